"""Registration from descriptors alone (SVD on the s = 256 best correspondences, no GICP).

Usage: .venv/bin/python tools/eval_registration.py [--model PATH] [--sim data/val] [--balm DIR]
       [--real PATH ...] [--real-min-distance 10]
       [--max-pairs 200] [--methods gmld,fpfh,fpfh-ransac,kiss-matcher] [--crop-radius 40]
       [--noise SIGMA] [--pairs-out PAIRS.parquet]
       [--orient sensor|random-yaw|true-yaw|true-level|true-world] [--yaws K] [--yaw-average K]
Pairs: all keyframe pairs within 5 m in the ground truth (inter-session, plus intra-session
revisits at least 30 keyframes apart). `--real` takes raw real recordings (clouds only; default
the recordings of ../shared/data/real_scans, none when absent): their pairs are the scans at
least `--real-min-distance` apart, with KISS-ICP odometry refined by GICP as the reference
(tools/real_scan_pairs.py; not available with `--orient`). Prints recall (RE < 5 deg and
TE < 2 m), mean TE and RE of the recalled pairs, per data set and method, as a Markdown table.
Two estimators per descriptor method (gmld, fpfh): `svd` is the paper's (SVD on all s best
correspondences), `svd+clique` first keeps the maximum clique of length-consistent
correspondences (the verify stage's coarse pose, still no GICP). The inlier ratio is the share
of the s best correspondences within 0.6 m under the true pose. The global registrations
`fpfh-ransac` (open3d) and `kiss-matcher` (KISS-Matcher) take the clouds as logged (no crop),
estimator `global`; their time is their whole call.
`--sim` takes data roots: simulated ones (tools/make_training_data.py) or roots of your own logs
(tools/make_log_training_data.py); `--balm none` leaves out the real BALM pairs.
`--pairs-out` also writes each pair's errors, so that two files' runs on the same pairs can be
compared pair by pair (tools/compare_registrations.py). `--orient` turns every cloud about its
sensor before describing it, a diagnostic of how far the descriptors depend on the clouds'
orientation: by a random yaw, or (reading the ground truth, so never a method) to the world's
heading, level, or both (`true-world`: every cloud in the world's axes). `--yaws K` is a
method, not a diagnostic: each pair's source cloud is described at K headings about its sensor,
and each estimator keeps the hypothesis its own consensus prefers (svd: the most of the s
correspondences within 0.6 m under its pose; svd+clique: the largest clique), never reading the
ground truth (gmld_logs/stages/yaw_search.py). `--yaw-average K` is a method too: every cloud
(source and target) is described at K headings and each keypoint of the cloud as logged takes
the mean of its descriptors over them (`describe.yaw_average`); one pose per estimator.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import polars as pl
import torch
from real_scan_pairs import recording_pairs
from scipy.spatial.transform import Rotation

from gmld_logs.baselines.fpfh_ransac import fpfh_ransac
from gmld_logs.baselines.kiss_matcher import kiss_matcher
from gmld_logs.errors import StageError
from gmld_logs.geometry.se3 import rotation_angle
from gmld_logs.ingest.session import ingest_log
from gmld_logs.model.data_roots import TRUTH_FILES, find_roots, root_keyframes, truth_file
from gmld_logs.model.describer import GmldDescriber
from gmld_logs.model.pairs import (
    BALM_SESSIONS,
    attach_ground_truth,
    clouds_of,
    load_ground_truth,
    load_keyframes,
    mine_pairs,
    transforms_of,
)
from gmld_logs.model.registration import correspondence_inlier_ratio
from gmld_logs.model.train import registration_errors
from gmld_logs.stages.describe import Describer, KeyframeDescription
from gmld_logs.stages.fpfh import FpfhDescriber
from gmld_logs.stages.verify import VerifyConfig, coarse_over_yaws
from gmld_logs.stages.yaw_search import (
    averaged_over_yaws,
    correspondences_per_yaw,
    describe_at_yaws,
    svd_over_yaws,
)
from gmld_logs.tables import atomic_path, points_column, transforms_column

ROOT = Path(__file__).resolve().parents[1]
RECALL_RE_DEG, RECALL_TE_M = 5.0, 2.0  # a pair registers below both
ORIENTATIONS = ("sensor", "random-yaw", "true-yaw", "true-level", "true-world")
DESCRIPTORS = ("gmld", "fpfh")
GlobalRegistration = Callable[[np.ndarray, np.ndarray], np.ndarray]


def _fpfh_ransac(source: np.ndarray, target: np.ndarray) -> np.ndarray:
    return fpfh_ransac(source, target)[0]


def _kiss_matcher(source: np.ndarray, target: np.ndarray) -> np.ndarray:
    return kiss_matcher(source, target).T_b_a


#: Global registrations of a source cloud onto a target cloud: ``T_target_source``, NaN failed.
GLOBAL: dict[str, GlobalRegistration] = {
    "fpfh-ransac": _fpfh_ransac,
    "kiss-matcher": _kiss_matcher,
}


def data_sets(sim: list[Path], balm: Path | None) -> list[tuple[str, pl.DataFrame]]:
    """(name, keyframes with T_world_sensor) per data set."""
    out = []
    for root in find_roots(sim) if sim else []:
        simulated = truth_file(root) == root / TRUTH_FILES[0]
        out.append((f"sim {root.name}" if simulated else root.name, root_keyframes(root)))
    if balm is not None:
        work = Path(tempfile.mkdtemp(prefix="gmld-eval-balm-"))
        ingest_log(balm / "session_a.mcap", work)
        ingest_log(balm / "session_b", work)
        keyframes = attach_ground_truth(
            load_keyframes(work), load_ground_truth(balm / "ground_truth.csv", BALM_SESSIONS)
        )
        out.append(("BALM (real)", keyframes))
    return out


def add_data_options(parser: argparse.ArgumentParser, max_pairs: int) -> None:
    """``--sim``, ``--balm`` and ``--max-pairs``, shared by the tools that use these pairs."""
    parser.add_argument("--sim", type=Path, nargs="*", default=[ROOT / "data" / "val"])
    parser.add_argument(
        "--balm", type=Path, default=ROOT.parent / "shared" / "data" / "balm_realworld"
    )
    parser.add_argument("--max-pairs", type=int, default=max_pairs)


def real_sets(
    paths: list[Path], min_distance: float
) -> list[tuple[str, pl.DataFrame, pl.DataFrame]]:
    """(name, keyframes, reference pairs) per raw recording (a directory: its ``*.mcap``)."""
    files = sorted(f for p in paths for f in (sorted(p.glob("*.mcap")) if p.is_dir() else [p]))
    out = []
    for path in files:
        keyframes, pairs, dropped = recording_pairs(path, min_distance)
        print(
            f"{path.name}: {keyframes.height} scans, {pairs.height} pairs at least "
            f"{min_distance:g} m apart ({dropped} dropped: refinement disagrees or fits badly)",
            flush=True,
        )
        out.append((f"real {path.stem} (>= {min_distance:g} m)", keyframes, pairs))
    return out


def benchmark_pairs(keyframes: pl.DataFrame) -> pl.DataFrame:
    """Every keyframe pair within 5 m in the ground truth: inter-session, plus revisits inside
    a session at least 30 keyframes apart."""
    return mine_pairs(
        transforms_of(keyframes["T_world_sensor"]),
        keyframes["session"].to_numpy(),
        max_distance=5.0,
        clouds=None,
        min_index_gap=30,
    )


def sample_pairs(pairs: pl.DataFrame, max_pairs: int, seed: int = 0) -> pl.DataFrame:
    """At most ``max_pairs`` of them, a fixed random sample (the same in every tool)."""
    return pairs.sample(max_pairs, seed=seed) if pairs.height > max_pairs else pairs


def _summary(rows: pl.DataFrame, seconds: float) -> dict[str, float]:
    """Recall, mean TE / RE of the registered pairs, mean inlier ratio: one estimator's rows."""
    ok = rows["registered"].to_numpy()
    re_a, te_a = rows["re_deg"].to_numpy(), rows["te_m"].to_numpy()
    inliers = rows["inlier_ratio"].drop_nulls().to_numpy()
    return {
        "pairs": rows.height,
        "inlier_ratio": float(np.nanmean(inliers)) if len(inliers) else float("nan"),
        "recall": float(ok.mean()) if len(ok) else float("nan"),
        "te": float(te_a[ok].mean()) if ok.any() else float("nan"),
        "re": float(re_a[ok].mean()) if ok.any() else float("nan"),
        "seconds": seconds,
        "seconds_per_pair": seconds / rows.height if rows.height else float("nan"),
    }


