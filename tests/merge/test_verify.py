"""The verify stage on a synthetic work directory: box 'city', fake descriptors, candidates."""

from __future__ import annotations

import hashlib
import itertools
import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest
from pydantic import ValidationError
from scipy.spatial.transform import Rotation

from gmld_logs.errors import StageError
from gmld_logs.geometry import se3
from gmld_logs.stages.describe import (
    KeyframeDescription,
    describe_session,
    descriptors_path,
    read_descriptions,
)
from gmld_logs.stages.verify import (
    SessionInputs,
    VerifyConfig,
    _blocks,
    candidates_path,
    load_session_inputs,
    pcm_hypotheses,
    run_verify,
    stored_key,
    verification_path,
    verify_pair,
)
from gmld_logs.stages.yaw_search import turned_method
from gmld_logs.tables import (
    matrices_from_column,
    points_column,
    points_of,
    read_table,
    transforms_column,
    write_table,
)

METHOD = "fake"
DIM = 32


def pose(t: list[float], yaw_deg: float) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("z", yaw_deg, degrees=True).as_matrix()
    T[:3, 3] = t
    return T


def city(rng: np.random.Generator, origin: tuple[float, float], n: int = 45) -> np.ndarray:
    """World points of a 'city': sparse ground plus box walls around ``origin``."""
    centres = rng.uniform(-60, 60, (n, 2)) + origin
    sizes = rng.uniform([3.0, 3.0, 4.0], [9.0, 9.0, 14.0], (n, 3))
    face_w = (sizes[:, [1, 1, 0, 0]] * sizes[:, [2]]).reshape(-1)
    m = rng.poisson(2.5 * face_w.sum())
    box, side = np.divmod(rng.choice(len(face_w), m, p=face_w / face_w.sum()), 4)
    u, v = rng.uniform(-0.5, 0.5, m), rng.uniform(0, 1, m)
    sign = np.where(side % 2 == 0, -0.5, 0.5)
    c, s = centres[box], sizes[box]
    x = np.where(side < 2, c[:, 0] + sign * s[:, 0], c[:, 0] + u * s[:, 0])
    y = np.where(side < 2, c[:, 1] + u * s[:, 1], c[:, 1] + sign * s[:, 1])
    ground = np.c_[rng.uniform(-75, 75, (int(1.0 * 150**2), 2)) + origin, np.zeros(150**2)]
    return np.concatenate([ground, np.c_[x, y, v * s[:, 2]]])


@dataclass
class Scene:
    work: Path
    truth: dict[tuple[int, int], np.ndarray]  # (keyframe_a, keyframe_b) -> true T_a_b


class FakeDescriber:
    """Returns prepared descriptions, looked up by a hash of the keyframe's points."""

    method = METHOD
    model_id = "fake-1"

    def __init__(self, table: dict[str, KeyframeDescription]) -> None:
        self.table = table

    def describe(self, points: np.ndarray) -> KeyframeDescription:
        return self.table[_hash(points)]


def _hash(points: np.ndarray) -> str:
    return hashlib.sha256(np.ascontiguousarray(points, np.float32).tobytes()).hexdigest()


def _keyframes(session: str, T_odom: np.ndarray, clouds: list[np.ndarray]) -> pa.Table:
    n = len(clouds)
    return pa.table(
        {
            "session": [session] * n,
            "keyframe": pa.array(range(n), pa.int32()),
            "stamp_ns": pa.array([10**9 * (k + 1) for k in range(n)], pa.int64()),
            "sensor_frame": ["lidar"] * n,
            "T_odom_sensor": transforms_column(T_odom),
            "num_points": pa.array([len(c) for c in clouds], pa.int32()),
            "points": points_column(clouds),
            "intensity": pa.nulls(n, pa.list_(pa.float32())),
        }
    )


def _unit(rng: np.random.Generator, n: int) -> np.ndarray:
    v = rng.normal(size=(n, DIM))
    return (v / np.linalg.norm(v, axis=1, keepdims=True)).astype(np.float32)


