"""``learn`` — fit, check and benchmark stable motions (a thin layer over the library).

    learn fit SOURCE -o MODEL [--kind discrete|periodic] [--preset fast|accurate|paper] [--seed N]
    learn check MODEL [--samples N]
    learn bench lasa [--shapes A B ...] [--scale 100] [--train-demos 0,1,2,3] [--out DIR]
    learn bench peers [--shapes ...] [--train-demos 0,1,2,3]     DMP, CLF-DM, SEDS on the same protocol
    learn bench seeds [--shapes ...]                             5 seeds per shape
    learn bench fit-time [--shapes ...]                          `learn fit` end to end
    learn bench periodic [--out DIR]

SOURCE is ``lasa:<Shape>``, ``cycle:<ellipse|bean|square>``, a demo ``.npz``, a ``collect record``
``.mcap``, or ROS 2 bag(s): a rosbag2 directory, a ROS 2 ``.mcap``, a directory of bags (``--topic``). Exit codes: 0 ok, 1 a check failed, 2 bad input (one line on stderr, never a traceback).
"""

from __future__ import annotations

import argparse
import math
import os
import sys
from pathlib import Path

# One BLAS thread unless the user asked for more. OpenBLAS reads this once, when numpy is first imported (by
# the imports below); the matrices here are small and the machine shared: two threads made a LASA fit slower
# (`learn fit lasa:Angle`, 7 alternating runs: 3.69 s median against 4.29 s).
os.environ.setdefault("OMP_NUM_THREADS", "1")

from learn.demos import DemoError
from learn.errors import first_line
from learn.modelfile import ModelFileError

EXIT_OK, EXIT_FAIL, EXIT_USAGE = 0, 1, 2
# the names of learn.train.PRESETS, spelled here so that parsing arguments does not import torch
# (tests/test_cli.py checks the two agree)
PRESET_NAMES = ("fast", "accurate", "paper")


class UsageError(Exception):
    """A user mistake found by the CLI itself (message: one line)."""


class _Parser(argparse.ArgumentParser):
    def error(self, message: str):  # one line instead of usage + message
        raise UsageError(f"{self.prog}: {message}")


def _user_errors() -> tuple[type[BaseException], ...]:
    """The errors that are a user's mistake: one line, exit 2. Read when an exception arrives: a recording's
    error can only come from ``collect.mcap_io`` once it is loaded, so it is not imported for this (0.06 s)."""
    errors: list[type[BaseException]] = [DemoError, ModelFileError, UsageError, OSError]
    mcap_io = sys.modules.get("collect.mcap_io")
    if mcap_io is not None:
        errors.append(mcap_io.RecordingError)
    return tuple(errors)


def _fmt(x, spec: str = ".3g") -> str:
    return "n/a" if x is None or (isinstance(x, float) and math.isnan(x)) else format(x, spec)


