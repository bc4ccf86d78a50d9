"""Yaw hypotheses: descriptions of a turned cloud come back in the sensor frame, and the data
(never the ground truth) pick the hypothesis that faces the target. Yaw averages: descriptors
averaged over the headings no longer depend on where the cloud points."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from gmld_logs.model.registration import register_from_descriptors
from gmld_logs.stages.describe import KeyframeDescription
from gmld_logs.stages.verify import VerifyConfig, coarse_over_yaws
from gmld_logs.stages.yaw_search import (
    YawAveragedDescriber,
    average_over_yaws,
    averaged_over_yaws,
    correspondences_per_yaw,
    describe_at_yaws,
    svd_over_yaws,
    turned_back,
    yaw_rotations,
)


class _FacingDescriber:
    """Keypoints = the points; descriptor = the point about the cloud's centroid, in the axes
    the cloud is given in: blind to translation, and matching only clouds that face alike."""

    method = "facing"
    model_id = "facing"

    def describe(self, points: NDArray[np.float32]) -> KeyframeDescription:
        pts = np.asarray(points, np.float32)
        n = len(pts)
        normals = np.tile(np.array([1.0, 0.0, 0.0], np.float32), (n, 1))
        cov = np.tile(np.diag(np.array([1.0, 2.0, 3.0], np.float32)), (n, 1, 1))
        return KeyframeDescription(pts.copy(), self.features(pts - pts.mean(0)), cov, normals)

    @staticmethod
    def features(centred: NDArray[np.float32]) -> NDArray[np.float32]:
        return centred


class _FacingSquaresDescriber(_FacingDescriber):
    """As :class:`_FacingDescriber` with the squared coordinates too, so that its mean over
    quarter turns still tells the points apart."""

    @staticmethod
    def features(centred: NDArray[np.float32]) -> NDArray[np.float32]:
        return np.concatenate([centred, centred**2 / 10.0], axis=1)


def _turn(yaw_deg: float, t: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> NDArray[np.float64]:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("z", yaw_deg, degrees=True).as_matrix()
    T[:3, 3] = t
    return T


def _pair(yaw_deg: float) -> tuple[NDArray[np.float32], NDArray[np.float32], NDArray[np.float64]]:
    """A source cloud, the target (the same points seen turned and moved), ``T_target_source``."""
    src = np.random.default_rng(5).uniform(-10.0, 10.0, (300, 3)).astype(np.float32)
    T = _turn(yaw_deg, (1.5, -0.7, 0.2))
    dst = (src.astype(np.float64) @ T[:3, :3].T + T[:3, 3]).astype(np.float32)
    return src, dst, T


def _errors(T: NDArray[np.float64], T_true: NDArray[np.float64]) -> tuple[float, float]:
    E = np.linalg.inv(T_true) @ T
    angle = np.degrees(np.arccos(np.clip((np.trace(E[:3, :3]) - 1) / 2, -1, 1)))
    return float(angle), float(np.linalg.norm(E[:3, 3]))


def test_rotations_start_at_the_identity_and_step_evenly() -> None:
    R = yaw_rotations(4)
    assert np.allclose(R[0], np.eye(3))
    assert np.allclose(R[3], _turn(270.0)[:3, :3])
    with pytest.raises(ValueError, match="at least 1"):
        yaw_rotations(0)


def test_turned_descriptions_come_back_in_the_sensor_frame() -> None:
    src, _, _ = _pair(0.0)
    found = describe_at_yaws(_FacingDescriber(), src, 4)
    assert len(found) == 4
    for h, d in enumerate(found):
        assert np.allclose(d.keypoints, src, atol=1e-4)
        assert np.allclose(d.normals @ yaw_rotations(4)[h].T, [1.0, 0.0, 0.0], atol=1e-6)
        assert np.allclose(
            d.covariances[0],
            _turn(-90.0 * h)[:3, :3] @ np.diag([1.0, 2.0, 3.0]) @ _turn(-90.0 * h)[:3, :3].T,
            atol=1e-5,
        )
    assert not np.allclose(found[1].descriptors, found[0].descriptors)  # seen turned
    same = turned_back(found[0], np.eye(3))
    assert np.array_equal(same.keypoints, found[0].keypoints)


@pytest.mark.parametrize("yaw_deg", [90.0, 180.0, -90.0])
def test_the_hypothesis_facing_the_target_wins(yaw_deg: float) -> None:
    src, dst, T_true = _pair(yaw_deg)
    describer = _FacingDescriber()
    target = describer.describe(dst)
    expected = round((yaw_deg % 360.0) / 90.0)
    pairs = correspondences_per_yaw(describe_at_yaws(describer, src, 4), target, 256)
    for fit in (
        svd_over_yaws(pairs),
        coarse_over_yaws(pairs, VerifyConfig(s=256)),
    ):
        assert fit.hypothesis == expected
        assert fit.T is not None
        re, te = _errors(fit.T, T_true)
        assert re < 1e-3 and te < 1e-3
    only_as_logged = svd_over_yaws(
        correspondences_per_yaw(describe_at_yaws(describer, src, 1), target, 256)
    )
    assert only_as_logged.T is not None
    assert _errors(only_as_logged.T, T_true)[0] > 5.0  # the clouds face apart: it fails


def test_no_pose_without_correspondences() -> None:
    empty = KeyframeDescription(
        np.zeros((0, 3), np.float32),
        np.zeros((0, 3), np.float32),
        np.zeros((0, 3, 3), np.float32),
        np.zeros((0, 3), np.float32),
    )
    src, _, _ = _pair(0.0)
    sources = describe_at_yaws(_FacingDescriber(), src, 2)
    pairs = correspondences_per_yaw(sources, empty, 256)
    assert svd_over_yaws(pairs).T is None
    assert coarse_over_yaws(pairs, VerifyConfig()).T is None


def _description(kp: list[list[float]], de: list[list[float]]) -> KeyframeDescription:
    n = len(kp)
    return KeyframeDescription(
        np.asarray(kp, np.float32),
        np.asarray(de, np.float32),
        np.zeros((n, 3, 3), np.float32),
        np.zeros((n, 3), np.float32),
    )


def test_average_takes_the_nearest_keypoint_within_the_radius() -> None:
    first = _description([[0, 0, 0], [10, 0, 0]], [[1, 0], [0, 1]])
    near = _description([[0.2, 0, 0], [13, 0, 0]], [[0, 1], [1, 0]])  # 0.2 m / 3 m away
    mean = average_over_yaws([first, near], radius=0.6)
    assert np.array_equal(mean.keypoints, first.keypoints)
    assert np.allclose(mean.descriptors, [[0.5**0.5, 0.5**0.5], [0, 1]])  # second: only its own
    assert np.allclose(average_over_yaws([first, near], radius=5.0).descriptors[1], [0.5**0.5] * 2)
    assert np.array_equal(average_over_yaws([first]).descriptors, first.descriptors)
    with pytest.raises(ValueError, match="no descriptions"):
        average_over_yaws([])


def test_averaged_descriptors_do_not_depend_on_the_heading() -> None:
    src, dst, _ = _pair(90.0)
    describer = YawAveragedDescriber(_FacingSquaresDescriber(), 4)
    a, b = describer.describe(src), describer.describe(dst)
    assert np.array_equal(a.keypoints, src)  # the cloud as logged keeps its keypoints
    assert np.allclose(a.descriptors, b.descriptors, atol=1e-5)  # a quarter turn: the same
    plain = _FacingSquaresDescriber()
    assert not np.allclose(plain.describe(src).descriptors, plain.describe(dst).descriptors)


@pytest.mark.parametrize("yaw_deg", [90.0, 180.0])
def test_averaged_descriptors_register_clouds_that_face_apart(yaw_deg: float) -> None:
    src, dst, T_true = _pair(yaw_deg)

    def register(describer: object) -> tuple[float, float]:
        a, b = describer.describe(src), describer.describe(dst)  # type: ignore[attr-defined]
        T, _ = register_from_descriptors(
            torch.from_numpy(a.keypoints),
            torch.from_numpy(a.descriptors),
            torch.from_numpy(b.keypoints),
            torch.from_numpy(b.descriptors),
            s=256,
        )
        return _errors(T.double().numpy(), T_true)

    re, te = register(YawAveragedDescriber(_FacingSquaresDescriber(), 4))
    assert re < 1e-2 and te < 1e-2
    assert register(_FacingSquaresDescriber())[0] > 5.0  # as logged: it fails


def test_yaw_averaged_describer_names() -> None:
    base = _FacingDescriber()
    assert averaged_over_yaws(base, 1) is base
    averaged = averaged_over_yaws(base, 8)
    assert isinstance(averaged, YawAveragedDescriber)
    assert averaged.method == "facing"  # the method's tables, redescribed: another model_id
    assert averaged.model_id != base.model_id and "yaw average 8" in averaged.model_id
    with pytest.raises(ValueError, match="at least 2"):
        YawAveragedDescriber(base, 1)
