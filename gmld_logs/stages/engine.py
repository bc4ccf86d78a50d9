"""Where ``gmld merge`` runs its describe, candidates and verify stages: the engine.

``local`` (the default) runs them in this process, as the stages' own functions do;
``ray`` (:mod:`gmld_logs.stages.ray_engine`) runs them on a Ray cluster. Either way the stages
read their inputs from the work directory and write their outputs into it (the same files, the
same atomic writes), so both engines give the same tables; consistency, optimize and export
always run in the merge's own process.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import TYPE_CHECKING, Literal, Protocol

from pydantic import BaseModel, ConfigDict, Field

from gmld_logs.errors import ConfigError
from gmld_logs.stages.candidates import CandidatesConfig, CandidatesSummary, run_candidates
from gmld_logs.stages.describe import Describer, describe_session
from gmld_logs.stages.describe_workers import DescriberSpec, DescribeWorkers
from gmld_logs.stages.verify import VerifyConfig, VerifySummary, run_verify
from gmld_logs.stages.yaw_search import describe_session_turned

if TYPE_CHECKING:
    from gmld_logs.stages.merge_config import MergeConfig

# progress(stage, done, total): a stage's own bar; total None while unknown
Progress = Callable[[str, int, int | None], None]


class EngineConfig(BaseModel):
    """Which engine runs the describe, candidates and verify stages, and how."""

    model_config = ConfigDict(extra="forbid")

    name: Literal["local", "ray"] = Field(
        "local",
        description="local: every stage in this process (describe.workers describes in "
        "parallel); ray: describe, candidates and verify on a Ray cluster (pip install "
        "'gmld-logs[ray]'), consistency, optimize and export in this process.",
    )
    address: str | None = Field(
        None,
        description="Ray cluster to join: host:port of its head, ray://host:port (Ray Client) "
        "or auto (the cluster `ray start` runs on this machine); null: start a local cluster "
        "for this merge. Every node must see the work directory at the same path.",
    )
    cpus: int | None = Field(
        None, ge=1, description="Local Ray cluster (address null): CPUs it uses (null: all)."
    )
    describe_actors: int | None = Field(
        None,
        ge=1,
        description="Ray describe actors, each holding the model once and describing one "
        "session's keyframes at a time (null: as many as the cluster's CPUs, or GPUs with "
        "describe.device cuda, allow; at most one per session).",
    )
    describe_cpus: int = Field(1, ge=1, description="CPUs (torch threads) of each describe actor.")
    describe_gpus: float = Field(
        1.0, gt=0, description="GPUs of each describe actor when describe.device is cuda."
    )
    pairs_per_task: int = Field(
        8,
        ge=1,
        description="Most session pairs per Ray candidates or verify task (fewer when that "
        "would leave CPUs of the cluster idle).",
    )
    task_cpus: int = Field(
        1, ge=1, description="CPUs the Ray cluster reserves for each candidates or verify task."
    )


@dataclass(frozen=True)
class Described:
    """What the describe stage did for one session."""

    new: int  # keyframes described now (plain heading)
    turned: int  # descriptions made now at the further yaw hypotheses


class Engine(Protocol):
    """Runs the distributable stages of a merge on a work directory."""

    def describe(
        self,
        work: Path,
        sessions: Sequence[str],
        cfg: MergeConfig,
        describer: Describer | None,
        progress: Progress | None,
    ) -> dict[str, Described]:
        """Describe every keyframe of ``sessions`` (``describer``: instead of the configured)."""
        ...

    def candidates(
        self, work: Path, sessions: Sequence[str], cfg: CandidatesConfig, progress: Progress | None
    ) -> CandidatesSummary:
        """The candidates stage over every session pair."""
        ...

    def verify(
        self,
        work: Path,
        sessions: Sequence[str],
        cfg: VerifyConfig,
        method: str,
        progress: Progress | None,
    ) -> VerifySummary:
        """The verify stage over every session pair."""
        ...

    def close(self) -> None:
        """Release what the engine started (a local cluster, its actors)."""
        ...


def describer_spec(cfg: MergeConfig) -> DescriberSpec:
    """The describer the configuration asks for, as the describe workers build it."""
    d = cfg.describe
    return DescriberSpec(d.method, d.model, d.device, d.crop_radius, d.yaw_average)


def make_describer(cfg: MergeConfig) -> Describer:
    """The describer the configuration asks for."""
    return describer_spec(cfg).build()


def describe_workers(cfg: MergeConfig) -> DescribeWorkers:
    """The pool of ``describe.workers`` processes, torch's threads shared among them."""
    return DescribeWorkers.sharing_threads(describer_spec(cfg), cfg.describe.workers)


