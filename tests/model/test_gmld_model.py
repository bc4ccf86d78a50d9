"""The whole descriptor model: shapes, gradients, rigid motion, over-fitting, exact resume."""

from __future__ import annotations

import math
import shutil
from pathlib import Path

import numpy as np
import polars as pl
import pytest
import torch

from gmld_logs.ingest.session import ingest_log
from gmld_logs.model.config import ModelConfig, TrainConfig
from gmld_logs.model.gmld_net import GmldNet
from gmld_logs.model.train import Trainer
from gmld_logs.sim.simulate import SimulateOptions, simulate

TINY = ModelConfig(
    init_dim=8,
    dense_dim=16,
    descriptor_dim=32,
    heads=2,
    layers=1,
    neighbor_limits=[16, 16, 16, 16],
    keypoint_k=16,
)


@pytest.fixture(scope="module")
def data_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """One simulated session of 12 keyframes 1 m apart, ingested, with ground truth."""
    root = tmp_path_factory.mktemp("train") / "tiny-1"
    options = SimulateOptions(
        trajectory="procedural",
        procedural_length_m=300,
        sessions=1,
        max_keyframes=12,
        keyframe_spacing_m=1.0,
        sensor="vlp16",
        voxel_m=0.3,
        workers=1,
    )
    (out,) = simulate(options, root / "sim")
    ingest_log(out.log, root / "work")
    return root


@pytest.fixture(scope="module")
def cloud(data_root: Path) -> np.ndarray:
    import polars as pl

    kf = pl.read_parquet(data_root / "work" / "keyframes" / "session_0.parquet")
    return np.asarray(kf["points"][0].to_list(), np.float32)


def test_shapes_and_gradients(cloud: np.ndarray) -> None:
    torch.manual_seed(0)
    model = GmldNet(TINY).train()
    out = model(model.prepare(cloud), generator=torch.Generator().manual_seed(0))
    n = out.keypoints.shape[0]
    assert n > 10
    assert out.descriptors.shape == (n, 32)
    assert torch.allclose(out.descriptors.norm(dim=1), torch.ones(n), atol=1e-5)
    assert out.covariances.shape == (n, 3, 3)
    assert out.normals.shape == (n, 3)
    (out.descriptors.sum() + out.keypoints.sum()).backward()
    missing = [
        name
        for name, p in model.named_parameters()
        if p.requires_grad and (p.grad is None or not torch.any(p.grad != 0))
    ]
    assert not missing, f"no gradient reaches {missing[:5]}"


def test_translated_cloud_gives_translated_keypoints(cloud: np.ndarray) -> None:
    """A shift by whole coarse voxels keeps every voxel grid: keypoints move with the cloud."""
    model = GmldNet(TINY).eval()
    shift = np.array([2.4 * 3, -2.4 * 2, 2.4], np.float32)
    with torch.no_grad():
        a = model(model.prepare(cloud))
        b = model(model.prepare(cloud + shift))
    assert a.keypoints.shape == b.keypoints.shape
    # floating-point rounding moves a few points across voxel borders; the rest is exact
    err = np.linalg.norm(b.keypoints.numpy() - shift - a.keypoints.numpy(), axis=1)
    assert np.quantile(err, 0.95) < 1e-3
    desc_err = np.linalg.norm(b.descriptors.numpy() - a.descriptors.numpy(), axis=1)
    assert np.quantile(desc_err, 0.95) < 1e-2  # unit-norm descriptors: float32 geometry


def test_rotated_cloud_gives_rotated_keypoints_within_a_voxel(cloud: np.ndarray) -> None:
    """Under rotation the grids differ, so keypoints move, but by less than the coarse voxel."""
    from scipy.spatial import cKDTree
    from scipy.spatial.transform import Rotation

    model = GmldNet(TINY).eval()
    R = Rotation.from_euler("z", 37, degrees=True).as_matrix().astype(np.float32)
    with torch.no_grad():
        a = model(model.prepare(cloud)).keypoints.numpy()
        b = model(model.prepare(cloud @ R.T)).keypoints.numpy()
    d, _ = cKDTree(a @ R.T).query(b)
    assert np.median(d) < 1.2  # half the 2.4 m voxel of the last stage


