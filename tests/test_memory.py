"""The allocator setting a training process makes (``memory.keep_freed_memory``)."""

from __future__ import annotations

import ctypes
import subprocess
import sys

import pytest

from rlfoundations import memory

# In a fresh process: malloc 4 MiB and say how many bytes glibc mapped for it with mmap
# (mallinfo2's hblkhd), after keep_freed_memory() or with glibc's defaults.
PROBE = """
import ctypes, sys
from rlfoundations.memory import keep_freed_memory
class Info(ctypes.Structure):
    _fields_ = [(n, ctypes.c_size_t) for n in ("arena", "ordblks", "smblks", "hblks",
                "hblkhd", "usmblks", "fsmblks", "uordblks", "fordblks", "keepcost")]
libc = ctypes.CDLL(None)
libc.mallinfo2.restype = Info
libc.malloc.restype, libc.malloc.argtypes = ctypes.c_void_p, [ctypes.c_size_t]
libc.free.argtypes = [ctypes.c_void_p]
kept = keep_freed_memory() if sys.argv[1] == "keep" else None
before = libc.mallinfo2().hblkhd
block = libc.malloc(4 << 20)
print(kept, libc.mallinfo2().hblkhd - before)
libc.free(block)
"""


def _glibc_with_mallinfo2() -> bool:
    try:
        return hasattr(ctypes.CDLL(None), "mallinfo2")
    except OSError:
        return False


def _probe(mode: str) -> tuple[str, int]:
    out = subprocess.run([sys.executable, "-c", PROBE, mode], capture_output=True,
                         text=True, check=True).stdout.split()
    return out[0], int(out[1])


@pytest.mark.skipif(not _glibc_with_mallinfo2(), reason="glibc's mallinfo2 is not here")
def test_blocks_under_the_threshold_come_from_the_heap_not_fresh_mappings():
    default_kept, default_mapped = _probe("default")
    kept, mapped = _probe("keep")
    assert default_mapped >= 4 << 20  # glibc's default maps a 4 MiB block: the probe sees it
    assert kept == "True" and mapped == 0


def test_without_glibc_it_changes_nothing_and_says_so(monkeypatch):
    class NoMallopt:
        def __init__(self, name):
            pass

    monkeypatch.setattr(ctypes, "CDLL", NoMallopt)
    assert memory.keep_freed_memory() is False

    def missing(name):
        raise OSError("no such library")

    monkeypatch.setattr(ctypes, "CDLL", missing)
    assert memory.keep_freed_memory() is False
