"""`gspl experiment`: the grid file expands into named, configured cells and is refused up
front naming the cell and key; the cost is exact arithmetic over given rates; finished
cells are skipped and unfinished ones resumed, on real tiny runs."""

from __future__ import annotations

import io
import json
import math
import subprocess
import sys
import threading
from pathlib import Path

import pytest
from typer.testing import CliRunner

from common.config import dump_toml, load_config
from services.cli.main import app
from services.experiment.cost import (
    Rates,
    RatesError,
    acting_key,
    eval_env_steps,
    grid_cost,
    learner_key,
)
from services.experiment.grid import ExperimentError, load_experiment
from services.experiment.progress import MetricsTail, PlainProgress
from services.experiment.runner import plan, run_grid
from tests.cluster_testing import free_port

ROOT = Path(__file__).resolve().parent.parent
EXPERIMENTS = ROOT / "experiments"
PAPER_METHODS = ["ours", "uvfa", "her", "neighbor", "shaped", "curriculum", "hdqn"]


def _write(tmp_path: Path, text: str, name: str = "grid.toml") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


GRID = """
name = "g"
preset = "smoke"
methods = ["ours", "uvfa"]
max_heights = [1, 2]
seeds = [0, 1]
env_steps_per_height = 500
overrides = ["eval.trials=3"]

[[variants]]
name = "fast"
overrides = ["learner.lr=0.001"]

[[variants]]
name = "wide"
overrides = ["model.width=0.25"]
"""


# --- the grid ----------------------------------------------------------------------------------


def test_the_grid_expands_seed_by_seed_with_every_override(tmp_path):
    exp = load_experiment(_write(tmp_path, GRID))
    names = [c.name for c in exp.cells]
    assert len(names) == 2 * 2 * 2 * 2
    assert names[:8] == [
        "ours-h1-s0-fast",
        "ours-h1-s0-wide",
        "uvfa-h1-s0-fast",
        "uvfa-h1-s0-wide",
        "ours-h2-s0-fast",
        "ours-h2-s0-wide",
        "uvfa-h2-s0-fast",
        "uvfa-h2-s0-wide",
    ]
    assert names[8:] == [n.replace("-s0-", "-s1-") for n in names[:8]]
    default_width = load_config("smoke").model.width
    for cell in exp.cells:
        cfg = cell.cfg
        assert cfg.run.name == cell.name
        assert (cfg.run.method, cfg.run.max_height, cfg.run.seed) == (
            cell.method,
            cell.max_height,
            cell.seed,
        )
        assert cfg.run.env_steps == cell.env_steps == 500 * cell.max_height
        assert cfg.eval.trials == 3
        assert cfg.policy.eps_anneal_steps == cell.env_steps  # derived from the cell's budget
        fast = cell.variant == "fast"
        assert cfg.learner.lr == (0.001 if fast else 1e-4)
        assert cfg.model.width == (default_width if fast else 0.25)
        assert load_config("smoke", None, [f"run.name={cell.name}", *cell.overrides]) == cfg


def test_without_variants_or_budget_the_names_are_plain_and_the_preset_budget_holds(tmp_path):
    text = 'name = "g"\npreset = "smoke"\nmethods = ["uvfa"]\nmax_heights = [1]\nseeds = [3]\n'
    exp = load_experiment(_write(tmp_path, text))
    assert [c.name for c in exp.cells] == ["uvfa-h1-s3"]
    assert exp.cells[0].env_steps == load_config("smoke").run.env_steps
    assert (exp.runner, exp.actors) == ("local", None)


