"""The shared training loop: presets, seeded reproducibility, early stopping keeps the best."""

import math

import pytest
import torch

from learn.train import PRESETS, OptimiseResult, TrainSettings, optimise, preset, set_seed


def _quadratic_problem(seed: int) -> tuple[torch.nn.Parameter, callable]:
    set_seed(seed)
    w = torch.nn.Parameter(torch.randn(5))
    target = torch.randn(5)
    noise = torch.Generator().manual_seed(seed)

    def loss(k: int) -> torch.Tensor:   # a noisy objective, so reproducibility is not trivial
        return ((w - target - 0.01 * torch.randn(5, generator=noise)) ** 2).sum()

    return w, loss


def test_presets_exist_with_the_papers_values():
    assert "fast" in PRESETS and "paper" in PRESETS
    p = PRESETS["paper"]
    assert (p.lr, p.lr_decay, p.iterations, p.batch) == (1e-5, 0.99, 2000, 64)
    assert p.rollout_iterations == 0            # the paper trains on the velocity loss (eq. 3) only
    assert isinstance(PRESETS["fast"], TrainSettings)
    assert preset("fast", seed=7).seed == 7 and PRESETS["fast"].seed == 0   # a copy, not the preset
    with pytest.raises(ValueError, match="unknown preset"):
        preset("nope")


def test_settings_round_trip_and_reject_unknown_keys():
    s = preset("fast", lr=3e-3)
    assert TrainSettings.from_dict(s.to_dict()) == s
    with pytest.raises(ValueError, match="unknown training settings"):
        TrainSettings.from_dict({"lr": 1.0, "learning_rate": 2.0})


def test_seeded_runs_are_identical_and_seeds_differ():
    settings = TrainSettings(lr=0.05, iterations=60, patience=1000)
    runs = []
    for seed in (3, 3, 4):
        w, loss = _quadratic_problem(seed)
        r = optimise([w], loss, settings, "t", progress=False)
        runs.append((w.detach().clone(), r))
    assert torch.equal(runs[0][0], runs[1][0]) and runs[0][1].history == runs[1][1].history
    assert not torch.equal(runs[0][0], runs[2][0])
    r = runs[0][1]
    assert isinstance(r, OptimiseResult) and r.iterations == 60 and len(r.history) == 60
    assert r.history[-1] < r.history[0] and r.best_loss == min(r.history)


def test_early_stopping_keeps_the_best_parameters():
    w = torch.nn.Parameter(torch.tensor([0.0]))
    # the loss is minimal at w = 1, but the learning rate is so large that AdamW overshoots and the
    # loss gets worse after the first steps: training must stop and restore the best w seen.
    def loss(k: int) -> torch.Tensor:
        return (w - 1.0).pow(2).sum()

    settings = TrainSettings(lr=0.6, iterations=500, patience=5, tolerance=0.0, lr_decay=1.0, grad_clip=None)
    seen = []

    def recording_loss(k: int) -> torch.Tensor:
        seen.append(float(w.detach()))
        return loss(k)

    r = optimise([w], recording_loss, settings, "t", progress=False)
    assert r.iterations < 500                      # stopped early
    best_w = seen[min(range(len(seen)), key=lambda i: r.history[i])]
    assert float(w.detach()) == best_w             # the parameters of the best evaluated loss
    assert float(loss(0).detach()) == r.best_loss


def test_non_finite_loss_stops_and_keeps_finite_parameters():
    w = torch.nn.Parameter(torch.tensor([2.0]))

    def loss(k: int) -> torch.Tensor:
        return (w ** 2).sum() if k < 3 else (w ** 2).sum() * math.inf

    r = optimise([w], loss, TrainSettings(lr=0.1, iterations=50), "t", progress=False)
    assert r.iterations == 3 and torch.isfinite(w).all()


def test_learning_rate_decays_every_n_iterations():
    # loss = w has a constant gradient, so each AdamW step moves w by exactly the current lr
    w = torch.nn.Parameter(torch.tensor([0.0], dtype=torch.float64))
    seen = []

    def loss(k: int) -> torch.Tensor:
        seen.append(float(w.detach()))
        return -w.sum() if k % 2 else w.sum() * 1.0 - 2 * w.sum()   # always d loss / dw = -1

    settings = TrainSettings(lr=1.0, iterations=9, lr_decay=0.5, lr_decay_every=3, patience=100,
                             grad_clip=None)
    optimise([w], loss, settings, "t", progress=False)
    steps = [b - a for a, b in zip(seen, seen[1:])]
    assert steps == pytest.approx([1.0, 1.0, 1.0, 0.5, 0.5, 0.5, 0.25, 0.25], rel=1e-6)