def _number(value: float) -> str:
    return "-" if np.isnan(value) else f"{value:.3f}"


def _percent(value: float) -> str:
    return "-" if np.isnan(value) else f"{value * 100:.1f} %"


def add_noise(clouds: list[np.ndarray], sigma: float, seed: int = 0) -> list[np.ndarray]:
    """Every point moved by Gaussian noise of ``sigma`` metres per axis (seeded per cloud)."""
    return [
        (c + np.random.default_rng([seed, k]).normal(0.0, sigma, c.shape)).astype(np.float32)
        for k, c in enumerate(clouds)
    ]


def _level(R_world_sensor: np.ndarray) -> np.ndarray:
    """The smallest rotation that turns the world's up, seen from the sensor, into z."""
    up = R_world_sensor.T @ np.array([0.0, 0.0, 1.0])
    turn, _ = Rotation.align_vectors([[0.0, 0.0, 1.0]], [up])
    return np.asarray(turn.as_matrix())


def reorient(keyframes: pl.DataFrame, orientation: str, seed: int = 0) -> pl.DataFrame:
    """Every cloud turned about its sensor by ``R`` (``ORIENTATIONS``), its pose by ``R^-1``, so
    the world points and the pairs stay the same and only the clouds' orientation changes."""
    if orientation not in ORIENTATIONS:
        raise ValueError(f"orientation {orientation!r}: use one of {', '.join(ORIENTATIONS)}")
    if orientation == "sensor":
        return keyframes
    rng = np.random.default_rng(seed)
    poses = transforms_of(keyframes["T_world_sensor"])
    clouds, moved = [], []
    for cloud, T in zip(clouds_of(keyframes["points"]), poses, strict=True):
        R_ws = T[:3, :3]
        if orientation == "random-yaw":
            R = Rotation.from_euler("z", rng.uniform(-np.pi, np.pi)).as_matrix()
        elif orientation == "true-yaw":  # about the sensor's z, until its x heads along the world's
            phi = float(np.arctan2(-R_ws[1, 0], R_ws[1, 1]))
            if R_ws[0, 0] * np.cos(phi) + R_ws[0, 1] * np.sin(phi) < 0:
                phi += np.pi
            R = Rotation.from_euler("z", -phi).as_matrix()
        elif orientation == "true-level":
            R = _level(R_ws)
        else:  # true-world
            R = R_ws
        clouds.append((cloud @ R.T).astype(np.float32))
        turned = T.copy()
        turned[:3, :3] = R_ws @ R.T
        moved.append(turned)
    return keyframes.with_columns(
        points=pl.Series(points_column(clouds)),
        T_world_sensor=pl.Series(transforms_column(np.stack(moved))),
    )


