"""Consistency of loop closures across sessions: one placement per session, or none.

The verify stage keeps, per session pair, its loop closures grouped into *hypotheses*: the
largest pairwise-consistent set (PCM max clique), then the largest among the rest, and so on.
Each hypothesis says where one session's odometry frame lies in the other's. A pair on its own
cannot tell a true overlap from a place that merely looks the same (repeated blocks); the
sessions together can:

1. **Cycles.** Walking around a cycle of sessions through one loop closure of each hypothesis and
   each session's odometry between them must come back to the identity within the noise
   (:func:`gmld_logs.geometry.consistency.cycle_mahalanobis`, the PCM noise model of the verify
   stage; a few loop closures of each hypothesis are tried and the best-fitting choice counts).
   Two hypotheses of one pair are one cycle of length two.
2. **Joint selection.** At most one placement per pair (two hypotheses of a pair that agree may
   both be kept), every cycle the chosen set closes consistent, the most loop closures in all:
   a branch and bound over the hypotheses, largest first (``max_search_steps`` bounds it).
3. **Ambiguity.** For every session, the loop closures that place it where the chosen set does
   (support ``s1``) are compared with the largest group of mutually agreeing loop closures that
   place it elsewhere (``s2``); unless ``s1 >= ambiguity_ratio * s2`` the session is left out of
   the map and reported as ambiguous, with its hypotheses. The least clear session goes first,
   then the selection is made again without it.
4. **Repetition.** A pair with two placements that disagree, neither outweighing the other
   ``ambiguity_ratio`` times (each of at least ``contest_support`` loop closures, one by
   default: two single verified registrations that contradict each other count), shows that
   the world there repeats. A session placed a whole number of periods away agrees with every
   placement made the same way, so cycles cannot refute it: no placement is made among the
   sessions that strong placements tie to such a pair (they are reported as ambiguous).

Hypotheses smaller than ``min_support`` loop closures are never chosen. Everything here works on
arrays; reading the work directory is the caller's job (:mod:`gmld_logs.stages.merge`).
"""

from __future__ import annotations

import heapq
import itertools
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
import pyarrow as pa
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field

from gmld_logs.geometry import consistency as cons
from gmld_logs.geometry.se3 import inverse
from gmld_logs.tables import check_table, matrices_from_column, transforms_column

F64 = NDArray[np.float64]
I64 = NDArray[np.int64]
Pair = tuple[str, str]

#: Reasons for loop closures this stage turns away (``verification.reason``).
AMBIGUOUS = "ambiguous"
CONSISTENCY = "consistency"
CROSS_SESSION = "cross_session"
SUPPORT = "support"


class SessionConsistencyConfig(BaseModel):
    """Options of the cross-session consistency check (part of the verify section)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    enabled: bool = Field(
        True,
        description="Check loop closures across sessions (else every pair's largest "
        "consistent set is accepted as it is).",
    )
    hypotheses: int = Field(
        3, ge=1, le=10, description="Consistent sets (placements) kept per session pair."
    )
    min_support: int = Field(2, ge=1, description="Loop closures a placement needs to be chosen.")
    contest_support: int = Field(
        1,
        ge=1,
        description="Loop closures each of two disagreeing placements of one pair needs for the "
        "pair to count as contested (the world there repeats).",
    )
    ambiguity_ratio: float = Field(
        3.0,
        ge=1.0,
        description="A session is placed only when the loop closures that place it exceed "
        "those of its best competing placement this many times; else it is left unmerged as "
        "ambiguous.",
    )
    representatives: int = Field(
        4, ge=1, le=16, description="Loop closures of each placement tried in a cycle test."
    )
    quantile: float = Field(0.99, gt=0, lt=1, description="Chi-square quantile of cycle tests.")
    max_search_steps: int = Field(
        20_000, ge=1, description="Branch-and-bound steps of the joint selection."
    )


@dataclass(frozen=True)
class SessionOdometry:
    """One session's keyframe poses in its own odometry frame and the distance along them."""

    T_odom_sensor: F64  # (n, 4, 4)
    path_m: F64  # (n,)


