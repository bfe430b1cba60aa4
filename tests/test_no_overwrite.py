"""No silent overwrite: `gspl train` and `gspl up` refuse a run folder that holds a run
unless told to resume it or to move it aside; checkpoints rotate, keeping the newest
``run.keep_checkpoints`` and ``best.pt``, the network of the best evaluation so far."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
import torch
from typer.testing import CliRunner

from common.config import load_config
from common.network import build_network
from common.run_dir import RunDir
from common.run_graph import run_graph
from services.cli.main import app
from services.experiment.grid import ExperimentError, load_experiment
from services.experiment.runner import plan
from services.learner.best import BestCheckpoint
from services.learner.checkpoint import read_checkpoint
from services.learner.run_record import RunRecorder
from services.local.trainer import LocalTrainer
from tests.tiny_run import TINY

RUNNER = CliRunner()
SETS = [arg for override in TINY for arg in ("--set", override)]


def _train(root: Path, *flags: str, name: str = "dup") -> object:
    args = ["train", "--preset", "smoke", "--run", name, "--root", str(root), *SETS, *flags]
    return RUNNER.invoke(app, args)


def _files(run: Path) -> dict[str, bytes]:
    """The run's checkpoints, summary and metrics, by path."""
    paths = [*sorted((run / "checkpoints").glob("*.pt")), run / "finished.json"]
    return {str(p.relative_to(run)): p.read_bytes() for p in [*paths, run / "metrics.jsonl"]}


@pytest.fixture(scope="module")
def trained(tmp_path_factory) -> Path:
    """A finished tiny run ``dup`` (48 env steps), trained through `gspl train`."""
    root = tmp_path_factory.mktemp("runs")
    result = _train(root)
    assert result.exit_code == 0, result.stderr
    return root


@pytest.fixture
def root(trained, tmp_path) -> Path:
    """A copy of the trained run's root to change."""
    shutil.copytree(trained / "dup", tmp_path / "dup")
    return tmp_path


def _error_line(result) -> str:
    lines = result.stderr.strip().splitlines()
    assert result.exit_code == 2 and len(lines) == 1, result.stderr
    assert lines[0].startswith("error: ") and "Traceback" not in result.output
    return lines[0]


def test_the_same_train_again_is_refused_in_one_line_and_changes_nothing(root):
    before = _files(root / "dup")
    line = _error_line(_train(root))
    assert str(root / "dup") in line and "--resume" in line and "--overwrite" in line
    assert _files(root / "dup") == before
    assert [p.name for p in root.iterdir()] == ["dup"]


def test_both_flags_are_one_line_error(root):
    before = _files(root / "dup")
    line = _error_line(_train(root, "--resume", "--overwrite"))
    assert "--resume" in line and "--overwrite" in line
    assert _files(root / "dup") == before


def test_overwrite_moves_the_old_run_aside_and_trains_afresh(root):
    before = _files(root / "dup")
    result = _train(root, "--overwrite")
    assert result.exit_code == 0, result.stderr
    (aside,) = [p for p in root.iterdir() if p.name != "dup"]
    assert aside.name.startswith("dup.replaced-") and aside.name.endswith("Z")
    assert _files(aside) == before  # moved, not changed
    run = RunDir("dup", root, create=False)
    events = [r.get("event") for r in run.read_metrics()]
    assert events.count("finished") == 1 and "resume" not in events
    summary = json.loads(run.finished.read_text())
    assert summary["env_steps"] >= 48 and summary["updates"] > 0


def test_resume_carries_the_run_on_to_a_larger_budget(root):
    old = json.loads((root / "dup" / "finished.json").read_text())
    result = _train(root, "--resume", "--set", "run.env_steps=64")
    assert result.exit_code == 0, result.stderr
    new = json.loads((root / "dup" / "finished.json").read_text())
    assert new["env_steps"] >= 64 and new["updates"] > old["updates"]
    events = [r.get("event") for r in RunDir("dup", root, create=False).read_metrics()]
    assert events.count("resume") == 1 and events.count("finished") == 2


def test_a_finished_run_resumed_without_more_budget_says_so_and_changes_nothing(root):
    before = _files(root / "dup")
    for command in (["train", *SETS], ["up", "--preset", "smoke", "--steps", "48", "--no-tui"]):
        args = [*command, "--run", "dup", "--root", str(root), "--resume"]
        result = RUNNER.invoke(app, args)
        assert result.exit_code == 0, result.stderr
        lines = result.stderr.strip().splitlines()
        assert len(lines) == 1 and "is finished" in lines[0] and "nothing to do" in lines[0]
        assert _files(root / "dup") == before
    assert not (root / "dup" / "cluster.json").exists()


