"""The memory estimate of a design and the memory available (``resources.py``)."""

from __future__ import annotations

from pathlib import Path

import pytest

from backstepping.resources import (
    BYTES_PER_POINT,
    FALLBACK_AVAILABLE,
    FIXED_BYTES,
    available_memory,
    design_memory_bytes,
    format_bytes,
)


def test_the_estimate_grows_with_the_grid_and_the_plant() -> None:
    one = design_memory_bytes(n_minus=2, n=4, n_grid=200)
    assert one == FIXED_BYTES + BYTES_PER_POINT * 201**2 * 36
    assert design_memory_bytes(n_minus=2, n=4, n_grid=200, loops=2) - FIXED_BYTES == 2 * (one - FIXED_BYTES)
    assert design_memory_bytes(n_minus=3, n=6, n_grid=200) > one
    # the measured peaks of the module docstring lie below the estimate (example 1, N = 200/400/800;
    # example 2's observer, N = 400; a 3x3 plant, N = 200), in MiB above the interpreter's ~85 MiB
    for m, n, grid, measured_mib in ((2, 4, 200, 93), (2, 4, 400, 271), (2, 4, 800, 904), (2, 4, 400, 241),
                                     (3, 6, 200, 189)):
        assert design_memory_bytes(n_minus=m, n=n, n_grid=grid) >= (measured_mib + 85) * 2**20
    with pytest.raises(ValueError):
        design_memory_bytes(n_minus=0, n=1, n_grid=10)


def test_available_memory_reads_meminfo_and_the_cgroup(tmp_path: Path) -> None:
    meminfo = tmp_path / "meminfo"
    meminfo.write_text("MemTotal:       16000000 kB\nMemFree:  1000 kB\nMemAvailable:    8000000 kB\n")
    cgroup = tmp_path / "cgroup"
    cgroup.mkdir()
    budget = available_memory(meminfo=meminfo, cgroup=cgroup)  # no cgroup files: MemAvailable
    assert budget.bytes == 8000000 * 1024 and "MemAvailable" in budget.source
    (cgroup / "memory.max").write_text("max\n")
    (cgroup / "memory.current").write_text("100\n")
    assert available_memory(meminfo=meminfo, cgroup=cgroup).bytes == 8000000 * 1024
    (cgroup / "memory.max").write_text(f"{2**30}\n")
    (cgroup / "memory.current").write_text(f"{2**28}\n")
    budget = available_memory(meminfo=meminfo, cgroup=cgroup)
    assert budget.bytes == 2**30 - 2**28 and "cgroup" in budget.source


def test_available_memory_falls_back(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import os

    missing = tmp_path / "none"
    budget = available_memory(meminfo=missing, cgroup=missing)
    assert budget.bytes > 0  # sysconf where it works
    monkeypatch.setattr(os, "sysconf", lambda name: (_ for _ in ()).throw(ValueError(name)))
    budget = available_memory(meminfo=missing, cgroup=missing)
    assert budget.bytes == FALLBACK_AVAILABLE and "4 GiB" in budget.source


def test_format_bytes() -> None:
    assert format_bytes(512) == "512 B"
    assert format_bytes(1.5 * 2**30) == "1.5 GiB"
    assert format_bytes(15 * 2**60) == "15.0 EiB"
