"""`gspl abstraction ...`: the options of the learned abstraction's commands (collect pairs,
train and score the side-view classifier, act with it), each run by one function of
``services.abstraction``."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Annotated, Any, TypeVar

import typer

from common.config import EVAL_POLICIES
from services.blocks.heightmap import SIDE_SUPERSAMPLE, SIDE_SUPERSAMPLE_MAX
from services.cli.choices import GOAL_SET_HELP, OBJECTS_HELP, one_of
from services.cli.out_paths import out_file

abstraction_app = typer.Typer(
    help="The learned abstraction: a side-view classifier of the abstract state.",
    no_args_is_help=True,
)
T = TypeVar("T")
SHARE = {"min": 0.0, "max": 1.0}  # the limits of an option that is a share


def _run(command: Callable[..., T], *args: Any, **kwargs: Any) -> T:
    """``command(*args, **kwargs)``, its refusal printed as an error with exit status 2."""
    from services.abstraction.command_error import CommandError

    try:
        return command(*args, **kwargs)
    except CommandError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2) from None


def _out(path: Path | None) -> Path | None:
    """An ``--out`` file made ready before any work (``out_paths.out_file``)."""
    return None if path is None else out_file(path)


def _opt(name: str, help: str | None = None, **limits: Any) -> Any:
    return typer.Option(name, help=help, **limits)


Device = Annotated[str, _opt("--device", "auto | cpu | cuda.")]
Threads = Annotated[int, _opt("--threads", "Torch threads (0: default).", min=0)]
Report = Annotated[Path | None, _opt("--out", "Also write the whole report here (JSON).")]
Json = Annotated[bool, _opt("--json", "Print the whole report.")]
Objects = Annotated[str | None, _opt("--objects", OBJECTS_HELP)]
MaxHeight = Annotated[int, _opt("--max-height", "Goals of Λ_H.", min=1, max=5)]
Seed = Annotated[int, _opt("--seed", "Collection seed.", min=0)]
Checkpoint = Annotated[Path, _opt("--ckpt", "Classifier checkpoint from `train`.")]
YawNoise = Annotated[float, _opt("--yaw-noise", "Max yaw of spawned blocks, rad.", min=0.0)]
# help texts too long to stand in their option's line
TALL_SHARE = (
    "Share of tall scenes: a goal taller than --tall-from-height, built up to there without"
    " wrong places and recorded from there (default: 0)."
)
CROSS_VIEW = (
    "Also record the side view turned a right angle (from the platform's near end), which"
    " sees across what the side view sees as depth."
)
WRONG = "Share of a scripted build's places misplaced (default: 0.2)."
TALL_FROM = "Height from which a tall scene is recorded (default: 3)."
AGENT = "Collect a trained checkpoint's own episodes (the paper's way; its graph)."
POLICY = f"The agent's policy: {one_of(EVAL_POLICIES)} (final: training's end noise; the default)."
ENVS = "Simulators the agent acts in (1..64) (default: 4)."
FUSION = (
    "Cross-view data: each view through the convolutions alone, joined at the hidden layer"
    " (early: input channels of the first conv) (default: late for cross-view data)."
)
EVAL_DATA = (
    "Data folder: the held-out scenes if trained on, the scenes beyond the training data's"
    " in a longer run of its collection, else all."
)
PRECISION = "Training forward pass: fp32 | bf16 (autocast; weights, Adam, loss stay fp32)."
SIGMAS = "Comma-separated position errors, mm on x, y and z."


@abstraction_app.command("collect")
def collect(
    out: Annotated[Path, _opt("--out", "New data folder to write.")],
    pairs: Annotated[int, _opt("--pairs", "Pairs to collect (paper: 150k).", min=1)],
    max_height: MaxHeight = 2,
    seed: Seed = 0,
    chunk: Annotated[int, _opt("--chunk", "Pairs per chunk file.", min=1)] = 5000,
    wrong_place_prob: Annotated[float | None, _opt("--wrong-place-prob", WRONG, **SHARE)] = None,
    yaw_noise: YawNoise = 0.05,
    side_supersample: Annotated[
        int, _opt("--side-supersample", "Rays per pixel side.", min=1, max=SIDE_SUPERSAMPLE_MAX)
    ] = SIDE_SUPERSAMPLE,
    cross_view: Annotated[bool, _opt("--cross-view/--no-cross-view", CROSS_VIEW)] = False,
    tall_share: Annotated[float | None, _opt("--tall-share", TALL_SHARE, **SHARE)] = None,
    tall_from_height: Annotated[int | None, _opt("--tall-from-height", TALL_FROM, min=1)] = None,
    objects: Objects = None,
    agent: Annotated[Path | None, _opt("--agent", AGENT)] = None,
    agent_policy: Annotated[str | None, _opt("--agent-policy", POLICY)] = None,
    envs: Annotated[int | None, _opt("--envs", ENVS, min=1)] = None,
    device: Device = "auto",
    threads: Threads = 0,
) -> None:
    """Pairs of side view and privileged abstract state after every action, from scripted
    builds of random goals (deliberately misplaced blocks, orientation noise on reset) or,
    with --agent, from a trained agent's own episodes over the goals of Λ_H."""
    from services.abstraction import data_commands as d

    recording = d.Recording(yaw_noise, side_supersample, cross_view)
    scripted = d.ScriptedSource(wrong_place_prob, tall_share, tall_from_height, objects)
    source = d.AgentSource(agent, agent_policy, envs, device, threads)
    collection = d.Collection(out, pairs, max_height, seed, chunk)
    summary = _run(d.collect, collection, recording, scripted, source)
    typer.echo(json.dumps(summary))


