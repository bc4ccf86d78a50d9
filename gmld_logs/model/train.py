"""Training of the descriptor network on pairs mined from ingested logs with ground truth.

Exact resume: everything random is a function of ``(seed, step)`` (pair order, crops,
augmentation, random dilation), so a run restarted from ``checkpoint.pt`` (model, optimiser,
scheduler, step, torch RNG) continues as if never stopped: bitwise with one CPU thread (with
several, some CPU kernels sum in a varying order, so even two fresh runs differ in the last
bits). Metrics go to ``OUT/metrics/part-*.parquet`` (long format: step, split, metric, value)
after each checkpoint.
"""

from __future__ import annotations

import json
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl
import torch

from gmld_logs.errors import StageError
from gmld_logs.geometry.se3 import inverse, rotation_angle
from gmld_logs.model.config import TrainConfig
from gmld_logs.model.data_roots import find_roots, root_keyframes
from gmld_logs.model.gmld_net import GmldNet
from gmld_logs.model.losses import GmldLoss
from gmld_logs.model.pairs import PairDataset, clouds_of, crop_cloud, mine_pairs, transforms_of
from gmld_logs.model.registration import (
    correspondence_inlier_ratio,
    register_from_descriptors,
    top_correspondences,
)
from gmld_logs.tables import atomic_path

Progress = Callable[[int, int, dict[str, float]], None]


@dataclass
class PairSet:
    """Clouds of several work directories and the pairs between them (global indices)."""

    clouds: list[np.ndarray]
    pairs: pl.DataFrame


def _pairs_of_root(
    root: Path,
    *,
    evaluation: bool,
    max_distance: float,
    min_overlap: float,
    announce: Callable[[str], None] | None = None,
) -> tuple[list[np.ndarray], pl.DataFrame]:
    """Clouds and pairs of one data root; the pairs are cached beside the data."""
    kind = "eval-5m-gap30" if evaluation else f"train-{max_distance}m-{min_overlap}"
    cache = root / f"pairs-{kind}.parquet"
    keyframes = root_keyframes(root)
    clouds = clouds_of(keyframes["points"])
    if cache.exists():
        return clouds, pl.read_parquet(cache)
    T = transforms_of(keyframes["T_world_sensor"])
    sessions = keyframes["session"].to_numpy()
    if announce is not None:
        announce(f"{root}: mining pairs of {len(T)} keyframes (once; cached in {cache.name})")
    if evaluation:  # all pairs within 5 m, revisits only inside a session (30 keyframes apart)
        pairs = mine_pairs(T, sessions, max_distance=5.0, clouds=None, min_index_gap=30)
    else:
        pairs = mine_pairs(
            T, sessions, max_distance=max_distance, min_overlap=min_overlap, clouds=clouds
        )
    pairs = pairs.select("i", "j", "T_j_i")
    with atomic_path(cache) as tmp:
        pairs.write_parquet(tmp)
    return clouds, pairs