def _config(root: Path, out: Path, **kw: object) -> TrainConfig:
    return TrainConfig(
        model=TINY,
        train_data=[root],
        val_data=[],
        out=out,
        steps=4,
        checkpoint_every=2,
        pair_max_distance=4.0,
        pair_min_overlap=0.3,
        crop_radius=None,
        max_points=1500,
        num_correspondences=32,
        transform_warmup_steps=0,
        threads=1,
        **kw,
    )  # type: ignore[arg-type]


def test_exact_resume(data_root: Path, tmp_path: Path) -> None:
    """Bitwise with one thread: with several, CPU kernels' summation order varies run to run."""
    straight = Trainer(_config(data_root, tmp_path / "a"))
    straight.run()
    first = Trainer(_config(data_root, tmp_path / "b"))
    first.run(steps=2)
    resumed = Trainer(_config(data_root, tmp_path / "b"))  # a new process would do the same
    assert resumed.step == 2
    resumed.run()
    for (name, x), (_, y) in zip(
        straight.model.state_dict().items(), resumed.model.state_dict().items(), strict=True
    ):
        assert torch.equal(x, y), name
    import polars as pl

    metrics = pl.read_parquet(tmp_path / "b" / "metrics" / "*.parquet")
    assert sorted(set(metrics["step"].to_list())) == [1, 2, 3, 4]


def test_loss_falls_when_overfitting_one_pair(data_root: Path, tmp_path: Path) -> None:
    # circle + Chamfer: the SVD term of untrained matches is noise (it joins after a warm-up);
    # 1e-3: at 3e-3 the loss spikes by 10-15 from step to step, and the test sat at its threshold
    # 2.4 m patches, as the test was calibrated: its 1,500-point VLP-16 crop is far sparser than
    # the HDL-64E clouds the 0.6 m default was chosen on, and the loss there fell 37 -> 34 only
    cfg = _config(data_root, tmp_path / "fit", augment=False, lr=1e-3, positive_radius=2.4)
    cfg = cfg.model_copy(update={"transform_warmup_steps": 10_000})
    trainer = Trainer(cfg)
    from gmld_logs.model.pairs import PairDataset
    from gmld_logs.model.train import load_pairs

    pairs = load_pairs([data_root], evaluation=False, max_distance=4.0, min_overlap=0.3)
    one = PairDataset(pairs.clouds, pairs.pairs.head(1), augment=False, max_points=1500)
    losses = [trainer.train_step(one)["total"] for _ in range(30)]
    # the 1,500-point crop is redrawn every step, so this is a small set, not one fixed input
    assert np.mean(losses[-5:]) < 0.85 * np.mean(losses[:5])


def test_validation_reports_recall_and_inlier_ratio(data_root: Path, tmp_path: Path) -> None:
    from gmld_logs.model.train import load_pairs

    trainer = Trainer(_config(data_root, tmp_path / "val"))
    # the tiny set has no revisits 30 keyframes apart, so its training pairs stand in
    fresh = tmp_path / "copy" / data_root.name  # no pair cache yet
    shutil.copytree(data_root, fresh, ignore=shutil.ignore_patterns("pairs-*.parquet"))
    heard: list[str] = []
    pairs = load_pairs(
        [fresh], evaluation=False, max_distance=4.0, min_overlap=0.3, announce=heard.append
    )
    assert len(heard) == 1 and "mining pairs of 12 keyframes" in heard[0]
    again = load_pairs(
        [fresh], evaluation=False, max_distance=4.0, min_overlap=0.3, announce=heard.append
    )
    # the second load reads the cache and so has nothing slow to announce
    assert len(heard) == 1 and again.pairs.equals(pairs.pairs)
    values = trainer.validate(pairs, limit=3)
    assert values["pairs"] == 3
    # the untrained network registers none of the three pairs (1-4 m apart) ...
    assert values["recall"] == 0.0 and math.isnan(values["te_m_mean"])
    # ... and the shipped weights, validated the same way, register all three
    from gmld_logs.model.describer import default_weights

    card = torch.load(default_weights(), map_location="cpu", weights_only=False)
    cfg = _config(data_root, tmp_path / "shipped").model_copy(
        update={
            "model": ModelConfig(**card["model_config"]),
            "init_from": default_weights(),
            "crop_radius": card["card"]["config"]["crop_radius"],
            "num_correspondences": card["card"]["config"]["num_correspondences"],
        }
    )
    shipped = Trainer(cfg).validate(pairs, limit=3)
    assert shipped["recall"] == 1.0
    assert shipped["te_m_mean"] < 0.5 and shipped["re_deg_mean"] < 2.0
    assert shipped["inlier_ratio"] > 2 * values["inlier_ratio"]