@abstraction_app.command("train")
def train(
    data: Annotated[Path, _opt("--data", "Data folder from `collect`.")],
    out: Annotated[Path, _opt("--out", "Checkpoint file to write (.pt).")],
    epochs: Annotated[int, _opt("--epochs", "Passes over the data.", min=1)] = 5,
    augment: Annotated[bool, _opt("--augment/--no-augment", "Perlin noise + blur.")] = True,
    augment_prob: Annotated[
        float, _opt("--augment-prob", "Share of each batch augmented.", **SHARE)
    ] = 1.0,
    batch_size: Annotated[int, _opt("--batch-size", min=1)] = 64,
    lr: Annotated[float, _opt("--lr", "Adam learning rate.", min=0.0)] = 1e-3,
    lr_schedule: Annotated[str, _opt("--lr-schedule", "cosine (to 0) | constant.")] = "cosine",
    width: Annotated[int, _opt("--width", "Channels of the first stage.", min=1)] = 16,
    late_fusion: Annotated[
        bool | None, _opt("--late-fusion/--early-fusion", FUSION, show_default=False)
    ] = None,
    held_out: Annotated[
        float, _opt("--held-out", "Share of scenes held out.", min=0.0, max=0.9)
    ] = 0.1,
    train_fraction: Annotated[
        float, _opt("--train-fraction", "Seeded share of the other scenes to train on.", **SHARE)
    ] = 1.0,
    seed: Annotated[int, _opt("--seed", "Split, init and noise seed.", min=0)] = 0,
    precision: Annotated[str, _opt("--precision", PRECISION)] = "fp32",
    device: Device = "auto",
    threads: Threads = 0,
) -> None:
    """Train the side-view classifier (structure and flag heads, cross-entropy) on the
    pairs outside the held-out scenes (or a share of them); prints one JSON summary."""
    from services.abstraction.classifier_commands import train as run_train

    settings = {"epochs": epochs, "batch_size": batch_size, "lr": lr, "augment": augment}
    settings.update(augment_prob=augment_prob, held_out=held_out, seed=seed, width=width)
    settings.update(lr_schedule=lr_schedule, train_fraction=train_fraction, precision=precision)
    typer.echo(
        json.dumps(_run(run_train, data, _out(out), late_fusion, device, threads, **settings))
    )


