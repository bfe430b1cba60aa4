"""`gspl report`: run folders are found and read (finished or still training), seeds are
aligned and aggregated exactly, the figures are real PNGs, the markdown holds the runs and
the per-goal table, and goal pictures are built in PyBullet once and then cached."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from typer.testing import CliRunner

from common.config import config_from_dict, dump_toml
from common.goal_graph import default_graph
from common.run_dir import RunDir
from services.cli.main import app
from services.report.build import make_report
from services.report.curves import learning_curves
from services.report.runs import (
    ReportError,
    find_run_dirs,
    load_run,
    load_runs,
    report_graph,
    seeds_caption,
)
from services.report.structures import contact_sheet, render_structures
from services.report.tables import final_rows, goal_tables

BUDGET = 10_000
EVERY = 2500

# (env steps, success, progress, per-goal success) per run; chosen so means and stds are
# exact in binary floating point.
EVALS = {
    ("ours", 0): [
        (2501, 0.25, 0.5, {"c_c": 0.0, "_b_": 0.25, "_r_": 0.5}),
        (5001, 0.5, 0.75, {"c_c": 0.5, "_b_": 0.0, "_r_": 1.0}),
    ],
    ("ours", 1): [
        (2503, 0.75, 1.0, {"c_c": 0.5, "_b_": 0.75, "_r_": 1.0}),
        (4999, 1.0, 1.0, {"c_c": 1.0, "_b_": 1.0, "_r_": 1.0}),
    ],
    ("uvfa", 0): [
        (2500, 0.0, 0.25, {"c_c": 0.0, "_b_": 0.0, "_r_": 0.0}),
        (5000, 0.25, 0.5, {"c_c": 0.0, "_b_": 0.25, "_r_": 0.5}),
    ],
    ("uvfa", 1): [(2502, 0.5, 0.5, {"c_c": 0.5, "_b_": 0.5, "_r_": 0.5})],
}
UNFINISHED = ("uvfa", 1)  # still training: 4,000 env steps, one evaluation so far


def write_run(
    root: Path,
    name: str,
    method: str,
    seed: int,
    evals: list[tuple[int, float, float, dict[str, float]]],
    finished: bool,
    last_steps: int | None = None,
    run_settings: dict | None = None,
) -> RunDir:
    """A run folder as the runners write it: config, training lines, eval events and, when
    ``finished``, the finished event and finished.json at the last evaluation."""
    cfg = config_from_dict(
        {
            "run": {
                "name": name,
                "method": method,
                "seed": seed,
                "max_height": 1,
                "env_steps": BUDGET,
                **(run_settings or {}),
            },
            "eval": {"every_env_steps": EVERY, "trials": 4},
        }
    )
    run = RunDir(name, root)
    run.config.write_text(dump_toml(cfg))
    for steps, success, progress, per_goal in evals:
        run.log(
            {
                "env_steps": steps - 1,
                "charts/success_rate": success / 2,
                "charts/progress": progress / 2,
            }
        )
        run.log(
            {
                "event": "eval",
                "env_steps": steps,
                "eval/success": success,
                "eval/progress": progress,
                "eval/per_goal": per_goal,
            }
        )
    if last_steps is not None:
        run.log({"env_steps": last_steps, "charts/success_rate": 0.5, "charts/progress": 0.5})
    if finished:
        steps, success, progress, per_goal = evals[-1]
        summary = {
            "run": name,
            "seed": seed,
            "env_steps": steps,
            "eval/success": success,
            "eval/progress": progress,
            "eval/per_goal": per_goal,
        }
        run.log({"event": "finished", **summary})
        run.finished.write_text(json.dumps(summary))
    return run


@pytest.fixture
def experiment(tmp_path: Path) -> Path:
    """2 methods x 2 seeds under experiment/<method>/runs/, one run still training."""
    top = tmp_path / "experiment"
    for (method, seed), evals in EVALS.items():
        unfinished = (method, seed) == UNFINISHED
        write_run(
            top / method / "runs",
            f"{method}-h1-s{seed}",
            method,
            seed,
            evals,
            finished=not unfinished,
            last_steps=4000 if unfinished else None,
        )
    return top


def _png(path: Path, min_width: int, min_height: int) -> np.ndarray:
    with Image.open(path) as image:
        assert image.format == "PNG"
        assert image.width >= min_width and image.height >= min_height, image.size
        pixels = np.asarray(image.convert("RGB"))
    assert pixels.std() > 10, f"{path} is blank"
    return pixels


# --- reading runs ----------------------------------------------------------------------


def test_run_folders_are_found_recursively_and_directly(experiment: Path, tmp_path: Path):
    found = find_run_dirs([experiment])
    assert [p.name for p in found] == ["ours-h1-s0", "ours-h1-s1", "uvfa-h1-s0", "uvfa-h1-s1"]
    one = experiment / "ours" / "runs" / "ours-h1-s0"
    assert find_run_dirs([one, experiment / "ours"]) == [one.resolve(), found[1]]
    (tmp_path / "empty" / "deep").mkdir(parents=True)
    with pytest.raises(ReportError, match="no run folder"):
        find_run_dirs([tmp_path / "empty"])


def test_a_finished_and_an_unfinished_run_are_read_as_they_stand(experiment: Path):
    done = load_run(experiment / "ours" / "runs" / "ours-h1-s1")
    assert (done.method, done.max_height, done.seed, done.budget) == ("ours", 1, 1, BUDGET)
    assert done.finished and done.env_steps == 4999
    assert [e.env_steps for e in done.evals] == [2503, 4999]
    assert done.final is not None and done.final.per_goal["c_c"] == 1.0
    training = load_run(experiment / "uvfa" / "runs" / "uvfa-h1-s1")
    assert not training.finished
    assert training.env_steps == 4000  # the training line after the last evaluation
    assert training.final is not None and training.final.env_steps == 2502
    assert [t.env_steps for t in training.training] == [2501, 4000]


def test_a_run_resumed_past_its_summary_is_training(tmp_path: Path):
    run = write_run(tmp_path, "r", "ours", 0, EVALS[("ours", 0)], finished=True)
    assert load_run(run.path).finished
    run.log({"env_steps": 6000, "charts/success_rate": 0.5, "charts/progress": 0.5})
    again = load_run(run.path)
    assert not again.finished and again.env_steps == 6000
    assert again.final is not None and again.final.env_steps == 5001  # the latest evaluation


def test_a_half_written_last_line_is_skipped_but_a_broken_one_is_an_error(tmp_path: Path):
    run = write_run(tmp_path, "r", "ours", 0, EVALS[("ours", 0)][:1], finished=False)
    with run.metrics.open("a") as fh:
        fh.write('{"event": "eval", "env_steps": 50')  # the writer is mid-line
    assert [e.env_steps for e in load_run(run.path).evals] == [2501]
    with run.metrics.open("a") as fh:
        fh.write("\n" + json.dumps({"env_steps": 2600}) + "\n")
    with pytest.raises(ReportError, match=r"metrics.jsonl:\d+: not a JSON line"):
        load_run(run.path)


# --- aggregation ------------------------------------------------------------------------


def test_curves_align_seeds_and_aggregate_exactly(experiment: Path):
    curves = {c.label: c for c in learning_curves(load_runs([experiment]))}
    assert list(curves) == ["ours", "uvfa"]  # ours first
    ours = curves["ours"]
    assert ours.seeds == (0, 1) and ours.max_height == 1
    assert [p.env_steps for p in ours.points] == [2502, 5000]  # 2501 + 2503, 5001 + 4999
    assert [(p.success.mean, p.success.std, p.success.n) for p in ours.points] == [
        (0.5, 0.25, 2),
        (0.75, 0.25, 2),
    ]
    assert [(p.progress.mean, p.progress.std) for p in ours.points] == [
        (0.75, 0.25),
        (0.875, 0.125),
    ]
    uvfa = curves["uvfa"]
    assert [p.env_steps for p in uvfa.points] == [2501, 5000]
    # The run still training has one evaluation: the second point has one seed.
    assert [(p.success.mean, p.success.std, p.success.n) for p in uvfa.points] == [
        (0.25, 0.25, 2),
        (0.25, 0.0, 1),
    ]


def test_final_and_per_goal_tables(experiment: Path):
    runs = load_runs([experiment])
    finals = {r.label: r for r in final_rows(runs)}
    assert (finals["ours"].success.mean, finals["ours"].success.std) == (0.75, 0.25)
    assert (finals["ours"].runs, finals["ours"].finished) == (2, 2)
    # uvfa: 0.25 at the end of seed 0, 0.5 as seed 1 stands now.
    assert (finals["uvfa"].success.mean, finals["uvfa"].success.std) == (0.375, 0.125)
    assert finals["uvfa"].finished == 1
    [table] = goal_tables(runs, default_graph())
    assert table.max_height == 1 and list(table.seeds) == ["ours", "uvfa"]
    rows = {r.name: r for r in table.rows}
    assert list(rows) == [default_graph().name(g) for g in default_graph().end_goals(1)]
    assert (rows["_b_"].cells["ours"].mean, rows["_b_"].cells["ours"].std) == (0.5, 0.5)
    assert (rows["c_c"].cells["uvfa"].mean, rows["c_c"].cells["uvfa"].std) == (0.25, 0.25)
    assert rows["_r_"].cells["ours"].n == 2


def test_a_transfer_run_s_table_holds_its_goal_set_in_the_extended_graph(tmp_path: Path):
    transfer = ["c_c,_b_,t_t", "_b_,c_c,t_t", "_b_,_b_,y_y", "c_c,c_c,y_y"]
    settings = {"objects": "t,y", "goal_set": "transfer", "max_height": 3}
    per_goal = dict(zip(transfer, (1.0, 0.5, 0.25, 0.0), strict=True))
    write_run(
        tmp_path, "ours-t-s0", "ours", 0, [(2500, 0.4375, 0.5, per_goal)], True, None, settings
    )
    write_run(tmp_path, "ours-h1-s0", "ours", 0, EVALS[("ours", 0)], True)
    runs = load_runs([tmp_path])
    graph = report_graph(runs)
    assert graph.objects == ("t", "y")
    h1, h3 = goal_tables(runs, graph)
    base = default_graph()  # the Λ1 run's own graph: no novel-object goals in its table
    assert [r.name for r in h1.rows] == [base.name(g) for g in base.end_goals(1)]
    rows = {r.name: r.cells["ours"].mean for r in h3.rows}
    assert set(rows) == set(transfer) and rows["_b_,c_c,t_t"] == 0.5


def test_grouping_by_name_drops_only_the_run_s_own_seed(tmp_path: Path):
    names = {"ours-h1-s0": 0, "ours-h1-s2-bf16": 2, "ours-h1-s1-s2": 2}
    for name, seed in names.items():
        write_run(tmp_path, name, "ours", seed, EVALS[("ours", 0)], True)
    labels = {r.name: r.label("name") for r in load_runs([tmp_path])}
    assert labels == {
        "ours-h1-s0": "ours-h1",
        "ours-h1-s2-bf16": "ours-h1-bf16",
        "ours-h1-s1-s2": "ours-h1-s1",
    }


# --- the report -------------------------------------------------------------------------


def test_report_writes_figures_and_markdown(experiment: Path, tmp_path: Path):
    out = tmp_path / "out"
    report = make_report(load_runs([experiment]), out, structures=False)
    assert set(report.figures) == {"curves", "training", "per_goal_h1"}
    _png(out / "curves.png", 500, 700)
    _png(out / "training.png", 500, 700)
    _png(out / "per_goal_h1.png", 400, 250)
    md = report.markdown.read_text()
    for name in ("curves.png", "training.png", "per_goal_h1.png"):
        assert f"]({name})" in md
    assert "| height | goal | ours (2 seeds) | uvfa (2 seeds) |" in md
    assert "| 1 | `c_c` | 75.0% ± 25.0 (n=2) | 25.0% ± 25.0 (n=2) |" in md
    assert "|  | `_b_` | 50.0% ± 50.0 (n=2) |" in md
    runs = {line.split(" | ")[0][2:]: line for line in md.splitlines() if "-h1-s" in line}
    assert "| finished | 100.0% |" in runs["ours-h1-s1"]
    assert "| training (40% of budget) | 50.0% (latest, at 2,502) |" in runs["uvfa-h1-s1"]
    assert "3 finished, 1 still training" in md


def test_the_report_names_run_folders_without_paths(experiment: Path, tmp_path: Path):
    """Inputs in a tmp folder, the report elsewhere: the folder column holds run folder
    names only, no absolute path and no ``..`` leading out of the report's folder."""
    for out in (tmp_path / "out", experiment / "report"):
        md = make_report(load_runs([experiment]), out, structures=False).markdown.read_text()
        assert str(tmp_path) not in md
        assert ".." not in md
        rows = [line for line in md.splitlines() if "-h1-s" in line and line.startswith("| ")]
        folders = [row.rstrip(" |").rsplit("| ", 1)[1] for row in rows]
        assert folders == [f"`{r.path.name}`" for r in load_runs([experiment])]
        assert all("/" not in f for f in folders)