def test_cells_select_a_part_of_the_grid_and_only_that_part_is_checked(tmp_path):
    text = GRID.replace('["ours", "uvfa"]', '["ours", "nope"]')
    with pytest.raises(ExperimentError, match="nope-h1-s0-fast"):
        load_experiment(_write(tmp_path, text))
    exp = load_experiment(_write(tmp_path, text), ["ours-h2-*", "ours-*-s1-wide"])
    assert [c.name for c in exp.cells] == [
        "ours-h2-s0-fast",
        "ours-h2-s0-wide",
        "ours-h1-s1-wide",
        "ours-h2-s1-fast",
        "ours-h2-s1-wide",
    ]
    with pytest.raises(ExperimentError, match="no cell matches"):
        load_experiment(_write(tmp_path, text), ["zzz*"])


BASE = 'name = "g"\npreset = "smoke"\nmethods = ["ours"]\nmax_heights = [1]\nseeds = [0]\n'


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        (BASE.replace('"ours"', '"ours", "nope"'), r"cell 'nope-h1-s0': run\.method: must be"),
        (BASE.replace("[1]", "[1, 6]"), r"cell 'ours-h6-s0': run\.max_height"),
        (
            BASE + '[[variants]]\nname = "v"\noverrides = ["learner.batchsize=4"]\n',
            r"cell 'ours-h1-s0-v': unknown key 'learner\.batchsize' "
            r"\(did you mean 'learner\.batch_size'\?\)",
        ),
        (BASE + 'overrides = ["model.width=wide"]\n', r"cell 'ours-h1-s0': model\.width"),
        (BASE + "seed = 1\n", r"unknown key 'seed' \(did you mean 'seeds'\?\)"),
        (BASE + 'overrides = ["run.seed=4"]\n', r"overrides\[0\]: 'run\.seed=4' sets run\.seed"),
        (
            BASE + 'env_steps = 100\noverrides = ["run.env_steps=5"]\n',
            r"overrides\[0\].*conflicts with the file's env-step budget",
        ),
        (BASE + "env_steps = 100\nenv_steps_per_height = 5\n", "not both"),
        (BASE + "actors = 2\n", r"actors: .* runner 'cluster' only"),
        (BASE.replace("[0]", "[0, 0]"), "seeds: listed twice: 0"),
        (BASE.replace('"smoke"', '"fast"'), "preset: unknown preset 'fast'"),
        (BASE.replace('name = "g"', 'name = "a/b"'), "name: letters"),
        (BASE + '[[variants]]\nname = "v"\nset = []\n', r"variants\[0\]: unknown key 'set'"),
        (BASE.replace("[1]", "[true]"), r"max_heights\[0\]: expected int"),
    ],
)
def test_a_bad_file_is_refused_naming_the_file_and_the_cell_or_key(tmp_path, text, expected):
    path = _write(tmp_path, text)
    with pytest.raises(ExperimentError, match=expected) as info:
        load_experiment(path)
    assert str(info.value).startswith(f"{path}: ")


def test_the_cli_refuses_a_bad_file_before_any_work(tmp_path):
    path = _write(tmp_path, BASE.replace('"ours"', '"ours", "nope"'))
    result = CliRunner().invoke(
        app, ["experiment", str(path), "--root", str(tmp_path / "runs"), "--dry-run"]
    )
    assert result.exit_code == 2
    assert "cell 'nope-h1-s0': run.method" in result.stderr
    assert "calibrating" not in result.stderr
    assert not (tmp_path / "runs").exists()


# --- the shipped files -------------------------------------------------------------------------


def test_the_paper_grid_has_every_method_height_and_seed_at_the_paper_budget():
    exp = load_experiment(EXPERIMENTS / "paper.toml")
    assert (exp.name, exp.preset, exp.runner) == ("paper", "paper", "local")
    assert sorted({c.method for c in exp.cells}) == sorted(PAPER_METHODS)  # all seven
    assert len(exp.cells) == 7 * 3 * 3
    assert {c.max_height for c in exp.cells} == {1, 3, 5}
    assert {c.seed for c in exp.cells} == {0, 1, 2}
    for cell in exp.cells:
        assert cell.env_steps == 50_000 * cell.max_height
        assert cell.cfg.learner.updates_per_env_step == 0.4


