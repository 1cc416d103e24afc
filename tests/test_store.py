"""Model files: round trip of real (briefly trained) models, and every broken file refused in one line."""

import numpy as np
import pytest

from learn import modelfile
from learn.cycles import make_cycle_demos
from learn.data import load_lasa
from learn.demos import Demos
from learn.fitting import fit
from learn.modelfile import ModelFileError
from learn.store import load_model, save_model
from learn.train import preset


def _sub(d: Demos, step: int = 10) -> Demos:
    idx = lambda n: np.r_[0:n:step, n - 1]  # noqa: E731  (keep the end point)
    return Demos(x=[x[idx(len(x))] for x in d.x], t=[t[idx(len(t))] for t in d.t], source=d.source,
                 kind=d.kind, meta=d.meta)


@pytest.fixture(scope="module")
def discrete_model():
    return fit(_sub(load_lasa("Angle")), settings=preset("fast", iterations=5), progress=False, evaluate=False)


@pytest.fixture(scope="module")
def model_file(tmp_path_factory, discrete_model):
    path = tmp_path_factory.mktemp("m") / "angle.lfd"
    save_model(path, discrete_model)
    return path


def test_round_trip_is_exact(discrete_model, model_file):
    back = load_model(model_file)
    x = np.random.default_rng(0).normal(scale=30.0, size=(50, 2))
    np.testing.assert_array_equal(back.velocity(x), discrete_model.velocity(x))
    np.testing.assert_array_equal(back.lyapunov(x), discrete_model.lyapunov(x))
    batch = back.velocity(x)
    for i in range(5):       # the one-point serving path gives the batch's answer
        np.testing.assert_allclose(back.velocity(x[i]), batch[i], rtol=1e-9, atol=1e-12 * np.abs(batch).max())
    assert back.kind == "discrete" and back.dim == 2
    np.testing.assert_array_equal(back.target, discrete_model.target)
    assert back.scale == discrete_model.scale
    md = back.metadata
    for key in ("kind", "dims", "target", "scale", "architecture", "training", "fit", "software", "source",
                "created", "data"):
        assert key in md, key
    assert md["training"]["iterations"] == 5 and md["source"] == "lasa:Angle"


def test_periodic_round_trip(tmp_path):
    m = fit(make_cycle_demos("ellipse", n_demos=2), settings=preset("fast", iterations=3), progress=False,
            evaluate=False)
    save_model(tmp_path / "e.lfd", m)
    back = load_model(tmp_path / "e.lfd")
    x = np.random.default_rng(1).normal(loc=[0.45, 0.05], scale=0.1, size=(20, 2))
    np.testing.assert_allclose(back.velocity(x), m.velocity(x), rtol=1e-12, atol=1e-15)
    assert back.kind == "periodic"


def test_world_frame_survives_the_round_trip(tmp_path):
    d = _sub(load_lasa("Angle"), 50)
    d.x = [x / 1000.0 for x in d.x]
    d.meta = {"units": "m", "frame": {"origin": [0.5, 0.0, 0.1], "axes": [[1, 0, 0], [0, 1, 0]]}}
    m = fit(d, settings=preset("fast", iterations=2), progress=False, evaluate=False)
    save_model(tmp_path / "w.lfd", m)
    back = load_model(tmp_path / "w.lfd")
    assert back.dim == 3
    p = np.array([[0.45, 0.02, 0.12]])
    np.testing.assert_array_equal(back.velocity(p), m.velocity(p))


def _one_line(e) -> str:
    assert "\n" not in str(e.value)
    return str(e.value)


def test_tampered_byte_is_refused(model_file, tmp_path):
    raw = bytearray(model_file.read_bytes())
    raw[-10] ^= 0xFF
    bad = tmp_path / "tampered.lfd"
    bad.write_bytes(bytes(raw))
    with pytest.raises(ModelFileError) as e:
        load_model(bad)
    assert str(bad) in _one_line(e) and "checksum" in str(e.value)


def test_truncated_and_foreign_files_are_refused(model_file, tmp_path):
    cut = tmp_path / "cut.lfd"
    cut.write_bytes(model_file.read_bytes()[:-100])
    with pytest.raises(ModelFileError, match="cut.lfd"):
        load_model(cut)
    foreign = tmp_path / "foreign.lfd"
    foreign.write_bytes(b"\x89PNG\r\n\x1a\n" + bytes(100))
    with pytest.raises(ModelFileError, match="not a model file"):
        load_model(foreign)
    with pytest.raises(ModelFileError, match="cannot read"):
        load_model(tmp_path / "missing.lfd")


def _rewrite(src, dst, edit_meta=None, edit_arrays=None):
    meta, arrays = modelfile.load(src)
    if edit_meta:
        edit_meta(meta)
    if edit_arrays:
        edit_arrays(arrays)
    modelfile.save(dst, meta, arrays)
    return dst


@pytest.mark.parametrize("edit_meta, edit_arrays, words", [
    (lambda m: m.update(format="something-else"), None, "not a motion model"),
    (lambda m: m.update(schema=99), None, "schema 99"),
    (lambda m: m.update(kind="spline"), None, "unknown model kind 'spline'"),
    (lambda m: m.pop("architecture"), None, "missing 'architecture'"),
    (lambda m: m.update(target=[0.0, 0.0, 0.0]), None, "target has shape"),
    (None, lambda a: a.pop("a"), "missing array"),
    (None, lambda a: a.update({"W": np.zeros((3, 3))}), "shape"),
])
def test_inconsistent_model_files_are_refused(model_file, tmp_path, edit_meta, edit_arrays, words):
    bad = _rewrite(model_file, tmp_path / "bad.lfd", edit_meta, edit_arrays)
    with pytest.raises(ModelFileError) as e:
        load_model(bad)
    msg = _one_line(e)
    assert words in msg and "bad.lfd" in msg


