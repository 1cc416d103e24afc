"""``python -m learn.demo --out out`` (``make demo``): one LASA shape and one periodic shape, fitted,
checked and drawn, with a short Markdown report ``out/report.md`` embedding the figures."""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path


def run_demo(out: Path, shape: str = "Angle", cycle: str = "bean", iterations: int | None = None) -> Path:
    import torch

    from learn.check import check
    from learn.cli import fit_table
    from learn.data import load_demos
    from learn.fitting import fit
    from learn.plots import plot_motion
    from learn.store import save_model
    from learn.train import preset

    torch.set_num_threads(int(os.environ.get("OMP_NUM_THREADS", "1") or 1))
    out.mkdir(parents=True, exist_ok=True)
    settings = preset("fast") if iterations is None else preset("fast", iterations=iterations)
    sections = []
    for source, stem in ((f"lasa:{shape}", shape.lower()), (f"cycle:{cycle}", cycle)):
        demos = load_demos(source)
        motion = fit(demos, settings=settings)
        model = out / f"{stem}.lfd"
        save_model(model, motion)
        png = plot_motion(motion, out / f"{stem}.lfd.png", demos=demos)
        report = check(motion)
        print(fit_table(motion, str(model)))
        sections.append(f"## {source} ({motion.kind})\n\n![{stem}]({png.name})\n\n"
                        f"```\n{fit_table(motion, model.name)}\n```\n\n`learn check {model.name}`:\n\n"
                        f"```\n{report.table()}\n```\n")
    text = ("# learn demo\n\nStable dynamical systems learned from demonstrations with the neural-Lyapunov "
            "method (streamlines of the learned field, demonstrations dotted white, reproductions from the "
            "demos' starts solid red; the target, or the learned limit cycle in yellow).\n\n"
            + "\n".join(sections))
    path = out / "report.md"
    path.write_text(text)
    return path


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m learn.demo", description=__doc__.splitlines()[0])
    p.add_argument("--out", default="out")
    p.add_argument("--shape", default="Angle", help="LASA shape")
    p.add_argument("--cycle", default="bean", help="synthetic cycle: ellipse, bean, square")
    p.add_argument("--iterations", type=int, default=None, help=argparse.SUPPRESS)
    a = p.parse_args(argv)
    from learn.demos import DemoError
    try:
        path = run_demo(Path(a.out), a.shape, a.cycle, a.iterations)
    except (DemoError, OSError) as e:
        print(f"learn.demo: error: {e}", file=sys.stderr)
        return 2
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