@dataclass(frozen=True)
class Hypothesis:
    """One placement of ``session_b``'s frame in ``session_a``'s: a consistent set of loop
    closures (rows of the pair's verification table)."""

    session_a: str
    session_b: str
    rank: int  # 0: the pair's largest consistent set
    rows: I64  # rows in the pair's verification table
    ka: I64  # rows of the keyframes in session a's odometry arrays
    kb: I64
    T_a_b: F64  # (m, 4, 4)
    covariance: F64  # (m, 6, 6) [t, r]

    @property
    def support(self) -> int:
        return len(self.rows)

    @property
    def pair(self) -> tuple[str, str]:
        return (self.session_a, self.session_b)

    def other(self, session: str) -> str:
        return self.session_b if session == self.session_a else self.session_a


@dataclass
class SessionVerdict:
    """Whether a session could be placed, and by what."""

    session: str
    state: str  # placed, ambiguous, alone (no chosen placement)
    support: int = 0  # loop closures that place it where the chosen set does
    competitor: int = 0  # loop closures of the best competing placement


@dataclass
class Selection:
    """The outcome: chosen hypotheses, the fate of the others, one verdict per session."""

    chosen: list[int]  # indices into the hypotheses
    reasons: dict[int, str]  # not chosen: index -> reason
    sessions: dict[str, SessionVerdict]
    search_complete: bool = True
    notes: list[str] = field(default_factory=list)


# --------------------------------------------------------------------------- cycle tests
@dataclass(frozen=True)
class _Step:
    """One hop of a cycle: hypothesis ``h`` walked from ``start`` to the other session."""

    h: int
    start: str


class _CycleTest:
    """Memoised cycle tests over a fixed list of hypotheses."""

    def __init__(
        self,
        hyps: Sequence[Hypothesis],
        odometry: Mapping[str, SessionOdometry],
        noise: cons.PcmNoise,
        cfg: SessionConsistencyConfig,
    ) -> None:
        self.hyps = hyps
        self.odometry = odometry
        self.noise = noise
        self.threshold = cons.pcm_threshold(cfg.quantile)
        self.reps = [self._representatives(h, cfg.representatives) for h in hyps]
        self._memo: dict[tuple[tuple[int, str], ...], bool] = {}

    @staticmethod
    def _representatives(h: Hypothesis, count: int) -> I64:
        order = np.argsort(h.ka, kind="stable")
        pick = np.unique(np.linspace(0, len(order) - 1, min(count, len(order))).round())
        return order[pick.astype(np.int64)]

    def consistent(self, steps: Sequence[_Step]) -> bool:
        key = tuple((s.h, s.start) for s in steps)
        if key not in self._memo:
            self._memo[key] = self.smallest_d2(steps) < self.threshold
        return self._memo[key]

    def smallest_d2(self, steps: Sequence[_Step]) -> float:
        """The best-fitting choice of one loop closure per hop: its squared Mahalanobis norm."""
        budget = max(1, round(4096 ** (1.0 / len(steps))))
        choices = [self.reps[s.h][: max(1, budget)] for s in steps]
        combos = np.array(list(itertools.product(*choices)), np.int64)  # (c, k)
        k = len(steps)
        factors = np.zeros((len(combos), 2 * k, 4, 4))
        covs = np.zeros((len(combos), 2 * k, 6, 6))
        for i, step in enumerate(steps):
            h = self.hyps[step.h]
            m = combos[:, i]
            forward = step.start == h.session_a
            Z = h.T_a_b[m] if forward else inverse(h.T_a_b[m])
            cov = (
                h.covariance[m] if forward else cons.inverse_covariance(h.T_a_b[m], h.covariance[m])
            )
            arrive = h.kb[m] if forward else h.ka[m]  # keyframe reached in the next session
            nxt = steps[(i + 1) % k]
            h2 = self.hyps[nxt.h]
            leave = (
                h2.ka[combos[:, (i + 1) % k]]
                if nxt.start == h2.session_a
                else h2.kb[combos[:, (i + 1) % k]]
            )
            odo = self.odometry[h.other(step.start)]
            factors[:, 2 * i] = Z
            covs[:, 2 * i] = cov
            factors[:, 2 * i + 1] = inverse(odo.T_odom_sensor[arrive]) @ odo.T_odom_sensor[leave]
            covs[:, 2 * i + 1] = cons.odometry_covariance(
                np.abs(odo.path_m[leave] - odo.path_m[arrive]), self.noise
            )
        return float(np.min(cons.cycle_mahalanobis(factors, covs)))


