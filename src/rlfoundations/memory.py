"""Placeholder until the memory-estimate module lands (replaced at merge)."""

from __future__ import annotations

import os


def available_bytes() -> int | None:
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    try:
        return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError):
        return None


def check_fits(what: str, nbytes: int) -> None:
    have = available_bytes()
    if have is not None and nbytes > have:
        raise ValueError(f"{what} needs about {nbytes / 2**30:.1f} GiB, this machine has "
                         f"{have / 2**30:.1f} GiB available")
