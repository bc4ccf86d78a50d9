"""Make the `balm-drift` benchmark logs: BALM's real clouds with simulated drifting odometry.

Usage: .venv/bin/python tools/make_balm_drift.py [--balm ../shared/data/balm_realworld]
    [-o data/bench/balm-drift] [--seed 0]

The BALM sessions' own poses are the sequence's refined trajectory, its ground truth itself
(../shared/data/README.md), so a merge of them has nothing to correct and no merged ATE can come
below theirs. This tool keeps every real cloud and stamp of both sessions and replaces their poses
with odometry drifting from that ground truth under the simulator's default drift model
(`gmld_logs.sim.odometry.DriftModel()`, the same as every simulated benchmark: about 0.7 %
KITTI-style relative error), drawn with a fixed seed, each session in its own odometry frame
starting at its first keyframe. The clouds stay in the sensor frame (`lidar`); the odometry is of
`lidar` in `odom`, with the drift model's per-step covariances. The ground truth is BALM's own
`ground_truth.csv` (stamps are kept). The inputs are read, never modified.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq

from gmld_logs.ingest.session import ingest_log
from gmld_logs.io.log_writer import LogWriter
from gmld_logs.io.messages import odometry_message
from gmld_logs.io.pointcloud2 import encode_pointcloud2
from gmld_logs.sim.odometry import DriftModel, simulate_odometry
from gmld_logs.stages.evaluate import load_truth
from gmld_logs.tables import points_of

ROOT = Path(__file__).resolve().parents[1]
SESSIONS = {"session_a": "session_a.mcap", "session_b": "session_b"}


def keyframes_of(log: Path, work: Path, session: str) -> tuple[np.ndarray, list, list]:
    """Stamps, sensor-frame points and intensities of every keyframe of one BALM log."""
    ingest_log(log, work, session=session)
    table = pq.read_table(work / "keyframes" / f"{session}.parquet")
    stamps = np.asarray(table["stamp_ns"].to_numpy(), np.int64)
    points = [points_of(p) for p in table["points"]]
    intensity = [
        None if i.as_py() is None else np.asarray(i.as_py(), np.float32) for i in table["intensity"]
    ]
    return stamps, points, intensity


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--balm", type=Path, default=ROOT.parent / "shared/data/balm_realworld")
    parser.add_argument("-o", "--out", type=Path, default=ROOT / "data/bench/balm-drift")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    truth_path = args.balm / "ground_truth.csv"
    if not truth_path.is_file():
        print(f"make_balm_drift.py: {truth_path}: no such file; pass --balm", file=sys.stderr)
        return 2
    truth = load_truth(truth_path, "balm", sessions=list(SESSIONS))
    args.out.mkdir(parents=True, exist_ok=True)
    model = DriftModel()
    with tempfile.TemporaryDirectory() as tmp:
        for index, (session, name) in enumerate(SESSIONS.items()):
            stamps, points, intensity = keyframes_of(args.balm / name, Path(tmp), session)
            gt_stamps, gt_T = truth[session]
            rows = np.searchsorted(gt_stamps, stamps)
            rows = np.minimum(rows, len(gt_stamps) - 1)
            if np.any(gt_stamps[rows] != stamps):
                print(
                    f"make_balm_drift.py: {session}: a keyframe stamp is not in {truth_path}",
                    file=sys.stderr,
                )
                return 1
            odom = simulate_odometry(gt_T[rows], model, np.random.default_rng([args.seed, index]))
            log = args.out / f"{session}.mcap"
            with LogWriter(log, "mcap", overwrite=True) as writer:
                for k, stamp in enumerate(stamps.tolist()):
                    cov = odom.covariance[k - 1] if k else np.diag([1e-8] * 6)
                    writer.write(
                        "/odometry",
                        "nav_msgs/msg/Odometry",
                        odometry_message(stamp, "odom", "lidar", odom.T_odom_base[k], cov),
                        stamp,
                    )
                    cloud = encode_pointcloud2(
                        points[k], stamp_ns=stamp, frame_id="lidar", intensity=intensity[k]
                    )
                    writer.write("/lidar/points", "sensor_msgs/msg/PointCloud2", cloud, stamp)
            end = np.linalg.norm(
                odom.T_odom_base[-1, :3, 3] - (np.linalg.inv(gt_T[rows[0]]) @ gt_T[rows[-1]])[:3, 3]
            )
            print(f"{log}: {len(stamps)} keyframes, odometry end error {end:.3f} m")
    return 0


if __name__ == "__main__":
    sys.exit(main())
