"""`gspl train` (single process) and `gspl eval` (a checkpoint over a goal set)."""

from __future__ import annotations

import json
import logging
from functools import partial
from pathlib import Path
from typing import Annotated

import typer

from services.cli.choices import DEFAULT_PRESET, GOAL_SET_HELP, METHOD_HELP, POLICY_HELP
from services.cli.config_cmd import (
    ConfigFileOption,
    OverridesOption,
    PresetOption,
    RootOption,
    check_tensorboard_installed,
    resolve_config,
)
from services.cli.out_paths import out_folder
from services.cli.run_claim import OVERWRITE_HELP, RESUME_HELP

log = logging.getLogger(__name__)
WHICH = ("latest", "best")
"""The checkpoints of a run `gspl eval --run` reads."""


def _fail(message: str) -> typer.Exit:
    typer.echo(f"error: {message}", err=True)
    return typer.Exit(2)


def train(
    run: Annotated[str, typer.Option("--run", help="Run name: writes runs/<name>/.")] = "local",
    preset: PresetOption = DEFAULT_PRESET,
    config_file: ConfigFileOption = None,
    overrides: OverridesOption = None,
    max_height: Annotated[int | None, typer.Option("--max-height", help="Λ_h.")] = None,
    steps: Annotated[int | None, typer.Option("--steps", help="Total env steps.")] = None,
    method: Annotated[str | None, typer.Option("--method", help=METHOD_HELP)] = None,
    seed: Annotated[int | None, typer.Option("--seed", help="Run seed.")] = None,
    device: Annotated[str | None, typer.Option("--device", help="auto | cpu | cuda.")] = None,
    resume: Annotated[bool, typer.Option("--resume", help=RESUME_HELP)] = False,
    overwrite: Annotated[bool, typer.Option("--overwrite", help=OVERWRITE_HELP)] = False,
    init_from: Annotated[
        Path | None,
        typer.Option("--init-from", help="Start from this checkpoint's network (run.init_from)."),
    ] = None,
    tensorboard: Annotated[
        bool, typer.Option("--tensorboard", help="Also write TensorBoard events (run.tensorboard).")
    ] = False,
    root: RootOption = Path("runs"),
) -> None:
    """Train in one process: the cluster's actor 0, replay core and learner in turn.

    A run folder that holds a run is refused unless --resume or --overwrite is given."""
    from common.run_dir import RunDir
    from services.cli.run_claim import clear, finished, resumes

    if resume and init_from is not None:
        raise _fail("--init-from starts a fresh run; a resumed run goes on from its own checkpoint")
    try:
        run_dir = RunDir(run, root, create=False)
        resumed = resumes(run_dir, resume, overwrite)
    except ValueError as exc:  # a bad run name, or a run folder it may not use
        raise _fail(str(exc)) from None
    if resume and not resumed:
        log.info("%s holds no run to resume: starting it", run_dir.path)
    resume = resumed
    flags = {
        "run.name": run,
        "run.max_height": max_height,
        "run.env_steps": steps,
        "run.method": method,
        "run.seed": seed,
        "run.device": device,
        "run.init_from": None if init_from is None else init_from.resolve(),
        "run.tensorboard": True if tensorboard else None,
    }
    sets = [f"{k}={v}" for k, v in flags.items() if v is not None] + list(overrides or [])
    saved = root / run / "config.toml"
    if resume:
        if not saved.exists():
            raise _fail(f"cannot resume: {saved} does not exist")
        cfg = resolve_config(None, saved, sets)
    else:
        cfg = resolve_config(preset, config_file, sets)
    check_tensorboard_installed(cfg)
    if resume and (line := finished(run_dir, cfg)):
        typer.echo(line, err=True)
        return
    if aside := clear(run_dir, overwrite):
        log.info("moved the old run folder aside to %s", aside)
    run_dir = RunDir(run, root)  # only once the config is known to be good
    from common.hardware import competing_load, other_work, usable_cores
    from common.thread_plan import apply_openmp_defaults, single_process_threads

    cores, load = usable_cores(), other_work()  # before torch loads: OpenMP reads them then
    threads = single_process_threads(cores, cfg.run.torch_threads, load)
    if warning := competing_load(cores, planned=cfg.run.torch_threads or cores, load=load):
        apply_openmp_defaults()
        log.warning(
            "%s; it takes %d torch thread(s), and OpenMP threads sleep while they wait",
            warning,
            threads,
        )
    from services.cli.train_progress import run_training
    from services.local.trainer import LocalTrainer

    try:
        trainer = LocalTrainer(cfg, run_dir, resume, threads)
    except (ValueError, FileNotFoundError) as exc:  # a bad checkpoint, config or replay
        raise _fail(str(exc)) from None
    summary = run_training(trainer)
    typer.echo(json.dumps(summary), err=True)