def test_the_lambda2_grid_runs_three_methods_on_a_two_actor_cluster():
    methods = ["ours", "uvfa", "her"]
    exp = load_experiment(EXPERIMENTS / "lambda2.toml", [f"{m}-*" for m in methods])
    assert [c.name for c in exp.cells] == [f"{m}-h2-s0" for m in methods]
    assert (exp.runner, exp.preset, exp.actors) == ("cluster", "cpu", 2)
    for cell in exp.cells:
        assert (cell.env_steps, cell.cfg.cluster.actors, cell.max_height) == (40_000, 2, 2)


# --- cost --------------------------------------------------------------------------------------


def _cost_grid(tmp_path: Path, extra: str = "") -> Path:
    return _write(
        tmp_path,
        BASE
        + "env_steps = 1000\n"
        + 'overrides = ["learner.updates_per_env_step=0.4", "eval.trials=2", '
        + '"eval.every_env_steps=0"]\n'
        + extra,
    )


def _rates(exp, ups: float, eps: float) -> Rates:
    cfg = exp.cells[0].cfg
    return Rates({learner_key(cfg): ups}, {acting_key(cfg, exp.runner): eps})


def test_cost_in_process_adds_learner_acting_and_evaluation(tmp_path):
    exp = load_experiment(_cost_grid(tmp_path))
    cost = grid_cost(exp, _rates(exp, ups=2.0, eps=10.0))
    (cell,) = cost.cells
    assert cell.updates == 400  # 1000 env steps x 0.4
    assert math.isclose(cell.learner_h * 3600, 200.0)  # 400 / 2
    assert math.isclose(cell.acting_h * 3600, 100.0)  # 1000 / 10
    # Λ1's end goals c_c, _b_, _r_: 2 + 1 + 1 blocks, a pick and a place each, 2 trials, once
    assert cell.eval_env_steps == 16
    assert math.isclose(cell.eval_h * 3600, 1.6)
    assert math.isclose(cell.hours * 3600, 301.6)
    assert (cell.bound, cell.actors) == ("learner", 1)
    doc = cost.to_json()
    assert doc["total"] == {
        "cells": 1,
        "env_steps": 1000,
        "updates": 400.0,
        "eval_env_steps": 16,
        "hours": cell.hours,
    }


def test_cost_on_the_cluster_takes_the_slower_side(tmp_path):
    exp = load_experiment(_cost_grid(tmp_path, 'runner = "cluster"\nactors = 4\n'))
    (cell,) = grid_cost(exp, _rates(exp, ups=2.0, eps=10.0)).cells
    assert math.isclose(cell.acting_h * 3600, 25.0)  # 1000 / (10 x 4 actors)
    assert math.isclose(cell.hours * 3600, 201.6)  # max(200, 25) + 1.6
    assert cell.bound == "learner"
    (cell,) = grid_cost(exp, _rates(exp, ups=20.0, eps=1.0)).cells
    assert math.isclose(cell.hours * 3600, 250.0 + 16.0)  # max(20, 1000 / 4) + 16 / 1
    assert cell.bound == "acting"


def test_evaluation_steps_count_each_periodic_evaluation_and_the_final_one():
    cfg = load_config("smoke", overrides=["eval.trials=1", "run.max_height=2"])
    # Λ2's 7 end goals hold 18 blocks: c_c,c_c 4; c_c,_b_ 3; c_c,_r_ 3; _b_,c_c 3; _b_,_b_ 2;
    # _b_,_r_ 2; _r_ 1
    assert eval_env_steps(cfg) == 36
    periodic = load_config(
        "smoke", overrides=["eval.trials=1", "run.env_steps=1000", "eval.every_env_steps=300"]
    )
    assert eval_env_steps(periodic) == 4 * 8  # at 300, 600, 900 and the end
    transfer = load_config(
        "smoke",
        overrides=["eval.trials=1", "run.max_height=3", "run.objects=t,y", "run.goal_set=transfer"],
    )
    # c_c,_b_,t_t 5; _b_,c_c,t_t 5; _b_,_b_,y_y 4; c_c,c_c,y_y 6 blocks
    assert eval_env_steps(transfer) == 2 * 20