def build_scene(root: Path, share: float = 0.2, n_kp: int = 250) -> Scene:
    """Sessions A (4 keyframes) and B (5): B's keyframe k < 4 sees A's keyframe k from ~2 m
    away; B's keyframe 4 is in another city (an unrelated candidate of A's keyframe 0).
    B's keyframe 2 has a corrupted odometry pose (+4 m): its loop closure is geometrically
    right but inconsistent with the others. Descriptors: ``share`` of the s best pairs are
    true keypoint matches (0.15 m noise), the rest pair random points."""
    rng = np.random.default_rng(0)
    world_1, world_2 = city(rng, (0.0, 0.0)), city(rng, (500.0, 0.0))
    WA = np.stack([pose([12.0 * k, 0.0, 1.8], 3.0 * k) for k in range(4)])
    WB = np.stack(
        [pose([12.0 * k + 2.0, -1.5, 1.8], 15.0 + 3.0 * k) for k in range(4)]
        + [pose([500.0, 3.0, 1.8], 40.0)]
    )

    def scan(world: np.ndarray, W: np.ndarray) -> np.ndarray:
        near = world[np.linalg.norm(world[:, :2] - W[:2, 3], axis=1) < 35.0]
        near = near + rng.normal(0, 0.01, near.shape)
        return se3.transform_points(se3.inverse(W), near).astype(np.float32)

    clouds_a = [scan(world_1, W) for W in WA]
    clouds_b = [scan(world_1, W) for W in WB[:4]] + [scan(world_2, WB[4])]
    odom_a = se3.inverse(WA[0]) @ WA
    odom_b = se3.inverse(WB[0]) @ WB
    odom_b[2] = pose([0.0, 4.0, 0.0], 0.0) @ odom_b[2]  # odometry glitch
    truth = {(k, k): se3.inverse(WA[k]) @ WB[k] for k in range(4)}
    truth[(0, 4)] = se3.inverse(WA[0]) @ WB[4]

    descriptions: dict[str, KeyframeDescription] = {}
    vectors = [_unit(rng, n_kp) for _ in range(4)]  # A keyframe k's descriptors
    n_in = int(share * n_kp)
    eye = np.tile(np.eye(3, dtype=np.float32), (n_kp, 1, 1))
    normals = np.tile(np.array([0, 0, 1], np.float32), (n_kp, 1))
    kp_a: list[np.ndarray] = []
    for k, cloud in enumerate(clouds_a):
        kp = cloud[rng.choice(len(cloud), n_kp, replace=False)].astype(np.float64)
        # the first n_in keypoints are points B's keyframe k also sees
        W_pts = se3.transform_points(WA[k], kp[:n_in])
        vis = np.linalg.norm(W_pts[:, :2] - WB[k][:2, 3], axis=1) < 30.0
        kp[:n_in][~vis] = se3.transform_points(se3.inverse(WA[k]), WB[k][None, :3, 3])[0]
        kp_a.append(kp)
        descriptions[_hash(cloud)] = KeyframeDescription(
            kp.astype(np.float32), vectors[k], eye, normals
        )
    for k, cloud in enumerate(clouds_b):
        ka = 0 if k == 4 else k
        kp = cloud[rng.choice(len(cloud), n_kp, replace=False)].astype(np.float64)
        if k < 4:  # true matches for the first n_in, random points for the rest
            T_ba = se3.inverse(truth[(ka, k)])
            kp[:n_in] = se3.transform_points(T_ba, kp_a[ka][:n_in])
            kp[:n_in] += rng.normal(0, 0.15, (n_in, 3))
        desc = vectors[ka] + rng.normal(0, 0.01, vectors[ka].shape).astype(np.float32)
        descriptions[_hash(cloud)] = KeyframeDescription(kp.astype(np.float32), desc, eye, normals)

    work = root / "work"
    write_table("keyframes", _keyframes("A", odom_a, clouds_a), work / "keyframes" / "A.parquet")
    write_table("keyframes", _keyframes("B", odom_b, clouds_b), work / "keyframes" / "B.parquet")
    describer = FakeDescriber(descriptions)
    describe_session(work, "A", describer)
    describe_session(work, "B", describer)
    pairs = [(0, 0), (1, 1), (2, 2), (3, 3), (0, 4), (1, 0)]  # (1, 0): not selected
    cands = pa.table(
        {
            "session_a": ["A"] * len(pairs),
            "keyframe_a": pa.array([p[0] for p in pairs], pa.int32()),
            "session_b": ["B"] * len(pairs),
            "keyframe_b": pa.array([p[1] for p in pairs], pa.int32()),
            "method": [METHOD] * len(pairs),
            "model_id": ["fake-1"] * len(pairs),
            "global_distance": pa.array([np.nan] * len(pairs), pa.float32()),
            "inter_scan_distance": pa.array([0.1] * len(pairs), pa.float32()),
            "scan_context_distance": pa.array([np.nan] * len(pairs), pa.float32()),
            "selected": [True] * 5 + [False],
            "selected_by": ["gmld"] * 5 + [None],
        }
    )
    write_table("candidates", cands, candidates_path(work, "A", "B", METHOD))
    return Scene(work, truth)