def evaluate(
    checkpoint: Annotated[
        Path | None, typer.Option("--checkpoint", help="A trainer .pt file (or --run).")
    ] = None,
    run_name: Annotated[
        str | None,
        typer.Option("--run", help="A run's checkpoint: runs/<name>/checkpoints/<which>.pt."),
    ] = None,
    which: Annotated[
        str,
        typer.Option(
            "--which",
            help="With --run: latest (the newest checkpoint) | best (the best evaluation's).",
        ),
    ] = "latest",
    root: Annotated[Path, typer.Option("--root", help="Folder of runs (with --run).")] = Path(
        "runs"
    ),
    max_height: Annotated[
        int | None, typer.Option("--max-height", help="End goals of Λ_h.")
    ] = None,
    goals: Annotated[str | None, typer.Option("--goals", help=GOAL_SET_HELP)] = None,
    trials: Annotated[int, typer.Option("--trials", min=1, help="Episodes per goal.")] = 10,
    envs: Annotated[int, typer.Option("--envs", min=1, help="Simulators stepped in turn.")] = 2,
    seed: Annotated[int, typer.Option("--seed", help="Simulator seed.")] = 1234,
    policy: Annotated[
        str | None,
        typer.Option("--policy", help=POLICY_HELP),
    ] = None,
    device: Annotated[str, typer.Option("--device", help="auto | cpu | cuda.")] = "auto",
    out: Annotated[
        Path | None, typer.Option("--out", help="Report folder (default: beside the checkpoint).")
    ] = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print the JSON report only.")] = False,
    abstraction: Annotated[
        str,
        typer.Option(
            "--abstraction",
            help="privileged | learned:CKPT (act with a side-view classifier, scored by the"
            " privileged abstraction; reports both).",
        ),
    ] = "privileged",
) -> None:
    """Evaluate a checkpoint over a goal set: per-goal success and progress.

    The checkpoint is --checkpoint's, or run --run's latest.pt or best.pt (--which)."""
    if (max_height is None) == (goals is None):
        raise _fail("give exactly one of --max-height H or --goals SET")
    checkpoint = _checkpoint_to_evaluate(checkpoint, run_name, root, which)
    if out is not None:
        out_folder(out)
    from services.abstraction.acting_commands import learned_evaluation
    from services.cli.train_progress import run_evaluation
    from services.evaluation.request import EvalRequest

    run = (
        run_evaluation if abstraction == "privileged" else partial(learned_evaluation, abstraction)
    )
    try:
        request = EvalRequest(
            checkpoint=checkpoint,
            max_height=max_height,
            goal_set=goals,
            trials=trials,
            num_envs=envs,
            seed=seed,
            device_name=device,
            out=out,
            quiet=as_json,
            policy=policy,
        )
        doc, md = run(request)
    except (ValueError, FileNotFoundError) as exc:
        raise _fail(str(exc)) from None
    typer.echo(json.dumps(doc) if as_json else md)


def _checkpoint_to_evaluate(
    checkpoint: Path | None, run_name: str | None, root: Path, which: str
) -> Path:
    """The checkpoint `gspl eval` reads: ``--checkpoint``, or ``which`` of run ``--run``."""
    from common.run_dir import RunDir

    if which not in WHICH:
        raise _fail(f"--which must be one of {', '.join(WHICH)}, got {which!r}")
    if (checkpoint is None) == (run_name is None):
        raise _fail("give exactly one of --checkpoint CKPT or --run NAME")
    if checkpoint is not None:
        if which != "latest":
            raise _fail("--which picks a checkpoint of --run NAME, not of --checkpoint")
        return checkpoint
    try:
        run_dir = RunDir(run_name, root, create=False)
    except ValueError as exc:
        raise _fail(str(exc)) from None
    if which == "best":
        best = run_dir.best_checkpoint
        if not best.exists():
            raise _fail(f"run {run_name!r} has no best checkpoint yet: {best} does not exist")
        return best
    latest = run_dir.latest_checkpoint
    if not latest.exists():
        raise _fail(f"run {run_name!r} has no checkpoint: {latest} does not exist")
    return latest