def test_missing_rates_are_one_per_distinct_key_and_a_rates_file_round_trips(tmp_path):
    exp = load_experiment(_write(tmp_path, GRID))
    learner, acting = Rates().missing(exp)
    widths = {load_config("smoke").model.width, 0.25}
    assert len(learner) == len(widths)  # fast and wide variants: two widths, same rest
    assert len(acting) == 2 * 2  # two widths x two heights
    rates = Rates({k: 1.5 for k in learner}, {k: 3.0 for k in acting})
    assert rates.missing(exp) == ({}, {})
    rates.save(tmp_path / "rates.json")
    assert Rates.load(tmp_path / "rates.json") == rates
    (tmp_path / "bad.json").write_text(json.dumps({"updates_per_s": {"k": -1}}))
    with pytest.raises(RatesError, match="expected the keys"):
        Rates.load(tmp_path / "bad.json")
    bad = {"updates_per_s": {"k": 0}, "env_steps_per_s": {}}
    (tmp_path / "bad.json").write_text(json.dumps(bad))
    with pytest.raises(RatesError, match="positive numbers"):
        Rates.load(tmp_path / "bad.json")


# --- resume ------------------------------------------------------------------------------------


def test_plan_skips_finished_cells_resumes_the_rest_and_refuses_other_settings(tmp_path):
    exp = load_experiment(_write(tmp_path, BASE.replace('"ours"', '"ours", "uvfa"')))
    root = tmp_path / "runs"
    assert {n: s.status for n, s in plan(exp, root).items()} == {
        "ours-h1-s0": "new",
        "uvfa-h1-s0": "new",
    }
    ours, uvfa = (root / "g" / c.name for c in exp.cells)
    ours.mkdir(parents=True)
    (ours / "config.toml").write_text(dump_toml(exp.cells[0].cfg))
    (ours / "finished.json").write_text(json.dumps({"env_steps": exp.cells[0].env_steps}))
    uvfa.mkdir()
    (uvfa / "config.toml").write_text(dump_toml(exp.cells[1].cfg))
    (uvfa / "metrics.jsonl").write_text(
        '{"env_steps": 250, "updates": 3}\n{"event": "eval", "env_steps": 260}\n'
    )
    states = plan(exp, root)
    assert (states["ours-h1-s0"].status, states["uvfa-h1-s0"].status) == ("done", "resume")
    assert states["uvfa-h1-s0"].env_steps == 250
    # a finished run below the budget is carried on
    (ours / "finished.json").write_text(json.dumps({"env_steps": 10}))
    assert plan(exp, root)["ours-h1-s0"].status == "resume"
    # a finished run made with other settings is not taken as this cell's result
    (ours / "finished.json").write_text(json.dumps({"env_steps": exp.cells[0].env_steps}))
    wider = load_config("smoke", overrides=["run.name=ours-h1-s0", "model.width=0.5"])
    (ours / "config.toml").write_text(dump_toml(wider))
    with pytest.raises(ExperimentError, match=r"cell 'ours-h1-s0': .*model\.width 0\.5 -> "):
        plan(exp, root)
    (ours / "config.toml").write_text(dump_toml(exp.cells[0].cfg))
    # a run started with other settings is not resumed with these
    other = load_config(
        "smoke", overrides=["run.name=uvfa-h1-s0", "run.method=uvfa", "model.width=0.5"]
    )
    (uvfa / "config.toml").write_text(dump_toml(other))
    with pytest.raises(ExperimentError, match=r"cell 'uvfa-h1-s0': .*model\.width 0\.5 -> "):
        plan(exp, root)
    # in process, replay data without a checkpoint cannot be resumed
    (uvfa / "config.toml").write_text(dump_toml(exp.cells[1].cfg))
    (uvfa / "replay").mkdir()
    (uvfa / "replay" / "segment-000001.seg").write_bytes(b"x")
    with pytest.raises(ExperimentError, match="no checkpoints/latest.pt"):
        plan(exp, root)