def test_validated_steps_keep_their_weights(data_root: Path, tmp_path: Path) -> None:
    from gmld_logs.model.describer import average_checkpoints

    cfg = _config(data_root, tmp_path / "keep").model_copy(
        update={"val_data": [data_root], "val_every": 2}
    )
    trainer = Trainer(cfg)
    seen: list[int] = []
    # the tiny set has no evaluation pairs (no revisits): stand in for validation itself
    trainer.validate = lambda data, limit: seen.append(trainer.step) or {}  # type: ignore[method-assign]
    trainer.run()
    kept = sorted((tmp_path / "keep" / "validated").glob("*.pt"))
    assert seen == [2, 4] and [p.name for p in kept] == ["step-00000002.pt", "step-00000004.pt"]
    last = average_checkpoints([kept[-1]])["model"]
    for name, value in trainer.model.state_dict().items():
        assert torch.equal(last[name], value), name
    assert torch.load(kept[0], weights_only=False)["step"] == 2
    off = Trainer(cfg.model_copy(update={"out": tmp_path / "off", "keep_validated": False}))
    off.validate = lambda data, limit: {}  # type: ignore[method-assign]
    off.run()
    assert not (tmp_path / "off" / "validated").exists()


def test_train_data_repeats_draw_a_path_more_often(data_root: Path, tmp_path: Path) -> None:
    from gmld_logs.errors import StageError
    from gmld_logs.model.train import load_pairs

    other = tmp_path / "other" / data_root.name
    shutil.copytree(data_root, other)
    kw = {"evaluation": False, "max_distance": 4.0, "min_overlap": 0.3}
    once = load_pairs([data_root, other], **kw)  # type: ignore[arg-type]
    weighted = load_pairs([data_root, other], repeats=[1, 3], **kw)  # type: ignore[arg-type]
    n = once.pairs.height // 2
    assert n > 0 and len(weighted.clouds) == len(once.clouds)
    assert weighted.pairs.height == 4 * n
    # the first path's pairs once, then the second's three times, indices into its own clouds
    assert weighted.pairs.head(n).equals(once.pairs.head(n))
    for k in range(1, 4):
        assert weighted.pairs.slice(k * n, n).equals(once.pairs.tail(n))
    with pytest.raises(StageError, match="one whole number >= 1 per train_data path"):
        load_pairs([data_root, other], repeats=[1], **kw)  # type: ignore[arg-type]
    with pytest.raises(StageError, match="train_data_repeats"):
        load_pairs([data_root, other], repeats=[1, 0], **kw)  # type: ignore[arg-type]


def test_min_turn_keeps_only_the_turned_pairs(data_root: Path) -> None:
    from gmld_logs.errors import StageError
    from gmld_logs.geometry.se3 import rotation_angle
    from gmld_logs.model.pairs import transforms_of
    from gmld_logs.model.train import load_pairs

    kw = {"evaluation": False, "max_distance": 4.0, "min_overlap": 0.3}
    every = load_pairs([data_root], **kw).pairs  # type: ignore[arg-type]
    turns = np.rad2deg(rotation_angle(transforms_of(every["T_j_i"])))
    threshold = float(np.median(turns))
    kept = load_pairs([data_root], min_turn_deg=threshold, **kw).pairs  # type: ignore[arg-type]
    assert 0 < kept.height < every.height
    assert kept.equals(every.filter(pl.Series(turns >= threshold)))
    with pytest.raises(StageError, match="turn by at least 180 deg"):
        load_pairs([data_root], min_turn_deg=180.0, **kw)  # type: ignore[arg-type]
