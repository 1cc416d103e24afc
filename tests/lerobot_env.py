"""The LeRobot virtualenv the export is proven with: ``.venv-lerobot`` at the repository root.

LeRobot 0.7.1 (with its ``dataset`` and ``training`` extras: the loader and ``lerobot-train``) needs
Python >= 3.12 and pins its own torch, so it cannot live in our ``.venv``; it gets a
virtualenv of its own, made from pyenv's Python 3.12 and guarded by a stamp holding the requirements it
was made with (a changed pin rebuilds it; an unchanged one costs nothing). PyPI's torch 2.13.0 for 3.12 is
the CUDA build: ~5.5 GB in the venv, it runs on the CPU. A machine without that Python fails loudly,
naming what to install — the proof is never skipped.

    python tests/lerobot_env.py          # make it (what `make lerobot-env` and the tests call)
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
VENV = Path(os.environ.get("LEROBOT_VENV", ROOT / ".venv-lerobot"))   # override: a measurement elsewhere
PYTHON312 = os.environ.get("LEROBOT_BASE_PYTHON", "/root/.pyenv/versions/3.12.1/bin/python")
REQUIREMENTS = ["torch==2.13.0", "lerobot[dataset,training]==0.7.1", "torchvision==0.28.0"]   # training: lerobot-train
STAMP = VENV / ".lfd-stamp"


class LeRobotEnvError(RuntimeError):
    """The LeRobot virtualenv cannot be made here (the message says what is missing)."""


def lerobot_python(log=print) -> Path:
    """The LeRobot venv's python, made first if its stamp is not the current requirements."""
    want = " ".join(REQUIREMENTS)
    py = VENV / "bin" / "python"
    if py.exists() and STAMP.exists() and STAMP.read_text() == want:
        return py
    if not Path(PYTHON312).exists():
        raise LeRobotEnvError(f"LeRobot 0.7.1 needs Python 3.12: {PYTHON312} is missing "
                              "(pyenv install 3.12.1, or set LEROBOT_BASE_PYTHON to a Python >= 3.12)")
    t0 = time.monotonic()
    if VENV.exists():
        shutil.rmtree(VENV)
    log(f"making {VENV} ({want}; ~5.5 GB, a few minutes the first time)")
    subprocess.run([PYTHON312, "-m", "venv", str(VENV)], check=True)
    # measured on this 2-core machine under load: 398 s from PyPI; a local wheelhouse gained nothing
    # (487 s: unpacking the CUDA libraries is the cost, not the download), so none is kept
    _pip(py, "install", "--quiet", *REQUIREMENTS)
    STAMP.write_text(want)
    log(f"{VENV} made in {time.monotonic() - t0:.0f} s")
    return py


def _pip(py: Path, *args: str) -> None:
    r = subprocess.run([str(py), "-m", "pip", *args], capture_output=True, text=True)
    if r.returncode != 0:
        tail = "\n".join(line for line in r.stderr.splitlines() if "is ignored: it is neither" not in line)[-2000:]
        raise LeRobotEnvError(f"pip {args[0]} {' '.join(REQUIREMENTS)} failed:\n{tail}")


if __name__ == "__main__":
    try:
        print(lerobot_python())
    except LeRobotEnvError as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(1)
