"""`gspl bench ...`: benchmarks that print one JSON document."""

from __future__ import annotations

import json
import logging
from collections.abc import Callable
from typing import Annotated, Any

import typer

from common.precision import PRECISIONS
from services.cli.choices import DEFAULT_PRESET, one_of, precisions_help
from services.cli.config_cmd import ConfigFileOption, OverridesOption, PresetOption

log = logging.getLogger(__name__)
bench_app = typer.Typer(help="Benchmarks; each prints one JSON object.", no_args_is_help=True)


def _listed(text: str) -> list[str]:
    """The items of a comma-separated option."""
    return [item.strip() for item in text.split(",") if item.strip()]


def _emit(run: Callable[[], dict[str, Any]]) -> None:
    """Print ``run``'s result as one JSON object, or its error (a bad value, a process that
    did not start in time or died) as one line (exit 2)."""
    try:
        result = run()
    except (ValueError, TimeoutError, RuntimeError) as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2) from None
    typer.echo(json.dumps(result))


@bench_app.command("learner")
def learner(
    updates: int = typer.Option(5, "--updates", help="Timed updates per width and path."),
    threads: int = typer.Option(0, "--threads", help="Torch threads; 0 = torch default."),
    device: str = typer.Option("cpu", "--device", help="auto | cpu | cuda | cuda:N."),
    precision: str = typer.Option("fp32,bf16", "--precision", help=precisions_help("learner")),
    compile_too: bool = typer.Option(
        False, "--compile", help="Also time torch.compile (compiles for minutes on a CPU)."
    ),
    profile: bool = typer.Option(
        False, "--profile", help="Also profile the plain update: the convolutions' share (CPU)."
    ),
    widths: str = typer.Option("1,0.25", "--widths", help="Comma-separated network widths."),
    batch: int = typer.Option(32, "--batch", min=1, help="Batch size of every update."),
    peak_gflops: str = typer.Option(
        "",
        "--peak-gflops",
        help="Nominal peaks to compare with, e.g. fp32=157,bf16=314 (cores x GHz x FLOP/cycle).",
    ),
) -> None:
    """DDQN update rate (batch 32 unless --batch) and action latency at the paper and CPU
    widths, the update's FLOPs and their fraction of this machine's matrix-product rate,
    the precision `auto` chooses, and the speed-up of each update option over the plain update."""
    # Imported here so other `gspl` commands do not pay torch's import time.
    from common.model import torch_device
    from services.bench.learner import run_learner_bench

    _emit(
        lambda: run_learner_bench(
            updates=updates,
            threads=threads,
            device=torch_device(device),
            precisions=_listed(precision),
            compile_too=compile_too,
            profile=profile,
            nominal_peak_gflops=_peaks(peak_gflops),
            widths=_widths(widths),
            batch_size=batch,
        )
    )


def _widths(text: str) -> list[float]:
    """``1,0.25`` as widths; ValueError naming a bad one."""
    try:
        widths = [float(w) for w in _listed(text)]
    except ValueError:
        widths = []
    if not widths or min(widths) <= 0:
        raise ValueError(f"--widths: expected positive widths such as 1,0.25, got {text!r}")
    return widths


def _peaks(text: str) -> dict[str, float]:
    """``fp32=157,bf16=314`` as {precision: GFLOP/s}; ValueError naming a bad item."""
    from common.precision import PRECISIONS

    peaks = {}
    for item in _listed(text):
        name, _, value = (part.strip() for part in item.partition("="))
        try:
            rate = float(value)
        except ValueError:
            rate = 0.0
        if name not in PRECISIONS or not rate > 0:
            raise ValueError(f"--peak-gflops: want fp32= or bf16= a positive rate, got {item!r}")
        peaks[name] = rate
    return peaks


@bench_app.command("threads")
def threads_bench(
    width: float = typer.Option(0.25, "--width", help="Network width (the cpu preset's)."),
    batch_size: int = typer.Option(32, "--batch-size", min=1),
    precision: str = typer.Option("fp32", "--precision", help=f"{one_of(PRECISIONS)}."),
    threads: str = typer.Option("1,2", "--threads", help="Comma-separated torch thread counts."),
    competitors: str = typer.Option(
        "0,1", "--competitors", help="Comma-separated counts of busy processes beside it."
    ),
    seconds: float = typer.Option(8.0, "--seconds", min=0.5, help="Timed seconds per case."),
) -> None:
    """Updates/s at each thread count and OpenMP wait policy, alone and beside busy
    processes: the measurement behind the OpenMP defaults and the thread plan."""
    from common.precision import checked_precision
    from services.bench.threads import run_thread_bench

    _emit(
        lambda: run_thread_bench(
            width,
            batch_size,
            checked_precision(precision, "--precision"),
            [int(n) for n in _listed(threads)],
            [int(n) for n in _listed(competitors)],
            seconds,
        )
    )


