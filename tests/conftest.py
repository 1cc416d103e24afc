"""Shared test set-up: one thread per numeric library (2-core machine), headless plotting."""

import os
import tempfile

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("MPLBACKEND", "Agg")
# passed checks are remembered by model bytes (learn.verdicts): each test session starts with none, so a
# test that serves a model runs the policy's check whatever an earlier session remembered
os.environ["LFD_PANDA_VERDICTS"] = tempfile.mkdtemp(prefix="lfd-verdicts-")

import torch  # noqa: E402

torch.set_num_threads(1)


import dataclasses  # noqa: E402

import numpy as np  # noqa: E402
import pytest  # noqa: E402


@pytest.fixture(scope="session")
def reach_model(tmp_path_factory):
    """(path, motion): a small point-to-point model to (0.5, 0, 0.3) m, trained here in a few seconds."""
    from learn import fit, save_model
    from learn.data import synthetic_reach
    from learn.train import PRESETS

    settings = dataclasses.replace(PRESETS["fast"], iterations=60, rollout_weight=0.0)
    motion = fit(synthetic_reach(np.array([0.5, 0.0, 0.3])), settings=settings, progress=False, evaluate=False)
    path = tmp_path_factory.mktemp("m") / "reach.lfd"
    save_model(path, motion)
    return path, motion


# A test that hangs fails on its own, with every thread's stack, instead of holding the suite until the CI's
# bound ends the whole run with no word of which test it was. The bound is far above any test's normal time
# (the LeRobot venv set-up, ~7 min on a fresh machine, runs in a fixture: the set-up phase gets longer).
PHASE_LIMIT_S = {"setup": 1800, "call": 600, "teardown": 300}


class _Hung(Exception):
    pass


def _on_alarm(signum, frame):
    raise _Hung("the test went past its time bound (tests/conftest.py PHASE_LIMIT_S); stacks are on stderr")


def _bounded(phase: str):
    import faulthandler
    import signal
    import sys

    limit = PHASE_LIMIT_S[phase]
    previous = signal.signal(signal.SIGALRM, _on_alarm)
    faulthandler.dump_traceback_later(limit - 1, exit=False, file=sys.__stderr__)
    signal.alarm(limit)
    try:
        yield
    finally:
        signal.alarm(0)
        faulthandler.cancel_dump_traceback_later()
        signal.signal(signal.SIGALRM, previous)


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_setup(item):
    yield from _bounded("setup")


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_call(item):
    yield from _bounded("call")


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_teardown(item):
    yield from _bounded("teardown")


def pytest_collection_modifyitems(session, config, items):
    """The mouse test (PyBullet's window under Xvfb, driven by xdotool) runs first, in a fresh test process:
    late in the suite its X server stopped answering xdotool (3 of 3 full runs, one of them a fresh-clone CI
    run alone on the machine) while it passed every run alone (14 of 14); the cause is not found yet."""
    first = [it for it in items if it.path.name == "test_teleop_gui.py"]
    items[:] = first + [it for it in items if it.path.name != "test_teleop_gui.py"]
