"""`gspl abstraction ...`: the learned abstraction (collect pairs, train and score the
side-view classifier), and the driver of `gspl eval --abstraction learned:CKPT`."""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, replace
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, cast

import typer
from rich.console import Console
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    TaskProgressColumn,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)

from services.blocks.heightmap import SIDE_SUPERSAMPLE, SIDE_SUPERSAMPLE_MAX
from services.cli.graph import OBJECTS_HELP, graph_for

if TYPE_CHECKING:
    import torch

    from common.goal_graph import GoalGraph
    from services.abstraction.agent_collect import AgentCollectOptions, RecordingEnv
    from services.abstraction.classifier import LearnedAbstraction
    from services.abstraction.acting_comparison import AbstractionComparison
    from services.actor.episode_loop import Env
    from services.actor.evaluate import GoalResult, Score
    from services.blocks.env import BlockEnv
    from services.cli.train_progress import EvalRequest

abstraction_app = typer.Typer(
    help="The learned abstraction: a side-view classifier of the abstract state.",
    no_args_is_help=True,
)
STDERR = Console(stderr=True)


def _fail(message: str) -> typer.Exit:
    typer.echo(f"error: {message}", err=True)
    return typer.Exit(2)


def _bar(description: str, quiet: bool = False) -> Progress:
    return Progress(
        TextColumn(f"[bold]{description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TaskProgressColumn(),
        TimeElapsedColumn(),
        TextColumn("eta"),
        TimeRemainingColumn(),
        TextColumn("{task.fields[info]}"),
        console=STDERR,
        disable=quiet,
    )


def _torch(device_name: str, threads: int) -> Any:
    import torch

    from common.model import torch_device

    if threads > 0:
        torch.set_num_threads(threads)
    try:
        return torch_device(device_name)
    except ValueError as exc:
        raise _fail(str(exc)) from None


DeviceOption = Annotated[str, typer.Option("--device", help="auto | cpu | cuda.")]
ThreadsOption = Annotated[int, typer.Option("--threads", min=0, help="Torch threads (0: default).")]
ReportOption = Annotated[
    Path | None, typer.Option("--out", help="Also write the whole report here (JSON).")
]
JsonOption = Annotated[bool, typer.Option("--json", help="Print the whole report.")]


@abstraction_app.command("collect")
def collect(
    out: Annotated[Path, typer.Option("--out", help="New data folder to write.")],
    pairs: Annotated[int, typer.Option("--pairs", min=1, help="Pairs to collect (paper: 150k).")],
    max_height: Annotated[
        int, typer.Option("--max-height", min=1, max=5, help="Goals of Λ_H.")
    ] = 2,
    seed: Annotated[int, typer.Option("--seed", min=0, help="Collection seed.")] = 0,
    chunk: Annotated[int, typer.Option("--chunk", min=1, help="Pairs per chunk file.")] = 5000,
    wrong_place_prob: Annotated[
        float | None,
        typer.Option(
            "--wrong-place-prob",
            min=0.0,
            max=1.0,
            help="Misplaced fraction of a scripted build's places [default: 0.2].",
        ),
    ] = None,
    yaw_noise: Annotated[
        float, typer.Option("--yaw-noise", min=0.0, help="Max yaw of spawned blocks, rad.")
    ] = 0.05,
    side_supersample: Annotated[
        int,
        typer.Option(
            "--side-supersample",
            min=1,
            max=SIDE_SUPERSAMPLE_MAX,
            help="Rays per side-view pixel side (1: one ray).",
        ),
    ] = SIDE_SUPERSAMPLE,
    depth_bits: Annotated[
        int,
        typer.Option(
            "--depth-bits",
            help="Bits a stored side-view depth has: 8 (0.47 mm a level) or 16 (1.8 µm).",
        ),
    ] = 8,
    distinct_frames: Annotated[
        bool,
        typer.Option(
            "--distinct-frames/--all-frames",
            help="Skip a frame that repeats its scene's previous one (after a pick).",
        ),
    ] = False,
    cross_view: Annotated[
        bool,
        typer.Option(
            "--cross-view/--no-cross-view",
            help="Also record the side view turned a right angle (from the platform's near"
            " end), which sees across what the side view sees as depth.",
        ),
    ] = False,
    tall_share: Annotated[
        float | None,
        typer.Option(
            "--tall-share",
            min=0.0,
            max=1.0,
            help="Share of tall scenes: a goal taller than --tall-from-height, its layers up"
            " to there built without wrong places and not recorded [default: 0].",
        ),
    ] = None,
    tall_from_height: Annotated[
        int | None,
        typer.Option(
            "--tall-from-height",
            min=1,
            help="Height from which a tall scene is recorded [default: 3].",
        ),
    ] = None,
    objects: Annotated[str | None, typer.Option("--objects", help=OBJECTS_HELP)] = None,
    agent: Annotated[
        Path | None,
        typer.Option(
            "--agent",
            help="Collect the episodes of this trained checkpoint (the paper's way; its graph)"
            " instead of scripted builds.",
        ),
    ] = None,
    agent_policy: Annotated[
        str | None,
        typer.Option(
            "--agent-policy", help="greedy | final (training's end noise) [default: final]."
        ),
    ] = None,
    envs: Annotated[
        int | None,
        typer.Option("--envs", min=1, help="Simulators the agent acts in (1..64) [default: 4]."),
    ] = None,
    device: DeviceOption = "auto",
    threads: ThreadsOption = 0,
) -> None:
    """Pairs of side view and privileged abstract state after every action, from scripted
    builds of random goals (deliberately misplaced blocks, orientation noise on reset) or,
    with --agent, from a trained agent's own episodes over the goals of Λ_H."""
    from services.abstraction.collect import CollectOptions
    from services.abstraction.collect import collect as run_collect

    if agent is None:
        if agent_policy is not None or envs is not None:
            raise _fail("--agent-policy and --envs are for collecting from an --agent")
        if tall_from_height is not None and not tall_share:
            raise _fail("--tall-from-height needs a --tall-share above 0")
        graph = graph_for(objects)
        try:
            options = CollectOptions(
                max_height,
                seed,
                CollectOptions.wrong_place_prob if wrong_place_prob is None else wrong_place_prob,
                yaw_noise_rad=yaw_noise,
                side_supersample=side_supersample,
                depth_bits=depth_bits,
                distinct_frames=distinct_frames,
                cross_view=cross_view,
                tall_share=tall_share or 0.0,
                tall_from_height=tall_from_height or CollectOptions.tall_from_height,
            )
        except ValueError as exc:
            raise _fail(str(exc)) from None

        def run(on_pair: Callable[[Any, int], None]) -> dict:
            return run_collect(out, graph, pairs, options, chunk, on_pair)

    else:
        scripted_only = (wrong_place_prob, objects, tall_share, tall_from_height)
        if any(option is not None for option in scripted_only):
            raise _fail(
                "--wrong-place-prob, --tall-share, --tall-from-height and --objects are for"
                " scripted builds, not --agent"
            )
        from services.abstraction.agent_collect import AgentCollectOptions

        try:
            agent_options = AgentCollectOptions(
                str(agent),
                max_height,
                seed,
                agent_policy or AgentCollectOptions.policy,
                yaw_noise_rad=yaw_noise,
                num_envs=envs or AgentCollectOptions.num_envs,
                side_supersample=side_supersample,
                depth_bits=depth_bits,
                distinct_frames=distinct_frames,
                cross_view=cross_view,
            )
        except ValueError as exc:
            raise _fail(str(exc)) from None
        run = _agent_collection(out, pairs, chunk, agent_options, _torch(device, threads))
    counts, scenes = {"flagged": 0}, set[int]()
    start = time.perf_counter()
    with _bar("collect") as bar:
        task = bar.add_task("collect", total=pairs, info="")

        def on_pair(frame: Any, scene: int) -> None:
            scenes.add(scene)  # ids skip the tall scenes that recorded nothing
            counts["flagged"] += frame.state.flag
            done = bar.tasks[0].completed + 1
            rate = done / max(time.perf_counter() - start, 1e-9)
            share = counts["flagged"] / done
            info = f"scenes {len(scenes)}  flagged {share:.1%}  {rate:.0f} pairs/s"
            bar.update(task, advance=1, info=info)

        try:
            manifest = run(on_pair)
        except FileExistsError as exc:
            raise _fail(str(exc)) from None
    elapsed = time.perf_counter() - start
    summary = {k: v for k, v in manifest.items() if k != "chunks"}
    summary.update(chunks=len(manifest["chunks"]), seconds=round(elapsed, 1))
    typer.echo(json.dumps(summary))


def _agent_collection(
    out: Path,
    pairs: int,
    chunk: int,
    options: AgentCollectOptions,
    device: torch.device,
) -> Callable[[Callable[[Any, int], None]], dict]:
    """The collection of ``options`` from its checkpoint's episodes, everything checked
    before any work: a function of the progress hook that runs it and returns the manifest."""
    import numpy as np

    from common.episode import check_heightmap_range
    from common.run_graph import run_graph
    from services.abstraction.agent_collect import collect_from_agent
    from services.blocks.env import BlockEnv
    from services.evaluation.greedy import greedy_evaluation, policy_from_checkpoint

    try:
        model, cfg = policy_from_checkpoint(Path(options.checkpoint), device)
        check_heightmap_range(model.heightmap_max_m, options.max_height)
    except (ValueError, FileNotFoundError) as exc:
        raise _fail(str(exc)) from None
    graph = run_graph(cfg)
    acting_cfg = replace(cfg, eval=replace(cfg.eval, policy=options.policy))
    rng = np.random.default_rng([options.seed, 2])

    def make_env(i: int) -> BlockEnv:
        seed = options.seed * 1000 + i
        return BlockEnv(graph, seed=seed, config=cfg.env, reset_yaw_noise=options.yaw_noise_rad)

    def run_round(recording: Sequence[RecordingEnv], goals: Sequence[int]) -> None:
        greedy_evaluation(model, graph, acting_cfg, goals, 1, recording, device, rng=rng)

    def run(on_pair: Callable[[Any, int], None]) -> dict:
        return collect_from_agent(out, graph, pairs, options, make_env, run_round, chunk, on_pair)

    return run


@abstraction_app.command("train")
def train(
    data: Annotated[Path, typer.Option("--data", help="Data folder from `collect`.")],
    out: Annotated[Path, typer.Option("--out", help="Checkpoint file to write (.pt).")],
    epochs: Annotated[int, typer.Option("--epochs", min=1, help="Passes over the data.")] = 5,
    augment: Annotated[
        bool, typer.Option("--augment/--no-augment", help="Perlin noise + blur on batches.")
    ] = True,
    augment_prob: Annotated[
        float,
        typer.Option("--augment-prob", min=0.0, max=1.0, help="Fraction of each batch augmented."),
    ] = 1.0,
    mirror: Annotated[
        bool,
        typer.Option(
            "--mirror/--no-mirror",
            help="Flip half of each batch left to right, structures mirrored.",
        ),
    ] = False,
    batch_size: Annotated[int, typer.Option("--batch-size", min=1)] = 64,
    lr: Annotated[float, typer.Option("--lr", min=0.0, help="Adam learning rate.")] = 1e-3,
    lr_schedule: Annotated[
        str, typer.Option("--lr-schedule", help="cosine (to 0 over the run) | constant.")
    ] = "cosine",
    width: Annotated[int, typer.Option("--width", min=1, help="Channels of the first stage.")] = 16,
    batch_norm: Annotated[
        bool,
        typer.Option("--batch-norm/--no-batch-norm", help="Batch normalisation after every conv."),
    ] = False,
    layer_head: Annotated[
        bool,
        typer.Option(
            "--layer-head/--no-layer-head",
            help="Also learn each layer's type with an auxiliary head (structures share it).",
        ),
    ] = False,
    depth_octaves: Annotated[
        int,
        typer.Option(
            "--depth-octaves",
            help="Fourier features of the depth at this many periods (48 mm, halving); 0: none.",
        ),
    ] = 0,
    coordinates: Annotated[
        bool,
        typer.Option(
            "--coordinates/--no-coordinates",
            help="Each pixel's column and row as two more input channels (CoordConv).",
        ),
    ] = False,
    margin_head: Annotated[
        bool,
        typer.Option(
            "--margin-head/--no-margin-head",
            help="Also regress each reading's distance from a rule's boundary (auxiliary).",
        ),
    ] = False,
    late_fusion: Annotated[
        bool | None,
        typer.Option(
            "--late-fusion/--early-fusion",
            help="Cross-view data: each view through the convolutions alone, joined at the"
            " hidden layer (early: the views are input channels of the first conv)."
            "  [default: late for cross-view data]",
            show_default=False,
        ),
    ] = None,
    held_out: Annotated[
        float, typer.Option("--held-out", min=0.0, max=0.9, help="Fraction of scenes held out.")
    ] = 0.1,
    train_fraction: Annotated[
        float,
        typer.Option(
            "--train-fraction",
            min=0.0,
            max=1.0,
            help="Seeded fraction of the other scenes to train on (same held-out scenes).",
        ),
    ] = 1.0,
    height_balance: Annotated[
        float,
        typer.Option(
            "--height-balance",
            min=0.0,
            max=1.0,
            help="Draw each epoch's pairs with weight (their height's share) ** -P: 0 the"
            " data's own mix, 1 every height equally often.",
        ),
    ] = 0.0,
    seed: Annotated[int, typer.Option("--seed", min=0, help="Split, init and noise seed.")] = 0,
    precision: Annotated[
        str,
        typer.Option(
            "--precision",
            help="Training forward pass: fp32 | bf16 (autocast; weights, Adam, loss stay fp32).",
        ),
    ] = "fp32",
    device: DeviceOption = "auto",
    threads: ThreadsOption = 0,
) -> None:
    """Train the side-view classifier (structure and flag heads, cross-entropy) on the
    pairs outside the held-out scenes (or a share of them); prints one JSON summary."""
    from common.precision import Precision
    from services.abstraction.classifier import save_classifier
    from services.abstraction.dataset import DataError, load_pairs
    from services.abstraction.train import (
        EpochRecord,
        LrSchedule,
        TrainOptions,
        checkpoint_meta,
        train_classifier,
        trainable_split,
    )

    dev = _torch(device, threads)
    try:
        options = TrainOptions(
            epochs=epochs,
            batch_size=batch_size,
            lr=lr,
            augment=augment,
            augment_prob=augment_prob,
            held_out=held_out,
            seed=seed,
            width=width,
            lr_schedule=cast(LrSchedule, lr_schedule),
            mirror=mirror,
            batch_norm=batch_norm,
            layer_head=layer_head,
            depth_octaves=depth_octaves,
            coordinates=coordinates,
            margin_head=margin_head,
            late_fusion=bool(late_fusion),
            train_fraction=train_fraction,
            precision=cast(Precision, precision),
            height_balance=height_balance,
        )
        pairs, manifest, graph = load_pairs(data)
    except (DataError, ValueError) as exc:
        raise _fail(str(exc)) from None
    if late_fusion is None:  # late fusion is what was shown to use the cross view
        options = replace(options, late_fusion=pairs.views == 2)
    try:
        train_pairs = int(trainable_split(pairs, options)[0].sum())
    except ValueError as exc:
        raise _fail(f"{data}: {exc}") from None
    batches = -(-train_pairs // batch_size)
    start = time.perf_counter()
    with _bar("train") as bar:
        task = bar.add_task("train", total=epochs * batches, info="")
        last: dict[str, str] = {"epoch": ""}

        def on_batch(epoch: int, done: int, loss: float) -> None:
            info = f"epoch {epoch}/{epochs}  loss {loss:.3f}  {last['epoch']}"
            bar.update(task, completed=(epoch - 1) * batches + done, info=info)

        def on_epoch(r: EpochRecord) -> None:
            held = "-" if r.held_out_accuracy is None else f"{r.held_out_accuracy:.2%}"
            last["epoch"] = f"(epoch {r.epoch}: train {r.train_accuracy:.2%}, held-out {held})"
            STDERR.print(f"epoch {r.epoch}: loss {r.loss:.4f}  {last['epoch']}  {r.seconds:.0f} s")

        model, history = train_classifier(pairs, graph, options, dev, on_batch, on_epoch)
    save_classifier(out, model, checkpoint_meta(manifest, options, history))
    final = history[-1]
    typer.echo(
        json.dumps(
            {
                "checkpoint": str(out),
                "pairs": len(pairs),
                "train_pairs": train_pairs,
                "options": asdict(options),
                "held_out_accuracy": final.held_out_accuracy,
                "train_accuracy": final.train_accuracy,
                "seconds": round(time.perf_counter() - start, 1),
            }
        )
    )


def _percent(rate: float | None) -> str:
    """A rate as a percentage, or n/a for a rate over no pairs."""
    return "n/a" if rate is None else f"{rate:.2%}"


@abstraction_app.command("compare")
def compare(
    data: Annotated[Path, typer.Option("--data", help="Data folder to score them on.")],
    ckpts: Annotated[
        list[Path],
        typer.Option(
            "--ckpt", help="Classifier checkpoint; two or more, the first is the reference."
        ),
    ],
    out: ReportOption = None,
    device: DeviceOption = "auto",
    threads: ThreadsOption = 0,
    as_json: JsonOption = False,
) -> None:
    """Score classifiers on the pairs of DATA that none of them trained on (each one's
    held-out or unseen scenes, or all), with standard errors, and set each against the
    first pair by pair."""
    from services.abstraction.classifier import load_classifier
    from services.abstraction.compare import Entrant, compare_classifiers
    from services.abstraction.dataset import DataError, load_pairs

    if len({c.resolve() for c in ckpts}) != len(ckpts):
        raise _fail(f"compare needs two or more distinct classifiers, got {list(map(str, ckpts))}")
    dev = _torch(device, threads)
    try:
        pairs, manifest, graph = load_pairs(data)
        entrants = [Entrant(str(c), *load_classifier(c, dev, len(graph))) for c in ckpts]
        report = compare_classifiers(entrants, graph, pairs, manifest, dev)
    except (DataError, ValueError, FileNotFoundError) as exc:
        raise _fail(str(exc)) from None
    report = {"data": str(data), **report}
    if out is not None:
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(report, indent=2) + "\n")
    if as_json:
        typer.echo(json.dumps(report))
        return
    typer.echo(f"{report['pairs']} common pairs ({report['flagged_pairs']} flagged) of {data}")
    for name, r in report["classifiers"].items():
        at = r["margin_at_least"]
        beyond = "  ".join(
            f"{label}+ {_percent(at[label]['accuracy'])}"
            for label in ("2 mm", "5 mm")
            if label in at
        )
        versus = ""
        if name in report["paired_with_reference"]:
            d = report["paired_with_reference"][name]["all"]
            diff, error = 100 * d["difference"], 100 * d["standard_error"]
            versus = f"  vs reference {diff:+.2f} +- {error:.2f} points"
        typer.echo(
            f"  {name} ({report['splits'][name]}): {_percent(r['accuracy'])}"
            f" +- {100 * r['standard_error']:.2f}  {beyond}  unflagged"
            f" {_percent(r['unflagged']['accuracy'])}  flagged"
            f" {_percent(r['flagged']['accuracy'])}{versus}"
        )
    if out is not None:
        typer.echo(f"wrote {out}")


@abstraction_app.command("eval")
def evaluate(
    data: Annotated[
        Path,
        typer.Option(
            "--data",
            help="Data folder: the held-out scenes if trained on, the scenes beyond the"
            " training data's in a longer run of its collection, else all.",
        ),
    ],
    ckpt: Annotated[Path, typer.Option("--ckpt", help="Classifier checkpoint from `train`.")],
    noise: Annotated[
        bool, typer.Option("--noise", help="Apply the training augmentation to the images.")
    ] = False,
    out: Annotated[
        Path | None, typer.Option("--out", help="Report path stem (default: beside CKPT).")
    ] = None,
    seed: Annotated[int, typer.Option("--seed", min=0, help="Noise seed.")] = 0,
    device: DeviceOption = "auto",
    threads: ThreadsOption = 0,
    as_json: JsonOption = False,
) -> None:
    """Accuracy overall, per height and per structure, and the most-confused pairs;
    writes STEM.json and STEM.png."""
    from services.abstraction.classifier import MARGIN_CLIP_M, load_classifier
    from services.abstraction.dataset import DataError, load_pairs
    from services.abstraction.evaluate import NEAR_MM, evaluate_classifier, write_report

    dev = _torch(device, threads)
    try:
        pairs, manifest, graph = load_pairs(data)
        model, meta = load_classifier(ckpt, dev, len(graph))
        report = evaluate_classifier(model, graph, pairs, manifest, meta, dev, noise, seed)
    except (DataError, ValueError, FileNotFoundError) as exc:
        raise _fail(str(exc)) from None
    report = {"checkpoint": str(ckpt), "data": str(data), **report}
    stem = out or ckpt.with_name(ckpt.stem + ("-eval-noise" if noise else "-eval"))
    if stem.suffix in (".json", ".png"):
        stem = stem.with_suffix("")
    json_path, png_path = (stem.with_name(stem.name + ext) for ext in (".json", ".png"))
    write_report(report, json_path, png_path)
    if as_json:
        typer.echo(json.dumps(report))
        return
    typer.echo(
        f"{report['split']} pairs {report['pairs']}, {'noisy' if noise else 'clean'} images:"
        f" accuracy {report['accuracy']:.2%} (structure {report['structure_accuracy']:.2%},"
        f" flag {report['flag_accuracy']:.2%})"
    )
    for state in ("unflagged", "flagged"):
        r = report[state]
        typer.echo(f"  {state} states: {_percent(r['accuracy'])} of {r['pairs']}")
    for h, r in report["per_height"].items():
        typer.echo(f"  height {h}: {r['accuracy']:.2%} of {r['pairs']}")
    for label, r in report["per_margin"].items():
        if r["pairs"]:
            typer.echo(f"  {label} from a rule's boundary: {r['accuracy']:.2%} of {r['pairs']}")
    for rule, r in report["per_rule"].items():
        near = r["near"]
        close = ""
        if near["pairs"]:
            close = f", {near['accuracy']:.2%} of {near['pairs']} within {NEAR_MM:g} mm"
        typer.echo(f"  nearest rule {rule}: {r['accuracy']:.2%} of {r['pairs']}{close}")
    head = report.get("margin_head", {}).get("within_clip", {"pairs": 0})
    if head["pairs"]:
        typer.echo(
            f"  margin head: {head['error_mm']} mm mean error over the {head['pairs']} pairs"
            f" within {MARGIN_CLIP_M * 1000:g} mm of a boundary"
        )
    for c in report["confusions"][:5]:
        typer.echo(f"  {c['true']} -> {c['predicted']}: {c['count']}")
    typer.echo(f"wrote {json_path} and {png_path}")


@abstraction_app.command("pose-noise")
def pose_noise(
    pairs: Annotated[int, typer.Option("--pairs", min=1, help="States to read, as `collect`.")],
    sigma_mm: Annotated[
        str,
        typer.Option("--sigma-mm", help="Comma-separated position errors (mm, on x, y and z)."),
    ] = "0,0.1,0.2,0.5,1,2",
    yaw_sigma: Annotated[
        float, typer.Option("--yaw-sigma", min=0.0, help="Yaw error of every block, rad.")
    ] = 0.0,
    max_height: Annotated[
        int, typer.Option("--max-height", min=1, max=5, help="Goals of Λ_H.")
    ] = 2,
    seed: Annotated[int, typer.Option("--seed", min=0, help="Collection seed.")] = 0,
    noise_seed: Annotated[int, typer.Option("--noise-seed", min=0, help="Pose-error seed.")] = 0,
    objects: Annotated[str | None, typer.Option("--objects", help=OBJECTS_HELP)] = None,
    out: Annotated[
        Path | None, typer.Option("--out", help="Write the full reports (JSON).")
    ] = None,
) -> None:
    """The exact rules read on the true poses of the scripted states `collect` records with
    the same seed and height (default placement noise, all frames), with a Gaussian error
    per block: the accuracy a pose-regressing reader of that precision would have. Prints
    one JSON summary."""
    from services.abstraction.collect import CollectOptions
    from services.abstraction.pose_noise import PoseError
    from services.abstraction.pose_noise import pose_noise as run_pose_noise

    try:
        sigmas = [float(v) for v in sigma_mm.split(",")]
    except ValueError:
        raise _fail(f"--sigma-mm must be comma-separated numbers, got {sigma_mm!r}") from None
    try:
        errors = [PoseError(s / 1000.0, yaw_sigma) for s in sigmas]
    except ValueError as exc:
        raise _fail(f"--sigma-mm / --yaw-sigma: {exc}") from None
    if out is not None and not out.parent.is_dir():
        raise _fail(f"--out {out}: no folder {out.parent}")
    options = CollectOptions(max_height, seed)
    graph = graph_for(objects)
    start = time.perf_counter()
    with _bar("read") as bar:
        task = bar.add_task("read", total=pairs, info="")
        reports = run_pose_noise(
            graph, pairs, options, errors, noise_seed, lambda n: bar.update(task, completed=n)
        )
    if out is not None:
        out.write_text(json.dumps(reports, indent=1) + "\n")
    keys = ("sigma_mm", "yaw_sigma_rad", "accuracy", "flagged", "margin_at_least")
    summary = {
        "states": pairs,
        "max_height": max_height,
        "seed": seed,
        "errors": [{k: r[k] for k in keys} for r in reports],
        "seconds": round(time.perf_counter() - start, 1),
    }
    typer.echo(json.dumps(summary))


@abstraction_app.command("act")
def act(
    ckpt: Annotated[Path, typer.Option("--ckpt", help="Classifier checkpoint.")],
    max_height: Annotated[
        int | None, typer.Option("--max-height", min=1, max=5, help="End goals of Λ_h.")
    ] = None,
    goals: Annotated[
        str | None, typer.Option("--goals", help="all | h<N> | end<N> | names split by ';'.")
    ] = None,
    trials: Annotated[int, typer.Option("--trials", min=1, help="Episodes per goal.")] = 5,
    seed: Annotated[int, typer.Option("--seed", help="Simulator seed.")] = 1234,
    place_jitter_px: Annotated[
        int,
        typer.Option(
            "--place-jitter-px", min=0, help="Move every place by up to N pixels in x and y."
        ),
    ] = 0,
    yaw_noise: Annotated[
        float,
        typer.Option("--yaw-noise", min=0.0, help="Turn spawned blocks by up to this (rad)."),
    ] = 0.0,
    out: ReportOption = None,
    device: DeviceOption = "auto",
    threads: ThreadsOption = 0,
    as_json: JsonOption = False,
) -> None:
    """The scripted oracle as the subgoal policy of the episode loop, over a goal set, with
    the privileged abstraction and acting with the classifier (planning and subgoal checks
    read it; success is scored by the privileged abstraction), on the same simulator seeds
    and place jitter: what the classifier's errors cost a policy that places blocks where
    it means to (or, with ``--place-jitter-px``, about where)."""
    from common.episode import reference_heightmap_max_m
    from common.goal_sets import parse_goal_set
    from services.abstraction.acting_comparison import comparison_json, comparison_markdown
    from services.actor.evaluate import evaluate as run_trials
    from services.actor.oracle_policy import subgoal_policy
    from services.blocks.env import BlockEnv
    from services.methods import acting_rule

    if (max_height is None) == (goals is None):
        raise _fail("give exactly one of --max-height H or --goals SET")
    dev = _torch(device, threads)
    try:
        classifier, graph = _learned_abstraction(ckpt, dev)
        indices = graph.end_goals(max_height) if max_height else parse_goal_set(graph, goals or "")
    except (ValueError, FileNotFoundError) as exc:
        raise _fail(str(exc)) from None
    if not indices:
        raise _fail(f"the goal set {goals!r} has no goals in {ckpt}'s graph")
    heightmap_max_m = reference_heightmap_max_m(max(graph.height(g) for g in indices))
    start = time.perf_counter()

    def run(
        envs: Sequence[Env],
        simulators: Sequence[BlockEnv],
        score: Score | None,
        on_episode: Callable[[Any], None],
    ) -> list[GoalResult]:
        (simulator,) = simulators  # the oracle acts on one env
        return run_trials(
            envs,
            graph,
            indices,
            trials,
            subgoal_policy(simulator, place_jitter_px=place_jitter_px, jitter_seed=seed),
            acting_rule("ours"),
            on_episode=on_episode,
            heightmap_max_m=heightmap_max_m,
            score=score,
        )

    comparison = _compare_with_bar(
        "act",
        len(indices) * trials,
        as_json,
        lambda i: BlockEnv(graph, seed=seed + i, reset_yaw_noise=yaw_noise),
        1,
        classifier,
        run,
    )
    meta = {
        "classifier": str(ckpt),
        "objects": ",".join(graph.objects),
        "max_height": max_height,
        "goal_set": goals,
        "policy": "oracle",
        "trials": trials,
        "seed": seed,
        "place_jitter_px": place_jitter_px,
        "yaw_noise_rad": yaw_noise,
    }
    doc = comparison_json(comparison, graph, f"learned:{ckpt}", meta)
    doc["seconds"] = round(time.perf_counter() - start, 1)
    if out is not None:
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(doc, indent=2) + "\n")
    if as_json:
        typer.echo(json.dumps(doc))
        return
    typer.echo(comparison_markdown(doc))
    if out is not None:
        typer.echo(f"wrote {out}")