def test_a_refresh_redraws_from_what_the_run_holds_now(tmp_path: Path):
    run = write_run(tmp_path / "runs", "live", "ours", 0, EVALS[("ours", 0)][:1], finished=False)
    out = tmp_path / "out"
    first = make_report(load_runs([run.path]), out, structures=False)
    assert [len(c.points) for c in first.curves] == [1]
    assert "training (25% of budget)" in first.markdown.read_text()
    write_run(tmp_path / "runs", "live", "ours", 0, EVALS[("ours", 0)][1:], finished=True)
    second = make_report(load_runs([run.path]), out, structures=False)
    assert [p.env_steps for p in second.curves[0].points] == [2501, 5001]
    assert "| finished | 50.0% |" in second.markdown.read_text()


def test_a_run_without_evaluations_is_reported(tmp_path: Path):
    run = write_run(tmp_path, "fresh", "ours", 0, [], finished=False, last_steps=250)
    report = make_report(load_runs([run.path]), tmp_path / "out", structures=False)
    assert report.curves[0].points == ()
    assert report.finals[0].success is None
    assert "no evaluation yet" in report.markdown.read_text()
    _png(report.figures["curves"], 500, 700)


def test_cli_json_summary_and_default_out(experiment: Path):
    result = CliRunner().invoke(app, ["report", str(experiment), "--no-structures", "--json"])
    assert result.exit_code == 0, result.output
    doc = json.loads(result.stdout)
    assert doc["out"] == str(experiment / "report")
    assert (experiment / "report" / "report.md").is_file()
    assert [r["finished"] for r in doc["runs"]] == [True, True, True, False]
    ours = next(c for c in doc["curves"] if c["label"] == "ours")
    assert [p["env_steps"] for p in ours["points"]] == [2502, 5000]
    assert ours["points"][0]["success"] == {"mean": 0.5, "std": 0.25, "n": 2}
    goals = {g["name"]: g for g in doc["per_goal"][0]["goals"]}
    assert goals["_b_"]["success"]["ours"] == {"mean": 0.5, "std": 0.5, "n": 2}
    # Grouped by run name (less the seed) instead of method: the same two series here.
    by_name = CliRunner().invoke(
        app, ["report", str(experiment), "--no-structures", "--json", "--group-by", "name"]
    )
    assert [c["label"] for c in json.loads(by_name.stdout)["curves"]] == ["ours-h1", "uvfa-h1"]