def load_pairs(
    paths: list[Path],
    *,
    evaluation: bool,
    max_distance: float,
    min_overlap: float,
    announce: Callable[[str], None] | None = None,
    repeats: Sequence[int] | None = None,
    min_turn_deg: float = 0.0,
) -> PairSet:
    """Pairs of every data root: training pairs (by overlap) or evaluation pairs (within 5 m).

    ``announce`` is told before a root's pairs are mined (slow the first time: minutes per
    thousand keyframes); later loads read them from the root's cache. ``repeats`` (one per
    path, default 1) lists each path's pairs that many times, so they are drawn that many
    times as often; ``min_turn_deg`` keeps only the pairs whose true rotation is at least
    that many degrees."""
    if repeats is None:
        repeats = [1] * len(paths)
    if len(repeats) != len(paths) or min(repeats, default=1) < 1:
        raise StageError(
            f"train_data_repeats {list(repeats)}: give one whole number >= 1 per train_data path "
            f"({len(paths)})"
        )
    clouds: list[np.ndarray] = []
    tables = []
    for path, times in zip(paths, repeats, strict=True):
        for root in find_roots([path]):
            found, pairs = _pairs_of_root(
                root,
                evaluation=evaluation,
                max_distance=max_distance,
                min_overlap=min_overlap,
                announce=announce,
            )
            if min_turn_deg > 0:
                turns = np.rad2deg(rotation_angle(transforms_of(pairs["T_j_i"])))
                pairs = pairs.filter(pl.Series(turns >= min_turn_deg))
            offset = len(clouds)
            clouds += found
            shifted = pairs.with_columns(pl.col("i") + offset, pl.col("j") + offset)
            tables += [shifted] * times
    pairs = pl.concat(tables)
    if min_turn_deg > 0 and pairs.height == 0:
        raise StageError(
            f"no training pairs in {', '.join(map(str, paths))} turn by at least "
            f"{min_turn_deg:g} deg: lower pair_min_turn_deg or add data with revisits"
        )
    return PairSet(clouds, pairs)


def registration_errors(T_est: np.ndarray, T_gt: np.ndarray) -> tuple[float, float]:
    """``(RE deg, TE m)`` of an estimate against the truth."""
    err = inverse(T_gt) @ T_est
    return float(np.rad2deg(rotation_angle(err))), float(np.linalg.norm(T_est[:3, 3] - T_gt[:3, 3]))