@pytest.fixture(scope="module")
def scene(tmp_path_factory: pytest.TempPathFactory) -> Scene:
    return build_scene(tmp_path_factory.mktemp("verify"))


def _errors(T: np.ndarray, truth: np.ndarray) -> tuple[float, float]:
    E = se3.inverse(truth) @ T
    return float(np.linalg.norm(E[:3, 3])), float(np.degrees(se3.rotation_angle(E)))


def test_run_verify_fates_and_poses(scene: Scene) -> None:
    cfg = VerifyConfig()
    summary = run_verify(scene.work, ["B", "A"], cfg, METHOD)
    assert (summary.pairs, summary.pairs_computed, summary.candidates) == (1, 1, 5)
    out = read_table("verification", verification_path(scene.work, "A", "B", METHOD))
    rows = {
        (a, b): i
        for i, (a, b) in enumerate(
            zip(out["keyframe_a"].to_pylist(), out["keyframe_b"].to_pylist(), strict=True)
        )
    }
    assert set(rows) == {(0, 0), (1, 1), (2, 2), (3, 3), (0, 4)}  # only selected rows
    reasons = out["reason"].to_pylist()
    T = matrices_from_column(out["T_a_b"])
    for pair in [(0, 0), (1, 1), (3, 3)]:
        i = rows[pair]
        assert reasons[i] == "accepted", (pair, reasons[i])
        dt, dr = _errors(T[i], scene.truth[pair])
        assert dt < 0.05
        assert dr < 0.2
        assert out["correspondences"][i].as_py() >= 40  # the clique kept the ~50 inliers
    # right geometry, wrong odometry: rejected by PCM
    i = rows[(2, 2)]
    assert reasons[i] == "consistency"
    assert _errors(T[i], scene.truth[(2, 2)])[0] < 0.05
    # unrelated clouds: rejected before PCM, with its reason
    assert reasons[rows[(0, 4)]] in {"svd", "gicp_failed", "inlier_ratio", "gicp_error"}
    assert out["accepted"].to_pylist() == [r == "accepted" for r in reasons]
    assert summary.accepted == 3
    assert summary.reasons["consistency"] == 1
    info = matrices_from_column(out["information"], 6)[rows[(0, 0)]]
    assert np.all(np.linalg.eigvalsh(info) > 0)
    assert np.all(np.isfinite(matrices_from_column(out["T_a_b_svd"])[rows[(1, 1)]]))


def test_caching_by_key(scene: Scene) -> None:
    cfg = VerifyConfig()
    run_verify(scene.work, ["A", "B"], cfg, METHOD)
    path = verification_path(scene.work, "A", "B", METHOD)
    key = stored_key(path)
    assert key is not None
    again = run_verify(scene.work, ["A", "B"], cfg, METHOD)
    assert (again.pairs_reused, again.pairs_computed) == (1, 0)
    assert again.accepted == 3
    assert stored_key(path) == key
    other = run_verify(scene.work, ["A", "B"], cfg.model_copy(update={"pcm": False}), METHOD)
    assert (other.pairs_reused, other.pairs_computed) == (0, 1)
    assert stored_key(path) != key
    assert other.accepted == 4  # without PCM the odometry glitch goes through


def test_plain_svd_fails_where_clique_succeeds(scene: Scene) -> None:
    cands = read_table("candidates", candidates_path(scene.work, "A", "B", METHOD))
    cfg = VerifyConfig(correspondence_filter="none", pcm=False, initial_guesses=("svd",))
    a = load_session_inputs(scene.work, "A", METHOD, [0, 1], cfg)
    b = load_session_inputs(scene.work, "B", METHOD, [0, 1], cfg)
    out = verify_pair(a, b, cands.slice(0, 2), cfg)
    T_svd = matrices_from_column(out["T_a_b_svd"])
    assert out["correspondences"].to_pylist() == [cfg.s, cfg.s]
    for i, pair in enumerate([(0, 0), (1, 1)]):
        dt, dr = _errors(T_svd[i], scene.truth[pair])
        assert dt > 2.0 or dr > 5.0  # 80 % outliers ruin the plain SVD
    assert out["accepted"].to_pylist() == [False, False]