def test_metrics_tail_reads_only_complete_appended_lines(tmp_path):
    path = tmp_path / "metrics.jsonl"
    tail = MetricsTail(path)
    assert tail.read() is None
    path.write_text('{"env_steps": 250}\n{"env_steps": 5')
    assert tail.read() == {"env_steps": 250}
    with path.open("a") as fh:
        fh.write('00}\n{"event": "eval", "env_steps": 600}\n')
    assert tail.read() == {"env_steps": 500}


def _snapshot(folder: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in (folder / "metrics.jsonl", folder / "finished.json")}


def test_a_real_grid_runs_is_skipped_when_done_and_resumes_an_unfinished_cell(tmp_path):
    """Two tiny in-process runs (smoke.toml) through the CLI, then the same command again:
    nothing is redone; with one finished.json removed, only that cell resumes from its
    checkpoint (its updates carry on, not start over)."""
    smoke = EXPERIMENTS / "smoke.toml"
    exp = load_experiment(smoke)
    assert [c.name for c in exp.cells] == ["ours-h1-s0", "uvfa-h1-s0"]
    rates = tmp_path / "rates.json"
    Rates(
        {learner_key(c.cfg): 5.0 for c in exp.cells},
        {acting_key(c.cfg, "local"): 50.0 for c in exp.cells},
    ).save(rates)
    root = tmp_path / "runs"
    args = ["experiment", str(smoke), "--root", str(root), "--rates", str(rates), "--no-tui"]
    first = CliRunner().invoke(app, args)
    assert first.exit_code == 0, first.stderr
    assert "calibrating" not in first.stderr
    assert "ours-h1-s0" in first.stdout and "new" in first.stdout
    folders = {c.name: root / "smoke" / c.name for c in exp.cells}
    summaries = {n: json.loads((f / "finished.json").read_text()) for n, f in folders.items()}
    for summary in summaries.values():
        assert summary["env_steps"] >= 64 and summary["updates"] > 0
    before = {n: _snapshot(f) for n, f in folders.items()}

    again = CliRunner().invoke(app, args)
    assert again.exit_code == 0, again.stderr
    assert again.stderr.count("finished earlier, skipped") == 2
    assert {n: _snapshot(f) for n, f in folders.items()} == before

    (folders["uvfa-h1-s0"] / "finished.json").unlink()
    states = plan(exp, root)
    assert (states["ours-h1-s0"].status, states["uvfa-h1-s0"].status) == ("done", "resume")
    stream = io.StringIO()
    progress = PlainProgress("smoke", 2, 128, stream)
    outcomes = run_grid(exp, root, states, progress, threading.Event())
    assert [(o.cell, o.status) for o in outcomes] == [
        ("ours-h1-s0", "skipped"),
        ("uvfa-h1-s0", "resumed"),
    ]
    assert _snapshot(folders["ours-h1-s0"]) == before["ours-h1-s0"]
    resumed = outcomes[1].summary
    old = summaries["uvfa-h1-s0"]
    # no env step is redone; the updates carry on from the checkpoint (the limiter's slack
    # may allow one more batch), and replay is restored, not refilled
    assert resumed["env_steps"] == old["env_steps"]
    assert old["updates"] <= resumed["updates"] <= old["updates"] + 1
    records = [json.loads(line) for line in (folders["uvfa-h1-s0"] / "metrics.jsonl").open()]
    events = [r.get("event") for r in records]
    assert events.count("resume") == 1
    after = records[events.index("resume") :]
    assert after[0]["replay_episodes"] == old["episodes"]
    assert all(r["env_steps"] >= old["env_steps"] for r in after[1:] if "env_steps" in r)
    assert "uvfa-h1-s0: resuming at" in stream.getvalue()


