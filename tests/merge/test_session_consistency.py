"""Cross-session consistency: planted placements that each pair alone cannot refute.

Four sessions drive straight lines in one world. a, b and c overlap pairwise; d is far away and
overlaps none. Loop closures are made from the true poses; planted ones link d to each of the
others as if d lay at a lattice shift of the world: consistent within each pair (every loop
closure of a planted set agrees with the others of that set), inconsistent across pairs.
"""

from __future__ import annotations

import numpy as np
import pyarrow as pa
import pytest
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from gmld_logs.geometry import consistency as cons
from gmld_logs.geometry.se3 import inverse
from gmld_logs.stages.session_consistency import (
    AMBIGUOUS,
    CROSS_SESSION,
    Hypothesis,
    SessionConsistencyConfig,
    SessionOdometry,
    check_sessions,
    select_placements,
)
from gmld_logs.tables import transforms_column

F64 = NDArray[np.float64]
NOISE = cons.PcmNoise()
CFG = SessionConsistencyConfig()


def _pose(x: float, y: float, yaw_deg: float = 0.0) -> F64:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("z", yaw_deg, degrees=True).as_matrix()
    T[:3, 3] = (x, y, 0.0)
    return T


def _line(x0: float, y: float, n: int, yaw_deg: float = 0.0) -> F64:
    """``T_world_sensor`` of n keyframes 2 m apart along the heading ``yaw_deg``."""
    h = np.radians(yaw_deg)
    return np.stack(
        [_pose(x0 + 2 * k * np.cos(h), y + 2 * k * np.sin(h), yaw_deg) for k in range(n)]
    )


class World:
    def __init__(self) -> None:
        rng = np.random.default_rng(0)
        self.truth = {
            "a": _line(0.0, 0.0, 40),
            "b": _line(40.0, 2.0, 40),  # overlaps a on x 40..78
            "c": _line(60.0, -30.0, 30, 90.0),  # crosses a and b near x = 60
            "d": _line(600.0, 400.0, 30),  # far from everything
        }
        # each session's odometry frame: its own, unknown to the merge
        self.T_world_odom = {
            s: _pose(*rng.uniform(-50, 50, 2), rng.uniform(-180, 180)) for s in self.truth
        }
        self.odometry = {
            s: SessionOdometry(
                inverse(self.T_world_odom[s]) @ T,
                np.concatenate(
                    [[0.0], np.cumsum(np.linalg.norm(np.diff(T[:, :3, 3], axis=0), axis=1))]
                ),
            )
            for s, T in self.truth.items()
        }

    def closures(
        self,
        a: str,
        b: str,
        shift: tuple[float, float] = (0.0, 0.0),
        within: float = 4.0,
        every: int = 1,
    ) -> tuple[list[int], list[int], F64]:
        """Keyframe pairs of a and b within ``within`` m once b is moved by ``shift``, and their
        relative poses as b's moved poses imply (``shift`` 0: the truth)."""
        S = _pose(*shift)
        Ta, Tb = self.truth[a], S @ self.truth[b]
        d = np.linalg.norm(Ta[:, None, :3, 3] - Tb[None, :, :3, 3], axis=-1)
        ka, kb = np.nonzero(d < within)
        ka, kb = ka[::every], kb[::every]
        return ka.tolist(), kb.tolist(), inverse(Ta[ka]) @ Tb[kb]

    def hypothesis(
        self, a: str, b: str, rank: int, shift: tuple[float, float] = (0.0, 0.0), every: int = 1
    ) -> Hypothesis:
        ka, kb, Z = self.closures(a, b, shift, every=every)
        assert ka, (a, b, shift)
        m = len(ka)
        cov = np.broadcast_to(np.diag([0.2**2] * 3 + [np.radians(0.5) ** 2] * 3), (m, 6, 6)).copy()
        return Hypothesis(a, b, rank, np.arange(m), np.array(ka), np.array(kb), Z, cov)


def _names(selection, hyps):
    return {(hyps[h].session_a, hyps[h].session_b, hyps[h].rank) for h in selection.chosen}