@bench_app.command("classifier")
def classifier(
    batches: int = typer.Option(40, "--batches", min=1, help="Training batches a round."),
    repeats: int = typer.Option(3, "--repeats", min=1, help="Interleaved rounds (median)."),
    threads: int = typer.Option(0, "--threads", help="Torch threads; 0 = torch default."),
    device: str = typer.Option("cpu", "--device", help="auto | cpu | cuda | cuda:N."),
    precision: str = typer.Option("fp32,bf16", "--precision", help=precisions_help("training")),
    width: int = typer.Option(16, "--width", min=1, help="The classifier's first-stage channels."),
    batch_size: int = typer.Option(64, "--batch-size", min=1),
    views: int = typer.Option(1, "--views", min=1, max=2, help="2: side and cross views."),
    late_fusion: bool = typer.Option(
        False, "--late-fusion/--early-fusion", help="Two views: each through the convolutions."
    ),
) -> None:
    """Side-view classifier: training examples/s per precision (the `abstraction train`
    step, augmentation included) and float32 prediction examples/s."""
    import torch

    from common.goal_graph import default_graph
    from common.model import torch_device
    from services.abstraction.train import TrainOptions
    from services.bench.classifier import run_classifier_bench

    if threads > 0:
        torch.set_num_threads(threads)
    _emit(
        lambda: run_classifier_bench(
            default_graph(),
            TrainOptions(width=width, batch_size=batch_size, late_fusion=late_fusion),
            batches,
            repeats,
            torch_device(device),
            _listed(precision),
            views,
        )
    )


@bench_app.command("wire")
def wire(
    episodes: int = typer.Option(500, "--episodes", min=1, help="Synthetic episodes to encode."),
    steps_per_episode: int = typer.Option(10, "--steps-per-episode", min=1, help="Steps each."),
    seed: int = typer.Option(0, "--seed", help="Scene generator seed."),
) -> None:
    """Wire encode/decode throughput and bytes per transition on synthetic block scenes."""
    from services.bench.wire import run_wire_bench

    typer.echo(json.dumps(run_wire_bench(episodes, steps_per_episode, seed)))


@bench_app.command("signatures")
def signatures(
    width: float = typer.Option(1.0, "--width", min=0.01, help="Network width of the message."),
    repeats: int = typer.Option(5, "--repeats", min=1, help="Timings per figure (median)."),
) -> None:
    """Sign and verify ms of one weights message: Ed25519 (over its digest, and whole) and
    HMAC-SHA256."""
    from services.bench.signatures import run_signatures_bench

    _emit(lambda: run_signatures_bench(width, repeats))


@bench_app.command("sim")
def sim(
    episodes: int = typer.Option(2000, "--episodes", min=1, help="Oracle episodes (RSS run)."),
    random_episodes: int = typer.Option(500, "--random-episodes", min=1, help="Random episodes."),
    quick: bool = typer.Option(
        False, "--quick", envvar="GSPL_BENCH_QUICK", help="Short run: 124 oracle, 40 random."
    ),
    seed: int = typer.Option(0, "--seed", help="Environment seed."),
) -> None:
    """Block domain: oracle and random steps/s, reset and render times, peak RSS."""
    from services.bench.sim import run_sim_bench

    if quick:
        episodes, random_episodes = 124, 40
    typer.echo(json.dumps(run_sim_bench(episodes, random_episodes, seed)))