def test_dry_run_prints_the_cost_as_json_and_does_no_work(tmp_path):
    exp = load_experiment(_cost_grid(tmp_path))
    rates = tmp_path / "rates.json"
    _rates(exp, ups=2.0, eps=10.0).save(rates)
    root = tmp_path / "runs"
    result = CliRunner().invoke(
        app,
        ["experiment", str(tmp_path / "grid.toml"), "--root", str(root)]
        + ["--rates", str(rates), "--dry-run", "--json"],
    )
    assert result.exit_code == 0, result.stderr
    doc = json.loads(result.stdout)
    assert doc["experiment"] == "g" and doc["measured_now"] == []
    assert math.isclose(doc["total"]["hours"] * 3600, 301.6)
    assert math.isclose(doc["total"]["hours_to_do"] * 3600, 301.6)
    assert doc["cells"][0]["state"] == {"status": "new", "env_steps": 0}
    assert not root.exists()


@pytest.mark.slow
def test_a_cluster_cell_runs_through_gspl_up_and_is_then_skipped(tmp_path):
    """One tiny cell on a one-actor cluster (replay, learner and actor processes, as
    `gspl up` starts them), then the same command again finds it done."""
    text = (EXPERIMENTS / "smoke.toml").read_text()
    text = text.replace('runner = "local"', 'runner = "cluster"\nactors = 1')
    text = text.replace('["ours", "uvfa"]', '["ours"]').replace(
        "overrides = [",
        (
            f'overrides = [\n  "cluster.zenoh_listen=tcp/127.0.0.1:{free_port()}",\n'
            f'  "cluster.metrics_port={free_port()}",'
        ),
    )
    path = _write(tmp_path, text)
    exp = load_experiment(path)
    rates = tmp_path / "rates.json"
    _rates(exp, ups=5.0, eps=50.0).save(rates)
    root = tmp_path / "runs"
    argv = [sys.executable, "-m", "services.cli.main", "experiment", str(path)]
    argv += ["--root", str(root), "--rates", str(rates), "--no-tui"]
    done = subprocess.run(argv, cwd=ROOT, capture_output=True, text=True, timeout=240)
    assert done.returncode == 0, done.stderr[-3000:]
    folder = root / "smoke" / "ours-h1-s0"
    summary = json.loads((folder / "finished.json").read_text())
    assert summary["run"] == "ours-h1-s0" and summary["env_steps"] >= 64
    assert "started actor-0" in done.stderr and "learner-0 finished the run" in done.stderr
    assert (folder / "logs" / "learner-0.log").exists()
    assert not (folder / "cluster.json").exists()  # every process stopped
    again = subprocess.run(argv, cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert again.returncode == 0, again.stderr[-3000:]
    assert "ours-h1-s0: finished earlier, skipped" in again.stderr
    assert "started" not in again.stderr


def test_a_cluster_cell_whose_weights_may_not_fit_a_message_is_refused_before_it_starts(
    tmp_path,
):
    text = (EXPERIMENTS / "smoke.toml").read_text()
    text = text.replace('runner = "local"', 'runner = "cluster"\nactors = 1')
    text = text.replace('["ours", "uvfa"]', '["ours"]').replace(
        "overrides = [", 'overrides = [\n  "cluster.max_message_bytes=100000",'
    )
    path = _write(tmp_path, text)
    rates = tmp_path / "rates.json"
    _rates(load_experiment(path), ups=5.0, eps=50.0).save(rates)
    root = tmp_path / "runs"
    args = ["experiment", str(path), "--root", str(root), "--rates", str(rates), "--no-tui"]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 2, result.output
    assert "cell 'ours-h1-s0'" in result.stderr and "signed weights take up to" in result.stderr
    assert not (root / "smoke" / "ours-h1-s0" / "logs").exists()  # no process was started
