"""A small fixed sample on which shipped weights record a figure that tests reproduce.

Six HDL-64E keyframes 1 m apart, simulated from a fixed seed (the simulator is bit-exact), and
registration from descriptors alone between pairs 1-5 m apart.
"""

from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np
import polars as pl
import torch

from gmld_logs.ingest.session import ingest_log
from gmld_logs.model.registration import register_from_descriptors
from gmld_logs.sim.simulate import SimulateOptions, simulate
from gmld_logs.stages.describe import Describer

SAMPLE = SimulateOptions(
    trajectory="procedural",
    seed=777,
    procedural_length_m=300,
    sessions=1,
    max_keyframes=6,
    keyframe_spacing_m=1.0,
    sensor="hdl64",
    voxel_m=0.3,
    workers=1,
)
PAIRS = ((0, 1), (0, 2), (1, 3), (2, 4), (3, 5), (0, 5))


def reference_figures(describer: Describer, s: int = 256) -> dict[str, float]:
    """Mean TE (m), mean RE (deg) and recall of descriptor-only registration on the sample."""
    from gmld_logs.model.train import registration_errors

    with tempfile.TemporaryDirectory(prefix="gmld-reference-") as tmp:
        (out,) = simulate(SAMPLE, Path(tmp) / "sim")
        ingest_log(out.log, Path(tmp) / "work")
        kf = pl.read_parquet(Path(tmp) / "work" / "keyframes" / "session_0.parquet")
        truth = pl.read_parquet(Path(tmp) / "sim" / "ground_truth" / "ground_truth.parquet")
    from gmld_logs.geometry.se3 import from_translation_quaternion, inverse

    T_world = from_translation_quaternion(
        truth.select("x", "y", "z").to_numpy(), truth.select("qx", "qy", "qz", "qw").to_numpy()
    )
    found = [describer.describe(np.asarray(p, np.float32)) for p in kf["points"].to_list()]
    re, te = [], []
    for i, j in PAIRS:
        T_est, _ = register_from_descriptors(
            torch.from_numpy(found[i].keypoints),
            torch.from_numpy(found[i].descriptors),
            torch.from_numpy(found[j].keypoints),
            torch.from_numpy(found[j].descriptors),
            s=s,
        )
        r, t = registration_errors(T_est.double().numpy(), inverse(T_world[j]) @ T_world[i])
        re.append(r)
        te.append(t)
    ok = (np.asarray(re) < 5.0) & (np.asarray(te) < 2.0)
    return {
        "mean_te_m": float(np.mean(te)),
        "mean_re_deg": float(np.mean(re)),
        "recall": float(ok.mean()),
    }