# --------------------------------------------------------------------------- selection
class _Graph:
    """Chosen hypotheses as a multigraph over sessions."""

    def __init__(self, hyps: Sequence[Hypothesis], chosen: Iterable[int]) -> None:
        self.hyps = hyps
        self.adj: dict[str, list[int]] = {}
        for h in chosen:
            self.add(h)

    def add(self, h: int) -> None:
        a, b = self.hyps[h].pair
        self.adj.setdefault(a, []).append(h)
        self.adj.setdefault(b, []).append(h)

    def remove(self, h: int) -> None:
        a, b = self.hyps[h].pair
        self.adj[a].remove(h)
        self.adj[b].remove(h)

    def path(self, start: str, goal: str) -> list[_Step] | None:
        """Hops of a shortest walk from ``start`` to ``goal``."""
        if start == goal:
            return []
        prev: dict[str, _Step] = {}
        frontier = [start]
        seen = {start}
        while frontier:
            nxt: list[str] = []
            for s in frontier:
                for h in self.adj.get(s, []):
                    t = self.hyps[h].other(s)
                    if t in seen:
                        continue
                    seen.add(t)
                    prev[t] = _Step(h, s)
                    if t == goal:
                        steps = []
                        while t != start:
                            steps.append(prev[t])
                            t = prev[t].start
                        return steps[::-1]
                    nxt.append(t)
            frontier = nxt
        return None


class _Selector:
    def __init__(self, hyps: Sequence[Hypothesis], test: _CycleTest, max_steps: int) -> None:
        self.hyps = hyps
        self.test = test
        self.max_steps = max_steps

    def agrees(self, graph: _Graph, h: int) -> bool | None:
        """Whether ``h`` agrees with the chosen set ``graph`` (None: no cycle to test it on)."""
        a, b = self.hyps[h].pair
        back = graph.path(b, a)
        if back is None:
            return None
        return self.test.consistent([_Step(h, a), *back])

    def select(self, allowed: Sequence[int]) -> tuple[list[int], bool]:
        """The jointly consistent subset of ``allowed`` with the most loop closures."""
        order = sorted(allowed, key=lambda h: (-self.hyps[h].support, h))
        suffix = np.concatenate([np.cumsum([self.hyps[h].support for h in order][::-1])[::-1], [0]])
        best: list[int] = []
        best_score = -1
        steps = 0
        graph = _Graph(self.hyps, [])
        chosen: list[int] = []

        def visit(i: int, score: int) -> None:
            nonlocal best, best_score, steps
            steps += 1
            if score > best_score:
                best, best_score = list(chosen), score
            if i == len(order) or score + suffix[i] <= best_score or steps > self.max_steps:
                return
            h = order[i]
            if self.agrees(graph, h) is not False:
                graph.add(h)
                chosen.append(h)
                visit(i + 1, score + self.hyps[h].support)
                chosen.pop()
                graph.remove(h)
            visit(i + 1, score)

        visit(0, 0)
        return best, steps <= self.max_steps


def _widest_path(
    hyps: Sequence[Hypothesis], allowed: Sequence[int], start: str, goal: str, avoid: str
) -> list[_Step] | None:
    """Hops from ``start`` to ``goal`` (not through ``avoid``) whose weakest placement has the
    most loop closures (ties: fewer hops); None when no such walk exists."""
    adj: dict[str, list[int]] = {}
    for h in allowed:
        for s in hyps[h].pair:
            adj.setdefault(s, []).append(h)
    best: dict[str, tuple[int, int]] = {start: (10**9, 0)}
    prev: dict[str, _Step] = {}
    heap = [(-(10**9), 0, start)]
    while heap:
        neg, hops, s = heapq.heappop(heap)
        if s == goal:
            steps = []
            while s != start:
                steps.append(prev[s])
                s = prev[s].start
            return steps[::-1]
        if (-neg, hops) != best.get(s):
            continue
        for h in adj.get(s, []):
            t = hyps[h].other(s)
            if t == avoid:
                continue
            cand = (min(-neg, hyps[h].support), hops + 1)
            old = best.get(t)
            if old is None or cand[0] > old[0] or (cand[0] == old[0] and cand[1] < old[1]):
                best[t] = cand
                prev[t] = _Step(h, s)
                heapq.heappush(heap, (-cand[0], cand[1], t))
    return None


