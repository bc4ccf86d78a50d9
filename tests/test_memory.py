"""Handing freed heap memory back to the operating system."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from gmld_logs.memory import kept_heap, release_freed_memory, resident_bytes


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's malloc_trim is Linux's")
def test_freed_heap_pages_are_returned() -> None:
    # 64 KiB blocks sit below glibc's mmap threshold, so they come from the heap; the block kept
    # alive last pins the top of the heap, so free() alone returns nothing.
    blocks = [np.ones(8192) for _ in range(4000)]  # 256 MiB
    keep = np.ones(8192)
    held = resident_bytes()
    del blocks
    freed_only = resident_bytes()
    assert release_freed_memory()
    trimmed = resident_bytes()
    assert keep.sum() == 8192
    assert held > 200e6
    assert freed_only - trimmed > 150e6, (held, freed_only, trimmed)


def test_resident_bytes_is_the_process_size() -> None:
    assert resident_bytes() > 10e6


_FAULTS_OF_A_LOOP = """
import resource, sys
import numpy as np
from gmld_logs.memory import kept_heap

def loop():
    start = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    for i in range(20):  # tensors of 24-32 MiB and 16 MiB, freed and made again each step
        a, b = np.ones((3 + i % 2) << 20), np.ones(2 << 20)
        del a, b
    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt - start

if sys.argv[1] == "kept":
    with kept_heap():
        print(loop())
else:
    print(loop())
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="mallopt is glibc's")
def test_kept_heap_reuses_freed_pages() -> None:
    def faults(mode: str) -> int:
        run = subprocess.run(
            [sys.executable, "-c", _FAULTS_OF_A_LOOP, mode],
            check=False,
            capture_output=True,
            text=True,
        )
        assert run.returncode == 0, run.stderr
        return int(run.stdout)

    default, kept = faults("default"), faults("kept")
    assert kept < default / 3, (default, kept)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="mallopt is glibc's")
def test_kept_heap_keeps_freed_pages_until_exit() -> None:
    with kept_heap():
        blocks = [np.ones(1 << 20) for _ in range(32)]  # 8 MiB blocks, 256 MiB
        del blocks
        kept = resident_bytes()
    after = resident_bytes()
    assert kept - after > 150e6, (kept, after)
