"""Hand memory the process has freed back to the operating system.

glibc keeps freed heap pages (of numpy arrays, Arrow buffers, small_gicp clouds and kd-trees) in
its arenas, so a loop that loads and drops large clouds grows its resident size block after block
although nothing is alive. ``malloc_trim`` returns those pages. Other C libraries (macOS, musl)
have no ``malloc_trim``; there the call only collects garbage.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import gc
import os
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from functools import cache
from pathlib import Path

# mallopt parameters. Once set, glibc's dynamic mmap threshold stays off for the process, so
# ``kept_heap`` leaves the values that dynamic threshold reaches once large blocks have been
# freed (its 64-bit maximum of 32 MiB, trim at twice that) and glibc's default top pad.
_M_TRIM_THRESHOLD, _M_TOP_PAD, _M_MMAP_THRESHOLD = -1, -2, -3
_AFTER_KEPT_HEAP = {
    _M_TRIM_THRESHOLD: 64 << 20,
    _M_TOP_PAD: 128 << 10,
    _M_MMAP_THRESHOLD: 32 << 20,
}


@cache
def _libc() -> ctypes.CDLL | None:
    name = ctypes.util.find_library("c")
    if name is None:
        return None
    try:
        return ctypes.CDLL(name)
    except OSError:
        return None


@cache
def _malloc_trim() -> Callable[[int], int] | None:
    trim = getattr(_libc(), "malloc_trim", None)
    if trim is None:
        return None
    trim.argtypes = [ctypes.c_size_t]
    trim.restype = ctypes.c_int
    return trim


@cache
def _mallopt() -> Callable[[int, int], int] | None:
    fn = getattr(_libc(), "mallopt", None)
    if fn is None:
        return None
    fn.argtypes = [ctypes.c_int, ctypes.c_int]
    fn.restype = ctypes.c_int
    return fn


def keep_heap_pages(trim_threshold: int = 1 << 30, mmap_threshold: int = 32 << 20) -> None:
    """:func:`kept_heap`'s settings for the rest of the process (a describe worker process, which
    runs nothing else). A no-op without glibc's ``mallopt``."""
    mallopt = _mallopt()
    if mallopt is None:
        return
    mallopt(_M_MMAP_THRESHOLD, mmap_threshold)
    mallopt(_M_TRIM_THRESHOLD, trim_threshold)
    mallopt(_M_TOP_PAD, 64 << 20)


@contextmanager
def kept_heap(trim_threshold: int = 1 << 30, mmap_threshold: int = 32 << 20) -> Iterator[None]:
    """Inside: blocks up to ``mmap_threshold`` come from the heap and freed heap pages are kept
    (up to ``trim_threshold``), so a loop that allocates and frees the same large tensors each
    step reuses pages instead of faulting fresh ones in. On exit the thresholds become those
    glibc's dynamic threshold settles at after large frees (see ``_AFTER_KEPT_HEAP``) and the
    heap is trimmed. A no-op without glibc's ``mallopt``."""
    mallopt = _mallopt()
    if mallopt is None:
        yield
        return
    keep_heap_pages(trim_threshold, mmap_threshold)
    try:
        yield
    finally:
        for param, value in _AFTER_KEPT_HEAP.items():
            mallopt(param, value)
        release_freed_memory()


def release_freed_memory() -> bool:
    """Collect garbage and trim the C heap; True when the heap could be trimmed."""
    gc.collect()
    trim = _malloc_trim()
    if trim is None:
        return False
    trim(0)
    return True


def resident_bytes() -> int:
    """Resident set size of this process (0 where /proc is not there)."""
    try:
        pages = int(Path("/proc/self/statm").read_text(encoding="ascii").split()[1])
    except (OSError, ValueError, IndexError):
        return 0
    return pages * os.sysconf("SC_PAGE_SIZE")