class Trainer:
    """One training run in ``cfg.out``; resumes from its checkpoint when there is one."""

    def __init__(self, cfg: TrainConfig) -> None:
        self.cfg = cfg
        if cfg.threads:
            torch.set_num_threads(cfg.threads)
        self.device = torch.device(cfg.device)
        torch.manual_seed(cfg.seed)
        self.model = GmldNet(cfg.model).to(self.device)
        self.optimizer = torch.optim.Adam(self.model.parameters(), lr=cfg.lr)
        self.scheduler = torch.optim.lr_scheduler.StepLR(
            self.optimizer, step_size=cfg.lr_decay_every, gamma=cfg.lr_decay
        )
        self.loss = GmldLoss(
            circle_weight=cfg.loss_circle,
            transformation_weight=cfg.loss_transform,
            chamfer_weight=cfg.loss_chamfer,
            patch_radius=cfg.positive_radius,
            overlap_threshold_m=cfg.overlap_threshold,
            s=cfg.num_correspondences,
        )
        self.step = 0
        self.out = cfg.out
        self.out.mkdir(parents=True, exist_ok=True)
        self.checkpoint_path = self.out / "checkpoint.pt"
        self._pending: list[dict[str, Any]] = []
        if self.checkpoint_path.exists():
            self._resume()
        elif cfg.init_from is not None:
            state = torch.load(cfg.init_from, map_location=self.device, weights_only=False)
            if state["model_config"] != json.loads(cfg.model.model_dump_json()):
                raise StageError(f"{cfg.init_from}: weights of another model configuration")
            self.model.load_state_dict(state["model"], strict=True)
        (self.out / "config.json").write_text(cfg.model_dump_json(indent=2) + "\n")

    def _resume(self) -> None:
        state = torch.load(self.checkpoint_path, map_location=self.device, weights_only=False)
        if state["model_config"] != json.loads(self.cfg.model.model_dump_json()):
            raise StageError(
                f"{self.checkpoint_path}: made with another model configuration; "
                "use a new --out or the same configuration"
            )
        self.model.load_state_dict(state["model"], strict=True)
        self.optimizer.load_state_dict(state["optimizer"])
        self.scheduler.load_state_dict(state["scheduler"])
        self.step = int(state["step"])
        torch.set_rng_state(state["torch_rng"])
        for part in (self.out / "metrics").glob("part-*.parquet"):
            if int(part.stem.split("-")[1]) > self.step:
                part.unlink()  # logged after the checkpoint we resume from: will be redone

    def save(self) -> None:
        """Checkpoint (atomic), then the metrics since the last one."""
        state = {
            "model": self.model.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "scheduler": self.scheduler.state_dict(),
            "step": self.step,
            "torch_rng": torch.get_rng_state(),
            "model_config": json.loads(self.cfg.model.model_dump_json()),
        }
        with atomic_path(self.checkpoint_path) as tmp:
            torch.save(state, tmp)
        if self._pending:
            path = self.out / "metrics" / f"part-{self.step:08d}.parquet"
            with atomic_path(path) as tmp:
                pl.DataFrame(self._pending).write_parquet(tmp)
            self._pending = []

    def keep_weights(self) -> Path:
        """This step's weights (no optimiser state) as ``<out>/validated/step-<step>.pt``, for
        averaging validated steps (``gmld weights export``)."""
        path = self.out / "validated" / f"step-{self.step:08d}.pt"
        state = {
            "model": self.model.state_dict(),
            "step": self.step,
            "model_config": json.loads(self.cfg.model.model_dump_json()),
        }
        with atomic_path(path) as tmp:
            torch.save(state, tmp)
        return path

    def _log(self, split: str, values: dict[str, float]) -> None:
        for metric, value in values.items():
            self._pending.append(
                {"step": self.step, "split": split, "metric": metric, "value": float(value)}
            )

    def train_step(self, data: PairDataset) -> dict[str, float]:
        """One optimisation step on the pair that ``self.step`` points at."""
        epoch, position = divmod(self.step, len(data))
        data.set_epoch(epoch)
        order = np.random.default_rng([self.cfg.seed, epoch]).permutation(len(data))
        a, b, T_b_a = data[int(order[position])]
        gen = torch.Generator().manual_seed(self.cfg.seed * 1_000_003 + self.step)
        self.model.train()
        t0 = time.perf_counter()
        out_a = self.model(self.model.prepare(a.numpy()).to(self.device), generator=gen)
        out_b = self.model(self.model.prepare(b.numpy()).to(self.device), generator=gen)
        terms = self.loss(out_a, out_b, T_b_a.to(self.device))
        parts = [self.cfg.loss_circle * terms["circle"], self.cfg.loss_chamfer * terms["chamfer"]]
        if self.step >= self.cfg.transform_warmup_steps:  # before: SVD of untrained matches
            parts.append(self.cfg.loss_transform * terms["transformation"])
        total = torch.stack(parts).sum()
        self.optimizer.zero_grad()
        skipped = not bool(torch.isfinite(total))
        if not skipped:
            total.backward()
            grads = [p.grad for p in self.model.parameters() if p.grad is not None]
            skipped = not all(bool(torch.isfinite(g).all()) for g in grads)
        if not skipped:  # a non-finite loss or gradient skips the update; counted in metrics
            torch.nn.utils.clip_grad_norm_(self.model.parameters(), 10.0)
            self.optimizer.step()
        self.scheduler.step()
        self.step += 1
        values = {k: float(v.detach()) for k, v in terms.items()}
        values["skipped_nonfinite"] = float(skipped)
        values["total"] = float(total.detach())
        values["lr"] = float(self.scheduler.get_last_lr()[0])
        values["seconds"] = time.perf_counter() - t0
        self._log("train", values)
        return values

    @torch.no_grad()
    def validate(self, data: PairSet, limit: int) -> dict[str, float]:
        """Registration from descriptors alone on up to ``limit`` pairs within 5 m, each cloud
        cropped to ``crop_radius`` as the describe stage crops it (no point subsampling)."""
        self.model.eval()
        n = min(limit, data.pairs.height)
        rows = data.pairs.sample(n, seed=self.cfg.seed) if data.pairs.height > n else data.pairs
        re, te, inliers = [], [], []
        for i, j, T_flat in rows.iter_rows():
            cloud_i = crop_cloud(data.clouds[i], None, self.cfg.crop_radius)
            cloud_j = crop_cloud(data.clouds[j], None, self.cfg.crop_radius)
            out_i = self.model(self.model.prepare(cloud_i).to(self.device))
            out_j = self.model(self.model.prepare(cloud_j).to(self.device))
            T_est, _ = register_from_descriptors(
                out_i.keypoints,
                out_i.descriptors,
                out_j.keypoints,
                out_j.descriptors,
                s=self.cfg.num_correspondences,
            )
            T_gt = np.asarray(T_flat, np.float64).reshape(4, 4)
            r, t = registration_errors(T_est.double().cpu().numpy(), T_gt)
            re.append(r)
            te.append(t)
            idx_i, idx_j, _ = top_correspondences(
                out_i.descriptors, out_j.descriptors, self.cfg.num_correspondences
            )
            inliers.append(
                correspondence_inlier_ratio(
                    out_i.keypoints[idx_i].cpu(),
                    out_j.keypoints[idx_j].cpu(),
                    torch.from_numpy(T_gt),
                )
            )
        if not re:
            raise StageError("no validation pairs within 5 m: check the validation data")
        ok = (np.asarray(re) < 5.0) & (np.asarray(te) < 2.0)
        values = {
            "recall": float(ok.mean()),
            "re_deg_mean": float(np.mean(np.asarray(re)[ok])) if ok.any() else float("nan"),
            "te_m_mean": float(np.mean(np.asarray(te)[ok])) if ok.any() else float("nan"),
            "pairs": float(n),
            "inlier_ratio": float(np.mean(inliers)),
        }
        self._log("val", values)
        return values

    def run(
        self,
        steps: int | None = None,
        progress: Progress | None = None,
        announce: Callable[[str], None] | None = None,
    ) -> None:
        """Train until ``cfg.steps`` (or ``steps`` more), checkpointing as configured;
        ``announce`` hears about slow data preparation (see ``load_pairs``)."""
        cfg = self.cfg
        train = load_pairs(
            cfg.train_data,
            evaluation=False,
            max_distance=cfg.pair_max_distance,
            min_overlap=cfg.pair_min_overlap,
            announce=announce,
            repeats=cfg.train_data_repeats,
            min_turn_deg=cfg.pair_min_turn_deg,
        )
        val = (
            load_pairs(
                cfg.val_data,
                evaluation=True,
                max_distance=cfg.pair_max_distance,
                min_overlap=cfg.pair_min_overlap,
                announce=announce,
            )
            if cfg.val_data
            else None
        )
        data = PairDataset(
            train.clouds,
            train.pairs,
            augment=cfg.augment,
            seed=cfg.seed,
            crop_radius=cfg.crop_radius,
            max_points=cfg.max_points,
            crop_radius_min=cfg.crop_radius_min,
            roll_pitch_deg=cfg.augment_roll_pitch_deg,
        )
        end = cfg.steps if steps is None else min(cfg.steps, self.step + steps)
        while self.step < end:
            values = self.train_step(data)
            if val is not None and self.step % cfg.val_every == 0:
                values.update({f"val_{k}": v for k, v in self.validate(val, cfg.val_pairs).items()})
                if cfg.keep_validated:
                    self.keep_weights()
            if self.step % cfg.checkpoint_every == 0 or self.step == end:
                self.save()
            if progress is not None:
                progress(self.step, end, values)


def validate_weights(weights: Path, cfg: TrainConfig) -> dict[str, float]:
    """The trainer's own validation of a weights file on ``cfg``'s validation pairs (its
    ``val_data`` and ``val_pairs``, sampled with its seed), so exported files compare with a
    run's logged figures."""
    with tempfile.TemporaryDirectory(prefix="gmld-validate-") as tmp:
        trainer = Trainer(cfg.model_copy(update={"out": Path(tmp), "init_from": weights}))
        val = load_pairs(cfg.val_data, evaluation=True, max_distance=5.0, min_overlap=0.0)
        return trainer.validate(val, cfg.val_pairs)