def test_missing_inputs_name_the_file(tmp_path: Path, scene: Scene) -> None:
    with pytest.raises(StageError, match=r"candidates/A__B-fake\.parquet.*gmld merge"):
        run_verify(tmp_path, ["A", "B"], VerifyConfig(), METHOD)
    with pytest.raises(StageError, match=r"descriptors/A-other\.parquet"):
        load_session_inputs(scene.work, "A", "other", [0], VerifyConfig())
    with pytest.raises(StageError, match=r"keyframes/C\.parquet.*gmld ingest"):
        load_session_inputs(scene.work, "C", METHOD, [0], VerifyConfig())


def test_config_forbids_unknown_keys() -> None:
    with pytest.raises(ValidationError):
        VerifyConfig(min_inlier_rato=0.3)  # type: ignore[call-arg]
    with pytest.raises(ValidationError):
        VerifyConfig(correspondence_filter="ransac")


def test_empty_selection_and_progress(scene: Scene) -> None:
    cands = read_table("candidates", candidates_path(scene.work, "A", "B", METHOD))
    cfg = VerifyConfig()
    a = load_session_inputs(scene.work, "A", METHOD, [], cfg)
    b = load_session_inputs(scene.work, "B", METHOD, [], cfg)
    out = verify_pair(a, b, cands.slice(5, 1), cfg)  # the one unselected row
    assert out.num_rows == 0
    assert (
        out.schema.names
        == read_table("verification", verification_path(scene.work, "A", "B", METHOD)).schema.names
    )
    seen: list[tuple[int, int]] = []
    run_verify(
        scene.work,
        ["A", "B"],
        cfg.model_copy(update={"max_iterations": 31}),
        METHOD,
        lambda n, total: seen.append((n, total)),
    )
    assert seen[-1] == (5, 5)
    assert len(seen) == 5


def test_intra_session_pairs(tmp_path: Path, scene: Scene) -> None:
    work = tmp_path / "work"
    shutil.copytree(scene.work, work)
    cands = read_table("candidates", candidates_path(work, "A", "B", METHOD)).slice(0, 2)
    intra = cands.set_column(2, "session_b", pa.array(["A", "A"])).set_column(
        3, "keyframe_b", pa.array([1, 2], pa.int32())
    )
    write_table("candidates", intra, candidates_path(work, "A", "A", METHOD))
    none = read_table("candidates", candidates_path(work, "A", "B", METHOD)).slice(5, 1)
    write_table("candidates", none, candidates_path(work, "B", "B", METHOD))  # none selected
    summary = run_verify(work, ["A", "B"], VerifyConfig(), METHOD, intra_session=True)
    assert (summary.pairs, summary.candidates) == (3, 7)
    out = read_table("verification", verification_path(work, "A", "A", METHOD))
    assert out["keyframe_b"].to_pylist() == [1, 2]
    assert not any(out["accepted"].to_pylist())  # unrelated descriptors: nothing to find


def test_coarse_stage_keeps_the_fine_result(scene: Scene) -> None:
    """The coarse GICP only rejects early: accepted poses equal those of the fine-only path."""
    cands = read_table("candidates", candidates_path(scene.work, "A", "B", METHOD))
    fates = {}
    for coarse in (1.0, None):
        cfg = VerifyConfig(coarse_voxel=coarse, pcm=False, initial_guesses=("svd",))
        a = load_session_inputs(scene.work, "A", METHOD, range(4), cfg)
        b = load_session_inputs(scene.work, "B", METHOD, range(5), cfg)
        out = verify_pair(a, b, cands, cfg)
        fates[coarse] = (out["reason"].to_pylist(), matrices_from_column(out["T_a_b"]))
    (with_coarse, T_c), (fine_only, T_f) = fates[1.0], fates[None]
    assert with_coarse.count("accepted") == fine_only.count("accepted") == 4
    for i, reason in enumerate(fine_only):
        if reason == "accepted":
            assert with_coarse[i] == "accepted"
            dt, dr = _errors(T_c[i], T_f[i])
            assert dt < 0.01 and dr < 0.05


