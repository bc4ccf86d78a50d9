"""Worker processes for the describe stage: several keyframes described at once on the CPU.

On few cores one model forward with every core is less efficient than one forward per core:
the model runs thousands of small operators, which two threads speed up by about 1.6x, not 2x
(``tools/bench_describe.py --threads 1`` against ``--threads 2``). :class:`DescribeWorkers`
keeps ``workers`` processes, each with its own copy of the describer and ``threads`` torch
threads, and takes keyframes one at a time; the describe stage keeps reading, writing and
caching in the parent (:func:`gmld_logs.stages.describe.describe_session`), in keyframe order.

Processes are started with ``spawn`` (torch and OpenMP are not fork-safe once initialised).
A worker builds its describer from :class:`DescriberSpec`, so weights are read from disk once
per worker, never pickled.
"""

from __future__ import annotations

import multiprocessing
import os
from concurrent.futures import Future, ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, replace
from pathlib import Path
from types import TracebackType
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from gmld_logs.errors import ConfigError, StageError
from gmld_logs.stages.describe import Describer, KeyframeDescription


@dataclass(frozen=True)
class DescriberSpec:
    """What a worker needs to build the describer (``gmld merge``'s describe section)."""

    method: Literal["gmld", "fpfh"]
    model: Path | None
    device: str
    crop_radius: float | Literal["training"] | None
    yaw_average: int = 1  # learned descriptors averaged over this many yaws (1: as logged)

    def build(self) -> Describer:
        """The describer (model weights loaded from ``model`` or the shipped file)."""
        from gmld_logs.model.describer import GmldDescriber
        from gmld_logs.stages.fpfh import FpfhDescriber
        from gmld_logs.stages.yaw_search import averaged_over_yaws

        gmld = GmldDescriber(self.model, self.device, crop_radius=self.crop_radius)
        if self.method == "fpfh":
            return FpfhDescriber(gmld)
        return averaged_over_yaws(gmld, self.yaw_average)


_WORKER: dict[str, Describer] = {}  # this worker process's describer, under "describer"


def _start_worker(spec: DescriberSpec, threads: int) -> None:
    """Process initialiser: thread counts, kept heap pages, the describer."""
    import numba
    import torch

    from gmld_logs.memory import keep_heap_pages

    torch.set_num_threads(threads)
    numba.set_num_threads(min(threads, numba.config.NUMBA_NUM_THREADS))  # type: ignore[attr-defined]
    keep_heap_pages()  # each keyframe frees and reallocates the same large tensors
    _WORKER["describer"] = spec.build()


def _describe(points: NDArray[np.float32]) -> KeyframeDescription:
    return _WORKER["describer"].describe(points)


class DescribeWorkers:
    """A pool of ``workers`` describe processes with ``threads`` torch threads each."""

    def __init__(self, spec: DescriberSpec, workers: int, threads: int = 1) -> None:
        from gmld_logs.model.describer import resolve_device

        if workers < 2:
            raise ConfigError(f"describe workers {workers}: a pool needs at least 2")
        device = resolve_device(spec.device) if spec.device == "auto" else spec.device
        if device != "cpu":
            raise ConfigError(
                f"describe workers {workers} on {device} (device {spec.device}): worker "
                "processes are for the CPU; set describe.workers to 1 on a GPU"
            )
        self.workers = workers
        self.spec = replace(spec, device=device)
        self.threads = threads
        self._pool: ProcessPoolExecutor | None = None  # started on the first keyframe
        self._saved_env: str | None = None

    @classmethod
    def sharing_threads(cls, spec: DescriberSpec, workers: int) -> DescribeWorkers:
        """``workers`` processes with an equal share of torch's threads (at least one each)."""
        import torch

        return cls(spec, workers, max(1, torch.get_num_threads() // workers))

    def _start(self) -> ProcessPoolExecutor:
        # The executor spawns its processes on demand, at later submits: the thread count their
        # OpenMP and BLAS runtimes read at start-up stays in the environment until close().
        self._saved_env = os.environ.get("OMP_NUM_THREADS")
        os.environ["OMP_NUM_THREADS"] = str(self.threads)
        return ProcessPoolExecutor(
            max_workers=self.workers,
            mp_context=multiprocessing.get_context("spawn"),
            initializer=_start_worker,
            initargs=(self.spec, self.threads),
        )

    def submit(self, points: NDArray[np.float32]) -> Future[KeyframeDescription]:
        """Describe ``points`` in a worker (the processes start on the first call)."""
        if self._pool is None:
            self._pool = self._start()
        return self._pool.submit(_describe, points)

    @staticmethod
    def result(job: Future[KeyframeDescription], where: str) -> KeyframeDescription:
        """The job's description; a worker that died becomes a :class:`StageError`."""
        try:
            return job.result()
        except BrokenProcessPool as err:
            raise StageError(
                f"{where}: a describe worker process stopped ({err}); out of memory? set "
                "describe.workers to 1 to describe in this process"
            ) from err

    def close(self) -> None:
        """Stop the worker processes (if they were started)."""
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None
            if self._saved_env is None:
                os.environ.pop("OMP_NUM_THREADS", None)
            else:
                os.environ["OMP_NUM_THREADS"] = self._saved_env

    def __enter__(self) -> DescribeWorkers:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()