def fit_table(motion, model_path: str) -> str:
    """The short summary ``learn fit`` prints (lengths shown in mm when the demos are in metres)."""
    md = motion.metadata
    u = md.get("units") or "units"
    to_mm = 1000.0 if u == "m" else 1.0        # metres -> mm for display; the metadata keeps demo units
    du = "mm" if u == "m" else u
    fitinfo, m = md.get("fit", {}), md.get("metrics", {})

    def mm(key: str, power: int = 1) -> float | None:
        return None if m.get(key) is None else m[key] * to_mm ** power

    rows = [("model", f"{model_path} ({motion.kind}, {md['dims']['task']}-D task, {u})"),
            ("train s", _fmt(fitinfo.get("train_seconds"), ".1f")
             + (f"  ({fitinfo['iterations']} iterations)" if fitinfo.get("iterations") else
                f"  (closed form, {_fmt(fitinfo.get('cpu_seconds'), '.1f')} s CPU)" if "iterations" in fitinfo else "")),
            ("loss", _fmt(fitinfo.get("loss"), ".3e"))]
    twist = fitinfo.get("twist") or {}
    if len(twist.get("tried", ())) > 1:       # the demos come round to the target from behind (learn.twist)
        c, (star, twisted) = twist["tried"][1], twist["reproduction_rms"][:2]
        verdict = "kept" if twist.get("kept") else "not kept (no clear gain)"
        rows.append(("twist", f"c = {c:g} rad per unit radius, {verdict}: reproductions {star:.3g} -> {twisted:.3g} "
                              "rms (normalised)"))
    if motion.kind == "discrete":
        rows += [("SEA", f"{_fmt(mm('sea', 2))} {du}²"), ("Vrmse", f"{_fmt(mm('vrmse'))} {du}/s"),
                 ("DTWD", f"{_fmt(mm('dtwd'))} {du}"), ("final error", f"{_fmt(mm('final_error'))} {du}"),
                 ("convergence", f"{_fmt(100 * m['convergence'] if 'convergence' in m else None, '.1f')}% "
                                 f"of {m.get('convergence_detail', {}).get('starts', '?')} grid starts")]
    else:
        rows += [("cycle distance", f"mean {_fmt(mm('cycle_mean'))} {du} ({_fmt(m.get('cycle_mean_pct'), '.2f')}%), "
                                    f"max {_fmt(mm('cycle_max'))} {du} ({_fmt(m.get('cycle_max_pct'), '.2f')}%)"),
                 ("period", f"{_fmt(m.get('period_learned'))} s (demos {_fmt(m.get('period_demo'))} s, "
                            f"error {_fmt(m.get('period_error_pct'), '.1f')}%)"),
                 ("convergence", f"{_fmt(100 * m['reach_fraction'] if 'reach_fraction' in m else None, '.0f')}% "
                                 f"of {m.get('starts', '?')} random starts reach the cycle "
                                 f"(median {_fmt(m.get('reach_time_median'), '.2f')} s)")]
    w = max(len(k) for k, _ in rows)
    return "\n".join(f"{k:<{w}}  {v}" for k, v in rows)


def subsample(demos, k: int):
    """Every ``k``-th sample of each demo, end point kept (quick looks and tests)."""
    from learn.demos import Demos

    if k < 1:
        raise UsageError("--subsample must be >= 1")
    pick = lambda n: sorted(set(range(0, n, k)) | {n - 1})  # noqa: E731
    return Demos(x=[x[pick(len(x))] for x in demos.x], t=[t[pick(len(t))] for t in demos.t],
                 source=demos.source, kind=demos.kind, meta=demos.meta)


def default_model_path(source: str) -> Path:
    """``run.mcap`` → ``run.lfd``, ``lasa:Angle`` → ``Angle.lfd``, a bag directory → ``<dir>.lfd``,
    in the current directory."""
    name = source.split(":", 1)[1] if source.startswith(("lasa:", "cycle:")) else Path(source.rstrip("/")).stem
    return Path((name or "model") + ".lfd")


def cmd_fit(a: argparse.Namespace) -> int:
    from learn.data import load_demos

    out = Path(a.output) if a.output else default_model_path(a.source)
    if out.is_dir():
        raise UsageError(f"{out}: is a directory; -o wants a model file name")
    if not out.parent.exists():
        raise UsageError(f"{out.parent}: output directory does not exist")
    bag = None
    if not a.source.startswith(("lasa:", "cycle:")):   # collect's ROS 2 readers only for a file (0.13 s to import)
        from collect.ros2bag import BagSelection

        bag = BagSelection(topic=a.topic, child_frame=a.child_frame, episodes_topic=a.episodes_topic, gap=a.gap)
    demos = load_demos(a.source, include_aborted=a.include_aborted, bag=bag)   # bad input fails here, before torch
    if demos.meta.get("skipped"):
        print(f"note: {demos.meta['skipped']}", file=sys.stderr)
    if a.subsample is not None:
        demos = subsample(demos, a.subsample)
    if a.iterations is not None and a.iterations < 1:
        raise UsageError("--iterations must be >= 1")
    from contextlib import nullcontext

    from learn.figure_process import FigureProcess
    from learn.fitting import evaluate_fit, fit, jsonable
    from learn.metrics import reproductions
    from learn.rollout import task_velocity
    from learn.store import save_model
    from learn.train import preset

    _threads()
    settings = preset(a.preset) if a.iterations is None else preset(a.preset, iterations=a.iterations)
    png = out.with_name(out.name + ".png")
    # the figure's process imports matplotlib during the fit and draws during the reproductions and metrics:
    # a second core's work
    with nullcontext() if a.no_plot else FigureProcess() as figure:
        motion = fit(demos, kind=a.kind, settings=settings, seed=a.seed, progress=not a.quiet, evaluate=False)
        if figure is not None:            # it draws the field while the reproductions are computed here
            figure.begin(motion, png, demos=demos)
        repro = None
        if motion.kind == "discrete":     # computed once: for the fit metrics and for the figure
            repro = reproductions(task_velocity(motion), demos.x, demos.t)
        if figure is not None:
            figure.add_reproductions(repro)
        # two threads for the grid check: by then the figure's process is done with the second core or nearly
        motion.metadata["metrics"] = jsonable(evaluate_fit(motion, demos, repro, workers=2))
        save_model(out, motion)
        if figure is not None:
            figure.result()
    print(fit_table(motion, str(out)))
    print(f"wrote {out}" + ("" if a.no_plot else f" and {png}"))
    return EXIT_OK