@bench_app.command("cluster")
def cluster(
    actors: int = typer.Option(2, "--actors", min=1, help="Actor processes in both phases."),
    seconds: float = typer.Option(20.0, "--seconds", min=1.0, help="Measured window per phase."),
    spi: float = typer.Option(
        0.0, "--spi", min=0.0, help="Replay samples per insert; 0 = the config's real ratio."
    ),
    preset: PresetOption = DEFAULT_PRESET,
    config_file: ConfigFileOption = None,
    overrides: OverridesOption = None,
) -> None:
    """The cluster vs `gspl train`'s loop at the real update ratio (env steps/s and updates
    per env step, measured against configured), and vs actors without transport."""
    from services.bench.cluster import run_cluster_bench
    from services.cli.config_cmd import resolve_config
    from services.cluster.processes import LaunchSpec, free_loopback_endpoint

    sets = [
        "run.name=bench",
        f"cluster.actors={actors}",
        f"cluster.zenoh_listen={free_loopback_endpoint()}",
        *([f"replay.samples_per_insert={spi}"] if spi > 0 else []),
        "run.env_steps=1000000000",  # the bench measures a window, not a whole run
        "eval.every_env_steps=0",
        *(overrides or []),
    ]
    cfg = resolve_config(preset, config_file, sets)
    spec = LaunchSpec("bench", preset, config_file.resolve() if config_file else None, tuple(sets))

    _emit(lambda: run_cluster_bench(cfg, spec, actors, seconds, log.info))


@bench_app.command("inference")
def inference(
    widths: str = typer.Option("1,0.25", "--widths", help="Comma-separated network widths."),
    actors: str = typer.Option("2,4,8", "--actors", help="Comma-separated actor counts."),
    seconds: float = typer.Option(8.0, "--seconds", min=0.5, help="Measured window per cell."),
    preset: PresetOption = DEFAULT_PRESET,
    config_file: ConfigFileOption = None,
    overrides: OverridesOption = None,
) -> None:
    """Actor env steps/s with local inference (a network per actor) against central
    inference (the inference role answering every actor), per width and actor count."""
    from services.bench.inference import run_inference_bench
    from services.cli.config_cmd import resolve_config
    from services.cluster.processes import free_loopback_endpoint

    sets = [
        "run.name=bench-inference",
        f"cluster.zenoh_listen={free_loopback_endpoint()}",
        *(overrides or []),
    ]
    cfg = resolve_config(preset, config_file, sets)
    try:
        counts = [int(a) for a in _listed(actors)]
    except ValueError:
        typer.echo(f"error: --actors must be comma-separated integers, got {actors!r}", err=True)
        raise typer.Exit(2) from None
    _emit(lambda: run_inference_bench(cfg, _widths(widths), counts, seconds, log.info))


@bench_app.command("status-flood")
def status_flood(
    seconds: float = typer.Option(10.0, "--seconds", min=0.5, help="Measured window per phase."),
    queries: int = typer.Option(20_000, "--queries", min=1, help="Status queries in the flood."),
    preset: PresetOption = DEFAULT_PRESET,
    overrides: OverridesOption = None,
) -> None:
    """Replay's insert and sample rates without and with a flood of status queries from
    another local peer (spread over the window), their ratios and the flood's replies."""
    from services.bench.status_flood import WIDE_OPEN, run_status_flood_bench
    from services.cli.config_cmd import resolve_config
    from services.cluster.processes import free_loopback_endpoint

    sets = [
        "run.name=bench",
        f"cluster.zenoh_listen={free_loopback_endpoint()}",
        *WIDE_OPEN,
        *(overrides or []),
    ]
    cfg = resolve_config(preset, None, sets)
    _emit(lambda: run_status_flood_bench(cfg, preset, sets, seconds, queries))


@bench_app.command("replay")
def replay_load(
    producers: int = typer.Option(32, "--producers", min=1, help="Synthetic producers."),
    steps_per_s: float = typer.Option(
        1000.0, "--steps-per-s", min=0.0, help="Env steps/s the producers send together."
    ),
    episode_steps: int = typer.Option(
        0, "--episode-steps", min=0, help="Steps per episode (0 = the run's longest, <= 10)."
    ),
    batch: Annotated[
        list[int] | None,
        typer.Option("--batch", min=1, help="Batch size to sample; repeatable (default 32, 128)."),
    ] = None,
    seconds: float = typer.Option(10.0, "--seconds", min=0.5, help="Measured window."),
    in_flight: int = typer.Option(3, "--in-flight", min=1, help="Sample requests in flight."),
    target: float = typer.Option(
        300.0, "--target-batches", min=0.0, help="Paced batches/s of 32 to check (0 = skip)."
    ),
    find_ceiling: bool = typer.Option(
        False, "--ceiling", help="Bisect for the most batches/s of 32 with inserts held."
    ),
    learn: bool = typer.Option(
        False, "--learn", help="Also: a DDQN learner's updates/s on replay's batches vs bare."
    ),
    device: str = typer.Option("cpu", "--device", help="The consumer's: auto | cpu | cuda."),
    preset: PresetOption = DEFAULT_PRESET,
    overrides: OverridesOption = None,
) -> None:
    """One replay process loaded over the real wire: producers inserting at a target
    rate, a consumer sampling with the learner's own fetch path. Per window: batches/s,
    transitions/s, inserts/s, sample latency p50/p99, bytes/s, CPU seconds per role."""
    from common.model import torch_device
    from services.bench.replay_load import run_replay_bench
    from services.cli.config_cmd import resolve_config
    from services.cluster.processes import free_loopback_endpoint

    sets = [
        "run.name=bench",
        f"cluster.zenoh_listen={free_loopback_endpoint()}",
        *(overrides or []),
    ]
    cfg = resolve_config(preset, None, sets)
    _emit(
        lambda: run_replay_bench(
            cfg,
            preset,
            sets,
            producers=producers,
            steps_per_s=steps_per_s,
            episode_steps=episode_steps,
            batch_sizes=batch or [32, 128],
            seconds=seconds,
            in_flight=in_flight,
            target_batches=target,
            find_ceiling=find_ceiling,
            learn=learn,
            device=torch_device(device),
            log=log.info,
        )
    )


