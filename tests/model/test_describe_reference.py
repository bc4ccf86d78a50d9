"""The shipped weights describe a fixed small cloud as they did when the reference was stored.

``data/describe_reference.npz`` holds a 0.3 m-voxelised simulated HDL-64E keyframe within 12 m
of its sensor (seed 5 of ``tools/bench_describe.py``'s procedural run) and the keypoints,
descriptors, covariances and normals the shipped weights gave it, on the CPU. Speed work on the
model (neighbour search, KPConv, keypoints, transformer) must keep them to float tolerance, so
that merges find the same loop closures. Regenerate only for new weights or a deliberate change
of the model: ``.venv/bin/python tests/model/test_describe_reference.py`` (describes the stored
cloud again).
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from gmld_logs.model.describer import GmldDescriber, default_weights
from gmld_logs.stages.describe import KeyframeDescription

REFERENCE = Path(__file__).parent / "data" / "describe_reference.npz"
CROP_M = 12.0
# Float rounding only: the reference and the code under test run the same operations up to
# summation order; a different neighbour list or keypoint would move values by far more.
POINT_TOL_M = 1e-4
DESCRIPTOR_TOL = 1e-4  # max abs difference of unit-length 256-d descriptors (values ~0.06)
COVARIANCE_TOL = 1e-5  # m^2
NORMAL_TOL = 1e-3


def _describe(points: np.ndarray) -> KeyframeDescription:
    return GmldDescriber(default_weights(), "cpu", crop_radius=CROP_M).describe(points)


def test_shipped_weights_describe_the_reference_cloud_as_stored() -> None:
    ref = np.load(REFERENCE)
    found = _describe(ref["points"])
    assert found.keypoints.shape == ref["keypoints"].shape
    assert np.abs(found.keypoints - ref["keypoints"]).max() <= POINT_TOL_M
    assert np.abs(found.descriptors - ref["descriptors"]).max() <= DESCRIPTOR_TOL
    assert np.abs(found.covariances - ref["covariances"]).max() <= COVARIANCE_TOL
    assert np.abs(found.normals - ref["normals"]).max() <= NORMAL_TOL


def test_the_reference_is_small_and_not_trivial() -> None:
    ref = np.load(REFERENCE)
    assert REFERENCE.stat().st_size < 200_000
    assert len(ref["keypoints"]) >= 50
    norms = np.linalg.norm(ref["descriptors"], axis=1)
    np.testing.assert_allclose(norms, 1.0, atol=1e-5)


def _regenerate(clouds: Path | None) -> None:
    """Store the reference: the stored cloud described again, or (``clouds``, an ``.npz`` of raw
    keyframes) its first keyframe cropped and voxelised."""
    from gmld_logs.geometry.voxel import voxel_downsample
    from gmld_logs.model.pairs import crop_cloud

    if clouds is None:
        points = np.load(REFERENCE)["points"]
    else:
        raw = np.load(clouds)["arr_0"]
        points = voxel_downsample(crop_cloud(raw, None, CROP_M).astype(np.float32), 0.3)[0]
    found = _describe(points)
    REFERENCE.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(
        REFERENCE,
        points=points.astype(np.float32),
        keypoints=found.keypoints,
        descriptors=found.descriptors,
        covariances=found.covariances,
        normals=found.normals,
    )
    print(f"{REFERENCE}: {len(points)} points, {len(found.keypoints)} keypoints")


if __name__ == "__main__":
    if len(sys.argv) > 2:
        raise SystemExit(f"usage: {sys.argv[0]} [CLOUDS.npz] (raw keyframes, arr_0 first)")
    _regenerate(Path(sys.argv[1]) if len(sys.argv) == 2 else None)