@abstraction_app.command("compare")
def compare(
    data: Annotated[Path, _opt("--data", "Data folder to score them on.")],
    ckpts: Annotated[
        list[Path], _opt("--ckpt", "Two or more classifiers; the first is the reference.")
    ],
    out: Report = None,
    device: Device = "auto",
    threads: Threads = 0,
    as_json: Json = False,
) -> None:
    """Score classifiers on the pairs of DATA that none of them trained on (each one's
    held-out or unseen scenes, or all), with standard errors, and set each against the
    first pair by pair."""
    from services.abstraction.classifier_commands import compare as run_compare

    report, lines = _run(run_compare, data, ckpts, _out(out), device, threads)
    typer.echo(json.dumps(report) if as_json else "\n".join(lines))


@abstraction_app.command("eval")
def evaluate(
    data: Annotated[Path, _opt("--data", EVAL_DATA)],
    ckpt: Checkpoint,
    noise: Annotated[bool, _opt("--noise", "Apply the training augmentation.")] = False,
    out: Annotated[Path | None, _opt("--out", "Report path stem (default: beside CKPT).")] = None,
    seed: Annotated[int, _opt("--seed", "Noise seed.", min=0)] = 0,
    device: Device = "auto",
    threads: Threads = 0,
    as_json: Json = False,
) -> None:
    """Accuracy overall, per height and per structure, and the most-confused pairs;
    writes STEM.json and STEM.png."""
    from services.abstraction.classifier_commands import evaluate as run_eval

    report, lines = _run(run_eval, data, ckpt, noise, _out(out), seed, device, threads)
    typer.echo(json.dumps(report) if as_json else "\n".join(lines))


@abstraction_app.command("pose-noise")
def pose_noise(
    pairs: Annotated[int, _opt("--pairs", "States to read, as `collect`.", min=1)],
    sigma_mm: Annotated[str, _opt("--sigma-mm", SIGMAS)] = "0,0.1,0.2,0.5,1,2",
    yaw_sigma: Annotated[float, _opt("--yaw-sigma", "Yaw error per block, rad.", min=0.0)] = 0.0,
    max_height: MaxHeight = 2,
    seed: Seed = 0,
    noise_seed: Annotated[int, _opt("--noise-seed", "Pose-error seed.", min=0)] = 0,
    objects: Objects = None,
    out: Annotated[Path | None, _opt("--out", "Write the full reports (JSON).")] = None,
) -> None:
    """The exact rules read on the true poses of the scripted states `collect` records with
    the same seed and height (default placement noise), with a Gaussian error per block:
    the accuracy a pose-regressing reader of that precision would have. Prints one JSON
    summary."""
    from services.abstraction.data_commands import read_perturbed

    args = (pairs, sigma_mm, yaw_sigma, max_height, seed, noise_seed, objects, _out(out))
    typer.echo(json.dumps(_run(read_perturbed, *args)))


@abstraction_app.command("act")
def act(
    ckpt: Checkpoint,
    max_height: Annotated[
        int | None, _opt("--max-height", "End goals of Λ_h.", min=1, max=5)
    ] = None,
    goals: Annotated[str | None, _opt("--goals", GOAL_SET_HELP)] = None,
    trials: Annotated[int, _opt("--trials", "Episodes per goal.", min=1)] = 5,
    seed: Annotated[int, _opt("--seed", "Simulator seed.")] = 1234,
    place_jitter_px: Annotated[
        int, _opt("--place-jitter-px", "Move every place by up to N pixels in x and y.", min=0)
    ] = 0,
    yaw_noise: YawNoise = 0.0,
    out: Report = None,
    device: Device = "auto",
    threads: Threads = 0,
    as_json: Json = False,
) -> None:
    """The scripted oracle as the subgoal policy of the episode loop, over a goal set, with
    the privileged abstraction and acting with the classifier (planning and subgoal checks
    read it; success is scored by the privileged abstraction), on the same simulator seeds
    and place jitter: what the classifier's errors cost a policy that places blocks where
    it means to (or, with ``--place-jitter-px``, about where)."""
    from services.abstraction.acting_commands import act as run_act
    from services.abstraction.acting_comparison import comparison_markdown

    rest = (place_jitter_px, yaw_noise, _out(out), device, threads, as_json)
    doc = _run(run_act, ckpt, max_height, goals, trials, seed, *rest)
    typer.echo(json.dumps(doc) if as_json else comparison_markdown(doc))
    if out is not None and not as_json:
        typer.echo(f"wrote {out}")