def test_cli_refuses_a_folder_without_runs(tmp_path: Path):
    result = CliRunner().invoke(app, ["report", str(tmp_path)])
    assert result.exit_code == 2 and "no run folder" in result.stderr
    bad = CliRunner().invoke(app, ["report", str(tmp_path), "--group-by", "colour"])
    assert bad.exit_code == 2 and "--group-by" in bad.stderr


# --- goal pictures (PyBullet) -----------------------------------------------------------


def test_goal_pictures_are_built_once_then_cached(tmp_path: Path):
    graph = default_graph()
    goals = [graph.index("c_c"), graph.index("_r_")]
    folder = tmp_path / "structures"
    images = render_structures(graph, goals, folder)
    assert [(i.name, i.built, i.cached) for i in images] == [
        ("c_c", True, False),
        ("_r_", True, False),
    ]
    cubes = _png(images[0].path, 200, 200).astype(int)
    roof = _png(images[1].path, 200, 200).astype(int)
    red = (cubes[..., 0] - cubes[..., 1] > 60).sum()
    green = (roof[..., 1] - roof[..., 0] > 60).sum()
    assert red > 500 and green > 500  # the red cubes and the green roof are in the picture
    Image.new("RGB", (8, 8), "blue").save(images[0].path)  # a marker: a rebuild would replace it
    again = render_structures(graph, goals, folder)
    assert [i.cached for i in again] == [True, True]
    assert Image.open(again[0].path).size == (8, 8)
    _png(contact_sheet(again, tmp_path / "sheet.png"), 300, 200)


def test_report_with_pictures_links_them(experiment: Path, tmp_path: Path):
    out = tmp_path / "out"
    report = make_report(load_runs([experiment]), out, structures=True)
    assert [s.name for s in report.structures] == ["c_c", "_b_", "_r_"]
    assert all((out / "structures" / f"{s.name}.png").is_file() for s in report.structures)
    md = report.markdown.read_text()
    assert '<img src="structures/c_c.png" width="64" alt="c_c">' in md
    assert "](structures.png)" in md
    _png(out / "structures.png", 400, 150)
    refreshed = make_report(load_runs([experiment]), out, structures=True)
    assert all(s.cached for s in refreshed.structures)


def test_seed_captions_count_runs_that_share_a_seed():
    assert seeds_caption([0, 1]) == "2 seeds"
    assert seeds_caption([3]) == "1 seed"
    assert seeds_caption([0, 1, 0, 1]) == "4 runs, 2 seeds"
