"""learn.figure_process: the figure drawn in its own process is the figure drawn in place, and a job it cannot
take is drawn in place."""

import dataclasses

import numpy as np

from learn.data import load_lasa
from learn.demos import Demos
from learn.figure_process import FigureProcess
from learn.fitting import fit
from learn.metrics import reproductions
from learn.plots import plot_motion
from learn.rollout import task_velocity
from learn.train import preset


def _fitted():
    d = load_lasa("Angle")
    idx = np.r_[0:1000:20, 999]
    demos = Demos(x=[x[idx] for x in d.x[:2]], t=[t[idx] for t in d.t[:2]], source=d.source, kind="discrete",
                  meta=d.meta)
    motion = fit(demos, settings=preset("fast"), progress=False, evaluate=False)
    return motion, demos, reproductions(task_velocity(motion), demos.x, demos.t)


def test_the_process_draws_the_same_png_as_in_place_and_falls_back_when_it_cannot(tmp_path):
    motion, demos, repro = _fitted()
    here = plot_motion(motion, tmp_path / "here.png", demos=demos, reproductions=repro)
    with FigureProcess() as figure:
        figure.begin(motion, tmp_path / "there.png", demos=demos)
        figure.add_reproductions(repro)
        there = figure.result()
    assert there == tmp_path / "there.png" and there.read_bytes() == here.read_bytes()

    unpicklable = dataclasses.replace(motion, metadata={**motion.metadata, "hook": lambda: None})
    with FigureProcess() as figure:
        figure.begin(unpicklable, tmp_path / "fallback.png", demos=demos)
        figure.add_reproductions(repro)
        assert figure.result().read_bytes() == here.read_bytes()


def test_without_reproductions_the_process_computes_them_as_plot_motion_does(tmp_path):
    motion, demos, _ = _fitted()
    here = plot_motion(motion, tmp_path / "here.png", demos=demos)
    with FigureProcess() as figure:
        figure.begin(motion, tmp_path / "there.png", demos=demos)
        assert figure.result().read_bytes() == here.read_bytes()
