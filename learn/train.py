"""The training loop shared by every model: AdamW, an exponential learning-rate schedule, early
stopping that keeps the best parameters, fixed seeds and a progress bar.

Importing this module does not import torch (the point-to-point fit never needs it).
Models supply a ``loss_fn(iteration) -> scalar tensor`` (the iteration index lets them draw their own
mini-batch or change a curriculum); ``optimise`` does the rest.

Learning-rate schedule: ``lr_k = lr · lr_decay ** (k // lr_decay_every)``. The paper states "AdamW,
lr 1e-5, decay 0.99" without saying what decays; we read it as an exponential learning-rate decay of
0.99 applied every ``lr_decay_every = 20`` iterations (over 2000 iterations the rate ends at
0.99**100 ≈ 0.37 of its start; a per-iteration 0.99 would leave 2e-9 of it, i.e. training would stop
after a few hundred steps). AdamW's own ``weight_decay`` is a separate field.
"""

from __future__ import annotations

import math
import random
import time
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING, Callable, Iterable

import numpy as np

from learn.progress import Progress

if TYPE_CHECKING:
    import torch


@dataclass
class TrainSettings:
    lr: float = 1e-2
    iterations: int = 1000
    batch: int | None = None          # samples per velocity mini-batch; None = full batch
    weight_decay: float = 0.0         # AdamW decoupled weight decay
    lr_decay: float = 0.99            # multiplicative factor ...
    lr_decay_every: int = 4           # ... applied every this many iterations
    seed: int = 0
    patience: int = 300               # stop after this many iterations without improvement ...
    tolerance: float = 1e-4           # ... where improvement means loss < best · (1 − tolerance)
    # Unused since learn v2 (the v1 point-to-point model's rollout phase); kept because callers set
    # them (serve's bench and tests pass rollout_weight=0) and old model files record them.
    rollout_iterations: int = 120
    rollout_lr: float = 4e-3
    rollout_weight: float = 2.0
    rollout_horizon: int = 20         # integration steps per shooting segment
    rollout_segments: int = 1024      # shooting segments per iteration (drawn along the demos)
    grad_clip: float | None = 10.0    # max gradient norm (None = no clipping)

    def to_dict(self) -> dict:
        return {k: getattr(self, k) for k in self.__dataclass_fields__}

    @classmethod
    def from_dict(cls, d: dict) -> "TrainSettings":
        unknown = set(d) - set(cls.__dataclass_fields__)
        if unknown:
            raise ValueError(f"unknown training settings: {sorted(unknown)}")
        return cls(**d)


PRESETS: dict[str, TrainSettings] = {
    # The point-to-point model (learn.discrete) is fitted in closed form plus L-BFGS: it reads only
    # ``seed`` and ``iterations`` (a cap on its L-BFGS iterations) from these. The periodic model
    # trains with ``optimise`` and reads the phase-1 fields; the rollout fields are unused since v2.
    "fast": TrainSettings(),
    # the periodic model trained twice as long, stopping later (not benchmarked for issue 10); the
    # point-to-point model is the same as with "fast" (its L-BFGS stops by itself well below the cap)
    "accurate": TrainSettings(iterations=2000, patience=600),
    # The paper's settings (Sec. IV): AdamW, lr 1e-5, decay 0.99 (read as lr ×0.99 every 20
    # iterations, see the module docstring), 2000 iterations, batch 64, velocity loss (eq. 3) only,
    # no early stopping; weight decay is AdamW's usual 1e-2 (the paper does not give one).
    "paper": TrainSettings(lr=1e-5, iterations=2000, batch=64, weight_decay=1e-2, lr_decay=0.99,
                           lr_decay_every=20, patience=2000, tolerance=0.0, rollout_iterations=0,
                           grad_clip=None),
}


def preset(name: str, **overrides) -> TrainSettings:
    """A copy of a named preset with some fields replaced (e.g. ``preset("fast", seed=3)``)."""
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r} (choose from {', '.join(PRESETS)})")
    return replace(PRESETS[name], **overrides)


def set_seed(seed: int) -> None:
    import torch

    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


@dataclass
class OptimiseResult:
    iterations: int
    final_loss: float
    best_loss: float
    seconds: float
    history: list[float] = field(default_factory=list)


def optimise(params: "Iterable[torch.nn.Parameter] | torch.nn.Module",
             loss_fn: "Callable[[int], torch.Tensor]", settings: TrainSettings, label: str,
             progress: bool = True) -> OptimiseResult:
    """Minimise ``loss_fn`` with AdamW; on return the parameters hold the best values seen.

    The loss of iteration k is evaluated with the parameters *before* step k, so "best" refers to
    parameters actually evaluated. A non-finite loss stops training (the best parameters are kept).
    """
    import torch   # here, not at the top: the settings and presets are read without torch

    params = list(params.parameters()) if isinstance(params, torch.nn.Module) else list(params)
    # fused: one kernel for the whole update; the small models here are bound by per-op overhead
    opt = torch.optim.AdamW(params, lr=settings.lr, weight_decay=settings.weight_decay, fused=True)
    every = max(int(settings.lr_decay_every), 1)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda k: settings.lr_decay ** (k // every))
    best, best_state, since_best = math.inf, [p.detach().clone() for p in params], 0
    history: list[float] = []
    t0 = time.monotonic()
    k = 0
    with Progress(settings.iterations, label, enabled=progress) as bar:
        for k in range(settings.iterations):
            opt.zero_grad(set_to_none=True)
            loss = loss_fn(k)
            value = float(loss.detach())
            if not math.isfinite(value):
                break
            history.append(value)
            if value < best * (1.0 - settings.tolerance) or best == math.inf:
                since_best = 0
            else:
                since_best += 1
            if value < best:
                best = value
                best_state = [p.detach().clone() for p in params]
            if since_best >= settings.patience:
                break
            loss.backward()
            if settings.grad_clip is not None:
                torch.nn.utils.clip_grad_norm_(params, settings.grad_clip)
            opt.step()
            sched.step()
            bar.update(1, postfix=f"loss {value:.3e}")
    with torch.no_grad():
        for p, b in zip(params, best_state):
            p.copy_(b)
    return OptimiseResult(iterations=len(history), final_loss=history[-1] if history else math.nan,
                          best_loss=best, seconds=time.monotonic() - t0, history=history)


__all__ = ["TrainSettings", "PRESETS", "preset", "set_seed", "OptimiseResult", "optimise"]
