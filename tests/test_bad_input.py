"""Bad input stops with one clear error that names what is wrong and leaves nothing behind:
files that are not gspl checkpoints (in `gspl eval`, `--resume` and a learner restart) and
refused configurations."""

from __future__ import annotations

import pytest
import torch
from prometheus_client import CollectorRegistry
from typer.testing import CliRunner

from common.config import load_config
from common.goal_graph import default_graph
from common.metrics import LearnerMetrics
from common.run_dir import RunDir
from common.run_secret import RunKeys
from services.cli.main import app
from services.learner.checkpoint import read_checkpoint
from services.learner.service import LearnerService

RUNNER = CliRunner()


@pytest.fixture(params=["garbage", "truncated", "other"])
def not_a_checkpoint(request, tmp_path):
    path = tmp_path / "runs" / "bad" / "checkpoints" / "latest.pt"
    path.parent.mkdir(parents=True)
    if request.param == "garbage":
        path.write_bytes(b"\x00\x01 not a checkpoint")
    elif request.param == "truncated":
        torch.save({"format": 1, "learner": {"w": torch.zeros(1000)}}, path)
        path.write_bytes(path.read_bytes()[:300])
    else:
        torch.save({"weights": torch.zeros(3)}, path)
    return path


def test_read_checkpoint_names_the_file(not_a_checkpoint):
    with pytest.raises(ValueError, match=r"latest\.pt: not a gspl checkpoint"):
        read_checkpoint(not_a_checkpoint)


def test_eval_refuses_it_with_one_line(not_a_checkpoint):
    result = RUNNER.invoke(
        app, ["eval", "--checkpoint", str(not_a_checkpoint), "--max-height", "1"]
    )
    assert result.exit_code == 2
    assert "not a gspl checkpoint" in result.stderr and str(not_a_checkpoint) in result.stderr
    assert "Traceback" not in result.output


def test_resume_refuses_it(not_a_checkpoint, tmp_path):
    root = tmp_path / "runs"
    (root / "bad" / "config.toml").write_text('[run]\nname = "bad"\n')
    result = RUNNER.invoke(app, ["train", "--run", "bad", "--resume", "--root", str(root)])
    assert result.exit_code == 2 and "not a gspl checkpoint" in result.stderr


def test_a_learner_restart_refuses_it(not_a_checkpoint, tmp_path):
    cfg = load_config("smoke", overrides=["run.name=bad"])
    with pytest.raises(ValueError, match="not a gspl checkpoint"):
        LearnerService(
            cfg,
            RunDir("bad", tmp_path / "runs"),
            default_graph(),
            LearnerMetrics(CollectorRegistry()),
            torch.device("cpu"),
            key=RunKeys.generate("bad"),
        )


@pytest.mark.parametrize(
    "flags",
    [["--preset", "nosuch"], ["--preset", "smoke", "--set", "learner.lr=-1"], ["--set", "x.y=1"]],
)
def test_a_refused_command_leaves_nothing_on_disk(flags, tmp_path):
    root = tmp_path / "runs"
    for command in (["train"], ["up", "--no-tui"]):
        result = RUNNER.invoke(app, [*command, "--run", "n", "--root", str(root), *flags])
        assert result.exit_code == 2, result.output
        assert "config error" in result.stderr
        assert not root.exists()


def test_up_refuses_a_run_whose_weights_may_not_fit_a_message_before_any_work(tmp_path):
    root = tmp_path / "runs"
    argv = ["up", "--run", "n", "--root", str(root), "--preset", "smoke", "--no-tui"]
    result = RUNNER.invoke(app, [*argv, "--set", "cluster.max_message_bytes=100000"])
    assert result.exit_code == 2, result.output
    assert "signed weights take up to" in result.stderr
    assert "cluster.max_message_bytes=100000" in result.stderr
    assert not root.exists()  # no run folder, no secret, no process
