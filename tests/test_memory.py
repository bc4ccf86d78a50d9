"""Handing freed heap memory back to the operating system."""

from __future__ import annotations

import sys

import numpy as np
import pytest

from gmld_logs.memory import release_freed_memory, resident_bytes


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