@bench_app.command("gpu-check")
def gpu_check(
    out: str = typer.Option("gpu-check.json", "--out", help="Where the JSON goes."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing --out."),
    tiny: bool = typer.Option(
        False, "--tiny", help="Toy sizes on the CPU (what the test runs), not the GPU check."
    ),
    device: str = typer.Option("", "--device", help="cuda (default) or, with --tiny, cpu."),
) -> None:
    """The GPU node check, at most 8 minutes: the learner bench on CUDA at widths 1 and
    0.25, fp32 and bf16, batch 32 and 128; replay feeding a CUDA learner; gspl up --preset
    gpu on Λ1 until 90% success; nvidia-smi and lscpu lines. One JSON file at --out."""
    from pathlib import Path

    from services.bench.gpu_check import run_gpu_check

    path = Path(out)
    if path.exists() and not overwrite:
        typer.echo(f"error: {path} exists; --overwrite replaces it", err=True)
        raise typer.Exit(2)
    result = run_gpu_check(tiny, device or ("cpu" if tiny else "cuda"), Path.cwd())
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(result, indent=1) + "\n", encoding="utf-8")
    summary = {"out": str(path), "passed": result["passed"], "wall_s": result["wall_s"]}
    typer.echo(json.dumps(summary))
    if not result["passed"]:
        raise typer.Exit(1)


@bench_app.command("chaos")
def chaos(
    minutes: float = typer.Option(10.0, "--minutes", min=1.0, help="Time limit of the soak."),
    seed: int = typer.Option(0, "--seed", min=0, help="Run seed; also draws the kills."),
    kill_every: str = typer.Option(
        "", "--kill-every", help="Seconds between kills, LO-HI (default 30-90, less under 10 min)."
    ),
    steps: int = typer.Option(0, "--steps", min=0, help="Env-step budget; 0 = sized to fit."),
    topology: str = typer.Option(
        "peer", "--topology", help="peer (embedded Zenoh) or router (a gspl router, killed once)."
    ),
    preset: PresetOption = DEFAULT_PRESET,
    overrides: OverridesOption = None,
) -> None:
    """A run of replay, the learner and 4 actors while a process is SIGKILLed every
    30-90 s: kills and recovery times, then whether every acknowledged episode is stored
    once, the learner never restored backwards, the run finished and kept its update
    ratio (and, through a router, that every client reconnected after its kill). Exits 1
    when a check fails."""
    import tempfile
    from pathlib import Path

    from services.bench.chaos import (
        check_preset,
        check_topology,
        default_kill_every,
        parse_kill_every,
        run_chaos_bench,
        sized_budget,
        soak_overrides,
        soak_spec,
    )
    from services.cli.config_cmd import resolve_config

    try:
        check_topology(topology)
        every = parse_kill_every(kill_every) if kill_every else default_kill_every(minutes)
        budget = steps or sized_budget(preset, minutes)
        base = resolve_config(check_preset(preset), None, overrides or [])
        sets = [*soak_overrides(base, budget, seed), *(overrides or [])]
        cfg = resolve_config(preset, None, sets)
        with tempfile.TemporaryDirectory(prefix="gspl-chaos-") as tmp:
            spec = soak_spec(cfg, preset, sets, Path(tmp), topology)
            result = run_chaos_bench(cfg, spec, Path(tmp), minutes, every, log.info)
    except ValueError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2) from None
    typer.echo(json.dumps(result))
    if not result["passed"]:
        raise typer.Exit(1)