def cmd_check(a: argparse.Namespace) -> int:
    from learn import verdicts
    from learn.check import FAST, check
    from learn.modelfile import read_bounded
    from learn.store import load_model_bytes

    raw = read_bounded(a.model)
    motion = load_model_bytes(raw, str(a.model))
    if a.samples < 1000:
        raise UsageError("--samples must be >= 1000")
    report = check(motion, samples=a.samples, fast=a.fast)
    print(report.table())
    if report.ok and (a.fast or a.samples >= FAST.samples):   # then the fast check would pass: it is a subset
        verdicts.remember(raw, "fast" if a.fast else "full", report.samples)
    return EXIT_OK if report.ok else EXIT_FAIL


def cmd_bench(a: argparse.Namespace) -> int:
    from learn import bench
    from learn.data import lasa_shapes

    if a.shapes:
        known = lasa_shapes()
        unknown = [s for s in a.shapes if s not in known]
        if unknown:
            raise UsageError(f"unknown LASA shape(s): {', '.join(unknown)}")
    train = _demo_list(a.train_demos) if a.train_demos else None
    _threads()
    if a.suite == "lasa":
        if a.scale <= 0:
            raise UsageError("--scale must be > 0")
        result = bench.run_lasa(shapes=a.shapes or None, out_dir=a.out, scale=a.scale, preset_name=a.preset,
                                iterations=a.iterations, train_demos=train)
        print(bench.lasa_markdown(result))
    elif a.suite == "peers":
        bench.run_peers(shapes=a.shapes or None, out_dir=a.out, train_demos=train)
        print((Path(a.out) / f"{bench._peers_file(train)}.md").read_text())
    elif a.suite == "seeds":
        bench.run_seeds(shapes=a.shapes or bench.SIX, out_dir=a.out)
        print((Path(a.out) / "lasa_seeds.md").read_text())
    elif a.suite == "fit-time":
        bench.run_fit_time(shapes=a.shapes or None, out_dir=a.out)
        print((Path(a.out) / "fit_time.md").read_text())
    else:
        _threads()
        result = bench.run_periodic(out_dir=a.out, preset_name=a.preset, iterations=a.iterations)
        print(bench.periodic_markdown(result))
    return EXIT_OK


def _demo_list(text: str) -> list[int]:
    try:
        idx = sorted({int(x) for x in text.split(",") if x.strip()})
    except ValueError:
        raise UsageError(f"--train-demos wants demo numbers like 0,1,2,3, got {text!r}") from None
    if not idx or idx[0] < 0 or idx[-1] > 6 or len(idx) > 6:
        raise UsageError("--train-demos: 1 to 6 of the LASA demos 0..6 (the others are scored)")
    return idx