def check_describer(cfg: MergeConfig, describer: Describer | None) -> None:
    """A given describer must be of the configured method."""
    method = cfg.describe.method
    if describer is not None and describer.method != method:
        raise ConfigError(f"describer method {describer.method} != describe.method {method}")


def stage_progress(progress: Progress | None, label: str) -> Callable[[int, int], None] | None:
    """``progress`` as one stage's ``(done, total)`` callback under ``label``."""
    if progress is None:
        return None
    return partial(progress, label)


def _turned_stage(
    progress: Progress | None, session: str, count: int, h: int
) -> Callable[[int, int], None] | None:
    """The progress callback of yaw hypothesis ``h`` of ``count`` of a session's describe."""
    return stage_progress(progress, f"describe {session} yaw {h}/{count}")


class LocalEngine:
    """Every stage in this process (``describe.workers`` processes for describe)."""

    name = "local"

    def describe(
        self,
        work: Path,
        sessions: Sequence[str],
        cfg: MergeConfig,
        describer: Describer | None,
        progress: Progress | None,
    ) -> dict[str, Described]:
        """Each session in turn, the further yaw hypotheses in this process."""
        count = cfg.verify.yaw_hypotheses  # descriptions per keyframe: 1 plain, count - 1 turned
        workers = None
        check_describer(cfg, describer)
        if describer is None:
            describer = make_describer(cfg)
            if cfg.describe.workers > 1:
                workers = describe_workers(cfg)
        elif cfg.describe.workers > 1:
            raise ConfigError("describe.workers > 1 needs the describer the configuration names")
        out: dict[str, Described] = {}
        try:
            for s in sessions:
                new, _kept = describe_session(
                    work,
                    s,
                    describer,
                    progress=stage_progress(progress, f"describe {s}"),
                    batch=cfg.describe.batch,
                    workers=workers,
                )
                turned = 0
                if count > 1:
                    turned, _ = describe_session_turned(
                        work, s, describer, count, partial(_turned_stage, progress, s, count)
                    )
                out[s] = Described(new, turned)
        finally:
            if workers is not None:
                workers.close()
        return out

    def candidates(
        self, work: Path, sessions: Sequence[str], cfg: CandidatesConfig, progress: Progress | None
    ) -> CandidatesSummary:
        """:func:`run_candidates` in this process."""
        if progress is None:
            return run_candidates(work, sessions, cfg)
        shown = progress

        def report(pair: str, done: int, total: int) -> None:
            shown(f"candidates {pair}", done, total)

        return run_candidates(work, sessions, cfg, progress=report)

    def verify(
        self,
        work: Path,
        sessions: Sequence[str],
        cfg: VerifyConfig,
        method: str,
        progress: Progress | None,
    ) -> VerifySummary:
        """:func:`run_verify` in this process."""
        return run_verify(work, sessions, cfg, method, progress=stage_progress(progress, "verify"))

    def close(self) -> None:
        """Nothing to release."""


def open_engine(cfg: EngineConfig) -> Engine:
    """The engine ``cfg`` names, connected (Ray: to its cluster, or a local one it starts).

    ``ConfigError`` when Ray is asked for and not installed or its cluster cannot be reached."""
    if cfg.name == "local":
        return LocalEngine()
    try:
        import ray  # noqa: F401
    except ImportError as err:
        raise ConfigError(
            f"engine ray: the ray package is not installed ({err}); install it with "
            "`pip install 'gmld-logs[ray]'` (or `pip install 'ray>=2.9'`), or use --engine local"
        ) from err
    from gmld_logs.stages.ray_engine import RayEngine

    return RayEngine(cfg)