def evaluate(
    keyframes: pl.DataFrame,
    describer: Describer,
    max_pairs: int,
    s: int,
    seed: int = 0,
    noise: float = 0.0,
    yaws: int = 1,
    pairs: pl.DataFrame | None = None,
) -> tuple[dict[str, dict[str, float]], pl.DataFrame]:
    """Per estimator its summary, and one row per pair and estimator (``i``, ``j``, their
    sessions, ``distance_m`` between the sensors, ``turn_deg``: the true rotation between
    them, ``estimator``, ``re_deg``, ``te_m``, ``registered``, ``inlier_ratio``, ``yaw_deg``:
    the yaw hypothesis the estimator chose). With ``yaws`` > 1 the source cloud of every pair
    is described at that many yaws (:mod:`gmld_logs.stages.yaw_search`). ``pairs``: the pairs
    to sample from (default :func:`benchmark_pairs`)."""
    pairs = sample_pairs(benchmark_pairs(keyframes) if pairs is None else pairs, max_pairs, seed)
    clouds = clouds_of(keyframes["points"])
    if noise > 0:
        clouds = add_noise(clouds, noise, seed)
    cache: dict[int, list[KeyframeDescription]] = {}
    re, te, re_c, te_c, inliers, chosen, chosen_c = [], [], [], [], [], [], []
    cfg = VerifyConfig(s=s)
    t0 = time.perf_counter()
    for i, j, T_flat in pairs.select("i", "j", "T_j_i").iter_rows():
        if i not in cache or len(cache[i]) < yaws:  # the source at every yaw, the target as is
            cache[i] = describe_at_yaws(describer, clouds[i], yaws)
        if j not in cache:
            cache[j] = describe_at_yaws(describer, clouds[j], 1)
        sources, target = cache[i][:yaws], cache[j][0]
        T_gt = np.asarray(T_flat).reshape(4, 4)
        pairs_h = correspondences_per_yaw(sources, target, s)
        fit = svd_over_yaws(pairs_h)
        r, t = (np.inf, np.inf) if fit.T is None else registration_errors(fit.T, T_gt)
        src, dst = pairs_h[fit.hypothesis]
        inliers.append(
            correspondence_inlier_ratio(
                torch.from_numpy(src), torch.from_numpy(dst), torch.from_numpy(T_gt)
            )
        )
        re.append(r)
        te.append(t)
        chosen.append(fit.hypothesis)
        coarse = coarse_over_yaws(pairs_h, cfg)  # clique-filtered SVD, still no GICP
        r, t = (np.inf, np.inf) if coarse.T is None else registration_errors(coarse.T, T_gt)
        re_c.append(r)
        te_c.append(t)
        chosen_c.append(coarse.hypothesis)
    seconds = time.perf_counter() - t0
    n = pairs.height
    truths = transforms_of(pairs["T_j_i"]) if n else np.zeros((0, 4, 4))
    turns = np.degrees(rotation_angle(truths))
    rows = pl.DataFrame(
        {
            "i": np.tile(pairs["i"].to_numpy(), 2),
            "j": np.tile(pairs["j"].to_numpy(), 2),
            "session_i": pairs["session_i"].to_list() * 2,
            "session_j": pairs["session_j"].to_list() * 2,
            "distance_m": np.tile(pairs["distance"].to_numpy(), 2),
            "turn_deg": np.tile(turns, 2),
            "estimator": ["svd"] * n + ["svd+clique"] * n,
            "re_deg": np.asarray(re + re_c, dtype=np.float64),
            "te_m": np.asarray(te + te_c, dtype=np.float64),
            "inlier_ratio": inliers + [None] * n,
            "yaw_deg": 360.0 / yaws * np.asarray(chosen + chosen_c, dtype=np.float64),
        },
        schema_overrides={"i": pl.Int64, "j": pl.Int64, "inlier_ratio": pl.Float64},
    ).with_columns(registered=(pl.col("re_deg") < RECALL_RE_DEG) & (pl.col("te_m") < RECALL_TE_M))
    summaries = {
        estimator: _summary(rows.filter(pl.col("estimator") == estimator), seconds)
        for estimator in ("svd", "svd+clique")
    }
    return summaries, rows