def _threads() -> None:
    # torch (periodic fits, the SEDS/CLF-DM peers) reads OMP_NUM_THREADS, set at the top, when first imported
    if "torch" in sys.modules:
        sys.modules["torch"].set_num_threads(max(int(os.environ.get("OMP_NUM_THREADS") or 1), 1))


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="learn", description="Learn stable motions (neural Lyapunov DS) from demonstrations.")
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)

    f = sub.add_parser("fit", help="fit a model to demonstrations")
    f.add_argument("source", help="lasa:<Shape>, cycle:<name>, demos.npz or run.mcap")
    f.add_argument("-o", "--output", help="model file to write (the figure goes to MODEL.png); "
                                           "default: the source's name with .lfd, here")
    f.add_argument("--kind", choices=("discrete", "periodic"), help="default: from the source, else discrete")
    f.add_argument("--preset", choices=PRESET_NAMES, default="fast",
                   help="training settings: fast (default), accurate (periodic: trained longer), paper (the paper's)")
    f.add_argument("--seed", type=int, default=None, help="random seed (default: the preset's)")
    f.add_argument("--iterations", type=int, default=None, help=argparse.SUPPRESS)   # tests, quick looks
    f.add_argument("--subsample", type=int, default=None, help=argparse.SUPPRESS)    # every k-th sample
    f.add_argument("--no-plot", action="store_true", help="do not write MODEL.png")
    f.add_argument("--include-aborted", action="store_true",
                   help="a recording's aborted episodes are demonstrations too (e.g. after a killed recording)")
    f.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    r = f.add_argument_group("ROS 2 bags (a rosbag2 directory, a ROS 2 .mcap, or a directory of bags)")
    r.add_argument("--topic", help="positions from this PoseStamped, TransformStamped or TFMessage topic "
                                   "(default: the only PoseStamped topic)")
    r.add_argument("--child-frame", metavar="FRAME", help="with a TFMessage topic (/tf): the frame whose path to learn")
    r.add_argument("--episodes-topic", metavar="TOPIC",
                   help="std_msgs/String start/end/abort markers cutting demonstrations (default /episodes if present)")
    r.add_argument("--gap", type=float, default=1.0, metavar="S",
                   help="without markers, a pause longer than S seconds starts a new demonstration (0: never; "
                        "default %(default)s)")
    f.set_defaults(run=cmd_fit)

    c = sub.add_parser("check", help="verify a model's stability numerically (exit 1 on a violation)")
    c.add_argument("model")
    c.add_argument("--samples", type=int, default=100_000, help="uniform samples over the 10x box")
    c.add_argument("--fast", action="store_true",
                   help="the smaller form a policy runs before swapping a model in (stops at the first failure)")
    c.set_defaults(run=cmd_check)

    b = sub.add_parser("bench", help="run a benchmark and write bench/results/<suite>.json/.md")
    b.add_argument("suite", choices=("lasa", "peers", "seeds", "fit-time", "periodic"))
    b.add_argument("--shapes", nargs="+", metavar="SHAPE", help="LASA shapes (default: all 30)")
    b.add_argument("--train-demos", metavar="I,J,..", help="fit on these LASA demos, score the others (held out)")
    b.add_argument("--scale", type=float, default=1.0, help="multiply positions before SEA/Vrmse (paper: 100)")
    b.add_argument("--out", default="bench/results", help="output directory")
    b.add_argument("--preset", choices=PRESET_NAMES, default="fast")
    b.add_argument("--iterations", type=int, default=None, help=argparse.SUPPRESS)
    b.set_defaults(run=cmd_bench)
    return p


def main(argv: list[str] | None = None) -> int:
    try:
        args = build_parser().parse_args(argv)
        return args.run(args)
    except _user_errors() as e:
        msg = first_line(e)
        if isinstance(e, OSError) and e.filename and str(e.filename) not in msg:
            msg = f"{e.filename}: {e.strerror or msg}"
        print(f"learn: error: {msg}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print("learn: interrupted", file=sys.stderr)
        return 130


def entry() -> None:
    """The ``learn`` console command: :func:`main`, then out of the process without the interpreter's teardown.

    Tearing down the ~900 modules a fit loads (numpy, matplotlib's in the figure's process aside) took
    0.1–0.15 s after the table was printed, which the user waited for. Nothing is left for it to do by then:
    the model file and the figure are written and closed, the figure's process and the worker threads are
    joined. Python's exit handlers still run, and the output is flushed."""
    import atexit

    code = main()
    try:
        atexit._run_exitfuncs()
        sys.stdout.flush()
        sys.stderr.flush()
    finally:
        os._exit(code)


if __name__ == "__main__":      # python -m learn.cli: a normal exit, for profilers and debuggers that write at exit
    sys.exit(main())
