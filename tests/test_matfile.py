"""learn.matfile against scipy.io (a third-party reader and writer): LASA's files, files scipy writes, bad files."""

import subprocess
import sys

import numpy as np
import pytest
import scipy.io

from learn import matfile
from learn.data import _lasa_dir


@pytest.mark.parametrize("path", sorted(_lasa_dir().glob("*.mat")), ids=lambda p: p.stem)
def test_every_lasa_file_reads_as_scipy_reads_it(path):
    ours, theirs = matfile.load(path), scipy.io.loadmat(str(path))
    np.testing.assert_array_equal(ours["dt"], theirs["dt"])
    assert ours["demos"].shape == theirs["demos"].shape
    for i in range(theirs["demos"].shape[1]):
        mine, ref = ours["demos"][0, i][0, 0], theirs["demos"][0, i][0, 0]
        assert set(mine) == set(ref.dtype.names)
        for name in ref.dtype.names:
            assert mine[name].shape == ref[name].shape and mine[name].dtype == np.float64
            np.testing.assert_array_equal(mine[name], ref[name])


@pytest.mark.parametrize("compressed", [False, True])
def test_a_file_scipy_writes(tmp_path, compressed):
    """Numbers of every width (small elements included), a column-major matrix, a cell and a struct."""
    rng = np.random.default_rng(0)
    cell = np.empty((1, 3), dtype=object)
    cell[0, 0], cell[0, 1], cell[0, 2] = rng.normal(size=(2, 5)), np.arange(4, dtype=np.int16), np.float32(2.5)
    data = {"m": rng.normal(size=(3, 4)), "i8": np.array([[-3]], dtype=np.int8), "u16": np.arange(7, dtype=np.uint16),
            "big": np.arange(1000, dtype=np.int64).reshape(10, 100), "c": cell,
            "s": {"pos": rng.normal(size=(2, 6)), "t": np.linspace(0, 1, 6), "dt": 0.2}}
    path = tmp_path / "x.mat"
    scipy.io.savemat(path, data, do_compression=compressed)
    got = matfile.load(path)
    np.testing.assert_array_equal(got["m"], data["m"])
    assert got["i8"].tolist() == [[-3.0]]
    np.testing.assert_array_equal(got["u16"], data["u16"][None, :])
    np.testing.assert_array_equal(got["big"], data["big"])
    np.testing.assert_array_equal(got["c"][0, 0], cell[0, 0])
    np.testing.assert_array_equal(got["c"][0, 1], np.arange(4)[None, :])
    assert got["c"][0, 2].tolist() == [[2.5]]
    s = got["s"][0, 0]
    np.testing.assert_array_equal(s["pos"], data["s"]["pos"])
    np.testing.assert_array_equal(s["t"], data["s"]["t"][None, :])
    assert s["dt"].tolist() == [[0.2]]


def test_files_it_cannot_read_are_one_clear_error(tmp_path):
    lasa = (_lasa_dir() / "Angle.mat").read_bytes()
    cases = {
        "not.mat": (b"PK\x03\x04" + bytes(300), "not a MATLAB 5.0 MAT-file"),
        "cut.mat": (lasa[:5000], "truncated"),
        "tag.mat": (lasa[:128] + lasa[128:132], "truncated"),
        "garbled.mat": (lasa[:136] + bytes(len(lasa) - 136), "corrupt"),
    }
    for name, (data, words) in cases.items():
        (tmp_path / name).write_bytes(data)
        with pytest.raises(matfile.MatFileError, match=words):
            matfile.load(tmp_path / name)
    scipy.io.savemat(tmp_path / "complex.mat", {"z": np.array([1 + 2j])})
    with pytest.raises(matfile.MatFileError, match="complex"):
        matfile.load(tmp_path / "complex.mat")
    scipy.io.savemat(tmp_path / "char.mat", {"name": "Angle"})
    with pytest.raises(matfile.MatFileError, match="class 4"):
        matfile.load(tmp_path / "char.mat")
    # a cell claiming 10⁹ elements in a few bytes is refused before anything is allocated
    body = (np.array([6, 8], "<u4").tobytes() + np.array([1, 0], "<u4").tobytes()
            + np.array([5, 8], "<u4").tobytes() + np.array([1, 10 ** 9], "<i4").tobytes()
            + np.array([(1 << 16) | 1, 0], "<u4").tobytes()[:4] + b"c\0\0\0")
    element = np.array([14, len(body)], "<u4").tobytes() + body
    (tmp_path / "huge.mat").write_bytes(lasa[:128] + element)
    with pytest.raises(matfile.MatFileError, match="elements in"):
        matfile.load(tmp_path / "huge.mat")


def test_a_discrete_fit_of_a_lasa_shape_imports_no_scipy():
    """``learn fit lasa:<Shape>``'s path (the data, the fit, its metrics) stays free of scipy's 0.5 s of imports."""
    probe = ("import sys; from learn.data import load_lasa; from learn import fit; from learn.train import preset; "
             "from learn.fitting import evaluate_fit; d = load_lasa('Line'); "
             "m = fit(d, settings=preset('fast', iterations=5), progress=False, evaluate=False); "
             "evaluate_fit(m, d); print(sorted(k for k in sys.modules if k.split('.')[0] == 'scipy'))")
    r = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "[]"


def test_lasa_loads_through_this_reader_as_before():
    from learn.data import load_lasa

    d = load_lasa("Angle")
    ref = scipy.io.loadmat(str(_lasa_dir() / "Angle.mat"))["demos"]
    assert len(d.x) == 7
    for x, t, r in zip(d.x, d.t, ref[0]):
        np.testing.assert_array_equal(x, r[0, 0]["pos"].T)
        np.testing.assert_array_equal(t, r[0, 0]["t"].ravel())


def test_a_damaged_lasa_file_is_one_demo_error(tmp_path, monkeypatch):
    """A LASA install whose file is cut short: `learn fit lasa:Angle` says which shape and why."""
    from learn import data
    from learn.demos import DemoError

    (tmp_path / "Angle.mat").write_bytes((_lasa_dir() / "Angle.mat").read_bytes()[:3000])
    monkeypatch.setattr(data, "_lasa_dir", lambda: tmp_path)
    with pytest.raises(DemoError, match=r"lasa:Angle: cannot read the LASA file \(truncated"):
        data.load_lasa("Angle")
