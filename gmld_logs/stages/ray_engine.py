"""The ``ray`` engine: describe, candidates and verify of ``gmld merge`` on a Ray cluster.

- describe: actors that each build the describer once (the model loaded once per actor; one
  GPU per actor with ``describe.device: cuda``) and take one session's keyframes at a time,
  the next session going to whichever actor is free. An actor runs the describe stage of the
  local engine on its session (:func:`describe_session`, then the further yaw hypotheses).
- candidates: tasks over blocks of session pairs (:func:`run_candidates` with ``pairs``),
  consecutive pairs together so that a block loads each session's descriptors once.
- verify: tasks over blocks of session pairs, each block about an equal share of the selected
  candidates (:func:`run_verify` with ``pairs``; a pair's candidates stay in one task, since
  its pairwise consistency check needs all of them).

Actors and tasks read their inputs from the work directory and write their outputs into it
with the stages' own atomic writes, so the tables are those of the local engine; this process
only schedules them and adds up their summaries. The work directory must therefore be at the
same path on every node (local disk for a local cluster, a shared mount otherwise).
"""

from __future__ import annotations

import dataclasses
import logging
import socket
import time
from collections import Counter
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Any, TypeVar

import pyarrow.parquet as pq
import ray

from gmld_logs.errors import ConfigError, GmldError, StageError
from gmld_logs.stages.candidates import (
    CandidatesConfig,
    CandidatesSummary,
    run_candidates,
    session_pairs,
)
from gmld_logs.stages.describe import Describer, describe_session
from gmld_logs.stages.describe_workers import DescriberSpec
from gmld_logs.stages.engine import (
    Described,
    EngineConfig,
    Progress,
    check_describer,
    describer_spec,
)
from gmld_logs.stages.verify import (
    REASONS,
    VerifyConfig,
    VerifySummary,
    candidates_path,
    run_verify,
)
from gmld_logs.stages.yaw_search import describe_session_turned

if TYPE_CHECKING:
    from gmld_logs.stages.merge_config import MergeConfig

Pair = tuple[str, str]
_T = TypeVar("_T")
_CONNECT_TIMEOUT_S = 5.0


def _work_on_node(work: str) -> Path:
    """The work directory as this node sees it; ``StageError`` when it does not."""
    path = Path(work)
    if not path.is_dir():
        raise StageError(
            f"{work}: the work directory is not there on Ray node "
            f"{ray.util.get_node_ip_address()}; every node must see it at the same path "
            "(a shared mount)"
        )
    return path


@ray.remote
class DescribeActor:
    """Holds one describer (its model loaded once) and describes whole sessions with it."""

    def __init__(self, source: DescriberSpec | Describer, threads: int) -> None:
        import numba
        import torch

        torch.set_num_threads(threads)
        numba.set_num_threads(min(threads, numba.config.NUMBA_NUM_THREADS))  # type: ignore[attr-defined]
        self.describer = source.build() if isinstance(source, DescriberSpec) else source

    def describe(self, work: str, session: str, batch: int, count: int) -> tuple[str, int, int]:
        """``(session, described now, turned descriptions made now)``, as the local engine."""
        path = _work_on_node(work)
        new, _kept = describe_session(path, session, self.describer, batch=batch)
        turned = 0
        if count > 1:
            turned, _ = describe_session_turned(path, session, self.describer, count)
        return session, new, turned


@ray.remote
def candidates_block(work: str, pairs: list[Pair], cfg: CandidatesConfig) -> CandidatesSummary:
    """The candidates stage of one block of session pairs."""
    sessions = sorted({s for pair in pairs for s in pair})
    return run_candidates(_work_on_node(work), sessions, cfg, pairs=pairs)


@ray.remote
def verify_block(work: str, pairs: list[Pair], cfg: VerifyConfig, method: str) -> VerifySummary:
    """The verify stage of one block of session pairs."""
    sessions = sorted({s for pair in pairs for s in pair})
    return run_verify(_work_on_node(work), sessions, cfg, method, pairs=pairs)


def pair_blocks(
    pairs: Sequence[Pair], weights: Sequence[float], slots: int, most: int
) -> list[list[Pair]]:
    """Consecutive pairs in blocks of at most ``most`` pairs, each block's weight about an equal
    share of the total over ``slots`` parallel tasks (a heavy pair may fill a block alone)."""
    share = sum(weights) / max(1, slots)
    blocks: list[list[Pair]] = []
    block: list[Pair] = []
    weight = 0.0
    for pair, w in zip(pairs, weights, strict=True):
        if block and (len(block) >= most or weight + w > share * (1 + 1e-9)):
            blocks.append(block)
            block, weight = [], 0.0
        block.append(pair)
        weight += w
    if block:
        blocks.append(block)
    return blocks


