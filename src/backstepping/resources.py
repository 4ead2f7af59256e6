"""What a design needs of the machine, estimated before it starts (``design --n``, ``simulate --n``).

The kernels of a design live on the triangle or square of the kernel grid: every solver holds a few
arrays of (N + 1)^2 points per kernel entry, and a plant with n_- parabolic and n hyperbolic states
has about (n_- + n)^2 such entries (P, K, N, Q and their inverses).  Measured peak resident memory
above the interpreter's (example 1, n_- = 2, n = 4, state feedback: 93, 271, 904 MiB at N = 200,
400, 800; example 2's observer: 241 MiB at N = 400; a random 3x3 plant, n = 6: 189 MiB at N = 200)
is bounded by :data:`BYTES_PER_POINT` bytes per point and entry plus :data:`FIXED_BYTES` (the
interpreter, the libraries, the self-verification), for each loop designed.

The memory available is the kernel's ``MemAvailable`` (``/proc/meminfo``), capped by the
cgroup's limit where one is set (``/sys/fs/cgroup/memory.max`` minus ``memory.current``); where
neither can be read, ``os.sysconf`` free physical pages; where that fails too, the documented
bound :data:`FALLBACK_AVAILABLE` (4 GiB).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Final

__all__ = [
    "BYTES_PER_POINT",
    "FIXED_BYTES",
    "FALLBACK_AVAILABLE",
    "MemoryBudget",
    "design_memory_bytes",
    "available_memory",
    "format_bytes",
]

#: bytes per point of the kernel grid and per kernel entry ((n_- + n)^2 entries), each loop
BYTES_PER_POINT: Final[int] = 48
#: the part that does not grow with the grid: interpreter, libraries, the self-verification
FIXED_BYTES: Final[int] = 200 * 2**20
#: the memory assumed available where the system does not tell
FALLBACK_AVAILABLE: Final[int] = 4 * 2**30


def design_memory_bytes(*, n_minus: int, n: int, n_grid: int, loops: int = 1) -> int:
    """Estimated peak memory (bytes) of ``loops`` designs (1: state feedback or observer, 2: both)
    of a plant with ``n_minus`` parabolic and ``n`` hyperbolic states on a kernel grid of
    ``n_grid`` cells."""
    if n_minus < 1 or n < n_minus or n_grid < 1 or loops < 1:
        raise ValueError("design_memory_bytes needs n_minus >= 1, n >= n_minus, n_grid >= 1 and loops >= 1")
    points = (n_grid + 1) ** 2
    return FIXED_BYTES + loops * BYTES_PER_POINT * points * (n_minus + n) ** 2


@dataclass(frozen=True, kw_only=True)
class MemoryBudget:
    """The memory available now (``bytes``) and where the figure comes from (``source``)."""

    bytes: int
    source: str


def _meminfo_available(path: Path) -> int | None:
    try:
        for line in path.read_text(encoding="ascii").splitlines():
            if line.startswith("MemAvailable:"):
                parts = line.split()
                return int(parts[1]) * (1024 if len(parts) > 2 and parts[2].lower() == "kb" else 1)
    except (OSError, ValueError, IndexError):
        return None
    return None


def _cgroup_room(root: Path) -> int | None:
    try:
        limit = (root / "memory.max").read_text(encoding="ascii").strip()
        if limit == "max":
            return None
        used = int((root / "memory.current").read_text(encoding="ascii").strip())
        return max(int(limit) - used, 0)
    except (OSError, ValueError):
        return None


def available_memory(*, meminfo: Path = Path("/proc/meminfo"), cgroup: Path = Path("/sys/fs/cgroup")) -> MemoryBudget:
    """The memory a new allocation can have now (see the module docstring for the sources)."""
    avail = _meminfo_available(meminfo)
    room = _cgroup_room(cgroup)
    if avail is not None and room is not None and room < avail:
        return MemoryBudget(bytes=room, source=f"the cgroup limit ({cgroup / 'memory.max'})")
    if avail is not None:
        return MemoryBudget(bytes=avail, source=f"MemAvailable of {meminfo}")
    if room is not None:
        return MemoryBudget(bytes=room, source=f"the cgroup limit ({cgroup / 'memory.max'})")
    try:
        pages = os.sysconf("SC_AVPHYS_PAGES")
        size = os.sysconf("SC_PAGE_SIZE")
        if pages > 0 and size > 0:
            return MemoryBudget(bytes=int(pages) * int(size), source="the free physical memory (sysconf)")
    except (ValueError, OSError, AttributeError):
        pass
    return MemoryBudget(bytes=FALLBACK_AVAILABLE, source="the documented bound of 4 GiB (the system does not tell)")


def format_bytes(value: float) -> str:
    """``value`` bytes in binary units (``1.5 GiB``)."""
    units = ("B", "KiB", "MiB", "GiB", "TiB", "PiB", "EiB")
    for unit in units[:-1]:
        if abs(value) < 1024.0:
            return f"{value:.0f} {unit}" if unit == "B" else f"{value:.1f} {unit}"
        value /= 1024.0
    return f"{value:.1f} {units[-1]}"
