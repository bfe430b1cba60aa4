"""`gspl bench sim`: speed and memory of the block domain in one process (one core).

Oracle episodes cycle through every goal; random episodes, interleaved with them,
take uniformly random pixels for at most ``RANDOM_MAX_STEPS`` steps or until a block
leaves the workspace (at most one random episode per oracle episode). Steps per
second count env steps over whole episodes, resets and the oracle's own work
included, per wall-clock second and (``steps_per_cpu_s_oracle``) per second of this
process's CPU time, which is the per-core rate when other work shares the cores.
``render_ms`` is a full (uncached) 90x90 heightmap render of the scene at the end of
an oracle episode; the env itself re-renders only the blocks that moved; ``side_view_ms``
and ``cross_view_ms`` are the classifier's two views of that scene. Memory: peak
RSS of the process and the growth of resident memory from the end of the first pass
over the goals to the end of the episodes.
"""

from __future__ import annotations

import os
import resource
import time

import numpy as np

from common.config import EnvConfig
from common.goal_graph import GoalGraph, default_graph
from services.blocks import geometry as g
from services.blocks.env import BlockEnv
from services.blocks.heightmap import SIDE_SUPERSAMPLE, heightmap_view, heights, solid
from services.blocks.oracle import Oracle

RANDOM_MAX_STEPS = 25
RENDER_SAMPLES = 50


def _rss_mb() -> float:
    with open("/proc/self/statm") as f:
        resident = int(f.read().split()[1])
    return resident * os.sysconf("SC_PAGE_SIZE") / 2**20


def run_sim_bench(
    episodes: int = 2000,
    random_episodes: int = 500,
    seed: int = 0,
    graph: GoalGraph | None = None,
    config: EnvConfig | None = None,
) -> dict[str, float | int]:
    """Run the benchmark and return its figures (see the module docstring)."""
    if episodes < 1 or random_episodes < 1:
        raise ValueError(
            f"episodes and random_episodes must be >= 1, got {episodes}, {random_episodes}"
        )
    graph = graph if graph is not None else default_graph()
    goals = graph.goals()
    env = BlockEnv(graph, seed=seed, config=config)
    oracle = Oracle(env)
    rng = np.random.default_rng(seed)
    view = heightmap_view()
    render_s: list[float] = []
    side_s: list[float] = []
    cross_s: list[float] = []
    reset_s = oracle_s = random_s = oracle_cpu_s = 0.0
    successes = disagreements = oracle_steps = random_steps = 0
    random_every = max(1, episodes // random_episodes)
    random_done = 0
    rss_after_pass = _rss_mb()
    for i in range(episodes):
        t, cpu = time.perf_counter(), time.process_time()
        result = oracle.run(goals[i % len(goals)])
        oracle_s += time.perf_counter() - t
        oracle_cpu_s += time.process_time() - cpu
        successes += result.success
        disagreements += result.disagreements
        oracle_steps += result.steps
        if i % max(1, episodes // RENDER_SAMPLES) == 0:
            solids = [solid(p.kind, p.position, p.rotation) for p in env.poses()]
            t = time.perf_counter()
            heights(view, solids)
            render_s.append(time.perf_counter() - t)
            t = time.perf_counter()
            env.side_view()
            side_s.append(time.perf_counter() - t)
            t = time.perf_counter()
            env.cross_view()
            cross_s.append(time.perf_counter() - t)
        if i % random_every == 0 and random_done < random_episodes:
            t = time.perf_counter()
            env.reset(goals[random_done % len(goals)])
            reset_s += time.perf_counter() - t
            for _ in range(RANDOM_MAX_STEPS):
                env.step(*(int(v) for v in rng.integers(0, g.IMAGE_SIZE, size=2)))
                random_steps += 1
                if env.left_workspace():
                    break
            random_s += time.perf_counter() - t
            random_done += 1
        if i == min(len(goals), episodes) - 1:
            rss_after_pass = _rss_mb()
    rss_end = _rss_mb()
    t = time.perf_counter()
    env.render_rgb()
    rgb_ms = (time.perf_counter() - t) * 1e3
    env.close()
    return {
        "episodes_oracle": episodes,
        "episodes_random": random_done,
        "steps_per_s_oracle": round(oracle_steps / oracle_s, 1),
        "steps_per_s_random": round(random_steps / random_s, 1),
        "steps_per_cpu_s_oracle": round(oracle_steps / oracle_cpu_s, 1),
        "oracle_success": round(successes / episodes, 4),
        "oracle_disagreements": disagreements,
        "oracle_steps_per_episode": round(oracle_steps / episodes, 2),
        "reset_ms": round(reset_s / random_done * 1e3, 3),
        "render_ms": round(float(np.mean(render_s)) * 1e3, 3),
        "side_view_ms": round(float(np.mean(side_s)) * 1e3, 3),
        "cross_view_ms": round(float(np.mean(cross_s)) * 1e3, 3),
        "side_view_rays_per_pixel": SIDE_SUPERSAMPLE**2,
        "render_rgb_ms": round(rgb_ms, 1),
        "physics_steps_per_env_step": round(
            env.physics_steps / max(1, oracle_steps + random_steps), 1
        ),
        "peak_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1),
        "rss_growth_mb": round(rss_end - rss_after_pass, 2),
        "settle_steps": env.config.settle_steps,
        "processes": 1,
    }