def check_address(address: str) -> None:
    """``ConfigError`` unless ``address`` names a reachable host and port (``auto`` passes: Ray
    itself fails at once when no local cluster runs)."""
    if address == "auto":
        return
    host, _, port = address.removeprefix("ray://").rpartition(":")
    if not host or not port.isdigit():
        raise ConfigError(
            f"--address {address}: not a Ray cluster address; give host:port of its head "
            "(ray://host:port for Ray Client, auto for the one on this machine)"
        )
    try:
        socket.create_connection((host, int(port)), timeout=_CONNECT_TIMEOUT_S).close()
    except OSError as err:
        raise ConfigError(
            f"--address {address}: no Ray cluster answers there ({err}); start one with "
            "`ray start --head`, check the address, or leave --address out for a local cluster"
        ) from err


def _remote(target: Any, **options: Any) -> Any:
    """A Ray actor class or remote function with ``options`` (Ray's own types do not say
    that a decorated class has ``options``)."""
    return target.options(**options)


def _first_line(err: BaseException) -> str:
    text = str(err).strip()
    return text.splitlines()[0] if text else type(err).__name__


class RayEngine:
    """Describe, candidates and verify on a Ray cluster: the one this process is connected to,
    the one at ``cfg.address``, or a local one it starts (and stops again at :meth:`close`)."""

    name = "ray"

    def __init__(self, cfg: EngineConfig) -> None:
        self.cfg = cfg
        self._owned = False
        if ray.is_initialized():
            return  # the caller's cluster (``ray.init`` before the merge)
        options: dict[str, Any] = {
            "include_dashboard": False,
            "logging_level": logging.WARNING,
            "log_to_driver": False,
        }
        if cfg.address is not None:
            check_address(cfg.address)
            options["address"] = cfg.address
        else:
            options["num_cpus"] = cfg.cpus
        try:
            ray.init(**options)
        except (ConnectionError, RuntimeError, ValueError) as err:
            where = cfg.address or "a local cluster"
            raise ConfigError(
                f"engine ray: cannot start or join {where} ({_first_line(err)}); check "
                "--address, or use --engine local"
            ) from err
        self._owned = True

    # ------------------------------------------------------------------ scheduling helpers
    def _slots(self, per: float, resource: str = "CPU") -> int:
        have = float(ray.cluster_resources().get(resource, 0.0))
        return max(1, int(have // per))

    @staticmethod
    def _get(ref: Any, what: str) -> Any:
        """``ray.get``; a user error raised in a task comes back as itself, a worker that died
        as a ``StageError``."""
        try:
            return ray.get(ref)
        except ray.exceptions.RayTaskError as err:
            if isinstance(err.cause, GmldError):
                raise err.cause from None
            raise
        except (
            ray.exceptions.RayActorError,
            ray.exceptions.WorkerCrashedError,
            ray.exceptions.OutOfMemoryError,
            ray.exceptions.NodeDiedError,
        ) as err:
            raise StageError(
                f"{what}: a Ray worker stopped ({_first_line(err)}); out of memory? give the "
                "cluster more memory or fewer workers per node (engine.describe_actors, "
                "engine.task_cpus)"
            ) from err

    def _gather(
        self, refs: Sequence[Any], what: str, done: Callable[[int], None] | None = None
    ) -> list[Any]:
        """Every ref's value in the order given, ``done(index)`` as each arrives."""
        index = {r: i for i, r in enumerate(refs)}
        values: dict[Any, Any] = {}
        pending = list(refs)
        while pending:
            ready, pending = ray.wait(pending, num_returns=1)
            values[ready[0]] = self._get(ready[0], what)
            if done is not None:
                done(index[ready[0]])
        return [values[r] for r in refs]

    @contextmanager
    def _stage(self) -> Iterator[None]:
        """A failing stage releases the cluster this engine started."""
        try:
            yield
        except BaseException:
            self.close()
            raise

    # ------------------------------------------------------------------ stages
    def describe(
        self,
        work: Path,
        sessions: Sequence[str],
        cfg: MergeConfig,
        describer: Describer | None,
        progress: Progress | None,
    ) -> dict[str, Described]:
        """Sessions over describe actors, each session to the next free actor."""
        with self._stage():
            check_describer(cfg, describer)
            if cfg.describe.workers > 1:
                raise ConfigError(
                    f"describe.workers {cfg.describe.workers} is for --engine local; on Ray "
                    "set engine.describe_actors (and engine.describe_cpus) instead"
                )
            names = list(sessions)
            if not names:
                return {}
            options: dict[str, Any] = {"num_cpus": self.cfg.describe_cpus}
            slots = self._slots(self.cfg.describe_cpus)
            if cfg.describe.device.startswith("cuda"):
                gpus = float(ray.cluster_resources().get("GPU", 0.0))
                if gpus < self.cfg.describe_gpus:
                    raise ConfigError(
                        f"describe.device {cfg.describe.device} on Ray: the cluster has {gpus:g} "
                        f"GPUs and each describe actor asks for engine.describe_gpus "
                        f"{self.cfg.describe_gpus:g}; lower it or describe on the cpu"
                    )
                options["num_gpus"] = self.cfg.describe_gpus
                slots = min(slots, self._slots(self.cfg.describe_gpus, "GPU"))
            count = min(len(names), self.cfg.describe_actors or slots)
            source: DescriberSpec | Describer
            if describer is not None:
                source = describer
            elif "num_gpus" in options:  # Ray shows each actor its own GPUs, from cuda:0
                source = dataclasses.replace(describer_spec(cfg), device="cuda")
            else:
                source = describer_spec(cfg)
            shared = ray.put(source)
            actors = [
                _remote(DescribeActor, **options).remote(shared, self.cfg.describe_cpus)
                for _ in range(count)
            ]
            where = str(work.absolute())
            args = (cfg.describe.batch, cfg.verify.yaw_hypotheses)
            queue = list(reversed(names))
            running: dict[Any, Any] = {}
            out: dict[str, Described] = {}
            try:
                for actor in actors:
                    if queue:
                        running[actor.describe.remote(where, queue.pop(), *args)] = actor
                while running:
                    ready, _ = ray.wait(list(running), num_returns=1)
                    actor = running.pop(ready[0])
                    session, new, turned = self._get(ready[0], f"describe ({work})")
                    out[session] = Described(new, turned)
                    if progress is not None:
                        progress("describe", len(out), len(names))
                    if queue:
                        running[actor.describe.remote(where, queue.pop(), *args)] = actor
            finally:
                for actor in actors:
                    ray.kill(actor)  # their CPUs (and GPUs) go to the next stages' tasks
            return {s: out[s] for s in names}

    def candidates(
        self, work: Path, sessions: Sequence[str], cfg: CandidatesConfig, progress: Progress | None
    ) -> CandidatesSummary:
        """Blocks of consecutive session pairs as tasks."""
        with self._stage():
            start = time.perf_counter()
            pairs = session_pairs(sessions, cfg.intra_session)
            where = str(work.absolute())
            blocks = pair_blocks(
                pairs, [1.0] * len(pairs), self._slots(self.cfg.task_cpus), self.cfg.pairs_per_task
            )
            refs = [
                _remote(candidates_block, num_cpus=self.cfg.task_cpus).remote(where, b, cfg)
                for b in blocks
            ]
            summaries: list[CandidatesSummary] = self._gather(
                refs, f"candidates ({work})", _pairs_done(progress, "candidates", blocks)
            )
            pieces = sorted(
                (p for s in summaries for p in s.pairs), key=lambda p: (p.session_a, p.session_b)
            )
            return CandidatesSummary(tuple(pieces), time.perf_counter() - start)

    def verify(
        self,
        work: Path,
        sessions: Sequence[str],
        cfg: VerifyConfig,
        method: str,
        progress: Progress | None,
    ) -> VerifySummary:
        """Blocks of session pairs with about equal shares of the selected candidates."""
        with self._stage():
            start = time.perf_counter()
            pairs = session_pairs(sessions, intra_session=False)
            where = str(work.absolute())
            weights = [1.0 + _selected(work, a, b, method) for a, b in pairs]
            blocks = pair_blocks(
                pairs, weights, self._slots(self.cfg.task_cpus), self.cfg.pairs_per_task
            )
            refs = [
                _remote(verify_block, num_cpus=self.cfg.task_cpus).remote(where, b, cfg, method)
                for b in blocks
            ]
            parts: list[VerifySummary] = self._gather(
                refs, f"verify ({work})", _pairs_done(progress, "verify", blocks)
            )
            return _sum_verify(parts, time.perf_counter() - start)

    def close(self) -> None:
        """Stop the local cluster this engine started (or leave the one it joined)."""
        if self._owned and ray.is_initialized():
            ray.shutdown()
        self._owned = False


def _selected(work: Path, a: str, b: str, method: str) -> int:
    """Selected candidates of a session pair (0 when its table is missing: the task reports)."""
    path = candidates_path(work, a, b, method)
    if not path.is_file():
        return 0
    return int(pq.read_table(path, columns=["selected"])["selected"].to_numpy().sum())


def _pairs_done(
    progress: Progress | None, stage: str, blocks: Sequence[Sequence[Pair]]
) -> Callable[[int], None] | None:
    """``done(block index)`` as each block finishes, reported as session pairs finished."""
    if progress is None:
        return None
    total = sum(len(b) for b in blocks)
    finished = 0
    shown = progress

    def done(index: int) -> None:
        nonlocal finished
        finished += len(blocks[index])
        shown(stage, finished, total)

    return done


def _sum_verify(parts: Sequence[VerifySummary], seconds: float) -> VerifySummary:
    """One summary of several blocks' (``seconds``: the stage's wall time)."""
    reasons: Counter[str] = Counter()
    guesses: Counter[str] = Counter()
    for p in parts:
        reasons.update(p.reasons)
        guesses.update(p.accepted_by)
    out = VerifySummary(
        pairs=sum(p.pairs for p in parts),
        pairs_computed=sum(p.pairs_computed for p in parts),
        pairs_reused=sum(p.pairs_reused for p in parts),
        candidates=sum(p.candidates for p in parts),
        reasons={r: reasons.get(r, 0) for r in REASONS},
        accepted_by={g: guesses.get(g, 0) for g in ("svd", "scan_context", "kiss_matcher")},
        seconds=seconds,
        seconds_registration=sum(p.seconds_registration for p in parts),
    )
    out.accepted = out.reasons["accepted"]
    return out
