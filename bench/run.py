"""``python -m bench.run`` (``make bench``): every benchmark suite in order, then ``bench/results/README.md``.

The registry is an explicit list. A suite is a function ``run(out_dir) -> str | dict | None`` that
writes its own ``<name>.json`` and ``<name>.md`` into ``out_dir``; the README gathers the Markdown
each suite wrote (or returned, if it returned a string). A suite whose module is not there yet is
skipped with a clear message; a suite that fails is reported and the others still run (exit 1).
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
import time
import traceback
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

OUT_DIR = Path("bench/results")


@dataclass(frozen=True)
class Suite:
    name: str
    module: str
    function: str
    markdown: tuple[str, ...]     # the .md files it writes, in README order


def _learn_peers(out_dir: Path):
    from learn.bench import run_peers
    run_peers(out_dir=out_dir)
    return run_peers(out_dir=out_dir, train_demos=HELD_OUT_TRAIN)


def _learn_lasa(out_dir: Path):
    from learn.bench import run_lasa
    return run_lasa(out_dir=out_dir)


def _learn_lasa_heldout(out_dir: Path):
    from learn.bench import run_lasa
    return run_lasa(out_dir=out_dir, train_demos=HELD_OUT_TRAIN)


def _learn_seeds(out_dir: Path):
    from learn.bench import run_seeds
    return run_seeds(out_dir=out_dir)


def _learn_fit_time(out_dir: Path):
    from learn.bench import run_fit_time
    return run_fit_time(out_dir=out_dir)


def _learn_periodic(out_dir: Path):
    from learn.bench import run_periodic
    return run_periodic(out_dir=out_dir)


HELD_OUT_TRAIN = (0, 1, 2, 3)      # LASA demos 0-3 train, 4-6 are scored

SUITES: list[Suite] = [
    # peers first: the LASA tables compare with them shape by shape
    Suite("learn: peers on LASA (DMP, CLF-DM, SEDS)", "bench.run", "_learn_peers", ("peers.md", "peers_heldout.md")),
    Suite("learn: LASA (lasa-v1)", "bench.run", "_learn_lasa", ("lasa.md",)),
    Suite("learn: LASA held out (demos 0-3 train, 4-6 scored)", "bench.run", "_learn_lasa_heldout",
          ("lasa_heldout.md",)),
    Suite("learn: LASA seeds", "bench.run", "_learn_seeds", ("lasa_seeds.md",)),
    Suite("learn: learn fit end to end", "bench.run", "_learn_fit_time", ("fit_time.md",)),
    Suite("learn: periodic", "bench.run", "_learn_periodic", ("periodic.md",)),
    Suite("collect: recording", "collect.bench", "run", ("collect.md",)),
    Suite("serve: closed loop", "serve.bench", "run", ("serve.md",)),
    Suite("foxglove: live view at 1 kHz", "bench.foxglove", "run", ("foxglove.md",)),
    Suite("stops: every process within 2 s of SIGINT / SIGTERM", "bench.stops", "run", ("stops.md",)),
    Suite("cameras: two cameras at 1 kHz", "bench.cameras", "run", ("cameras.md",)),
]


def _resolve(suite: Suite) -> Callable | None:
    try:
        module = importlib.import_module(suite.module)
    except ModuleNotFoundError as e:
        if e.name == suite.module:
            return None
        raise
    return getattr(module, suite.function, None)


def run_suites(suites: list[Suite], out_dir: Path) -> tuple[list[str], bool]:
    """Run ``suites``; returns (README sections, all ok)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    sections, ok = [], True
    claimed: set[Path] = set()           # Markdown files already gathered under an earlier suite
    for suite in suites:
        fn = _resolve(suite)
        if fn is None:
            msg = f"skipped: module {suite.module} (function {suite.function}) does not exist yet"
            print(f"bench: {suite.name}: {msg}", file=sys.stderr)
            sections.append(f"## {suite.name}\n\n_{msg}._")
            continue
        print(f"bench: {suite.name} ...", file=sys.stderr)
        t0 = time.time()
        try:
            returned = fn(out_dir)
        except Exception as e:  # one broken suite must not hide the others' results
            ok = False
            traceback.print_exc()
            sections.append(f"## {suite.name}\n\n_failed: {type(e).__name__}: {e}_")
            continue
        seconds = time.time() - t0
        parts = [returned] if isinstance(returned, str) else []
        declared = [out_dir / m for m in suite.markdown]
        fresh = sorted((p for p in out_dir.glob("*.md")
                        if p.name != "README.md" and p not in claimed and p.stat().st_mtime >= t0),
                       key=lambda p: p.stat().st_mtime)
        for md in declared + [p for p in fresh if p not in declared]:
            text = md.read_text().strip() if md.exists() else ""
            claimed.add(md)
            if text and text not in parts:
                parts.append(text)
        body = "\n\n".join(parts) if parts else "_no Markdown table written_"
        sections.append(f"## {suite.name} ({seconds:.0f} s)\n\n{body}")
    return sections, ok


def _previous_sections(readme: Path) -> dict[str, str]:
    """The ``## <suite name> (N s)`` sections of an earlier README, by suite name, so that a run of
    ``--only`` some suites keeps the others' results (a suite's own ``##`` headings stay inside it)."""
    if not readme.exists():
        return {}
    found: dict[str, list[str]] = {}
    current: list[str] | None = None
    for line in readme.read_text().splitlines():
        suite = next((x for x in SUITES if line == f"## {x.name}" or line.startswith(f"## {x.name} (")), None)
        if suite is not None:
            current = found.setdefault(suite.name, [])
        if current is not None:
            current.append(line)
    return {name: "\n".join(lines).strip() for name, lines in found.items()}


def _stored_section(suite: Suite, out: Path) -> str | None:
    """A section from the Markdown a suite wrote in an earlier run, when the README has none for it."""
    texts = [(out / m).read_text().strip() for m in suite.markdown if (out / m).exists()]
    return f"## {suite.name} (earlier run)\n\n" + "\n\n".join(texts) if any(texts) else None


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench.run", description=__doc__.splitlines()[0])
    p.add_argument("--out", default=str(OUT_DIR))
    p.add_argument("--only", nargs="+", metavar="NAME", help="run only suites whose name contains one of these")
    a = p.parse_args(argv)
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    try:
        import torch
        torch.set_num_threads(int(os.environ["OMP_NUM_THREADS"]))
    except ImportError:
        pass
    suites = [s for s in SUITES if not a.only or any(o.lower() in s.name.lower() for o in a.only)]
    out = Path(a.out)
    kept = _previous_sections(out / "README.md") if a.only else {}
    sections, ok = run_suites(suites, out)
    fresh = dict(zip((s.name for s in suites), sections))
    if a.only:      # the suites not run keep their earlier sections
        ordered = [fresh.get(s.name) or kept.get(s.name) or _stored_section(s, out) for s in SUITES]
    else:
        ordered = [fresh.get(s.name) for s in SUITES]
    stamp = time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())
    note = f" (this run: {', '.join(fresh)}; the other sections are from the previous run)" if a.only else ""
    readme = (f"# Benchmark results\n\nMade by `make bench` (`python -m bench.run`) on {stamp}{note}; "
              "every figure is in the suite's JSON beside this file.\n\n"
              + "\n\n".join(s for s in ordered if s) + "\n")
    (out / "README.md").write_text(readme)
    print(f"bench: wrote {out / 'README.md'}", file=sys.stderr)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
