"""Demo sources (LASA in place, .npz, dispatch) and the one-line DemoError for every bad input."""

import io
import json

import numpy as np
import pytest

from learn.data import lasa_shapes, load_demos, load_lasa, load_npz, save_npz

from learn.demos import MAX_SAMPLES, DemoError, Demos, validate


def _demos(**kw) -> Demos:
    t = np.linspace(0, 1, 5)
    base = dict(x=[np.stack([t, t], 1), np.stack([t, 2 * t], 1)], t=[t, t.copy()], source="test")
    base.update(kw)
    return Demos(**base)


def _one_line(e: pytest.ExceptionInfo) -> str:
    msg = str(e.value)
    assert "\n" not in msg
    return msg


def test_lasa_shapes_are_the_30_sorted_names():
    names = lasa_shapes()
    assert len(names) == 30 and names == sorted(names)
    assert {"Angle", "Sine", "Multi_Models_1", "Multi_Models_4"} <= set(names)


def test_load_lasa_units_and_layout():
    d = load_lasa("Angle")
    assert len(d) == 7 and d.dim == 2 and d.kind == "discrete"
    assert d.meta["units"] == "mm" and d.source == "lasa:Angle"
    assert all(x.shape == (1000, 2) for x in d.x)
    assert np.allclose([x[-1] for x in d.x], 0.0)                       # LASA ends at the origin
    assert all(np.all(np.diff(t) > 0) for t in d.t)
    assert load_demos("lasa:angle").source == "lasa:Angle"              # case-insensitive name


def test_unknown_lasa_name_suggests_close_matches():
    with pytest.raises(DemoError) as e:
        load_demos("lasa:Angel")
    msg = _one_line(e)
    assert "unknown LASA shape" in msg and "Angle" in msg


def test_npz_round_trip(tmp_path):
    d = _demos(kind="periodic", meta={"units": "m", "task": "x"})
    save_npz(tmp_path / "d.npz", d)
    back = load_demos(str(tmp_path / "d.npz"))
    assert back.kind == "periodic" and back.meta == {"units": "m", "task": "x"}
    for a, b in zip(d.x, back.x):
        np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("kw, words", [
    (dict(x=[], t=[]), "no demonstrations"),
    (dict(x=[np.zeros((0, 2))], t=[np.zeros(0)]), "demo 0 is empty"),
    (dict(x=[np.zeros((1, 2))], t=[np.zeros(1)]), "single sample"),
    (dict(x=[np.zeros((3, 2)), np.zeros((3, 3))], t=[np.arange(3.0)] * 2), "demo 1 has dimension 3"),
    (dict(x=[np.array([[0, 0], [np.nan, 1], [2, 2]])], t=[np.arange(3.0)]), "NaN/inf sample at index 1"),
    (dict(x=[np.array([[0, 0], [1, np.inf], [2, 2]])], t=[np.arange(3.0)]), "NaN/inf"),
    (dict(x=[np.zeros((3, 2))], t=[np.array([0.0, 1.0, 1.0])]), "not strictly increasing at sample 2"),
    (dict(x=[np.zeros((3, 1))], t=[np.arange(3.0)]), "dimension 1 not supported"),
    (dict(x=[np.zeros((3, 2))], t=[np.arange(4.0)]), "times of shape"),
    (dict(kind="spiral"), "unknown kind"),
])
def test_validate_rejects_bad_demos_with_one_line(kw, words):
    with pytest.raises(DemoError) as e:
        validate(_demos(**kw))
    msg = _one_line(e)
    assert words in msg and msg.startswith("test:")


def test_bad_npz_files(tmp_path):
    junk = tmp_path / "junk.npz"
    junk.write_bytes(b"this is not a zip file at all")
    with pytest.raises(DemoError) as e:
        load_demos(str(junk))
    assert "not a readable .npz" in _one_line(e) and str(junk) in str(e.value)

    np.savez(tmp_path / "nodemos.npz", y=np.zeros(3))
    with pytest.raises(DemoError, match="no demonstrations"):
        load_npz(tmp_path / "nodemos.npz")

    np.savez(tmp_path / "notime.npz", x_0=np.zeros((3, 2)))
    with pytest.raises(DemoError, match="no matching time array t_0"):
        load_npz(tmp_path / "notime.npz")

    np.savez(tmp_path / "nan.npz", x_0=np.array([[0, 0], [np.nan, 0.0]]), t_0=np.arange(2.0))
    with pytest.raises(DemoError, match="NaN/inf sample at index 1"):
        load_demos(str(tmp_path / "nan.npz"))

    np.savez(tmp_path / "meta.npz", x_0=np.zeros((3, 2)), t_0=np.arange(3.0), meta=np.array("{not json"))
    with pytest.raises(DemoError, match="'meta' is not a JSON object"):
        load_npz(tmp_path / "meta.npz")

    np.savez(tmp_path / "obj.npz", x_0=np.array([object()], dtype=object), t_0=np.arange(1.0))
    with pytest.raises(DemoError, match="not a readable .npz"):       # pickles are refused
        load_npz(tmp_path / "obj.npz")