def _agreement(
    session: str, incident: list[int], allowed: Sequence[int], test: _CycleTest
) -> dict[tuple[int, int], bool]:
    """Whether two placements of ``session`` agree: some cycle they close with a walk between
    their partners that avoids the session is consistent (tried: each placement of the two
    partners directly, and the walk whose weakest placement is strongest). No such walk: they
    may agree, and are counted together."""
    hyps = test.hyps
    agree: dict[tuple[int, int], bool] = {}
    for g, h in itertools.combinations(incident, 2):
        if hyps[g].pair == hyps[h].pair:
            cycle = [_Step(g, hyps[g].session_a), _Step(h, hyps[h].session_b)]
            agree[(g, h)] = test.consistent(cycle)
            continue
        yg, yh = hyps[g].other(session), hyps[h].other(session)
        walks = [[_Step(k, yg)] for k in allowed if set(hyps[k].pair) == {yg, yh}]
        widest = _widest_path(hyps, allowed, yg, yh, session)
        if widest is not None and widest not in walks:
            walks.append(widest)
        agree[(g, h)] = not walks or any(
            test.consistent([_Step(g, session), *walk, _Step(h, yh)]) for walk in walks
        )
    return agree


def _cliques(members: list[int], agree: dict[tuple[int, int], bool]) -> list[tuple[int, ...]]:
    """Every set of ``members`` that agree pairwise (all of them up to 12, else one per member:
    the member with all that agree with it and each other, greedily)."""
    if len(members) <= 12:
        return [
            group
            for r in range(1, len(members) + 1)
            for group in itertools.combinations(members, r)
            if all(agree[pair] for pair in itertools.combinations(group, 2))
        ]
    out = []
    for g in members:
        group = [g]
        for h in members:
            if h != g and all(agree[(min(h, x), max(h, x))] for x in group):
                group.append(h)
        out.append(tuple(sorted(group)))
    return out


def _session_verdict(session: str, allowed: Sequence[int], test: _CycleTest) -> SessionVerdict:
    """The session's best-supported placement against its best competitor (``s1``, ``s2``)."""
    hyps = test.hyps
    incident = sorted(h for h in allowed if session in hyps[h].pair)
    if not incident:
        return SessionVerdict(session, "alone")
    agree = _agreement(session, incident, allowed, test)
    cliques = _cliques(incident, agree)

    def weight(group: tuple[int, ...]) -> int:
        return sum(hyps[h].support for h in group)

    top = max(cliques, key=lambda g: (weight(g), -len(g)))
    rivals = {h for h in incident if any(not agree[(min(h, t), max(h, t))] for t in top if t != h)}
    competitor = max((weight(g) for g in cliques if rivals & set(g)), default=0)
    return SessionVerdict(session, "placed", weight(top), competitor)


def _aliased_sessions(
    hyps: Sequence[Hypothesis], test: _CycleTest, cfg: SessionConsistencyConfig
) -> set[str]:
    """Sessions of a contested pair: two placements of the pair that disagree, the second
    with at least ``contest_support`` loop closures and more than ``1 / ambiguity_ratio`` of
    the first's (whether or not the ambiguity check refused a session over it)."""
    by_pair: dict[Pair, list[int]] = {}
    for k, h in enumerate(hyps):
        if h.support >= cfg.contest_support:
            by_pair.setdefault(h.pair, []).append(k)
    out: set[str] = set()
    for pair, members in by_pair.items():
        top, *rest = sorted(members, key=lambda k: -hyps[k].support)
        for g in rest:
            strong = hyps[top].support < cfg.ambiguity_ratio * hyps[g].support
            cycle = [_Step(top, hyps[top].session_a), _Step(g, hyps[g].session_b)]
            if strong and not test.consistent(cycle):
                out.update(pair)
    return out


def _repeating_region(
    hyps: Sequence[Hypothesis], aliased: set[str], cfg: SessionConsistencyConfig
) -> set[str]:
    """Sessions that placements with at least ``min_support`` loop closures tie, directly or
    through others, to a session of a contested pair.

    A contested pair shows that the world there repeats: the same scans fit two places. A
    session placed at a whole number of periods from where it is agrees with every other
    placement made the same way, so no cycle can refute it; in a region where repetition has
    been seen, placements are therefore not trusted at all."""
    graph = _Graph(hyps, [k for k, h in enumerate(hyps) if h.support >= cfg.min_support])
    region = set(aliased)
    frontier = list(aliased)
    while frontier:
        s = frontier.pop()
        for t in (hyps[h].other(s) for h in graph.adj.get(s, [])):
            if t not in region:
                region.add(t)
                frontier.append(t)
    return region


