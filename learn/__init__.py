"""learn: stable dynamical systems from demonstrations (the neural-Lyapunov method, DESIGN §2).

The Python API every later stage uses::

    from learn import load_model
    motion = load_model("angle.lfd")      # no code executed from the file
    v = motion.velocity(x)                # numpy (d,) or (N, d) in the demos' units, no autograd

``fit(demos)`` learns one (``Demos`` from ``learn.data.load_demos``), ``save_model`` writes it.
Importing this package does not import torch; fitting does.
"""

import importlib

# Imported on first use (PEP 562): ``import learn.cli`` then loads no numpy before the CLI has chosen the number
# of BLAS threads (OpenBLAS reads it once, when numpy is first imported). No submodule is named like an export:
# importing it would rebind the package's attribute to the module.
_EXPORTS = {"load_model": "learn.store", "save_model": "learn.store", "fit": "learn.fitting", "Demos": "learn.demos",
            "DemoError": "learn.demos", "LearnedMotion": "learn.motion", "load_demos": "learn.data",
            "ModelFileError": "learn.modelfile"}
__all__ = list(_EXPORTS)


def __getattr__(name: str):
    if name not in _EXPORTS:
        raise AttributeError(f"module 'learn' has no attribute {name!r}")
    value = getattr(importlib.import_module(_EXPORTS[name]), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted([*globals(), *_EXPORTS])
