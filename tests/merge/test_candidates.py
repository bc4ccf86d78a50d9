"""The candidates stage: exact inter-scan distances, prefilter, selection, per-pair file cache."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from numpy.typing import NDArray

from gmld_logs.errors import StageError
from gmld_logs.stages.candidates import (
    KEY_META,
    CandidatesConfig,
    candidates_for_pair,
    candidates_path,
    prefilter_pairs,
    read_candidates,
    run_candidates,
    select_candidates,
)
from gmld_logs.stages.describe import descriptors_path
from gmld_logs.tables import points_column, read_table, write_table

Desc = NDArray[np.float32]
DIM = 32


def _lists(arrays: list[NDArray[np.float32]], width: int | None) -> pa.ListArray:
    rows = [len(a) for a in arrays]
    offsets = pa.array(np.concatenate([[0], np.cumsum(rows)]).astype(np.int32))
    flat = np.concatenate([a.reshape(-1) for a in arrays]).astype(np.float32)
    child = pa.array(flat) if width is None else pa.FixedSizeListArray.from_arrays(flat, width)
    return pa.ListArray.from_arrays(offsets, child)


def write_descriptors(
    work: Path,
    session: str,
    descs: list[Desc],
    *,
    model_id: str = "m1",
    method: str = "gmld",
) -> Path:
    """A descriptors table as `gmld describe` writes it (keypoints etc. are placeholders)."""
    n = [len(d) for d in descs]
    zeros = [np.zeros((k, 3), np.float32) for k in n]
    table = pa.table(
        {
            "session": [session] * len(n),
            "keyframe": pa.array(np.arange(len(n)), pa.int32()),
            "stamp_ns": pa.array(np.arange(len(n)) * 10**8, pa.int64()),
            "method": [method] * len(n),
            "model_id": [model_id] * len(n),
            "num_keypoints": pa.array(n, pa.int32()),
            "descriptor_dim": pa.array([descs[0].shape[1]] * len(n), pa.int32()),
            "keypoints": points_column(zeros),
            "descriptors": _lists([d.reshape(-1) for d in descs], None),
            "covariances": _lists([np.tile(np.eye(3).reshape(-1), (k, 1)) for k in n], 9),
            "normals": points_column(zeros),
        }
    )
    path = descriptors_path(work, session, method)
    write_table("descriptors", table, path)
    return path


def unit(x: NDArray[np.float64]) -> Desc:
    return (x / np.linalg.norm(x, axis=-1, keepdims=True)).astype(np.float32)


def random_keyframes(
    rng: np.random.Generator, count: int, lo: int = 150, hi: int = 260
) -> list[Desc]:
    return [unit(rng.standard_normal((int(rng.integers(lo, hi)), DIM))) for _ in range(count)]


def revisit(rng: np.random.Generator, source: Desc, noise: float = 0.08) -> Desc:
    """Another view of the same place: 70 % of the keypoints again (noisy), plus new ones."""
    keep = source[rng.permutation(len(source))[: int(0.7 * len(source))]]
    extra = rng.standard_normal((len(source) - len(keep), DIM))
    return unit(np.concatenate([keep + noise * rng.standard_normal(keep.shape), extra]))


def brute_force(f: Desc, g: Desc, s: int) -> float:
    d = np.linalg.norm(f[:, None].astype(np.float64) - g[None].astype(np.float64), axis=-1)
    return float(np.sort(d.reshape(-1))[:s].mean())


PLANTED = {(1, 2), (4, 0), (6, 5)}  # (keyframe of a, keyframe of b)


@pytest.fixture
def planted(tmp_path: Path) -> tuple[Path, list[Desc], list[Desc]]:
    rng = np.random.default_rng(7)
    a = random_keyframes(rng, 8)
    b = random_keyframes(rng, 7)
    for i, j in PLANTED:
        b[j] = revisit(rng, a[i])
    write_descriptors(tmp_path, "sa", a)
    write_descriptors(tmp_path, "sb", b)
    return tmp_path, a, b


def pairs_of(table: pa.Table, column: str | None = None) -> set[tuple[int, int]]:
    rows = table.filter(table[column]) if column else table
    return set(zip(rows["keyframe_a"].to_pylist(), rows["keyframe_b"].to_pylist(), strict=True))


def distances(table: pa.Table) -> dict[tuple[int, int], float]:
    keys = zip(table["keyframe_a"].to_pylist(), table["keyframe_b"].to_pylist(), strict=True)
    return dict(zip(keys, table["inter_scan_distance"].to_pylist(), strict=True))


CFG = CandidatesConfig(
    s=64,
    threshold=0.8,
    prefilter="global",
    top_k=2,
    batch_pairs=3,
    block_keyframes=3,
    scan_context_select=False,  # these sessions have descriptors but no clouds
)


def test_planted_matches_are_found_and_selected(planted: tuple[Path, list, list]) -> None:
    work, _, _ = planted
    table = candidates_for_pair(work, "sa", "sb", CFG)
    assert pairs_of(table, "selected") == PLANTED
    dist = distances(table)
    planted_d = [d for p, d in dist.items() if p in PLANTED]
    others = [d for p, d in dist.items() if p not in PLANTED]
    assert max(planted_d) < 0.6  # real separation, not luck
    assert min(others) > CFG.threshold
    assert table["method"].unique().to_pylist() == ["gmld"]
    assert table["model_id"].unique().to_pylist() == ["m1"]
    assert np.isfinite(table["global_distance"].to_numpy()).all()


def test_distance_equals_brute_force(tmp_path: Path) -> None:
    rng = np.random.default_rng(3)
    # mixed sizes: padding, a keyframe with fewer than s keypoints, one smaller than s overall
    a = [*random_keyframes(rng, 4, 100, 400), unit(rng.standard_normal((40, DIM)))]
    b = [*random_keyframes(rng, 3, 280, 300), unit(rng.standard_normal((3, DIM)))]
    b[1] = revisit(rng, a[2])
    write_descriptors(tmp_path, "a", a)
    write_descriptors(tmp_path, "b", b)
    for dtype in ("bfloat16", "float32"):
        cfg = CandidatesConfig(
            prefilter="exhaustive",
            batch_pairs=3,
            block_keyframes=2,
            matmul_dtype=dtype,
            scan_context_select=False,
        )
        table = candidates_for_pair(tmp_path, "a", "b", cfg)
        assert table.num_rows == len(a) * len(b)
        assert np.isnan(table["global_distance"].to_numpy(zero_copy_only=False)).all()
        got = table["inter_scan_distance"].to_numpy()
        want = [
            brute_force(a[i], b[j], cfg.s)
            for i, j in zip(
                table["keyframe_a"].to_pylist(), table["keyframe_b"].to_pylist(), strict=True
            )
        ]
        np.testing.assert_allclose(got, want, rtol=0, atol=2e-6)


def test_general_path_for_unnormalised_descriptors(tmp_path: Path) -> None:
    rng = np.random.default_rng(4)
    a = [
        np.abs(rng.standard_normal((int(rng.integers(120, 200)), 33))).astype(np.float32) * 20
        for _ in range(3)
    ]
    b = [np.abs(rng.standard_normal((150, 33))).astype(np.float32) * 20 for _ in range(3)]
    write_descriptors(tmp_path, "a", a, method="fpfh")
    write_descriptors(tmp_path, "b", b, method="fpfh")
    cfg = CandidatesConfig(
        method="fpfh", s=100, prefilter="exhaustive", threshold=100.0, scan_context_select=False
    )
    table = candidates_for_pair(tmp_path, "b", "a", cfg)  # sessions come out sorted
    assert table["session_a"][0].as_py() == "a"
    got = table["inter_scan_distance"].to_numpy()
    want = [
        brute_force(a[i], b[j], 100)
        for i, j in zip(
            table["keyframe_a"].to_pylist(), table["keyframe_b"].to_pylist(), strict=True
        )
    ]
    np.testing.assert_allclose(got, want, rtol=1e-6)


def test_near_identical_descriptors_stay_exact(tmp_path: Path) -> None:
    # collapsed descriptors: bfloat16 cannot order the entries, the float32/float64 paths must
    rng = np.random.default_rng(6)
    base = rng.standard_normal(DIM)
    a = [unit(base + 0.01 * rng.standard_normal((300, DIM))) for _ in range(2)]
    b = [unit(base + 0.01 * rng.standard_normal((290, DIM))) for _ in range(2)]
    write_descriptors(tmp_path, "a", a)
    write_descriptors(tmp_path, "b", b)
    cfg = CandidatesConfig(s=64, prefilter="exhaustive", scan_context_select=False)
    table = candidates_for_pair(tmp_path, "a", "b", cfg)
    want = [brute_force(a[i], b[j], 64) for i in range(2) for j in range(2)]
    np.testing.assert_allclose(table["inter_scan_distance"].to_numpy(), want, rtol=0, atol=2e-6)


def test_prefilter_with_large_top_k_equals_exhaustive(planted: tuple[Path, list, list]) -> None:
    work, a, b = planted
    ex = candidates_for_pair(work, "sa", "sb", CFG.model_copy(update={"prefilter": "exhaustive"}))
    pf = candidates_for_pair(work, "sa", "sb", CFG.model_copy(update={"top_k": 50}))
    assert pf.num_rows == ex.num_rows == len(a) * len(b)
    for col in ("keyframe_a", "keyframe_b", "inter_scan_distance", "selected"):
        assert pf[col].to_pylist() == ex[col].to_pylist()
    small = candidates_for_pair(work, "sa", "sb", CFG.model_copy(update={"top_k": 1}))
    assert small.num_rows < ex.num_rows  # a real prefilter ...
    assert pairs_of(small, "selected") >= PLANTED  # ... that keeps the planted matches here


def test_selection_rule() -> None:
    # keyframes a0, a1 (nodes 0, 1) and b0, b1 (nodes 2, 3)
    na = np.array([0, 0, 1, 1])
    nb = np.array([2, 3, 2, 3])
    d = np.array([0.3, 0.5, 0.4, 0.9])
    # a0-b0 best of a0 and b0; a0-b1 best of b1; a1-b0 best of a1 (0.4 < 0.9); a1-b1 best of none
    assert select_candidates(na, nb, d, 1.0).tolist() == [True, True, True, False]
    assert select_candidates(na, nb, d, 0.45).tolist() == [True, False, True, False]


def test_intra_session_pairs_keep_the_index_gap(tmp_path: Path) -> None:
    rng = np.random.default_rng(5)
    a = random_keyframes(rng, 12)
    a[10] = revisit(rng, a[1])
    write_descriptors(tmp_path, "s", a)
    cfg = CFG.model_copy(update={"intra_session": True, "min_index_gap": 5, "top_k": 3})
    table = candidates_for_pair(tmp_path, "s", "s", cfg)
    ka, kb = table["keyframe_a"].to_numpy(), table["keyframe_b"].to_numpy()
    assert table.num_rows > 0
    assert (kb - ka >= 5).all()
    assert pairs_of(table, "selected") == {(1, 10)}
    ex = candidates_for_pair(tmp_path, "s", "s", cfg.model_copy(update={"prefilter": "exhaustive"}))
    assert ex.num_rows == sum(1 for i in range(12) for j in range(12) if j - i >= 5)


def _mtime(path: Path) -> int:
    return path.stat().st_mtime_ns


def test_cache_reuse_recompute_and_new_session(planted: tuple[Path, list, list]) -> None:
    work, a, _ = planted
    first = run_candidates(work, ["sb", "sa"], CFG)
    path_ab = candidates_path(work, "sa", "sb", "gmld")
    assert first.computed == [("sa", "sb")] and first.reused == []
    assert first.selected == len(PLANTED)
    assert KEY_META in pq.read_schema(path_ab).metadata
    stamp = _mtime(path_ab)

    again = run_candidates(work, ["sa", "sb"], CFG)
    assert again.reused == [("sa", "sb")] and again.computed == []
    assert _mtime(path_ab) == stamp

    # a third session: the existing pair's file is reused, the two new pairs computed
    rng = np.random.default_rng(11)
    c = random_keyframes(rng, 4)
    c[2] = revisit(rng, a[3])
    write_descriptors(work, "sc", c)
    third = run_candidates(work, ["sa", "sb", "sc"], CFG)
    assert third.reused == [("sa", "sb")]
    assert third.computed == [("sa", "sc"), ("sb", "sc")]
    assert _mtime(path_ab) == stamp
    assert (3, 2) in pairs_of(
        read_table("candidates", candidates_path(work, "sa", "sc", "gmld")), "selected"
    )

    # new descriptors for sc (one keyframe lost keypoints): only its pairs are recomputed
    c[0] = c[0][:100]
    write_descriptors(work, "sc", c)
    changed = run_candidates(work, ["sa", "sb", "sc"], CFG)
    assert changed.computed == [("sa", "sc"), ("sb", "sc")]
    assert changed.reused == [("sa", "sb")]

    # a distance-relevant option recomputes; a new threshold only re-selects
    assert run_candidates(work, ["sa", "sb"], CFG.model_copy(update={"s": 32})).computed
    low = run_candidates(work, ["sa", "sb"], CFG.model_copy(update={"s": 32, "threshold": 0.01}))
    assert [p.status for p in low.pairs] == ["reselected"]
    assert low.selected == 0
    assert read_table("candidates", path_ab)["selected"].to_pylist() == [False] * low.rows

    # performance-only options do not change the key
    fast = CFG.model_copy(
        update={"s": 32, "threshold": 0.01, "batch_pairs": 1, "block_keyframes": 64}
    )
    assert run_candidates(work, ["sa", "sb"], fast).reused == [("sa", "sb")]


def test_read_candidates_concatenates_selected_rows(planted: tuple[Path, list, list]) -> None:
    work, _, _ = planted
    run_candidates(work, ["sa", "sb"], CFG)
    table = read_candidates(work, ["sa", "sb"], "gmld")
    assert pairs_of(table) == PLANTED
    assert table["selected"].to_pylist() == [True] * len(PLANTED)
    assert read_candidates(work, ["sa"], "gmld").num_rows == 0  # no pair
    with pytest.raises(StageError, match="no candidates for sessions sa and sc"):
        write_descriptors(work, "sc", random_keyframes(np.random.default_rng(1), 2))
        read_candidates(work, ["sa", "sb", "sc"], "gmld")


def test_missing_descriptors_is_a_stage_error(planted: tuple[Path, list, list]) -> None:
    work, _, _ = planted
    missing = descriptors_path(work, "nope", "gmld")
    with pytest.raises(StageError, match=rf"{missing}.*run `gmld describe {work}`"):
        run_candidates(work, ["sa", "nope"], CFG)
    with pytest.raises(StageError, match="run `gmld describe"):
        candidates_for_pair(work, "sa", "sb", CFG.model_copy(update={"method": "fpfh"}))


def test_sessions_by_different_models_are_refused(planted: tuple[Path, list, list]) -> None:
    work, a, _ = planted
    write_descriptors(work, "sc", a[:2], model_id="m2")
    with pytest.raises(StageError, match="one model"):
        run_candidates(work, ["sa", "sc"], CFG)


def _scene(rng: np.random.Generator, n_boxes: int = 25) -> NDArray[np.float32]:
    """A LiDAR-like cloud: ground plus boxes of random heights around the sensor."""
    ground = np.c_[rng.uniform(-60, 60, (4000, 2)), np.full(4000, -1.7)]
    boxes = []
    for _ in range(n_boxes):
        c, h = rng.uniform(-50, 50, 2), rng.uniform(1, 15)
        boxes.append(np.c_[c + rng.uniform(-3, 3, (300, 2)), rng.uniform(-1.7, h, 300)])
    return np.concatenate([ground, *boxes]).astype(np.float32)


def _write_clouds(work: Path, session: str, clouds: list[NDArray[np.float32]]) -> None:
    n = len(clouds)
    eye = np.tile(np.eye(4).reshape(-1), (n, 1))
    table = pa.table(
        {
            "session": [session] * n,
            "keyframe": pa.array(range(n), pa.int32()),
            "stamp_ns": pa.array([10**9 * (k + 1) for k in range(n)], pa.int64()),
            "sensor_frame": ["lidar"] * n,
            "T_odom_sensor": pa.array(list(eye), pa.list_(pa.float64(), 16)),
            "num_points": pa.array([len(c) for c in clouds], pa.int32()),
            "points": points_column(clouds),
            "intensity": pa.nulls(n, pa.list_(pa.float32())),
        }
    )
    write_table("keyframes", table, work / "keyframes" / f"{session}.parquet")


def test_scan_context_prefilter_retrieves_by_the_clouds(
    planted: tuple[Path, list[Desc], list[Desc]],
) -> None:
    """Planted revisits share a (yawed) cloud: the ring-key prefilter retrieves them first."""
    work, _, _ = planted
    rng = np.random.default_rng(3)
    clouds_a = [_scene(rng) for _ in range(8)]
    clouds_b = [_scene(rng) for _ in range(7)]
    for i, j in PLANTED:
        c, s = np.cos(1.1), np.sin(1.1)
        clouds_b[j] = clouds_a[i] @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]], np.float32).T
    _write_clouds(work, "sa", clouds_a)
    _write_clouds(work, "sb", clouds_b)
    cfg = CFG.model_copy(update={"prefilter": "scan_context", "top_k": 1})
    ka, kb, _ = prefilter_pairs(work, "sa", "sb", cfg)
    assert set(zip(ka.tolist(), kb.tolist(), strict=True)) >= PLANTED
    table = candidates_for_pair(work, "sa", "sb", cfg)
    assert pairs_of(table, "selected") >= PLANTED


def test_scan_context_prefilter_needs_the_keyframes_table(
    planted: tuple[Path, list[Desc], list[Desc]],
) -> None:
    work, _, _ = planted
    cfg = CFG.model_copy(update={"prefilter": "scan_context"})
    with pytest.raises(StageError, match=r"keyframes/s[ab]\.parquet.*gmld ingest"):
        candidates_for_pair(work, "sa", "sb", cfg)


def test_scan_context_selection_finds_cloud_revisits(tmp_path: Path) -> None:
    """Descriptors that match nothing, clouds with planted (yawed) revisits: the paper's rule
    selects nothing below its threshold, the Scan Context rule selects the revisits; a new
    Scan Context threshold only re-selects."""
    rng = np.random.default_rng(8)
    write_descriptors(tmp_path, "sa", random_keyframes(rng, 8))
    write_descriptors(tmp_path, "sb", random_keyframes(rng, 7))
    clouds_a = [_scene(rng) for _ in range(8)]
    clouds_b = [_scene(rng) for _ in range(7)]
    for i, j in PLANTED:
        c, s = np.cos(0.7), np.sin(0.7)
        clouds_b[j] = clouds_a[i] @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]], np.float32).T
    _write_clouds(tmp_path, "sa", clouds_a)
    _write_clouds(tmp_path, "sb", clouds_b)
    cfg = CFG.model_copy(
        update={
            "prefilter": "exhaustive",
            "threshold": 0.3,
            "scan_context_select": True,
            "scan_context_threshold": 0.2,
        }
    )
    table = candidates_for_pair(tmp_path, "sa", "sb", cfg)
    by = dict(
        zip(
            zip(table["keyframe_a"].to_pylist(), table["keyframe_b"].to_pylist(), strict=True),
            table["selected_by"].to_pylist(),
            strict=True,
        )
    )
    assert {p for p, b in by.items() if b is not None} == PLANTED
    assert {by[p] for p in PLANTED} == {"scan_context"}
    sc = dict(zip(by, table["scan_context_distance"].to_pylist(), strict=True))
    assert max(sc[p] for p in PLANTED) < 0.5 * min(d for p, d in sc.items() if p not in PLANTED)
    run_candidates(tmp_path, ["sa", "sb"], cfg)
    strict = run_candidates(
        tmp_path, ["sa", "sb"], cfg.model_copy(update={"scan_context_threshold": 0.01})
    )
    assert [p.status for p in strict.pairs] == ["reselected"]
    assert strict.selected == 0
    off = candidates_for_pair(
        tmp_path, "sa", "sb", cfg.model_copy(update={"scan_context_select": False})
    )
    assert not any(off["selected"].to_pylist())
    assert np.isnan(off["scan_context_distance"].to_numpy(zero_copy_only=False)).all()