def select_placements(
    hyps: Sequence[Hypothesis],
    odometry: Mapping[str, SessionOdometry],
    noise: cons.PcmNoise,
    cfg: SessionConsistencyConfig,
) -> Selection:
    """Choose the loop closures' placements jointly over all sessions; refuse the ambiguous."""
    sessions = sorted(odometry)
    test = _CycleTest(hyps, odometry, noise, cfg)
    reasons: dict[int, str] = {
        h: SUPPORT for h in range(len(hyps)) if hyps[h].support < cfg.min_support
    }
    allowed = [h for h in range(len(hyps)) if h not in reasons]
    verdicts: dict[str, SessionVerdict] = {}
    while True:  # refuse the least clear session, then look again without it
        pending = {s: _session_verdict(s, allowed, test) for s in sessions if s not in verdicts}
        unclear = [
            v
            for v in pending.values()
            if v.state == "placed" and v.support < cfg.ambiguity_ratio * v.competitor
        ]
        if not unclear:
            break
        worst = min(unclear, key=lambda v: (v.support / v.competitor, -v.competitor, v.session))
        verdicts[worst.session] = SessionVerdict(
            worst.session, AMBIGUOUS, worst.support, worst.competitor
        )
        for h in [h for h in allowed if worst.session in hyps[h].pair]:
            reasons[h] = AMBIGUOUS
        allowed = [h for h in allowed if worst.session not in hyps[h].pair]
    chosen, complete = _Selector(hyps, test, cfg.max_search_steps).select(allowed)
    repeating = _repeating_region(hyps, _aliased_sessions(hyps, test, cfg), cfg)
    chosen_set = {h for h in chosen if not repeating & set(hyps[h].pair)}
    chosen_pairs = {hyps[h].pair for h in chosen_set}
    for h in allowed:
        if repeating & set(hyps[h].pair):
            reasons[h] = AMBIGUOUS
        elif h not in chosen_set:  # beaten within its pair, or by other pairs' loop closures
            reasons[h] = CONSISTENCY if hyps[h].pair in chosen_pairs else CROSS_SESSION
    placed = {s for h in chosen_set for s in hyps[h].pair}
    refused = {s for h, why in reasons.items() if why == AMBIGUOUS for s in hyps[h].pair}
    for s, v in pending.items():
        if s in placed:
            verdicts[s] = v
        else:
            state = AMBIGUOUS if s in refused else "alone"
            verdicts[s] = SessionVerdict(s, state, v.support, v.competitor)
    notes = (
        []
        if complete
        else [
            f"session consistency: the joint selection stopped after {cfg.max_search_steps} "
            "steps; the best set found so far is used"
        ]
    )
    return Selection(sorted(chosen_set), reasons, verdicts, complete, notes)


def session_frame(h: Hypothesis, odometry: Mapping[str, SessionOdometry]) -> F64:
    """``T_odomA_odomB`` of a hypothesis: the medoid of what its loop closures imply."""
    Ta = odometry[h.session_a].T_odom_sensor[h.ka]
    Tb = odometry[h.session_b].T_odom_sensor[h.kb]
    frames = Ta @ h.T_a_b @ inverse(Tb)
    if len(frames) <= 2:
        return np.asarray(frames[0])
    gaps = np.linalg.norm(frames[:, None, :3, 3] - frames[None, :, :3, 3], axis=-1)
    return np.asarray(frames[int(np.argmin(np.median(gaps, axis=1)))])


# --------------------------------------------------------------------------- tables


@dataclass
class SessionCheck:
    """The verification tables after the check, the placements table and the selection."""

    tables: dict[Pair, pa.Table]
    placements: pa.Table
    selection: Selection
    hypotheses: list[Hypothesis]


def loop_closure_covariance(information: F64, floor_t: float, floor_r: float) -> F64:
    """``(m, 6, 6)`` covariance of loop closures: inverse GICP information plus a floor."""
    lam = 1e-9 * np.maximum(np.trace(information, axis1=1, axis2=2) / 6.0, 1e-12)
    cov = np.linalg.inv(information + lam[:, None, None] * np.eye(6))
    return np.asarray(cov + np.diag([floor_t**2] * 3 + [floor_r**2] * 3))