def evaluate_global(
    keyframes: pl.DataFrame,
    register: GlobalRegistration,
    max_pairs: int,
    seed: int = 0,
    noise: float = 0.0,
    pairs: pl.DataFrame | None = None,
) -> tuple[dict[str, dict[str, float]], pl.DataFrame]:
    """:func:`evaluate` for a global registration of the clouds as logged (estimator
    ``global``; no inlier ratio, yaw 0): cloud i registered onto cloud j, against ``T_j_i``.
    A registration that raises ``StageError`` (too few points) counts as failed."""
    pairs = sample_pairs(benchmark_pairs(keyframes) if pairs is None else pairs, max_pairs, seed)
    clouds = clouds_of(keyframes["points"])
    if noise > 0:
        clouds = add_noise(clouds, noise, seed)
    re, te = [], []
    t0 = time.perf_counter()
    for i, j, T_flat in pairs.select("i", "j", "T_j_i").iter_rows():
        try:
            T = register(clouds[i], clouds[j])
        except StageError:
            T = np.full((4, 4), np.nan)
        r, t = (
            registration_errors(T, np.asarray(T_flat).reshape(4, 4))
            if np.isfinite(T).all()
            else (np.inf, np.inf)
        )
        re.append(r)
        te.append(t)
    seconds = time.perf_counter() - t0
    truths = transforms_of(pairs["T_j_i"]) if pairs.height else np.zeros((0, 4, 4))
    rows = pl.DataFrame(
        {
            "i": pairs["i"].to_numpy(),
            "j": pairs["j"].to_numpy(),
            "session_i": pairs["session_i"].to_list(),
            "session_j": pairs["session_j"].to_list(),
            "distance_m": pairs["distance"].to_numpy(),
            "turn_deg": np.degrees(rotation_angle(truths)),
            "estimator": ["global"] * pairs.height,
            "re_deg": np.asarray(re, dtype=np.float64),
            "te_m": np.asarray(te, dtype=np.float64),
            "inlier_ratio": [None] * pairs.height,
            "yaw_deg": np.zeros(pairs.height),
        },
        schema_overrides={"i": pl.Int64, "j": pl.Int64, "inlier_ratio": pl.Float64},
    ).with_columns(registered=(pl.col("re_deg") < RECALL_RE_DEG) & (pl.col("te_m") < RECALL_TE_M))
    return {"global": _summary(rows, seconds)}, rows