def test_coarse_stage_rejects_a_hopeless_start(scene: Scene) -> None:
    """A candidate the coarse GICP cannot align is rejected before the fine GICP runs."""
    cfg = VerifyConfig(coarse_min_inlier_ratio=1.0)  # nothing passes the coarse gate
    summary = run_verify(scene.work, ["A", "B"], cfg.model_copy(update={"pcm": False}), METHOD)
    assert summary.accepted == 0
    out = read_table("verification", verification_path(scene.work, "A", "B", METHOD))
    assert set(out["reason"].to_pylist()) <= {"svd", "gicp_failed", "distance", "inlier_ratio"}
    assert "inlier_ratio" in out["reason"].to_pylist()


def test_scan_context_guess_registers_without_descriptor_matches(tmp_path: Path) -> None:
    """Descriptors that match nothing (no true correspondence among the s best): the SVD start
    fails, the Scan Context yaw start registers the true revisits; the unrelated pair stays
    rejected, and with the SVD start alone nothing is accepted."""
    hopeless = build_scene(tmp_path, share=0.0)
    cands = read_table("candidates", candidates_path(hopeless.work, "A", "B", METHOD))
    fates = {}
    for guesses in (("svd", "scan_context"), ("svd",)):
        cfg = VerifyConfig(pcm=False, initial_guesses=guesses)
        a = load_session_inputs(hopeless.work, "A", METHOD, range(4), cfg)
        b = load_session_inputs(hopeless.work, "B", METHOD, range(5), cfg)
        out = verify_pair(a, b, cands, cfg)
        fates[guesses] = out
    both, svd_only = fates[("svd", "scan_context")], fates[("svd",)]
    assert not any(svd_only["accepted"].to_pylist())
    assert set(svd_only["initial_guess"].to_pylist()) == {"svd"}
    pairs = list(zip(both["keyframe_a"].to_pylist(), both["keyframe_b"].to_pylist(), strict=True))
    T = matrices_from_column(both["T_a_b"])
    for i, pair in enumerate(pairs):
        if pair == (0, 4):  # another city
            assert not both["accepted"][i].as_py()
            continue
        assert both["reason"][i].as_py() == "accepted", pair
        assert both["initial_guess"][i].as_py() == "scan_context"
        dt, dr = _errors(T[i], hopeless.truth[pair])
        assert dt < 0.05 and dr < 0.2


def test_blocks_bound_the_keyframes_held() -> None:
    ka = np.array([0, 0, 1, 2, 3, 3, 4, 5])
    kb = np.array([7, 8, 7, 9, 1, 2, 3, 3])
    blocks = _blocks(ka, kb, False, 4)
    assert blocks[0][0] == 0 and blocks[-1][1] == len(ka)
    assert all(hi == lo2 for (_, hi), (lo2, _) in itertools.pairwise(blocks))
    for lo, hi in blocks:
        assert len(set(ka[lo:hi])) + len(set(kb[lo:hi])) <= 4
    assert _blocks(ka, kb, False, 1) == [(i, i + 1) for i in range(len(ka))]  # one row fits
    intra = _blocks(np.array([0, 1, 1]), np.array([1, 2, 3]), True, 3)
    assert intra == [(0, 2), (2, 3)]  # keyframes {0, 1, 2}, then {1, 3}


def test_small_blocks_give_the_same_verification(scene: Scene) -> None:
    """Holding two keyframes at a time changes memory, not results (nor the cache key)."""
    whole = run_verify(scene.work, ["A", "B"], VerifyConfig(), METHOD)
    path = verification_path(scene.work, "A", "B", METHOD)
    first = read_table("verification", path)
    key = stored_key(path)
    path.unlink()
    small = run_verify(scene.work, ["A", "B"], VerifyConfig(max_loaded_keyframes=2), METHOD)
    again = read_table("verification", path)
    assert stored_key(path) == key
    assert (small.accepted, small.reasons) == (whole.accepted, whole.reasons)
    assert again["reason"].to_pylist() == first["reason"].to_pylist()
    np.testing.assert_allclose(
        matrices_from_column(again["T_a_b"]), matrices_from_column(first["T_a_b"]), atol=1e-9
    )