def test_learn_v1_point_to_point_files_are_refused_with_how_to_refit(model_file, tmp_path):
    old = _rewrite(model_file, tmp_path / "old.lfd", lambda m: m.update(schema=1))
    with pytest.raises(ModelFileError) as e:
        load_model(old)
    msg = _one_line(e)
    assert "schema 1" in msg and f"learn fit lasa:Angle -o {old}" in msg


def test_learn_v1_and_v2_periodic_files_are_refused_with_how_to_refit(tmp_path):
    m = fit(make_cycle_demos("ellipse", n_demos=2), progress=False, evaluate=False)
    save_model(tmp_path / "new.lfd", m)
    for schema in (1, 2):
        old = _rewrite(tmp_path / "new.lfd", tmp_path / "old.lfd", lambda meta: meta.update(schema=schema))
        with pytest.raises(ModelFileError) as e:
            load_model(old)
        msg = _one_line(e)
        assert f"schema {schema}" in msg and "periodic" in msg and f"learn fit synthetic:ellipse -o {old}" in msg


def test_learn_v2_point_to_point_files_still_load(model_file, tmp_path):
    old = _rewrite(model_file, tmp_path / "old.lfd", lambda m: m.update(schema=2))
    x = np.array([[0.4, 0.1], [0.5, 0.0]]) * 100
    np.testing.assert_array_equal(load_model(old).velocity(x), load_model(model_file).velocity(x))


def _raw_model(header: dict, body: bytes = b"") -> bytes:
    import hashlib
    import json
    import struct

    header = {"sha256": hashlib.sha256(body).hexdigest(), **header}
    text = json.dumps(header).encode()
    return modelfile.MAGIC + struct.pack("<IQ", modelfile.FORMAT_VERSION, len(text)) + text + body


@pytest.mark.parametrize("header, words", [
    ({"meta": {}, "arrays": {"w": {"dtype": "float64", "shape": [2 ** 30, 2 ** 30, 2 ** 10], "offset": 0, "nbytes": 8}}},
     "does not match"),
    ({"meta": {}, "arrays": {"w": {"dtype": "float64", "shape": [-1], "offset": 0, "nbytes": 8}}}, "corrupt index"),
    ({"meta": {}, "arrays": {"w": {"dtype": "float64", "shape": ["2"], "offset": 0, "nbytes": 8}}}, "corrupt index"),
    ({"meta": {}, "arrays": {"w": {"dtype": "object", "shape": [1], "offset": 0, "nbytes": 8}}}, "corrupt index"),
    ({"meta": [], "arrays": {}}, "corrupt header"),
])
def test_hostile_array_index_is_one_line(tmp_path, header, words):
    bad = tmp_path / "bad.lfd"
    bad.write_bytes(_raw_model(header, bytes(8)))
    with pytest.raises(ModelFileError, match=words) as e:
        load_model(bad)
    assert str(bad) in str(e.value) and "\n" not in str(e.value)


def test_deeply_nested_header_and_tiny_scale_are_refused(tmp_path, model_file):
    import hashlib
    import struct

    nested = tmp_path / "nested.lfd"
    text = b'{"meta": ' + b"[" * 20000 + b"]" * 20000 + b', "arrays": {}, "sha256": "' + \
        hashlib.sha256(b"").hexdigest().encode() + b'"}'
    nested.write_bytes(modelfile.MAGIC + struct.pack("<IQ", modelfile.FORMAT_VERSION, len(text)) + text)
    with pytest.raises(ModelFileError, match="corrupt header"):
        load_model(nested)
    tiny = _rewrite(model_file, tmp_path / "tiny.lfd", lambda m: m.update(scale=1e-300))
    with pytest.raises(ModelFileError, match="scale 1e-300 outside"):
        load_model(tiny)


def test_non_files_and_huge_files_are_refused_unread(tmp_path):
    import os

    fifo = tmp_path / "fifo.lfd"
    os.mkfifo(fifo)
    with pytest.raises(ModelFileError, match="not a regular file \\(a FIFO\\)"):
        load_model(fifo)                            # would block forever in a plain open()
    with pytest.raises(ModelFileError, match="character device"):
        load_model("/dev/zero")
    with pytest.raises(ModelFileError, match="directory"):
        load_model(tmp_path)
    sparse = tmp_path / "sparse.lfd"
    with open(sparse, "wb") as f:
        f.truncate(1 << 30)
    with pytest.raises(ModelFileError, match="byte limit"):
        load_model(sparse)


def test_a_failed_write_names_the_model_file_and_devices_are_never_replaced(model_file, tmp_path):
    import subprocess
    import sys

    with pytest.raises(ModelFileError, match="/dev/full: exists and is not a regular file"):
        save_model("/dev/full", load_model(model_file))
    # a write that fails as on a full disk (the file-size limit: EFBIG, like ENOSPC a failed write())
    out = tmp_path / "out.lfd"
    code = ("import resource, signal, sys\n"
            "from learn.store import load_model, save_model\n"
            "m = load_model(sys.argv[1])\n"
            "signal.signal(signal.SIGXFSZ, signal.SIG_IGN)\n"
            "resource.setrlimit(resource.RLIMIT_FSIZE, (4096, 4096))\n"
            "from learn.modelfile import ModelFileError\n"
            "try:\n    save_model(sys.argv[2], m)\nexcept ModelFileError as e:\n    print(e)\n")
    r = subprocess.run([sys.executable, "-c", code, str(model_file), str(out)], capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 0 and "Traceback" not in r.stderr, r.stderr
    assert r.stdout.strip().startswith(f"{out}: cannot write (File too large)"), r.stdout
    assert not out.exists() and not out.with_name("out.lfd.tmp").exists()