def hypotheses_of(
    tables: Mapping[Pair, pa.Table],
    keyframes: Mapping[str, I64],
    floor_t: float,
    floor_r: float,
) -> list[Hypothesis]:
    """The placements in verification tables (rows with ``hypothesis >= 0``)."""
    out: list[Hypothesis] = []
    for (a, b), table in sorted(tables.items()):
        if a == b or table.num_rows == 0:
            continue
        rank = np.asarray(table["hypothesis"].to_numpy(), np.int64)
        ka = np.searchsorted(keyframes[a], np.asarray(table["keyframe_a"].to_numpy(), np.int64))
        kb = np.searchsorted(keyframes[b], np.asarray(table["keyframe_b"].to_numpy(), np.int64))
        T = matrices_from_column(table["T_a_b"])
        info = matrices_from_column(table["information"], 6)
        for r in sorted(set(rank[rank >= 0].tolist())):
            rows = np.flatnonzero(rank == r)
            cov = loop_closure_covariance(info[rows], floor_t, floor_r)
            out.append(Hypothesis(a, b, r, rows, ka[rows], kb[rows], T[rows], cov))
    return out


def _placements_table(
    hyps: Sequence[Hypothesis],
    selection: Selection | None,
    odometry: Mapping[str, SessionOdometry],
) -> pa.Table:
    chosen = set(selection.chosen) if selection else set(range(len(hyps)))
    fates = [
        "chosen" if k in chosen else (selection.reasons.get(k, CROSS_SESSION) if selection else "")
        for k in range(len(hyps))
    ]
    frames = np.stack([session_frame(h, odometry) for h in hyps]) if hyps else np.zeros((0, 4, 4))
    table = pa.table(
        {
            "session_a": pa.array([h.session_a for h in hyps], pa.string()),
            "session_b": pa.array([h.session_b for h in hyps], pa.string()),
            "hypothesis": pa.array([h.rank for h in hyps], pa.int32()),
            "support": pa.array([h.support for h in hyps], pa.int32()),
            "chosen": pa.array([k in chosen for k in range(len(hyps))], pa.bool_()),
            "fate": pa.array(fates, pa.string()),
            "T_odom_a_odom_b": transforms_column(frames),
        }
    )
    return check_table("placements", table)


def check_sessions(
    tables: Mapping[Pair, pa.Table],
    odometry: Mapping[str, SessionOdometry],
    keyframes: Mapping[str, I64],
    noise: cons.PcmNoise,
    cfg: SessionConsistencyConfig,
) -> SessionCheck:
    """Choose placements over all session pairs; the verification tables with their fates.

    Rows of a chosen placement are accepted; the rows of every other placement get the reason
    it lost by. With ``cfg.enabled`` false, each pair's largest set is accepted as it is.
    """
    hyps = hypotheses_of(tables, keyframes, noise.floor_t, noise.floor_r)
    if cfg.enabled:
        selection = select_placements(hyps, odometry, noise, cfg)
    else:
        first = [k for k, h in enumerate(hyps) if h.rank == 0]
        selection = Selection(
            first, {k: CONSISTENCY for k in range(len(hyps)) if k not in first}, {}
        )
    fate: dict[Pair, dict[int, str]] = {}
    for k, h in enumerate(hyps):
        reason = "accepted" if k in set(selection.chosen) else selection.reasons[k]
        fate.setdefault(h.pair, {}).update({int(r): reason for r in h.rows})
    out: dict[Pair, pa.Table] = {}
    for pair, table in tables.items():
        reasons = np.asarray(table["reason"].to_pylist(), dtype=object)
        for row, reason in fate.get(pair, {}).items():
            reasons[row] = reason
        out[pair] = with_fates(table, reasons)
    return SessionCheck(out, _placements_table(hyps, selection, odometry), selection, hyps)


def with_fates(table: pa.Table, reasons: NDArray[np.object_]) -> pa.Table:
    """A verification table with new ``reason`` values (and ``accepted`` to match)."""
    accepted = pa.array(reasons == "accepted", pa.bool_())
    table = table.set_column(table.schema.get_field_index("accepted"), "accepted", accepted)
    return table.set_column(
        table.schema.get_field_index("reason"), "reason", pa.array(reasons.tolist(), pa.string())
    )


__all__ = [
    "AMBIGUOUS",
    "CROSS_SESSION",
    "SUPPORT",
    "Hypothesis",
    "Selection",
    "SessionCheck",
    "SessionConsistencyConfig",
    "SessionOdometry",
    "SessionVerdict",
    "check_sessions",
    "hypotheses_of",
    "select_placements",
    "session_frame",
    "with_fates",
]
