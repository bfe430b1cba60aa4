"""The ``gspl up`` loop: supervise the cluster and show its figures until asked to stop."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import replace

from rich.console import Console
from rich.live import Live

from common.hardware import competing_load
from services.cluster.dashboard import Snapshot, build_snapshot, render, scrape_pages, summary_line
from services.cluster.supervisor import Supervisor

TICK_S = 0.5
"""Supervision period: crash detection, scale requests, cluster.json."""
REFRESH_S = 2.0
"""Dashboard scrape period."""
SUMMARY_EVERY_S = 5.0
"""Period of the one-line summary with ``--no-tui``."""


def snapshot(sup: Supervisor, replay_capacity: int) -> Snapshot:
    """Scrape every process of ``sup`` that has announced its metrics URL."""
    urls: dict[str, list[str]] = {"replay": [], "learner": [], "actor": []}
    for child in sup.children:
        if child.metrics_url and child.pid and child.role in urls:
            urls[child.role].append(child.metrics_url)
    pages = scrape_pages(urls)
    snap = build_snapshot(pages, sup.actors_target, sup.restarts, replay_capacity)
    plan = sup.spec.threads
    if plan is None:
        return snap
    own = plan.busy(len(urls["actor"]))
    return replace(snap, load_warning=competing_load(plan.cores, own_busy=own, planned=own))


def run_cluster(
    sup: Supervisor,
    replay_capacity: int,
    stop: threading.Event,
    tui: bool,
    console: Console,
    echo: Callable[[str], None],
) -> None:
    """Start the cluster, supervise it until ``stop`` is set, the run has finished or the
    supervisor has given up on a process, then stop every process."""
    began = time.monotonic()
    sup.start()
    try:
        if tui:
            with Live(console=console, auto_refresh=False) as live:

                def show_view() -> None:
                    view = render(snapshot(sup, replay_capacity), sup.spec.run, _since(began))
                    live.update(view, refresh=True)

                _loop(sup, stop, REFRESH_S, show_view)
        else:

            def show_line() -> None:
                echo(summary_line(snapshot(sup, replay_capacity), _since(began)))

            _loop(sup, stop, SUMMARY_EVERY_S, show_line)
    finally:
        sup.stop()


def _since(began: float) -> float:
    return time.monotonic() - began


def _loop(sup: Supervisor, stop: threading.Event, every_s: float, show: Callable[[], None]) -> None:
    last_show = float("-inf")
    while not stop.is_set() and not sup.finished and sup.gave_up is None:
        sup.tick()
        now = time.monotonic()
        if now - last_show >= every_s:
            show()
            last_show = now
        stop.wait(TICK_S)