def _compare_with_bar(
    name: str,
    episodes: int,
    quiet: bool,
    make_env: Callable[[int], BlockEnv],
    num_envs: int,
    classifier: LearnedAbstraction,
    run_episodes: Callable[
        [Sequence[Env], Sequence[BlockEnv], Score | None, Callable[[Any], None]],
        list[GoalResult],
    ],
) -> AbstractionComparison:
    """``compare_abstractions`` of ``run_episodes`` (envs, simulators, score, a callback per
    episode), ``episodes`` a run, under one progress bar over both runs."""
    from services.abstraction.acting_comparison import compare_abstractions

    with _bar(name, quiet) as bar:
        task = bar.add_task(name, total=2 * episodes, info="privileged")

        def run(
            envs: Sequence[Env], simulators: Sequence[BlockEnv], score: Score | None
        ) -> list[GoalResult]:
            bar.update(task, info="privileged" if score is None else "learned")
            return run_episodes(envs, simulators, score, lambda _: bar.advance(task))

        return compare_abstractions(make_env, num_envs, classifier, run)


def _learned_abstraction(
    path: Path, device: torch.device, graph: GoalGraph | None = None
) -> tuple[LearnedAbstraction, GoalGraph]:
    """The classifier at ``path`` as an abstraction that renders as its training data were,
    and its graph: ``graph``, which its structure head must fit, or else the graph of the
    objects it was trained on."""
    from common.goal_graph import novel_graph
    from services.abstraction.classifier import LearnedAbstraction, load_classifier
    from services.abstraction.dataset import depth_bits, side_supersample

    net, meta = load_classifier(path, device, None if graph is None else len(graph))
    if graph is None:
        objects = meta.get("objects", "")  # absent before checkpoints recorded it: none
        if not isinstance(objects, str):
            raise ValueError(f"{path}: objects must be a string of letters, got {objects!r}")
        graph = novel_graph(objects)
        if net.num_structures != len(graph):
            raise ValueError(
                f"{path}: {net.num_structures} structures, its objects' graph has {len(graph)}"
            )
    classifier = LearnedAbstraction(net, device, side_supersample(meta), depth_bits(meta))
    return classifier, graph


