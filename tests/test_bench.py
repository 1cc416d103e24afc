"""Benchmark suites write their JSON and Markdown; the runner tolerates suites not written yet."""

import json

from bench.run import Suite, run_suites
from learn.bench import run_lasa, run_periodic


def test_lasa_suite_writes_json_and_markdown(tmp_path):
    r = run_lasa(shapes=["Line"], out_dir=tmp_path, iterations=3, progress=False)
    data = json.loads((tmp_path / "lasa.json").read_text())
    row = data["shapes"]["Line"]
    for key in ("sea", "vrmse", "dtwd", "final_error", "convergence", "train_s", "query_us"):
        assert row[key] >= 0, key
    assert data["protocol"] == "lasa-v1" and data["machine"]["cores"] >= 1
    assert "torch_threads" in data["machine"] and r["mean"]["sea"] == row["sea"]
    md = (tmp_path / "lasa.md").read_text()
    assert "| Line |" in md and "**mean**" in md


def test_periodic_suite(tmp_path):
    r = run_periodic(out_dir=tmp_path, iterations=3, progress=False, cases=[("ellipse", False)], seeds=(0,))
    assert set(r["cycles"]) == {"ellipse"} and 0 <= r["cycles"]["ellipse"]["reach_fraction"] <= 1
    assert (tmp_path / "periodic.md").read_text().count("|") > 20
    assert json.loads((tmp_path / "periodic.json").read_text())["cycles"]["ellipse"]["starts"] == 100


def test_runner_skips_missing_suite_modules_with_a_message(tmp_path, capsys):
    sections, ok = run_suites([Suite("ghost", "no_such_module_for_bench", "run", ())], tmp_path)
    assert ok and "skipped" in sections[0] and "no_such_module_for_bench" in sections[0]
    assert "does not exist yet" in capsys.readouterr().err


def test_runner_reports_a_failing_suite_and_goes_on(tmp_path):
    # learn.bench.machine_info takes no out_dir: calling it as a suite fails, the next suite still runs
    suites = [Suite("broken", "learn.bench", "machine_info", ()), Suite("ghost", "no_such_module_for_bench", "run", ())]
    sections, ok = run_suites(suites, tmp_path)
    assert not ok and "failed: TypeError" in sections[0] and "skipped" in sections[1]


def test_held_out_split_scores_only_the_other_demos(tmp_path):
    r = run_lasa(shapes=["Line"], out_dir=tmp_path, progress=False, train_demos=[0, 1, 2, 3])
    data = json.loads((tmp_path / "lasa_heldout.json").read_text())
    assert data["train_demos"] == [0, 1, 2, 3] and data["split"] == "train 0,1,2,3"
    assert r["shapes"]["Line"]["convergence"] == 1.0
    assert "trained on demos 0,1,2,3, scored on the others" in (tmp_path / "lasa_heldout.md").read_text()


def test_only_some_suites_keeps_the_other_sections_of_the_readme(tmp_path):
    from bench.run import SUITES, main

    other = SUITES[0].name
    (tmp_path / "README.md").write_text(f"# Benchmark results\n\nold\n\n## {other} (12 s)\n\nthe old table\n\n"
                                        "## a heading of that suite's own\n\nmore of it\n")
    assert main(["--out", str(tmp_path), "--only", "collect"]) == 0
    readme = (tmp_path / "README.md").read_text()
    assert f"## {other} (12 s)\n\nthe old table\n\n## a heading of that suite's own\n\nmore of it" in readme
    assert "## collect: recording (" in readme and "| " in readme.split("## collect: recording")[1]
    assert readme.index(f"## {other}") < readme.index("## collect: recording")
    (tmp_path / SUITES[1].markdown[0]).write_text("a table written by an earlier run")   # not in the README
    assert main(["--out", str(tmp_path), "--only", "collect"]) == 0
    readme = (tmp_path / "README.md").read_text()
    assert f"## {SUITES[1].name} (earlier run)\n\na table written by an earlier run" in readme