def test_dispatch_errors(tmp_path):
    with pytest.raises(DemoError, match="no such file"):
        load_demos(str(tmp_path / "missing.npz"))
    with pytest.raises(DemoError, match="is a directory"):
        load_demos(str(tmp_path))
    other = tmp_path / "notes.txt"
    other.write_text("hello")
    with pytest.raises(DemoError, match="unknown demo file type"):
        load_demos(str(other))
    with pytest.raises(DemoError, match="unknown synthetic cycle"):
        load_demos("cycle:circle")


def test_npz_content_sniffed_without_suffix(tmp_path):
    save_npz(tmp_path / "d.npz", _demos())
    (tmp_path / "d.npz").rename(tmp_path / "d.bin")
    assert len(load_demos(str(tmp_path / "d.bin"))) == 2
    assert json.loads(json.dumps(load_demos("cycle:ellipse").meta))["units"] == "m"


@pytest.mark.parametrize("content", [b"", b"not an mcap file, just text", b"\x89MCAP0\r\n" + b"\x00" * 40])
def test_bad_mcap_files_give_one_line_naming_the_file(tmp_path, content):
    p = tmp_path / "run.mcap"
    p.write_bytes(content)
    with pytest.raises(DemoError) as e:
        load_demos(str(p))
    assert str(p) in _one_line(e)


def test_a_zip_bomb_npz_is_refused_before_it_is_inflated(tmp_path):
    import subprocess
    import sys
    import zipfile

    bomb = tmp_path / "bomb.npz"                   # 600 MB of zeros in a ~0.6 MB zip member
    n = 600 * 1024 * 1024 // 8
    with zipfile.ZipFile(bomb, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        with zf.open("x_0.npy", "w", force_zip64=True) as f:
            np.lib.format.write_array_header_1_0(f, {"descr": "<f8", "fortran_order": False, "shape": (n,)})
            chunk = bytes(1 << 20)
            for _ in range(n * 8 // len(chunk)):
                f.write(chunk)
        zf.writestr("t_0.npy", b"")
    assert bomb.stat().st_size < 5 * 1024 * 1024
    # the child's peak RSS (VmHWM: ru_maxrss would carry the parent's over the fork and exec)
    code = ("import sys\nfrom learn.data import DemoError, load_demos\n"
            "try:\n    load_demos(sys.argv[1])\nexcept DemoError as e:\n    print(e)\n"
            "print(next(l.split()[1] for l in open('/proc/self/status') if l.startswith('VmHWM')))\n")
    r = subprocess.run([sys.executable, "-c", code, str(bomb)], capture_output=True, text=True, timeout=120)
    message, peak_kb = r.stdout.strip().splitlines()
    assert "Traceback" not in r.stderr and message.startswith(str(bomb)) and "limit of a demo file" in message
    assert int(peak_kb) < 300 * 1024, f"{int(peak_kb) // 1024} MB used to refuse it"
    # a member whose .npy header claims more than it holds (numpy would allocate the claim)
    liar = tmp_path / "liar.npz"
    with zipfile.ZipFile(liar, "w") as zf:
        header = io.BytesIO()
        np.lib.format.write_array_header_1_0(header, {"descr": "<f8", "fortran_order": False,
                                                      "shape": (10 ** 6, 10 ** 4)})
        zf.writestr("x_0.npy", header.getvalue() + bytes(64))
    with pytest.raises(DemoError, match="claims 80000000000 bytes") as e:
        load_demos(str(liar))
    assert str(liar) in _one_line(e)


def test_too_many_dimensions_or_samples_are_refused():
    with pytest.raises(DemoError, match="dimension 1000 not supported"):
        validate(Demos(x=[np.zeros((5, 1000))], t=[np.arange(5.0)], source="wide"))
    n = MAX_SAMPLES // 2 + 1
    with pytest.raises(DemoError, match="more than the 2000000 this tool learns from"):
        validate(Demos(x=[np.zeros((n, 2))] * 2, t=[np.arange(float(n))] * 2, source="long"))
