"""Simulated hosts for multi-host tests: Linux network namespaces joined to this one by veth
pairs, with links that can be cut (a partition). Latency and loss come from
``latency_proxy`` instead of ``tc netem``, which many kernels (this one) lack.

The test process stays in the root namespace, which plays the router's host: each host is
a namespace at 10.213.<k>.2, reaching the root at 10.213.<k>.1, where k is a subnet no
link of this machine holds yet (links left by a killed run, or another run's, keep theirs).
Needs root and ``ip``; ``available()`` says whether this machine can make them.
"""

from __future__ import annotations

import functools
import json
import os
import re
import shutil
import subprocess
import sys
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass


def _ip(*args: str) -> None:
    subprocess.run(["ip", *args], check=True, capture_output=True)


@functools.cache
def available() -> str:
    """'' when namespaces can be made here, else why not."""
    if os.geteuid() != 0:
        return "needs root"
    if shutil.which("ip") is None:
        return "needs ip (iproute2)"
    probe = f"gsplprobe{uuid.uuid4().hex[:6]}"
    try:
        _ip("netns", "add", probe)
    except (subprocess.CalledProcessError, OSError) as exc:
        return f"cannot make network namespaces: {exc}"
    _ip("netns", "del", probe)
    return ""


@dataclass(frozen=True)
class Host:
    """One simulated host: its namespace, its address and the root side of its link."""

    netns: str
    address: str
    gateway: str
    root_link: str

    def command(self, argv: list[str], env: dict[str, str] | None = None) -> list[str]:
        """``argv`` run inside this host (with extra environment variables)."""
        extra = [f"{k}={v}" for k, v in (env or {}).items()]
        return ["ip", "netns", "exec", self.netns, "env", *extra, *argv]

    def cut(self) -> None:
        """Take the link down: the host can reach nothing (a partition)."""
        _ip("link", "set", self.root_link, "down")

    def heal(self) -> None:
        """Bring the link back up."""
        _ip("link", "set", self.root_link, "up")


def in_host(host: Host, url: str, name: str) -> float:
    """One sample of a /metrics page read from inside ``host`` (0 when absent)."""
    code = (
        "import json, sys; from common.metrics import scrape; "
        "print(json.dumps(scrape(sys.argv[1]).get(sys.argv[2], 0.0)))"
    )
    out = subprocess.run(
        host.command([sys.executable, "-c", code, url, name]),
        check=True,
        capture_output=True,
        text=True,
        timeout=30,
    )
    return float(json.loads(out.stdout))


def free_subnets(count: int) -> list[int]:
    """The ``count`` lowest k in 1..254 with no address of 10.213.k.0/24 on this machine's
    links."""
    out = subprocess.run(
        ["ip", "-o", "-4", "addr", "show"], check=True, capture_output=True, text=True
    ).stdout
    used = {int(m) for m in re.findall(r"inet 10\.213\.(\d+)\.", out)}
    free = [k for k in range(1, 255) if k not in used][:count]
    if len(free) < count:
        raise RuntimeError(f"fewer than {count} free subnets in 10.213.0.0/16")
    return free


@contextmanager
def simulated_hosts(count: int) -> Iterator[list[Host]]:
    """``count`` hosts, removed (namespaces and links) on exit."""
    tag = uuid.uuid4().hex[:5]
    hosts: list[Host] = []
    try:
        for i, k in enumerate(free_subnets(count)):
            netns, root_link = f"gspl{tag}h{i}", f"gs{tag}r{i}"
            subnet = f"10.213.{k}"
            _ip("netns", "add", netns)
            hosts.append(Host(netns, f"{subnet}.2", f"{subnet}.1", root_link))
            _ip("link", "add", root_link, "type", "veth", "peer", "name", f"gs{tag}p{i}")
            _ip("link", "set", f"gs{tag}p{i}", "netns", netns)
            _ip("netns", "exec", netns, "ip", "link", "set", f"gs{tag}p{i}", "name", "eth0")
            _ip("addr", "add", f"{subnet}.1/24", "dev", root_link)
            _ip("link", "set", root_link, "up")
            for args in (
                ("addr", "add", f"{subnet}.2/24", "dev", "eth0"),
                ("link", "set", "eth0", "up"),
                ("link", "set", "lo", "up"),
            ):
                _ip("netns", "exec", netns, "ip", *args)
        yield hosts
    finally:
        for host in hosts:
            subprocess.run(["ip", "link", "del", host.root_link], capture_output=True)
            subprocess.run(["ip", "netns", "del", host.netns], capture_output=True)