def test_up_refuses_a_run_folder_that_holds_a_run_before_any_work(root):
    before = _files(root / "dup")
    args = ["up", "--run", "dup", "--root", str(root), "--preset", "smoke", "--no-tui"]
    line = _error_line(RUNNER.invoke(app, args))
    assert str(root / "dup") in line and "--resume" in line and "--overwrite" in line
    _error_line(RUNNER.invoke(app, [*args, "--resume", "--overwrite"]))
    assert _files(root / "dup") == before
    assert not (root / "dup" / "cluster.json").exists() and not (root / "dup" / "logs").exists()


def test_resume_on_a_folder_without_a_run_starts_it(tmp_path):
    result = _train(tmp_path, "--resume", name="new")
    assert result.exit_code == 0, result.stderr
    assert json.loads((tmp_path / "new" / "finished.json").read_text())["env_steps"] >= 48


def test_checkpoints_rotate_keeping_the_newest_k_and_latest_is_the_newest(root):
    cfg = load_config(None, root / "dup" / "config.toml", ["run.keep_checkpoints=2"])
    run = RunDir("dup", root)
    trainer = LocalTrainer(cfg, run, resume=True)
    try:
        start = trainer.learner.updates
        for _ in range(4):
            trainer.learner.updates += 1
            trainer.checkpoint()
    finally:
        trainer.close()
    kept = run.rotated_checkpoints()
    assert [p.name for p in kept] == [f"ckpt-{start + 3}.pt", f"ckpt-{start + 4}.pt"]
    assert run.latest_checkpoint.read_bytes() == kept[-1].read_bytes()
    assert read_checkpoint(run.latest_checkpoint)["learner"]["updates"] == start + 4


def test_keep_checkpoints_must_be_at_least_one():
    with pytest.raises(ValueError, match="run.keep_checkpoints"):
        load_config("smoke", overrides=["run.keep_checkpoints=0"])


def test_best_holds_the_best_evaluations_weights_and_loads_in_eval(root):
    run = RunDir("dup", root)
    run.best_checkpoint.unlink()
    cfg = load_config(None, run.config)
    graph = run_graph(cfg)
    nets = []
    for seed in range(3):
        torch.manual_seed(seed)
        nets.append(build_network(graph, cfg))
    scores = iter([0.2, 0.5, 0.3])
    recorder = RunRecorder(
        cfg,
        run,
        lambda model, steps: {
            "eval/success": next(scores),
            "eval/progress": 0.0,
            "eval/worst_goal": "c_c",
            "eval/per_goal": {},
        },
        best=BestCheckpoint(run, cfg, graph.state_size),
    )
    for steps, net in enumerate(nets):
        recorder.start_eval(net, steps)
    payload = read_checkpoint(run.best_checkpoint)
    assert payload["extra"]["eval"] == {"env_steps": 1, "success": 0.5}
    for name, tensor in nets[1].state_dict().items():
        assert torch.equal(payload["learner"]["online"][name], tensor), name
    assert BestCheckpoint(run, cfg, graph.state_size).success == 0.5  # a resume keeps it
    args = ["eval", "--run", "dup", "--root", str(root), "--which", "best", "--max-height", "1"]
    result = RUNNER.invoke(app, [*args, "--trials", "1", "--envs", "1", "--json"])
    assert result.exit_code == 0, result.stderr


def test_a_run_keeps_its_best_evaluation_and_eval_reads_it(trained):
    run = RunDir("dup", trained, create=False)
    evals = [r for r in run.read_metrics() if r.get("event") == "eval"]
    best = read_checkpoint(run.best_checkpoint)["extra"]["eval"]
    assert best["success"] == max(r["eval/success"] for r in evals)


def test_eval_which_best_is_one_line_error_before_the_first_evaluation(root):
    (root / "dup" / "checkpoints" / "best.pt").unlink()
    args = ["eval", "--run", "dup", "--root", str(root), "--which", "best", "--max-height", "1"]
    line = _error_line(RUNNER.invoke(app, args))
    assert "best" in line and str(root / "dup" / "checkpoints" / "best.pt") in line


def test_an_experiment_refuses_a_cell_folder_holding_a_run_it_did_not_start(tmp_path):
    grid = tmp_path / "grid.toml"
    grid.write_text(
        'name = "g"\npreset = "smoke"\nmethods = ["ours"]\nmax_heights = [1]\nseeds = [0]\n'
    )
    exp = load_experiment(grid)
    cell = tmp_path / "runs" / "g" / exp.cells[0].name
    (cell / "checkpoints").mkdir(parents=True)
    (cell / "checkpoints" / "latest.pt").write_bytes(b"someone else's")
    with pytest.raises(ExperimentError, match=r"holds a run \(checkpoints/latest.pt\)"):
        plan(exp, tmp_path / "runs")
