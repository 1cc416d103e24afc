"""sim.world.pushes: human-like push profiles, seeded presets, schedule files with one-line errors, applied in sim."""


import numpy as np
import pytest

from sim.world.control import CartesianImpedanceController
from sim.world.pushes import PRESETS, Push, PushFileError, PushSchedule, load, preset, schedule
from sim.world.scene import World


def test_a_push_ramps_up_and_down_with_its_peak_and_duration():
    p = Push(1.0, 0.3, np.array([0.0, 30.0, 0.0]), "left")
    ts = np.linspace(0.9, 1.4, 5001)
    f = np.array([p.force_at(t) for t in ts])
    mag = np.linalg.norm(f, axis=1)
    on = ts[mag > 0]
    assert on.min() == pytest.approx(1.0, abs=1e-3) and on.max() == pytest.approx(1.3, abs=1e-3)
    assert mag.max() == pytest.approx(30.0, rel=1e-4)
    assert ts[mag.argmax()] == pytest.approx(1.15, abs=1e-3)
    k = mag.argmax()
    assert np.all(np.diff(mag[:k + 1]) >= 0) and np.all(np.diff(mag[k:]) <= 0)   # up, then down
    assert np.allclose(np.cross(f[k], [0, 1, 0]), 0)                               # along the peak
    assert p.active(1.1) and not p.active(1.31) and not p.active(0.99)


def test_schedule_sums_overlapping_pushes_and_reports_active_ones():
    s = PushSchedule([Push(1.0, 0.4, np.array([10.0, 0, 0]), "a"), Push(1.1, 0.2, np.array([0, 10.0, 0]), "b")])
    assert np.allclose(s.force_at(1.2), [10.0, 10.0, 0])
    assert [p.label for p in s.active(1.2)] == ["a", "b"]
    assert s.active(2.0) == [] and np.allclose(s.force_at(2.0), 0)
    assert s.end == pytest.approx(1.4)


def test_long_schedules_agree_with_summing_every_push():
    s = preset("rough", 3600.0, seed=0)            # an hour of pushes: found by bisection
    assert len(s.pushes) > 1000
    for t in np.random.default_rng(0).uniform(0, 3600.0, 300).tolist() + [p.t0 + p.duration / 2 for p in s.pushes[:50]]:
        brute = sum((p.force_at(t) for p in s.pushes), np.zeros(3))
        assert np.allclose(s.force_at(t), brute)
        assert [p.label for p in s.active(t)] == [p.label for p in s.pushes if p.active(t)]


@pytest.mark.parametrize("name", ["gentle", "human", "rough"])
def test_presets_are_seeded_human_like_and_mostly_in_the_plane(name):
    plane = np.array([[1.0, 0.0], [0.0, 0.0], [0.0, 1.0]])          # a vertical x-z plane
    a = preset(name, 60.0, seed=3, plane_axes=plane)
    b = preset(name, 60.0, seed=3, plane_axes=plane)
    c = preset(name, 60.0, seed=4, plane_axes=plane)
    assert a.to_json() == b.to_json() and a.to_json() != c.to_json()
    assert len(a.pushes) >= 8 and a.source == name
    for p in a.pushes:
        assert 0.1 <= p.duration <= 0.5 and 10.0 <= np.linalg.norm(p.force) <= 60.0
        assert abs(p.force[1]) <= 0.21 * np.linalg.norm(p.force)      # normal (y) share is small
        assert p.t1 <= 60.0
    gaps = [q.t0 - p.t1 for p, q in zip(a.pushes, a.pushes[1:])]
    assert min(gaps) > 1.5                                            # time to recover in between
    assert a.pushes[0].t0 >= 1.0


def test_preset_strength_is_ordered_and_none_is_empty():
    peak = {n: np.mean([np.linalg.norm(p.force) for p in preset(n, 120.0, seed=0).pushes])
            for n in ("gentle", "human", "rough")}
    assert peak["gentle"] < peak["human"] < peak["rough"]
    assert preset("none", 100.0).pushes == [] and set(PRESETS) == {"none", "gentle", "human", "rough"}
    with pytest.raises(ValueError, match="unknown push preset 'brutal'; valid: none, gentle"):
        preset("brutal", 10.0)


def test_schedule_file_round_trip(tmp_path):
    s = preset("human", 20.0, seed=1)
    f = tmp_path / "pushes.json"
    s.save(f)
    back = load(f)
    assert back.to_json() == s.to_json() and back.source == str(f)
    assert schedule(str(f), 5.0).to_json() == s.to_json()            # a file: taken as it is
    assert schedule("gentle", 30.0, seed=2).to_json() == preset("gentle", 30.0, seed=2).to_json()
    f.write_text('[{"t0": 1, "duration": 0.2, "force": [0, 20, 0]}]')
    assert load(f).pushes[0].label == "push0"


@pytest.mark.parametrize("content, problem", [
    ("not json", "not JSON"),
    ('{"t0": 1}', "expected a JSON list"),
    ('[3]', "push 0: expected an object"),
    ('[{"t0": 1, "duration": 0.2}]', "push 0: missing 'force'"),
    ('[{"t0": 1, "duration": 0.2, "force": [1, 2]}]', "force must be a list of 3"),
    ('[{"t0": 1, "duration": 0.2, "force": [1, NaN, 2]}]', "force must be a list of 3 finite"),
    ('[{"t0": -1, "duration": 0.2, "force": [1, 1, 2]}]', "t0 must be"),
    ('[{"t0": 1, "duration": 0, "force": [1, 1, 2]}]', "duration must be"),
    ('[{"t0": 1, "duration": true, "force": [1, 1, 2]}]', "duration must be"),
    ('[{"t0": 1, "duration": 0.2, "force": [1e4, 0, 0]}]', "exceeds"),
    ('[{"t0": 1, "duration": 0.2, "force": [1, 0, 0], "peak": 3}]', "unknown field"),
    ('[{"t0": 1, "duration": 0.2, "force": [1, 0, 0], "label": 3}]', "label must be a string"),
])
def test_bad_schedule_files_give_one_line_errors_naming_the_file(tmp_path, content, problem):
    f = tmp_path / "bad.json"
    f.write_text(content)
    with pytest.raises(PushFileError) as e:
        load(f)
    msg = str(e.value)
    assert str(f) in msg and problem in msg and "\n" not in msg


def test_missing_file_or_unknown_spec(tmp_path):
    with pytest.raises(PushFileError, match="no such push schedule file"):
        load(tmp_path / "nope.json")
    with pytest.raises(PushFileError, match="neither a preset"):
        schedule("hurricane", 10.0)


def test_a_push_displaces_the_arm_which_then_returns():
    with World() as w:
        p = w.panda
        p.reset_to_ee([0.5, 0.0, 0.25])
        c = CartesianImpedanceController(p)
        c.reset()
        x0 = p.ee_pose()[0]
        s = PushSchedule([Push(0.2, 0.3, np.array([0.0, 30.0, 0.0]), "side")])
        peak_dev = 0.0
        for _ in range(1500):
            r = p.read()
            p.apply_external_force(s.force_at(w.t), r.ee_position)
            p.apply_torques(c.hold(w.dt, r))
            w.step()
            peak_dev = max(peak_dev, r.ee_position[1] - x0[1])
        assert 0.005 < peak_dev < 0.05                       # pushed sideways by ~K⁻¹ F
        assert np.linalg.norm(p.ee_pose()[0] - x0) < 2e-3   # and back after the push