def test_a_far_session_placed_differently_by_each_partner_is_left_ambiguous() -> None:
    w = World()
    # d moved onto a's street, onto b's and onto c's: three placements, 600 m apart from the truth
    # and from one another; each pair alone is consistent
    hyps = [
        w.hypothesis("a", "b", 0),
        w.hypothesis("a", "c", 0),
        w.hypothesis("b", "c", 0),
        w.hypothesis("a", "d", 0, shift=(-580.0, -400.0)),
        w.hypothesis("b", "d", 0, shift=(-540.0, -398.0)),
        w.hypothesis("c", "d", 0, shift=(-600.0, -380.0)),
    ]
    sel = select_placements(hyps, w.odometry, NOISE, CFG)
    assert _names(sel, hyps) == {("a", "b", 0), ("a", "c", 0), ("b", "c", 0)}
    assert sel.sessions["d"].state == AMBIGUOUS
    assert {sel.reasons[k] for k in (3, 4, 5)} == {AMBIGUOUS}
    assert all(sel.sessions[s].state == "placed" for s in "abc")


def test_per_pair_consistent_outliers_are_rejected_across_sessions() -> None:
    """a-c has a strong true placement and a weaker planted one whose loop closures agree among
    themselves: the cycle a-b-c refutes it, c stays placed (its support dwarfs the planted set)."""
    w = World()
    hyps = [
        w.hypothesis("a", "b", 0),
        w.hypothesis("b", "c", 0),
        w.hypothesis("a", "c", 0),
        w.hypothesis("a", "c", 1, shift=(-20.0, 0.0), every=3),
    ]
    assert hyps[3].support >= 2
    sel = select_placements(hyps, w.odometry, NOISE, CFG)
    assert _names(sel, hyps) == {("a", "b", 0), ("b", "c", 0), ("a", "c", 0)}
    assert sel.reasons[3] == "consistency"
    assert sel.sessions["c"].state == "placed"

    # the planted set as the only a-c placement: beaten by the cycle through b
    sel = select_placements([hyps[0], hyps[1], hyps[3]], w.odometry, NOISE, CFG)
    assert sel.reasons[2] == CROSS_SESSION
    assert sel.sessions["c"].state == "placed"


def test_two_equally_supported_placements_of_a_pair_are_ambiguous() -> None:
    w = World()
    hyps = [w.hypothesis("a", "b", 0), w.hypothesis("a", "b", 1, shift=(-30.0, 0.0))]
    sel = select_placements(hyps, w.odometry, NOISE, CFG)
    assert sel.chosen == []
    assert {sel.sessions["a"].state, sel.sessions["b"].state} & {AMBIGUOUS}
    # with one clearly dominant placement the pair merges
    weak = w.hypothesis("a", "b", 1, shift=(-30.0, 0.0), every=8)
    sel = select_placements([hyps[0], weak], w.odometry, NOISE, CFG)
    assert sel.chosen == [0]
    assert sel.sessions["b"].state == "placed"
    assert sel.sessions["b"].competitor == weak.support


def test_no_placement_is_made_where_a_contested_pair_shows_the_world_repeats() -> None:
    """a-b has two strong placements 30 m apart: the world repeats there. c is tied to b by a
    placement that nothing contests, but it could be a whole period off as well: it is refused
    too, while without the contest it is placed."""
    w = World()
    contested = [w.hypothesis("a", "b", 0), w.hypothesis("a", "b", 1, shift=(-30.0, 0.0))]
    tie = w.hypothesis("b", "c", 0)
    sel = select_placements([*contested, tie], w.odometry, NOISE, CFG)
    assert sel.chosen == []
    assert sel.reasons[2] == AMBIGUOUS
    assert sel.sessions["c"].state == AMBIGUOUS
    sel = select_placements([contested[0], tie], w.odometry, NOISE, CFG)
    assert sel.chosen == [0, 1]
    assert sel.sessions["c"].state == "placed"


def test_two_single_loop_closures_that_disagree_also_show_repetition() -> None:
    """a-b has one loop closure at the truth and two at a 30 m shift (a few verified
    registrations that contradict each other): a-c and b-c, strong and consistent, are not
    trusted."""
    w = World()
    single = [
        w.hypothesis("a", "b", 0, every=100),
        w.hypothesis("a", "b", 1, shift=(-30.0, 0.0), every=100),
    ]
    assert [h.support for h in single] == [1, 2]
    strong = [w.hypothesis("a", "c", 0), w.hypothesis("b", "c", 0)]
    sel = select_placements([*single, *strong], w.odometry, NOISE, CFG)
    assert sel.chosen == []
    assert all(sel.sessions[s].state == AMBIGUOUS for s in "abc")