class _TableDescriber:
    """A fixed description per keyframe cloud (by hash), under any method name."""

    def __init__(self, method: str, table: dict[str, KeyframeDescription]) -> None:
        self.method, self.model_id, self.table = method, "fake-1|turned", table

    def describe(self, points: np.ndarray) -> KeyframeDescription:
        return self.table[_hash(points)]


def test_yaw_hypotheses_start_from_the_hypothesis_that_matches(tmp_path: Path) -> None:
    """Plain descriptions that match nothing, and among B's further yaw hypotheses one whose
    descriptors match: with ``yaw_hypotheses`` the svd start registers the true revisits (and
    only from that hypothesis); without it, nothing is accepted; missing tables are named."""
    good = build_scene(tmp_path / "good", share=0.3)
    hopeless = build_scene(tmp_path / "hopeless", share=0.0)  # the same clouds (same seed)
    count, right = 4, 2
    cfg = VerifyConfig(pcm=False, initial_guesses=("svd",), yaw_hypotheses=count)
    with pytest.raises(StageError, match=r"fake-yaw1of4\.parquet: no such descriptors table"):
        load_session_inputs(hopeless.work, "B", METHOD, range(5), cfg)
    for session in ("A", "B"):
        kf = read_table("keyframes", hopeless.work / "keyframes" / f"{session}.parquet")
        hashes = [_hash(points_of(p)) for p in kf["points"]]
        for h in range(1, count):
            source = good if (h == right and session == "B") else hopeless
            found = dict(read_descriptions(descriptors_path(source.work, session, METHOD)))
            table = {hashes[k]: found[k] for k in range(len(hashes))}
            describe_session(
                hopeless.work, session, _TableDescriber(turned_method(METHOD, h, count), table)
            )
    cands = read_table("candidates", candidates_path(hopeless.work, "A", "B", METHOD))
    fates = {}
    for k in (1, count):
        c = cfg.model_copy(update={"yaw_hypotheses": k})
        a = load_session_inputs(hopeless.work, "A", METHOD, range(4), c)
        b = load_session_inputs(hopeless.work, "B", METHOD, range(5), c)
        assert len(b.turned) == (5 if k > 1 else 0)
        fates[k] = verify_pair(a, b, cands, c)
    assert not any(fates[1]["accepted"].to_pylist())
    out = fates[count]
    T = matrices_from_column(out["T_a_b"])
    pairs = list(zip(out["keyframe_a"].to_pylist(), out["keyframe_b"].to_pylist(), strict=True))
    for i, pair in enumerate(pairs):
        if pair == (0, 4):  # another city
            assert not out["accepted"][i].as_py()
            continue
        assert out["reason"][i].as_py() == "accepted", pair
        dt, dr = _errors(T[i], hopeless.truth[pair])
        assert dt < 0.05 and dr < 0.2


def test_pcm_hypotheses_rank_the_consistent_sets_of_a_pair() -> None:
    """Loop closures at two placements of b (the truth and 40 m along x): two sets, the larger
    first; a lone outlier joins neither when sets need two members."""
    n = 30
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, 0, 3] = 2.0 * np.arange(n)
    path = 2.0 * np.arange(n, dtype=np.float64)
    a = SessionInputs("A", np.arange(n), T, path, {}, {})
    b = SessionInputs("B", np.arange(n), T.copy(), path, {}, {})
    shift = np.eye(4)
    shift[0, 3] = 40.0
    true_k = np.arange(0, 12)
    alias_k = np.arange(15, 22)
    Z_true = np.tile(np.eye(4), (len(true_k), 1, 1))  # b's keyframe k is a's keyframe k
    Z_alias = np.stack([se3.inverse(T[k]) @ shift @ T[k] for k in alias_k])
    odd = np.eye(4)
    odd[1, 3] = 9.0
    Z = np.concatenate([Z_true, Z_alias, odd[None]])
    ka = np.concatenate([true_k, alias_k, [25]])
    cfg = VerifyConfig(pcm_min_clique=2, pcm_hypotheses=3)
    rank = pcm_hypotheses(a, b, ka, ka.copy(), Z, None, cfg)
    assert rank.tolist() == [0] * len(true_k) + [1] * len(alias_k) + [-1]
    one = pcm_hypotheses(a, b, ka, ka.copy(), Z, None, cfg.model_copy(update={"pcm_hypotheses": 1}))
    assert one.tolist() == [0] * len(true_k) + [-1] * (len(alias_k) + 1)
