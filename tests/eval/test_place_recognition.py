"""Place-recognition PR, F1-max and AP: hand-computed cases, sequence and cross-session runs."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from numpy.typing import NDArray
from scipy.spatial.distance import cdist

from gmld_logs.eval.place_recognition import (
    PrResult,
    cross_session_mask,
    evaluate_cross_session,
    evaluate_sequence,
    evaluate_top1,
    has_true_match,
    precision_recall,
    sequence_mask,
    top1,
)
from gmld_logs.eval.plots import plot_pr_curves

INF = np.inf


def _case() -> tuple[NDArray, NDArray, NDArray]:
    dist = np.array([0.1, 0.2, 0.3, 0.4, INF, 0.5])
    tp = np.array([True, False, True, False, False, False])
    has = np.array([True, True, True, False, False, True])
    return dist, tp, has


def test_hand_computed_positives_convention() -> None:
    res = precision_recall(*_case())
    np.testing.assert_allclose(res.thresholds, [0.1, 0.2, 0.3, 0.4, 0.5])
    np.testing.assert_allclose(res.precision, [1, 1 / 2, 2 / 3, 2 / 4, 2 / 5])
    np.testing.assert_allclose(res.recall, [0.25, 0.25, 0.5, 0.5, 0.5])
    assert res.ap == pytest.approx(0.25 * 1 + 0.25 * 2 / 3)
    assert res.f1_max == pytest.approx(2 * (2 / 3) * 0.5 / (2 / 3 + 0.5))
    assert res.threshold_at_f1_max == pytest.approx(0.3)
    assert (res.queries, res.positives) == (6, 4)


def test_hand_computed_tp_fn_convention() -> None:
    res = precision_recall(*_case(), convention="tp_fn")
    # FN = queries with a match that are not accepted: 3, 2, 1, 1, 0
    np.testing.assert_allclose(res.recall, [1 / 4, 1 / 3, 2 / 3, 2 / 3, 1.0])
    expected_ap = 0.25 * 1 + (1 / 3 - 1 / 4) * 0.5 + (2 / 3 - 1 / 3) * 2 / 3 + (1 - 2 / 3) * 0.4
    assert res.ap == pytest.approx(expected_ap)


def test_ties_make_one_sweep_point() -> None:
    dist = np.array([0.2, 0.2, 0.1])
    tp = np.array([True, False, True])
    res = precision_recall(dist, tp, np.ones(3, bool))
    np.testing.assert_allclose(res.thresholds, [0.1, 0.2])
    np.testing.assert_allclose(res.precision, [1.0, 2 / 3])
    np.testing.assert_allclose(res.recall, [1 / 3, 2 / 3])


def test_top1_and_masks() -> None:
    mask = sequence_mask(5, exclude_recent=2)
    assert mask[3].tolist() == [True, False, False, False, False]  # 3 - 2 = 1: only j = 0
    assert not mask[:3].any()
    D = np.arange(25.0).reshape(5, 5)[:, ::-1]
    idx, dist = top1(D, mask)
    assert idx.tolist() == [-1, -1, -1, 0, 1]
    assert dist[:3].tolist() == [INF] * 3 and dist[4] == D[4, 1]
    cm = cross_session_mask(["a", "a", "b"], ["a", "b", "b"])
    assert cm.tolist() == [[False, True, True], [False, True, True], [True, False, False]]


def test_has_true_match_is_strict_and_respects_the_mask() -> None:
    q = np.zeros((2, 3))
    db = np.array([[5.0, 0.0, 0.0], [4.9, 0.0, 0.0]])
    assert has_true_match(q, db[:1]).tolist() == [False, False]  # exactly 5 m is not < 5 m
    allowed = np.array([[True, True], [True, False]])
    assert has_true_match(q, db, allowed).tolist() == [True, False]


def _two_laps(rng: np.random.Generator, n_lap: int = 100) -> NDArray:
    s = np.linspace(0, 2 * np.pi, n_lap, endpoint=False)
    lap = np.column_stack([30 * np.cos(s), 30 * np.sin(s), np.zeros(n_lap)])
    return np.concatenate([lap, lap + rng.normal(0, 0.5, lap.shape)])


def _reference_pr(dist: NDArray, tp: NDArray, has: NDArray) -> tuple[NDArray, NDArray]:
    """Brute force: count accepted/TP at every distinct threshold."""
    ths = np.unique(dist[np.isfinite(dist)])
    p, r = [], []
    for t in ths:
        acc = dist <= t
        p.append((acc & tp).sum() / acc.sum())
        r.append((acc & tp).sum() / has.sum())
    return np.array(p), np.array(r)


def test_sequence_protocol_on_a_revisited_loop() -> None:
    rng = np.random.default_rng(7)
    pos = _two_laps(rng)
    desc = pos + rng.normal(0, 0.3, pos.shape)
    wrong = rng.choice(np.arange(130, 200), 12, replace=False)
    desc[wrong] = desc[wrong - 60] + rng.normal(0, 0.05, (12, 3))  # aliased, and very confident
    D = cdist(desc, desc)
    res = evaluate_sequence(D, pos)

    idx, dist = top1(D, sequence_mask(len(pos)))
    assert np.all(idx[idx >= 0] < np.flatnonzero(idx >= 0) - 50)  # never one of the 50 recent
    # the second lap has true matches, the first only where it closes on its start (i ~ 99, j ~ 0)
    has = has_true_match(pos, pos, sequence_mask(len(pos)))
    assert res.positives == int(has.sum()) and 100 <= res.positives <= 104
    assert not has[:95].any()
    gt = np.linalg.norm(pos - pos[np.clip(idx, 0, None)], axis=1)
    p, r = _reference_pr(np.where(idx >= 0, dist, INF), (idx >= 0) & (gt < 5.0), has)
    np.testing.assert_allclose(res.precision, p)
    np.testing.assert_allclose(res.recall, r)
    # the 12 aliased queries are accepted (nearly) first: precision starts at 0,
    # recall ends at 90/102
    assert res.precision[:11].max() == 0.0
    assert res.recall[-1] == pytest.approx((res.positives - 12) / res.positives)
    assert 0.85 < res.f1_max < 0.92
    assert 0.6 < res.ap < 0.7
    assert res.ap == pytest.approx(np.sum(np.diff(r, prepend=0.0) * p))


def test_cross_session_protocol_and_per_session_denominators(tmp_path: Path) -> None:
    rng = np.random.default_rng(8)
    lap = _two_laps(rng, 80)[:80]
    a = lap
    b = lap[:40] + np.array([2.0, 0.0, 0.0])  # session b covers half of a's loop, 2 m aside
    pos = np.concatenate([a, b])
    sessions = np.array(["a"] * 80 + ["b"] * 40)
    desc = pos + rng.normal(0, 0.4, pos.shape)
    D = cdist(desc, desc)
    allowed = cross_session_mask(sessions, sessions)
    idx, dist = top1(D, allowed)
    res = evaluate_cross_session(idx, dist, pos, sessions)

    brute = (cdist(pos, pos) < 5.0) & allowed
    assert res.overall.positives == int(brute.any(axis=1).sum())
    assert res.per_session["a"].positives == int(brute[:80].any(axis=1).sum())
    assert 38 <= res.per_session["a"].positives <= 44  # only the half that b covers
    assert res.per_session["b"].positives == 40
    assert res.per_session["b"].recall[-1] == 1.0
    assert res.per_session["b"].f1_max == pytest.approx(1.0)
    # a's uncovered half can only give false positives: precision ends near one half
    assert 0.4 < res.per_session["a"].precision[-1] < 0.6
    assert res.overall.queries == 120
    rows = res.metrics()
    assert {r["session"] for r in rows} == {None, "a", "b"}

    with pytest.raises(ValueError, match="own session"):
        evaluate_cross_session(np.zeros(120, np.int64), dist, pos, sessions)

    # the same figures from evaluate_top1 with the mask, and a plot of both conventions
    same = evaluate_top1(idx, dist, pos, pos, allowed)
    assert same.ap == pytest.approx(res.overall.ap)
    lcd = evaluate_top1(idx, dist, pos, pos, allowed, convention="tp_fn")
    assert lcd.recall[-1] >= same.recall[-1]
    curves: dict[str, PrResult | tuple[NDArray, NDArray]] = {
        "positives": same,
        "tp_fn": lcd,
        "raw": (same.precision, same.recall),
    }
    out = plot_pr_curves(curves, tmp_path / "pr.png")
    assert out.read_bytes().startswith(b"\x89PNG") and out.stat().st_size > 10_000
