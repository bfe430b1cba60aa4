"""What this machine is, for choices that depend on it: the CPU's identity, the cores this
process may use, whether other work competes for them, and the kind of device a run's
``run.device`` names. Torch is loaded only to ask about a GPU that is there."""

from __future__ import annotations

import os
import platform
from dataclasses import dataclass
from pathlib import Path

CPUINFO = Path("/proc/cpuinfo")
CPU_TOPOLOGY = Path("/sys/devices/system/cpu")
LOADAVG = Path("/proc/loadavg")
SPEED_FLAGS = ("avx2", "avx512f", "avx512_bf16", "amx_bf16", "amx_tile", "asimd", "bf16", "sve")
"""CPU flags that change which precision is fastest; part of a CPU's identity, since one
model name ("AMD EPYC") covers generations with and without native bf16."""
NVIDIA_CONTROL = Path("/dev/nvidiactl")
"""Present wherever an NVIDIA driver runs: without it torch cannot see a CUDA device."""
BUSY_LOAD_MARGIN = 0.75
"""Load beyond a run's own below this is noise (a finished install, a shell), not work."""


@dataclass(frozen=True)
class CpuIdentity:
    """A CPU as a cache key: its model name, family and model numbers, and speed flags."""

    model_name: str
    family: str
    model: str
    flags: tuple[str, ...]

    def describe(self) -> str:
        """One line: the model name and which bf16 paths it has."""
        native = [f for f in ("avx512_bf16", "amx_bf16") if f in self.flags]
        return f"{self.model_name} ({', '.join(native) if native else 'no native bf16'})"


def cpu_identity(cpuinfo: str | None = None) -> CpuIdentity:
    """This machine's CPU from ``/proc/cpuinfo`` (or the given text); the platform's
    processor name where there is no such file."""
    if cpuinfo is None:
        try:
            cpuinfo = CPUINFO.read_text(encoding="utf-8", errors="replace")
        except OSError:
            cpuinfo = ""
    fields: dict[str, str] = {}
    for line in cpuinfo.splitlines():
        if not line.strip():
            break  # the first processor describes them all
        name, _, value = line.partition(":")
        fields.setdefault(name.strip(), value.strip())
    flags = set((fields.get("flags") or fields.get("Features", "")).split())
    return CpuIdentity(  # Arm names its cores by implementer and part, not a model name
        model_name=fields.get("model name") or platform.processor() or platform.machine(),
        family=fields.get("cpu family") or fields.get("CPU implementer", ""),
        model=fields.get("model") or fields.get("CPU part", ""),
        flags=tuple(f for f in SPEED_FLAGS if f in flags),
    )


def usable_cores(topology: Path = CPU_TOPOLOGY) -> int:
    """The physical cores this process may run on (its affinity mask, SMT siblings counted
    once, as torch counts its default threads), at least 1."""
    try:
        cpus = sorted(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        cpus = list(range(os.cpu_count() or 1))
    cores: set[tuple[str, str]] = set()
    for cpu in cpus:
        folder = topology / f"cpu{cpu}" / "topology"
        try:
            package = (folder / "physical_package_id").read_text().strip()
            cores.add((package, (folder / "core_id").read_text().strip()))
        except OSError:
            cores.add(("cpu", str(cpu)))
    return max(1, len(cores))


def load_average() -> float:
    """The 1-minute load average (0 where the system gives none)."""
    try:
        return os.getloadavg()[0]
    except OSError:
        return 0.0


def other_work(loadavg: Path = LOADAVG) -> float:
    """Work on the cores beside this process now: the smaller of the 1-minute load average
    and the processes runnable this instant less this one, so that the tail of a command
    that just ended (an install) does not count."""
    average = load_average()
    try:
        running = int(loadavg.read_text().split()[3].split("/")[0]) - 1
    except (OSError, IndexError, ValueError):
        return average
    return max(0.0, min(average, float(running)))


def competing_load(
    cores: int, own_busy: float = 0.0, planned: float = 0.0, load: float | None = None
) -> str | None:
    """A warning when the load (default: the 1-minute load average) shows other work
    competing with a run for ``cores``; None when it does not. ``own_busy`` is the run's own
    busy processes already counted in the load, ``planned`` those it will have: other work
    competes once it is more than ``BUSY_LOAD_MARGIN`` and more than the cores the run
    leaves free."""
    load = load_average() if load is None else load
    others = load - own_busy
    if others <= max(BUSY_LOAD_MARGIN, cores - planned):
        return None
    return (
        f"the load is {load:.1f} on {cores} cores: other work competes with "
        "this run for them, so it will run slower than its measured rates"
    )


def device_type(name: str) -> str:
    """``cpu`` or ``cuda``: the kind of device ``run.device`` ``name`` is (auto, cpu, cuda or
    cuda:N); for ``auto`` torch is asked only where an NVIDIA driver runs."""
    if name != "auto":
        return "cuda" if name.startswith("cuda") else "cpu"
    if not NVIDIA_CONTROL.exists():
        return "cpu"
    import torch

    return "cuda" if torch.cuda.is_available() else "cpu"
