"""learn: stable dynamical systems from demonstrations (the neural-Lyapunov method, DESIGN §2).

The Python API every later stage uses::

    from learn import load_model
    motion = load_model("angle.lfd")      # no code executed from the file
    v = motion.velocity(x)                # numpy (d,) or (N, d) in the demos' units, no autograd

``fit(demos)`` learns one (``Demos`` from ``learn.data.load_demos``), ``save_model`` writes it.
Importing this package does not import torch; fitting does.
"""

from learn.data import load_demos

from learn.demos import Demos, DemoError
from learn.fit import fit
from learn.modelfile import ModelFileError
from learn.motion import LearnedMotion
from learn.store import load_model, save_model

__all__ = ["load_model", "save_model", "fit", "Demos", "DemoError", "LearnedMotion", "load_demos",
           "ModelFileError"]