def write_pair_rows(rows: pl.DataFrame, path: Path) -> None:
    """The per-pair table as Parquet, written atomically."""
    with atomic_path(path) as tmp:
        rows.write_parquet(tmp)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", type=Path, default=None)
    add_data_options(parser, max_pairs=200)
    parser.add_argument(
        "--real",
        type=Path,
        nargs="*",
        default=[ROOT.parent / "shared" / "data" / "real_scans"],
        help="Raw real recordings (clouds only) or directories of them; none: leave out.",
    )
    parser.add_argument(
        "--real-min-distance",
        type=float,
        default=10.0,
        help="Real recordings: pairs of scans at least this far apart (m, by the odometry).",
    )
    parser.add_argument(
        "--methods",
        default="gmld,fpfh",
        help=f"Comma-separated, of {', '.join((*DESCRIPTORS, *GLOBAL))}.",
    )
    parser.add_argument(
        "--crop-radius",
        type=float,
        default=40.0,
        help="Describe points within this radius (m; the describe stage's default); 0: all.",
    )
    parser.add_argument("-s", type=int, default=256)
    parser.add_argument(
        "--noise",
        type=float,
        default=0.0,
        help="Add Gaussian noise of this sigma (m, per axis) to every cloud before describing.",
    )
    parser.add_argument(
        "--pairs-out",
        type=Path,
        default=None,
        help="Also write every pair's errors to this Parquet file (for "
        "tools/compare_registrations.py).",
    )
    parser.add_argument(
        "--orient",
        choices=ORIENTATIONS,
        default="sensor",
        help="Turn every cloud before describing it (a diagnostic; the true-* choices read the "
        "ground truth).",
    )
    parser.add_argument(
        "--yaws",
        type=int,
        default=1,
        help="Describe each pair's source cloud at this many yaws about its sensor and keep the "
        "best-supported pose (gmld_logs/stages/yaw_search.py); 1: as logged only.",
    )
    parser.add_argument(
        "--yaw-average",
        type=int,
        default=1,
        help="Average every keypoint's learned descriptor over this many headings of its cloud "
        "(gmld_logs/stages/yaw_search.py); 1: as logged only.",
    )
    args = parser.parse_args()
    if args.yaws < 1:
        parser.error(f"--yaws {args.yaws}: need at least 1")
    if args.yaw_average < 1:
        parser.error(f"--yaw-average {args.yaw_average}: need at least 1")
    chosen = args.methods.split(",")
    unknown = [m for m in chosen if m not in (*DESCRIPTORS, *GLOBAL)]
    if unknown:
        parser.error(f"--methods {unknown[0]}: choose among {', '.join((*DESCRIPTORS, *GLOBAL))}")
    real = [p for p in args.real if p.exists()]
    if real and args.orient != "sensor":
        print(
            "note: the real recordings are left out under --orient (their pairs' reference "
            "is not turned with the clouds)"
        )
        real = []
    gmld = GmldDescriber(args.model, crop_radius=args.crop_radius or None)
    methods: dict[str, Describer] = {
        "gmld": averaged_over_yaws(gmld, args.yaw_average),
        "fpfh": FpfhDescriber(gmld),
    }
    balm = args.balm if args.balm.is_dir() else None
    sets: list[tuple[str, pl.DataFrame, pl.DataFrame | None]] = [
        (name, reorient(as_logged, args.orient), None)
        for name, as_logged in data_sets(args.sim, balm)
    ]
    sets += real_sets(real, args.real_min_distance)
    print(
        "| data | method | estimator | pairs | recall | TE (m) | RE (deg) "
        "| inlier ratio of the s best (0.6 m) | time (s) | s / pair |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|")
    tables = []
    for name, keyframes, pairs in sets:
        for method in chosen:
            if method in GLOBAL:
                summaries, rows = evaluate_global(
                    keyframes, GLOBAL[method], args.max_pairs, noise=args.noise, pairs=pairs
                )
            else:
                summaries, rows = evaluate(
                    keyframes,
                    methods[method],
                    args.max_pairs,
                    args.s,
                    noise=args.noise,
                    yaws=args.yaws,
                    pairs=pairs,
                )
            tables.append(rows.with_columns(data=pl.lit(name), method=pl.lit(method)))
            for estimator, r in summaries.items():
                print(
                    f"| {name} | {method} | {estimator} | {r['pairs']} | "
                    f"{r['recall'] * 100:.1f} % | {_number(r['te'])} | {_number(r['re'])} | "
                    f"{_percent(r['inlier_ratio'])} | {r['seconds']:.0f} | "
                    f"{r['seconds_per_pair']:.2f} |",
                    flush=True,
                )
    if args.pairs_out is not None and tables:
        table = pl.concat(tables)
        first = ["data", "method", "estimator", "i", "j"]
        rest = [c for c in table.columns if c not in first]
        write_pair_rows(table.select(*first, *rest), args.pairs_out)


if __name__ == "__main__":
    main()
