"""Drifting LiDAR odometry from ground truth, with honest per-step covariances.

Each step's true relative pose ``T_k^-1 T_k+1`` is perturbed on the right by an independent
``δ = [Exp(r) | t]`` with ``t ~ N(0, σ_t² I)`` and ``r ~ N(0, diag(σ_roll², σ_pitch², σ_yaw²))``:

* translation: ``σ_t = translation_frac * d`` for a step of ``d`` metres (white, per axis);
* rotation: a random walk in travelled distance, ``σ = rw * sqrt(d)`` per axis, yaw strongest.

Drift comes mostly from the heading random walk (lateral error grows as ``L^1.5``), as in
real LiDAR odometry. The defaults give about 0.7 % KITTI-style relative translational error
over 100-800 m segments and a rotational error of about 0.002 deg/m (the figures of good
LiDAR odometry on KITTI). The covariance of step ``k`` is ``diag(σ_t², σ_t², σ_t², σ_roll²,
σ_pitch², σ_yaw²)``, order [tx, ty, tz, rx, ry, rz], exactly the distribution of ``δ``.

Each session's odometry frame is its first pose (identity there): nothing relates sessions.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from gmld_logs.errors import ConfigError
from gmld_logs.geometry import se3

F64 = NDArray[np.float64]

#: Segment lengths of the KITTI odometry metric, metres.
KITTI_SEGMENTS_M: tuple[float, ...] = (100.0, 200.0, 300.0, 400.0, 500.0, 600.0, 700.0, 800.0)


@dataclass(frozen=True)
class DriftModel:
    """Per-step odometry noise (see the module docstring); all standard deviations, >= 0.

    ``translation_frac``: translation std per axis as a fraction of the step length.
    ``yaw_rw_deg_per_sqrt_m`` / ``roll_pitch_rw_deg_per_sqrt_m``: rotation random walk
    densities (a step of ``d`` m gets ``rw * sqrt(d)`` degrees). ``min_*``: floors added in
    quadrature so covariances stay positive definite when the vehicle stands still.
    """

    translation_frac: float = 0.007
    yaw_rw_deg_per_sqrt_m: float = 0.06
    roll_pitch_rw_deg_per_sqrt_m: float = 0.015
    min_translation_sigma_m: float = 1e-4
    min_rotation_sigma_deg: float = 1e-4

    def __post_init__(self) -> None:
        for field in (
            "translation_frac",
            "yaw_rw_deg_per_sqrt_m",
            "roll_pitch_rw_deg_per_sqrt_m",
            "min_translation_sigma_m",
            "min_rotation_sigma_deg",
        ):
            value = getattr(self, field)
            if not (np.isfinite(value) and value >= 0):
                raise ConfigError(f"drift model: {field} must be finite and >= 0, got {value}")

    @classmethod
    def noiseless(cls) -> DriftModel:
        """A model that reproduces the ground-truth relative motion exactly."""
        return cls(0.0, 0.0, 0.0, 0.0, 0.0)

    def step_sigmas(self, step_m: F64) -> F64:
        """Standard deviations ``(K, 6)`` [tx, ty, tz, rx, ry, rz] (m, rad) for step lengths."""
        d = np.asarray(step_m, dtype=np.float64)
        st = np.hypot(self.translation_frac * d, self.min_translation_sigma_m)
        floor = np.radians(self.min_rotation_sigma_deg)
        srp = np.hypot(np.radians(self.roll_pitch_rw_deg_per_sqrt_m) * np.sqrt(d), floor)
        sy = np.hypot(np.radians(self.yaw_rw_deg_per_sqrt_m) * np.sqrt(d), floor)
        return np.stack([st, st, st, srp, srp, sy], axis=-1)

    def predicted_relative_drift(
        self, *, step_m: float = 1.0, segment_m: tuple[float, ...] = KITTI_SEGMENTS_M
    ) -> float:
        """Expected KITTI-style translational error per metre on a straight drive.

        End-point error over ``L`` m: lateral variance ``σ_yaw'² L³/3`` (heading random walk),
        vertical ``σ_pitch'² L³/3``, plus ``(f² d) L`` per axis from the white translation noise
        with steps of ``d = step_m``. ``E‖e‖`` is estimated from fixed Gaussian draws.
        """
        draws = np.random.default_rng(0).standard_normal((4096, 3))
        f2d = self.translation_frac**2 * step_m
        qy2 = np.radians(self.yaw_rw_deg_per_sqrt_m) ** 2
        qp2 = np.radians(self.roll_pitch_rw_deg_per_sqrt_m) ** 2
        rel = []
        for L in segment_m:
            sd = np.sqrt([f2d * L, f2d * L + qy2 * L**3 / 3, f2d * L + qp2 * L**3 / 3])
            rel.append(np.linalg.norm(draws * sd, axis=1).mean() / L)
        return float(np.mean(rel))

    @classmethod
    def for_relative_drift(
        cls,
        drift_frac: float,
        *,
        translation_frac: float = 0.007,
        roll_pitch_ratio: float = 0.25,
        step_m: float = 1.0,
    ) -> DriftModel:
        """The model whose :meth:`predicted_relative_drift` is ``drift_frac`` (e.g. 0.01).

        The rotation random walk (yaw, roll/pitch at ``roll_pitch_ratio`` of it) makes up what
        the white translation noise does not.
        """
        base = cls(translation_frac, 0.0, 0.0)
        if not drift_frac > base.predicted_relative_drift(step_m=step_m):
            raise ConfigError(
                f"drift {drift_frac} is below what translation_frac={translation_frac} alone "
                "gives; lower translation_frac"
            )
        lo, hi = 0.0, 10.0
        for _ in range(60):
            mid = (lo + hi) / 2
            trial = replace(
                base, yaw_rw_deg_per_sqrt_m=mid, roll_pitch_rw_deg_per_sqrt_m=mid * roll_pitch_ratio
            )
            if trial.predicted_relative_drift(step_m=step_m) < drift_frac:
                lo = mid
            else:
                hi = mid
        return replace(
            base, yaw_rw_deg_per_sqrt_m=lo, roll_pitch_rw_deg_per_sqrt_m=lo * roll_pitch_ratio
        )


@dataclass(frozen=True)
class OdometryResult:
    """Simulated odometry of one session.

    ``T_odom_base (N, 4, 4)``: poses in the session's odometry frame (identity at pose 0).
    ``T_rel (N-1, 4, 4)``: measured step ``k -> k+1``. ``covariance (N-1, 6, 6)``: of each
    step's right perturbation, order [tx, ty, tz, rx, ry, rz]. ``noise (N-1, 6)``: the drawn
    perturbation itself (for tests and diagnostics).
    """

    T_odom_base: F64
    T_rel: F64
    covariance: F64
    noise: F64


def simulate_odometry(
    T_world_base: F64, model: DriftModel, rng: np.random.Generator
) -> OdometryResult:
    """Drifting odometry along ground-truth base poses ``(N, 4, 4)``; see the module docstring."""
    T = np.asarray(T_world_base, dtype=np.float64)
    if T.ndim != 3 or T.shape[1:] != (4, 4) or len(T) == 0:
        raise ValueError(f"T_world_base must be (N, 4, 4) with N >= 1, got {T.shape}")
    rel_gt = se3.inverse(T[:-1]) @ T[1:]
    sigmas = model.step_sigmas(np.linalg.norm(rel_gt[:, :3, 3], axis=1))
    noise = rng.standard_normal(sigmas.shape) * sigmas
    delta = np.tile(np.eye(4), (len(rel_gt), 1, 1))
    if len(rel_gt):
        delta[:, :3, :3] = Rotation.from_rotvec(noise[:, 3:]).as_matrix()
    delta[:, :3, 3] = noise[:, :3]
    rel = rel_gt @ delta
    odom = np.empty_like(T)
    odom[0] = np.eye(4)
    for k in range(len(rel)):
        odom[k + 1] = odom[k] @ rel[k]
    cov = np.zeros((len(rel), 6, 6))
    cov[:, np.arange(6), np.arange(6)] = sigmas**2
    return OdometryResult(T_odom_base=odom, T_rel=rel, covariance=cov, noise=noise)


def _segment_errors(
    T_gt: F64, T_odom: F64, segment_m: float | tuple[float, ...], stride: int
) -> tuple[F64, F64]:
    """Translation (fraction) and rotation (rad/m) errors of KITTI-style segments."""
    gt = np.asarray(T_gt, dtype=np.float64)
    od = np.asarray(T_odom, dtype=np.float64)
    if gt.shape != od.shape or gt.ndim != 3:
        raise ValueError(f"T_gt {gt.shape} and T_odom {od.shape} must both be (N, 4, 4)")
    lengths = (segment_m,) if isinstance(segment_m, (int, float)) else tuple(segment_m)
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(gt[:, :3, 3], axis=0), axis=1))])
    first = np.arange(0, len(gt), max(stride, 1))
    t_err: list[F64] = []
    r_err: list[F64] = []
    for L in lengths:
        last = np.searchsorted(s, s[first] + L)
        ok = last < len(gt)
        i, j = first[ok], last[ok]
        if not len(i):
            continue
        err = se3.inverse(se3.inverse(gt[i]) @ gt[j]) @ (se3.inverse(od[i]) @ od[j])
        t_err.append(np.linalg.norm(err[:, :3, 3], axis=1) / L)
        r_err.append(se3.rotation_angle(err) / L)
    if not t_err:
        raise ConfigError(
            f"trajectory of {s[-1]:.0f} m is shorter than every segment length {lengths}; "
            "use shorter segments"
        )
    return np.concatenate(t_err), np.concatenate(r_err)


def relative_drift(
    T_gt: F64,
    T_odom: F64,
    segment_m: float | tuple[float, ...] = KITTI_SEGMENTS_M,
    *,
    stride: int = 10,
) -> float:
    """Mean relative translational error per metre over segments (the KITTI ``t_err``).

    For start poses every ``stride`` poses and each segment length ``L`` (ground-truth path
    length), ``‖trans((T_gt_i⁻¹ T_gt_j)⁻¹ T_od_i⁻¹ T_od_j)‖ / L``; e.g. 0.01 for 1 %.
    """
    return float(_segment_errors(T_gt, T_odom, segment_m, stride)[0].mean())


def relative_rotation_drift(
    T_gt: F64,
    T_odom: F64,
    segment_m: float | tuple[float, ...] = KITTI_SEGMENTS_M,
    *,
    stride: int = 10,
) -> float:
    """Mean relative rotational error in degrees per metre over segments (the KITTI ``r_err``)."""
    return float(np.degrees(_segment_errors(T_gt, T_odom, segment_m, stride)[1].mean()))
