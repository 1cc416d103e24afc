"""The `learn` command end to end (subprocesses): fit + check on a real shape, and one-line errors."""

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from learn import modelfile

ENV = {**os.environ, "OMP_NUM_THREADS": "1", "MPLBACKEND": "Agg"}
LEARN = Path(sys.executable).with_name("learn")       # the console command a user types (learn.cli:entry)


def learn(*args: str, cwd: Path | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([str(LEARN), *args], capture_output=True, text=True, env=ENV, cwd=cwd, timeout=300)


def assert_one_line_error(r: subprocess.CompletedProcess, *words: str) -> str:
    assert r.returncode == 2, (r.returncode, r.stdout, r.stderr)
    err = r.stderr.strip()
    assert "Traceback" not in r.stderr
    assert len(err.splitlines()) == 1, r.stderr
    for w in words:
        assert w in err, (w, err)
    return err


@pytest.fixture(scope="module")
def fitted(tmp_path_factory):
    here = tmp_path_factory.mktemp("cli")        # no -o: the model is named after the source, here
    r = learn("fit", "lasa:Line", "--iterations", "8", "--seed", "2", "-q", "--subsample", "4", cwd=here)
    assert r.returncode == 0, r.stderr
    out = here / "Line.lfd"
    assert "wrote Line.lfd and Line.lfd.png" in r.stdout
    return out, r


def test_fit_prints_the_table_and_writes_model_and_figure(fitted):
    """... and all of it reaches a pipe: the command leaves with os._exit, after flushing."""
    out, r = fitted
    for word in ("train s", "loss", "SEA", "Vrmse", "DTWD", "convergence"):
        assert word in r.stdout, word
    assert r.stdout.endswith("wrote Line.lfd and Line.lfd.png\n")
    assert out.exists() and Path(str(out) + ".png").stat().st_size > 10_000
    meta, _ = modelfile.load(out)
    assert meta["training"]["seed"] == 2 and meta["source"] == "lasa:Line"


def test_check_passes_on_the_fitted_model(fitted):
    out, _ = fitted
    r = learn("check", str(out), "--samples", "20000")
    assert r.returncode == 0, r.stdout + r.stderr
    assert "PASS" in r.stdout and "dV/dt < 0" in r.stdout


def _npz(path: Path, **arrays) -> str:
    np.savez(path, **arrays)
    return str(path)


def test_bad_inputs_give_one_line_errors(tmp_path):
    t = np.arange(3.0)
    cases = [
        (_npz(tmp_path / "nan.npz", x_0=np.array([[0, 0], [np.nan, 1], [2, 2]]), t_0=t), ("NaN", "nan.npz")),
        (_npz(tmp_path / "empty.npz", x_0=np.zeros((0, 2)), t_0=np.zeros(0)), ("empty", "empty.npz")),
        (_npz(tmp_path / "one.npz", x_0=np.zeros((1, 2)), t_0=np.zeros(1)), ("single sample",)),
        (_npz(tmp_path / "dims.npz", x_0=np.zeros((3, 2)), t_0=t, x_1=np.zeros((3, 3)), t_1=t), ("dimension 3",)),
        ("lasa:Angel", ("unknown LASA shape", "Angle")),
    ]
    garbage = tmp_path / "garbage.npz"
    garbage.write_bytes(os.urandom(300))
    cases.append((str(garbage), ("not a readable .npz", "garbage.npz")))
    fake_mcap = tmp_path / "run.mcap"
    fake_mcap.write_bytes(b"definitely not mcap")
    cases.append((str(fake_mcap), ("run.mcap",)))        # the collect reader's error, one line too
    for source, words in cases:
        assert_one_line_error(learn("fit", source, "-o", str(tmp_path / "m.lfd")), *words)
    assert not (tmp_path / "m.lfd").exists()


def test_bad_model_files_and_usage_give_one_line_errors(tmp_path, fitted):
    out, _ = fitted
    cut = tmp_path / "cut.lfd"
    cut.write_bytes(out.read_bytes()[:500])
    assert_one_line_error(learn("check", str(cut)), "cut.lfd")
    assert_one_line_error(learn("check", str(tmp_path / "none.lfd")), "none.lfd", "cannot read")
    assert_one_line_error(learn("fit"), "source")                                # missing argument
    assert_one_line_error(learn("fit", "lasa:Line", "-o", str(tmp_path / "no" / "m.lfd")), "does not exist")
    assert_one_line_error(learn("bench", "lasa", "--shapes", "Nope"), "unknown LASA shape")
    assert_one_line_error(learn("frobnicate"), "invalid choice")


def test_python_m_learn_cli_is_the_same_command(tmp_path):
    """``python -m learn.cli`` (what profilers and debuggers run) exits normally with the same codes."""
    r = subprocess.run([sys.executable, "-m", "learn.cli", "fit", "lasa:Angel"], capture_output=True, text=True,
                       env=ENV, timeout=120)
    assert_one_line_error(r, "unknown LASA shape")


def test_preset_names_offered_by_the_cli_are_the_training_presets():
    from learn.cli import PRESET_NAMES
    from learn.train import PRESETS

    assert set(PRESET_NAMES) == set(PRESETS)


def _threads_after_import(modules: str, **env: str) -> int:
    """OS threads of a fresh Python that imported ``modules`` and numpy and multiplied two matrices."""
    probe = f"import os, {modules}numpy; numpy.ones((64, 64)) @ numpy.ones((64, 64)); print(len(os.listdir('/proc/self/task')))"
    clean = {k: v for k, v in os.environ.items() if k not in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS")}
    r = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, env={**clean, **env}, timeout=120)
    assert r.returncode == 0, r.stderr
    return int(r.stdout.split()[-1])


@pytest.mark.parametrize("cli", ["learn.cli", "sim.cli", "serve.cli", "collect.cli"])
def test_every_command_runs_one_blas_thread_unless_asked(cli):
    """OpenBLAS reads OMP_NUM_THREADS once, when numpy is first imported: each CLI module sets it before that."""
    assert _threads_after_import("") >= 2, "numpy alone starts no BLAS thread here: the test below could not fail"
    one = _threads_after_import(f"{cli}, ")
    assert _threads_after_import(f"{cli}, ", OMP_NUM_THREADS="2") == one + 1      # the user's choice is kept


def test_the_package_imports_lazily_and_its_names_stay_what_they_name():
    """``import learn`` loads no numpy (the CLIs choose the BLAS threads first); an exported name is the
    function or class even when its module was imported before (no module shadows it)."""
    probe = ("import sys, learn; assert 'numpy' not in sys.modules, 'import learn loaded numpy'\n"
             "import learn.fitting, learn.store, learn.data, learn.demos, learn.motion, learn.modelfile\n"
             "from learn import *\n"
             "assert all(callable(v) for v in (fit, load_model, save_model, load_demos, Demos, LearnedMotion))\n"
             "assert issubclass(DemoError, Exception) and issubclass(ModelFileError, Exception)\n"
             "assert learn.fit is fit and sorted(learn.__all__) == sorted(['load_model', 'save_model', 'fit', "
             "'Demos', 'DemoError', 'LearnedMotion', 'load_demos', 'ModelFileError'])")
    r = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, env=ENV, timeout=120)
    assert r.returncode == 0, r.stderr
    with pytest.raises(AttributeError, match="no attribute 'nothing'"):
        __import__("learn").nothing
