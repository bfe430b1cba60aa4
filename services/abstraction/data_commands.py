"""`gspl abstraction collect` and `pose-noise`: the pairs of scripted builds or of an agent's
episodes, and the exact rules read on perturbed poses of the scripted states."""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from common.goal_graph import GoalGraph, novel_graph
from common.progress_bar import progress_bar
from services.abstraction.agent_collect import AgentCollectOptions, collect_from_checkpoint
from services.abstraction.collect import CollectOptions, Frame
from services.abstraction.collect import collect as collect_scripted
from services.abstraction.command_error import CommandError
from services.abstraction.pose_noise import PoseError, pose_noise
from services.abstraction.torch_setup import command_device


@dataclass(frozen=True)
class Collection:
    """What to collect and where: pairs over the goals of Λ_max_height, seeded, into a new
    data folder in chunk files of ``chunk`` pairs."""

    out: Path
    pairs: int
    max_height: int
    seed: int
    chunk: int


@dataclass(frozen=True)
class Recording:
    """How every frame is recorded, from scripted builds or an agent's episodes."""

    yaw_noise_rad: float
    side_supersample: int
    cross_view: bool


@dataclass(frozen=True)
class ScriptedSource:
    """The scripted builds' own options (None: not given)."""

    wrong_place_prob: float | None
    tall_share: float | None
    tall_from_height: int | None
    objects: str | None  # novel objects of the graph, "t,y"

    def given(self) -> bool:
        """Whether any option of scripted builds was given."""
        options = (self.wrong_place_prob, self.tall_share, self.tall_from_height, self.objects)
        return any(o is not None for o in options)


@dataclass(frozen=True)
class AgentSource:
    """The agent's checkpoint and options (None: not given), and its device."""

    checkpoint: Path | None
    policy: str | None
    envs: int | None
    device: str
    threads: int


def collect(
    c: Collection, recording: Recording, scripted: ScriptedSource, agent: AgentSource
) -> dict[str, Any]:
    """Collect from scripted builds, or from the agent when it has a checkpoint, under a
    progress bar; the manifest's summary with the wall time. CommandError for options of
    the other source, bad settings or an existing data folder."""
    source = _scripted if agent.checkpoint is None else _from_agent
    run = source(c, recording, scripted, agent)
    counts, scenes = {"flagged": 0}, set[int]()
    start = time.perf_counter()
    with progress_bar("collect") as progress:
        task = progress.add_task("collect", total=c.pairs, info="")

        def on_pair(frame: Frame, scene: int) -> None:
            scenes.add(scene)  # ids skip the tall scenes that recorded nothing
            counts["flagged"] += frame.state.flag
            done = progress.tasks[0].completed + 1
            rate = done / max(time.perf_counter() - start, 1e-9)
            share = counts["flagged"] / done
            info = f"scenes {len(scenes)}  flagged {share:.1%}  {rate:.0f} pairs/s"
            progress.update(task, advance=1, info=info)

        try:
            manifest = run(on_pair)
        except FileExistsError as exc:
            raise CommandError(str(exc)) from None
    summary = {k: v for k, v in manifest.items() if k != "chunks"}
    summary.update(chunks=len(manifest["chunks"]), seconds=round(time.perf_counter() - start, 1))
    return summary


Run = Callable[[Callable[[Frame, int], None]], dict]
"""A checked collection: runs it with a hook for every stored frame, returns the manifest."""


def _scripted(
    c: Collection, recording: Recording, scripted: ScriptedSource, agent: AgentSource
) -> Run:
    if agent.policy is not None or agent.envs is not None:
        raise CommandError("--agent-policy and --envs are for collecting from an --agent")
    if scripted.tall_from_height is not None and not scripted.tall_share:
        raise CommandError("--tall-from-height needs a --tall-share above 0")
    graph = graph_of(scripted.objects)
    try:
        options = CollectOptions(
            c.max_height,
            c.seed,
            CollectOptions.wrong_place_prob
            if scripted.wrong_place_prob is None
            else scripted.wrong_place_prob,
            yaw_noise_rad=recording.yaw_noise_rad,
            side_supersample=recording.side_supersample,
            cross_view=recording.cross_view,
            tall_share=scripted.tall_share or 0.0,
            tall_from_height=scripted.tall_from_height or CollectOptions.tall_from_height,
        )
    except ValueError as exc:
        raise CommandError(str(exc)) from None
    return lambda on_pair: collect_scripted(c.out, graph, c.pairs, options, c.chunk, on_pair)


def _from_agent(
    c: Collection, recording: Recording, scripted: ScriptedSource, agent: AgentSource
) -> Run:
    if scripted.given():
        raise CommandError(
            "--wrong-place-prob, --tall-share, --tall-from-height and --objects are for"
            " scripted builds, not --agent"
        )
    try:
        options = AgentCollectOptions(
            str(agent.checkpoint),
            c.max_height,
            c.seed,
            agent.policy or AgentCollectOptions.policy,
            yaw_noise_rad=recording.yaw_noise_rad,
            num_envs=agent.envs or AgentCollectOptions.num_envs,
            side_supersample=recording.side_supersample,
            cross_view=recording.cross_view,
        )
    except ValueError as exc:
        raise CommandError(str(exc)) from None
    device = command_device(agent.device, agent.threads)
    try:
        return collect_from_checkpoint(c.out, c.pairs, c.chunk, options, device)
    except (ValueError, FileNotFoundError) as exc:
        raise CommandError(str(exc)) from None


def graph_of(objects: str | None) -> GoalGraph:
    """The paper's graph extended with the novel ``objects`` ("t,y"); CommandError naming an
    unknown letter."""
    try:
        return novel_graph((objects or "").split(","))
    except ValueError as exc:
        raise CommandError(str(exc)) from None


def read_perturbed(
    pairs: int,
    sigma_mm: str,
    yaw_sigma: float,
    max_height: int,
    seed: int,
    noise_seed: int,
    objects: str | None,
    out: Path | None,
) -> dict[str, Any]:
    """`pose-noise`: the rules read on the scripted states with each comma-separated
    ``sigma_mm`` of position error, under a progress bar; writes the full reports to
    ``out`` and returns the summary. CommandError for bad sigmas."""
    try:
        sigmas = [float(v) for v in sigma_mm.split(",")]
    except ValueError:
        raise CommandError(
            f"--sigma-mm must be comma-separated numbers, got {sigma_mm!r}"
        ) from None
    try:
        errors = [PoseError(s / 1000.0, yaw_sigma) for s in sigmas]
    except ValueError as exc:
        raise CommandError(f"--sigma-mm / --yaw-sigma: {exc}") from None
    options = CollectOptions(max_height, seed)
    graph = graph_of(objects)
    start = time.perf_counter()
    with progress_bar("read") as progress:
        task = progress.add_task("read", total=pairs, info="")
        reports = pose_noise(
            graph, pairs, options, errors, noise_seed, lambda n: progress.update(task, completed=n)
        )
    if out is not None:
        out.write_text(json.dumps(reports, indent=1) + "\n")
    keys = ("sigma_mm", "yaw_sigma_rad", "accuracy", "flagged", "margin_at_least")
    return {
        "states": pairs,
        "max_height": max_height,
        "seed": seed,
        "errors": [{k: r[k] for k in keys} for r in reports],
        "seconds": round(time.perf_counter() - start, 1),
    }
