"""The collect command: record -> info -> repair -> export, and one-line errors (exit 2) for every user mistake."""

import json
import subprocess
import sys

import numpy as np
import pytest
from mcap.writer import Writer

from collect.cli import main
from collect.reader import read_recording


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    d = tmp_path_factory.mktemp("cli")
    out = d / "run.mcap"
    assert main(["record", "--task", "reach", "--demos", "2", "-o", str(out), "--seed", "5", "--quiet",
                 "--pushes", "gentle", "--rate", "50"]) == 0
    return d, out


def test_record_info_repair_export_round_trip(recorded, capsys, tmp_path):
    d, out = recorded
    rec = read_recording(out)
    assert rec.run.rate == 50.0 and rec.run.seed == 5 and len(rec.complete_episodes) == 2
    capsys.readouterr()

    assert main(["info", str(out)]) == 0
    text = capsys.readouterr().out
    assert "episodes  2: 2 complete" in text and "/panda/state" in text

    assert main(["info", str(out), "--json"]) == 0
    d_json = json.loads(capsys.readouterr().out)
    assert d_json["topics"]["/panda/state"]["rate_hz"] == pytest.approx(50.0, rel=1e-3)

    data = out.read_bytes()
    cut, fixed = tmp_path / "cut.mcap", tmp_path / "fixed.mcap"
    cut.write_bytes(data[: int(len(data) * 0.8)])
    assert main(["repair", str(cut), "-o", str(fixed)]) == 0
    assert "input was damaged" in capsys.readouterr().out
    assert main(["info", str(fixed)]) == 0
    capsys.readouterr()

    npz = tmp_path / "demos.npz"
    assert main(["export", str(out), "-o", str(npz)]) == 0
    assert "2 demos (discrete" in capsys.readouterr().out
    with np.load(npz, allow_pickle=False) as z:
        assert z["x_0"].shape[1] == 3 and json.loads(str(z["meta"]))["units"] == "m"


def bad_files(tmp_path, good):
    data = good.read_bytes()
    files = {"truncated": tmp_path / "cut.mcap", "empty": tmp_path / "empty.mcap",
             "not an MCAP": tmp_path / "text.mcap", "not an lfd-panda": tmp_path / "foreign.mcap"}
    files["truncated"].write_bytes(data[: len(data) // 2])
    files["empty"].write_bytes(b"")
    files["not an MCAP"].write_text("time,x,y\n0,1,2\n")
    with open(files["not an lfd-panda"], "wb") as f:
        w = Writer(f)
        w.start()
        sid = w.register_schema("foxglove.Log", "jsonschema", b"{}")
        cid = w.register_channel("/rosout", "json", sid)
        w.add_message(cid, log_time=0, data=b"{}", publish_time=0)
        w.finish()
    return files


def assert_one_line(err: str, path, what: str) -> None:
    lines = err.strip().splitlines()
    assert len(lines) == 1 and str(path) in lines[0] and what in lines[0], err
    assert "Traceback" not in err


def test_a_recording_is_never_replaced_unless_asked(recorded, capsys, tmp_path):
    _, out = recorded
    before = out.read_bytes()
    for command in ("record", "teleop"):
        assert main([command, "--task", "reach", "-o", str(out), "--quiet"][: 6 if command == "record" else 5]) == 2
        err = capsys.readouterr().err.strip()
        assert err.endswith("already exists (%d bytes); choose another -o or pass --overwrite" % len(before)), err
        assert str(out) in err and len(err.splitlines()) == 1
    assert out.read_bytes() == before
    again = tmp_path / "again.mcap"
    again.write_bytes(b"an older file")
    assert main(["record", "--task", "reach", "--demos", "1", "-o", str(again), "--quiet", "--rate", "50",
                 "--overwrite"]) == 0
    assert len(read_recording(again).complete_episodes) == 1


def test_bad_files_give_one_line_errors_and_exit_2(recorded, capsys, tmp_path):
    _, good = recorded
    for what, path in bad_files(tmp_path, good).items():
        for argv in (["info", str(path)], ["export", str(path), "-o", str(tmp_path / "o.npz")]):
            assert main(argv) == 2
            assert_one_line(capsys.readouterr().err, path, what)


def test_learn_fit_on_bad_files_gives_the_same_one_line_errors(recorded, capsys, tmp_path):
    from learn.cli import main as learn
    _, good = recorded
    for what, path in bad_files(tmp_path, good).items():
        assert learn(["fit", str(path), "-o", str(tmp_path / "m.model"), "-q", "--no-plot"]) == 2
        assert_one_line(capsys.readouterr().err, path, what)


def test_bad_options_are_one_line_errors(capsys, tmp_path):
    out = tmp_path / "x.mcap"
    cases = [
        (["record", "--demos", "1", "-o", str(out)], "--task is required"),
        (["record", "--task", "reach", "--demos", "0", "-o", str(out)], "--demos must be at least 1"),
        (["record", "--task", "reach", "--demos", "1", "-o", str(out), "--rate", "300"], "does not divide"),
        (["record", "--task", "nope", "--demos", "1", "-o", str(out)], "unknown task 'nope'"),
        (["record", "--task", "reach", "--demos", "1", "-o", str(out), "--pushes", "hard"], "neither a preset"),
        (["record", "--task", "reach", "--demos", "1", "-o", str(tmp_path / "no" / "x.mcap"), "--quiet"],
         "cannot write"),
        (["record", "--from-zenoh", "panda/**", "-o", str(out), "--duration", "-1"], "--duration must be > 0"),
        (["repair", str(tmp_path / "missing.mcap"), "-o", str(out)], "cannot open"),
        (["record", "--task", "reach", "--demos", "many", "-o", str(out)], "invalid int value: 'many'"),
        (["inspect", str(out)], "invalid choice: 'inspect'"),
    ]
    for argv, what in cases:
        assert main(argv) == 2, argv
        err = capsys.readouterr().err
        assert len(err.strip().splitlines()) == 1 and what in err, (argv, err)
    assert not out.exists()


def test_the_installed_command_prints_no_traceback(tmp_path):
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    p = subprocess.run([sys.executable, "-m", "collect.cli", "info", str(empty)], capture_output=True, text=True)
    assert p.returncode == 2
    assert_one_line(p.stderr, empty, "empty")