def learned_evaluation(abstraction: str, request: EvalRequest) -> tuple[dict[str, Any], str]:
    """`gspl eval --abstraction learned:CKPT`: the checkpoint's greedy policy over the goal
    set twice on the same simulator seeds, with the privileged abstraction and acting with
    the classifier (scored by the privileged one); writes privileged/ and learned/ reports
    and comparison.json, returns (comparison, markdown)."""
    from services.abstraction.acting_comparison import comparison_json, comparison_markdown
    from services.actor.evaluate import markdown_table, write_report
    from services.blocks.env import BlockEnv
    from services.cli.train_progress import evaluation_setup
    from services.evaluation.greedy import greedy_evaluation

    kind, _, classifier_path = abstraction.partition(":")
    if kind != "learned" or not classifier_path:
        raise ValueError(f"--abstraction must be privileged or learned:CKPT, got {abstraction!r}")
    model, cfg, graph, goals, device = evaluation_setup(request)
    classifier = _learned_abstraction(Path(classifier_path), device, graph)[0]

    def run(
        envs: Sequence[Env],
        _: Sequence[BlockEnv],
        score: Score | None,
        on_episode: Callable[[Any], None],
    ) -> list[GoalResult]:
        return greedy_evaluation(
            model, graph, cfg, goals, request.trials, envs, device, on_episode, score=score
        )

    comparison = _compare_with_bar(
        "eval",
        len(goals) * request.trials,
        request.quiet,
        lambda i: BlockEnv(graph, seed=request.seed + i, config=cfg.env),
        request.num_envs,
        classifier,
        run,
    )
    meta = request.meta(cfg)
    out_dir = request.out or request.checkpoint.parent.parent / "eval" / "abstraction"
    write_report(
        comparison.privileged, {**meta, "abstraction": "privileged"}, out_dir / "privileged"
    )
    write_report(comparison.learned, {**meta, "abstraction": abstraction}, out_dir / "learned")
    doc = comparison_json(comparison, graph, abstraction, {**meta, "classifier": classifier_path})
    (out_dir / "comparison.json").write_text(json.dumps(doc, indent=2) + "\n")
    md = (
        f"{comparison_markdown(doc)}\n\n## privileged\n\n{markdown_table(comparison.privileged)}"
        f"\n## learned\n\n{markdown_table(comparison.learned)}"
    )
    return doc, md