def test_a_true_placement_split_in_two_sets_is_kept_whole() -> None:
    """Two sets of one pair that agree (PCM split one true overlap) are both chosen."""
    w = World()
    ka, kb, Z = w.closures("a", "b")
    cov = np.broadcast_to(np.diag([0.2**2] * 3 + [np.radians(0.5) ** 2] * 3), (len(ka), 6, 6))
    half = len(ka) // 2
    parts = [slice(0, half), slice(half, len(ka))]
    hyps = [
        Hypothesis(
            "a", "b", r, np.arange(len(ka))[p], np.array(ka)[p], np.array(kb)[p], Z[p], cov[p]
        )
        for r, p in enumerate(parts)
    ]
    sel = select_placements(hyps, w.odometry, NOISE, CFG)
    assert sel.chosen == [0, 1]
    assert sel.sessions["a"].competitor == 0


def test_small_placements_are_not_chosen() -> None:
    w = World()
    one = w.hypothesis("a", "b", 0, every=100)
    assert one.support == 1
    sel = select_placements([one], w.odometry, NOISE, CFG)
    assert sel.chosen == [] and sel.reasons[0] == "support"
    assert select_placements(
        [one], w.odometry, NOISE, CFG.model_copy(update={"min_support": 1})
    ).chosen == [0]


def _verification(h: Hypothesis, extra_failed: int = 1) -> pa.Table:
    """A pair's verification table: the hypothesis' rows, then rows that failed a check."""
    m = h.support + extra_failed
    T = np.concatenate([h.T_a_b, np.tile(np.eye(4), (extra_failed, 1, 1))])
    info = np.tile(np.diag([400.0] * 3 + [4e4] * 3).reshape(1, 36), (m, 1))
    return pa.table(
        {
            "keyframe_a": pa.array(np.concatenate([h.ka, np.zeros(extra_failed, int)]), pa.int32()),
            "keyframe_b": pa.array(np.concatenate([h.kb, np.zeros(extra_failed, int)]), pa.int32()),
            "T_a_b": transforms_column(T),
            "information": pa.FixedSizeListArray.from_arrays(pa.array(info.reshape(-1)), 36),
            "hypothesis": pa.array([h.rank] * h.support + [-1] * extra_failed, pa.int32()),
            "accepted": pa.array([h.rank == 0] * h.support + [False] * extra_failed),
            "reason": ["accepted" if h.rank == 0 else "consistency"] * h.support
            + ["gicp_error"] * extra_failed,
        }
    )


@pytest.mark.parametrize("enabled", [True, False])
def test_check_sessions_writes_the_fates_into_the_tables(enabled: bool) -> None:
    w = World()
    hyps = {
        ("a", "b"): w.hypothesis("a", "b", 0),
        ("a", "d"): w.hypothesis("a", "d", 0, shift=(-580.0, -400.0)),
        ("b", "d"): w.hypothesis("b", "d", 0, shift=(-540.0, -398.0)),
    }
    tables = {pair: _verification(h) for pair, h in hyps.items()}
    keyframes = {s: np.arange(len(T)) for s, T in w.truth.items()}
    cfg = CFG.model_copy(update={"enabled": enabled})
    check = check_sessions(tables, w.odometry, keyframes, NOISE, cfg)
    ab = check.tables[("a", "b")]
    assert ab["reason"].to_pylist() == ["accepted"] * hyps[("a", "b")].support + ["gicp_error"]
    d_rows = check.tables[("a", "d")]["reason"].to_pylist()[:-1]
    assert set(d_rows) == ({AMBIGUOUS} if enabled else {"accepted"})
    assert check.tables[("a", "d")]["accepted"].to_pylist()[-1] is False
    placements = check.placements.to_pylist()
    assert [(p["session_a"], p["session_b"], p["chosen"]) for p in placements] == [
        ("a", "b", True),
        ("a", "d", not enabled),
        ("b", "d", not enabled),
    ]
    # the placement of b in a's odometry frame is the true one
    T = np.asarray(placements[0]["T_odom_a_odom_b"]).reshape(4, 4)
    truth = inverse(w.T_world_odom["a"]) @ w.T_world_odom["b"]
    assert np.allclose(T, truth, atol=1e-9)
