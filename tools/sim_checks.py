"""Simulator checks for the docs: odometry drift against its configuration, session overlaps.

Usage: .venv/bin/python tools/sim_checks.py [--seeds 6]
Drift: KITTI-style relative translational error (100-800 m segments) of simulated odometry,
mean over seeds, on a straight 2 km drive (where the configured figure is exact) and on the
KITTI 00 drive. Overlaps: poses of each session within 5 m of another session's (4 sessions).
"""

from __future__ import annotations

import argparse

import numpy as np

from gmld_logs.sim.odometry import (
    DriftModel,
    relative_drift,
    relative_rotation_drift,
    simulate_odometry,
)
from gmld_logs.sim.sessions import session_overlaps, split_sessions
from gmld_logs.sim.simulate import SimulateOptions, source_trajectory
from gmld_logs.sim.trajectory import resample_by_distance


def straight(length_m: float = 2000.0) -> np.ndarray:
    """Base poses every metre along x."""
    T = np.tile(np.eye(4), (int(length_m) + 1, 1, 1))
    T[:, 0, 3] = np.arange(len(T))
    return T


def drift_row(name: str, T_gt: np.ndarray, model: DriftModel, seeds: int) -> str:
    t_err, r_err = [], []
    for seed in range(seeds):
        odom = simulate_odometry(T_gt, model, np.random.default_rng(seed))
        T = odom.T_odom_base
        t_err.append(relative_drift(T_gt, T))
        r_err.append(relative_rotation_drift(T_gt, T))
    return (
        f"| {name} | {model.predicted_relative_drift() * 100:.2f} % | "
        f"{np.mean(t_err) * 100:.2f} % (sd {np.std(t_err) * 100:.2f}) | "
        f"{np.mean(r_err):.4f} |"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=6)
    args = parser.parse_args()
    kitti = source_trajectory(SimulateOptions(trajectory="kitti00"))
    T_kitti = resample_by_distance(kitti, 1.0).T_world_base
    print(
        "| drive and model | configured (straight-drive prediction) | measured t_err | "
        "measured r_err (deg/m) |"
    )
    print("|---|---|---|---|")
    for frac in (0.005, 0.01, 0.02):
        print(
            drift_row(
                f"straight 2 km, for_relative_drift({frac})",
                straight(),
                DriftModel.for_relative_drift(frac),
                args.seeds,
            )
        )
    print(drift_row("KITTI 00, defaults", T_kitti, DriftModel(), args.seeds))
    print()
    plans = split_sessions(kitti, 4, 0, overlap_m=80.0)
    overlaps = session_overlaps(plans, radius_m=5.0)
    opposite = session_overlaps(plans, radius_m=5.0, opposite=True)
    print(
        "| session | poses | reversed | lateral offset (m) | poses within 5 m of session 0/1/2/3 |"
        " of which opposite direction |"
    )
    print("|---|---|---|---|---|---|")
    for i, plan in enumerate(plans):
        print(
            f"| {plan.name} | {len(plan.indices)} | {plan.reversed} | "
            f"{plan.lateral_offset_m:+.2f} | {' / '.join(map(str, overlaps[i]))} | "
            f"{' / '.join(map(str, opposite[i]))} |"
        )


if __name__ == "__main__":
    main()
