"""The describe stage: rows per keyframe, reuse of what the same model described, FPFH."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from gmld_logs.errors import StageError
from gmld_logs.ingest.session import ingest_log
from gmld_logs.sim.simulate import SimulateOptions, simulate
from gmld_logs.stages.describe import (
    KeyframeDescription,
    describe_session,
    descriptors_path,
    read_descriptions,
)
from gmld_logs.stages.fpfh import FPFH_DIM, FpfhDescriber


class CountingDescriber:
    """Keypoints = the first points; descriptors = their coordinates; counts its calls."""

    method = "counting"

    def __init__(self, model_id: str = "m1") -> None:
        self.model_id = model_id
        self.calls = 0

    def describe(self, points: np.ndarray) -> KeyframeDescription:
        self.calls += 1
        kp = points[:10]
        return KeyframeDescription(
            kp,
            np.tile(kp, (1, 2)),
            np.tile(np.eye(3), (10, 1, 1)),
            np.tile([0.0, 0.0, 1.0], (10, 1)).astype(np.float32),
        )


@pytest.fixture(scope="module")
def work(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("describe")
    (out,) = simulate(
        SimulateOptions(
            trajectory="procedural",
            procedural_length_m=300,
            sessions=1,
            max_keyframes=3,
            sensor="vlp16",
            workers=1,
        ),
        root / "sim",
    )
    ingest_log(out.log, root / "work")
    return root / "work"


def test_rows_round_trip_and_reuse(work: Path) -> None:
    d = CountingDescriber()
    assert describe_session(work, "session_0", d) == (3, 0)
    assert d.calls == 3
    rows = read_descriptions(descriptors_path(work, "session_0", "counting"))
    assert [k for k, _ in rows] == [0, 1, 2]
    first = rows[0][1]
    assert first.keypoints.shape == (10, 3)
    np.testing.assert_array_equal(first.descriptors, np.tile(first.keypoints, (1, 2)))
    assert describe_session(work, "session_0", d) == (0, 3)  # same model: nothing recomputed
    assert d.calls == 3
    other = CountingDescriber("m2")
    assert describe_session(work, "session_0", other) == (3, 0)  # another model: recomputed


def test_a_session_in_step_is_not_rewritten(work: Path) -> None:
    d = CountingDescriber("m3")
    describe_session(work, "session_0", d)
    path = descriptors_path(work, "session_0", "counting")
    before = path.stat().st_mtime_ns, path.stat().st_ino
    seen: list[tuple[int, int]] = []
    assert describe_session(work, "session_0", d, progress=lambda a, b: seen.append((a, b))) == (
        0,
        3,
    )
    assert (path.stat().st_mtime_ns, path.stat().st_ino) == before  # left as it was
    assert seen[-1] == (3, 3)
    assert d.calls == 3


def test_fpfh_describer_on_grid_keypoints(work: Path) -> None:
    assert describe_session(work, "session_0", FpfhDescriber()) == (3, 0)
    rows = read_descriptions(descriptors_path(work, "session_0", "fpfh"))
    found = rows[0][1]
    assert found.descriptors.shape == (len(found.keypoints), FPFH_DIM)
    assert len(found.keypoints) > 20
    assert np.isfinite(found.descriptors).all()
    assert np.allclose(np.linalg.norm(found.normals, axis=1), 1.0, atol=1e-4)


def test_missing_session_is_a_stage_error(work: Path) -> None:
    with pytest.raises(StageError, match="run `gmld ingest` first"):
        describe_session(work, "nope", CountingDescriber())


def test_a_renumbered_keyframe_is_described_again(work: Path, tmp_path: Path) -> None:
    import shutil

    import pyarrow as pa
    import pyarrow.compute as pc

    from gmld_logs.tables import read_table, write_table

    copy = tmp_path / "work"
    shutil.copytree(work, copy)
    d = CountingDescriber("renumber")
    assert describe_session(copy, "session_0", d) == (3, 0)
    path = copy / "keyframes" / "session_0.parquet"
    table = read_table("keyframes", path)
    moved = pc.add(table["stamp_ns"], pa.array([0, 1, 0], pa.int64()))
    write_table("keyframes", table.set_column(2, "stamp_ns", moved), path)
    assert describe_session(copy, "session_0", d) == (1, 2)  # keyframe 1 is another cloud now


class PreparingDescriber(CountingDescriber):
    """CountingDescriber split into prepare (records its thread) and run (records the order)."""

    def __init__(self, model_id: str = "p1", fail_on: int | None = None) -> None:
        super().__init__(model_id)
        self.threads: list[str] = []
        self.order: list[float] = []
        self.fail_on = fail_on

    def prepare(self, points: np.ndarray) -> np.ndarray:
        import threading

        self.threads.append(threading.current_thread().name)
        if self.fail_on is not None and len(self.threads) == self.fail_on:
            raise ValueError("prepare failed")
        return points

    def run(self, prepared: np.ndarray) -> KeyframeDescription:
        self.order.append(float(prepared[0, 0]))
        return self.describe(prepared)


def _copy(work: Path, to: Path) -> Path:
    """The work directory without the descriptors earlier tests wrote."""
    import shutil

    shutil.copytree(work, to, ignore=shutil.ignore_patterns("descriptors"))
    return to


def test_batched_describe_writes_the_same_rows(work: Path, tmp_path: Path) -> None:
    one, three = _copy(work, tmp_path / "one"), _copy(work, tmp_path / "three")
    plain, ahead = PreparingDescriber(), PreparingDescriber()
    assert describe_session(one, "session_0", plain, batch=1) == (3, 0)
    assert plain.threads == []  # batch 1: describe() on the calling thread
    assert describe_session(three, "session_0", ahead, batch=3) == (3, 0)
    assert len(ahead.threads) == 3
    assert all(name != "MainThread" for name in ahead.threads)
    a = read_descriptions(descriptors_path(one, "session_0", "counting"))
    b = read_descriptions(descriptors_path(three, "session_0", "counting"))
    assert [k for k, _ in a] == [k for k, _ in b] == [0, 1, 2]
    for (_, x), (_, y) in zip(a, b, strict=True):
        np.testing.assert_array_equal(x.keypoints, y.keypoints)
        np.testing.assert_array_equal(x.descriptors, y.descriptors)
    firsts = [float(d.keypoints[0, 0]) for _, d in b]
    assert ahead.order == firsts  # the model ran in keyframe order


def test_a_failing_prepare_writes_no_table(work: Path, tmp_path: Path) -> None:
    copy = _copy(work, tmp_path / "w")
    with pytest.raises(ValueError, match="prepare failed"):
        describe_session(copy, "session_0", PreparingDescriber(fail_on=2), batch=2)
    assert not descriptors_path(copy, "session_0", "counting").exists()


def test_batch_below_one_is_refused(work: Path) -> None:
    from gmld_logs.errors import ConfigError

    with pytest.raises(ConfigError, match="batch 0"):
        describe_session(work, "session_0", CountingDescriber(), batch=0)


def test_learned_describer_batched_equals_one_at_a_time(work: Path, tmp_path: Path) -> None:
    from gmld_logs.model.describer import GmldDescriber

    one, two = _copy(work, tmp_path / "one"), _copy(work, tmp_path / "two")
    describer = GmldDescriber()
    describe_session(one, "session_0", describer, batch=1)
    describe_session(two, "session_0", describer, batch=2)
    a = read_descriptions(descriptors_path(one, "session_0", "gmld"))
    b = read_descriptions(descriptors_path(two, "session_0", "gmld"))
    for (_, x), (_, y) in zip(a, b, strict=True):
        np.testing.assert_allclose(x.keypoints, y.keypoints, atol=1e-5)
        np.testing.assert_allclose(x.descriptors, y.descriptors, atol=1e-5)


def test_worker_processes_write_the_rows_of_one_process(work: Path, tmp_path: Path) -> None:
    """describe.workers: the same keyframes, in order, with the same keypoints and descriptors
    (to float rounding: a worker runs torch with one thread)."""
    from gmld_logs.model.describer import GmldDescriber
    from gmld_logs.stages.describe_workers import DescriberSpec, DescribeWorkers

    one, pool = _copy(work, tmp_path / "one"), _copy(work, tmp_path / "pool")
    describer = GmldDescriber(crop_radius="training")
    assert describe_session(one, "session_0", describer) == (3, 0)
    with DescribeWorkers(DescriberSpec("gmld", None, "cpu", "training"), 2) as workers:
        assert describe_session(pool, "session_0", describer, workers=workers) == (3, 0)
        assert describe_session(pool, "session_0", describer, workers=workers) == (0, 3)
    a = read_descriptions(descriptors_path(one, "session_0", "gmld"))
    b = read_descriptions(descriptors_path(pool, "session_0", "gmld"))
    assert [k for k, _ in a] == [k for k, _ in b] == [0, 1, 2]
    for (_, x), (_, y) in zip(a, b, strict=True):
        assert len(x.keypoints) == len(y.keypoints) > 0
        np.testing.assert_allclose(x.keypoints, y.keypoints, atol=1e-4)
        np.testing.assert_allclose(x.descriptors, y.descriptors, atol=1e-4)
        np.testing.assert_allclose(x.covariances, y.covariances, atol=1e-4)


def test_worker_processes_are_for_the_cpu() -> None:
    from gmld_logs.errors import ConfigError
    from gmld_logs.stages.describe_workers import DescriberSpec, DescribeWorkers

    with pytest.raises(ConfigError, match="workers"):
        DescribeWorkers(DescriberSpec("gmld", None, "cuda", "training"), 2)
    with pytest.raises(ConfigError, match="at least 2"):
        DescribeWorkers(DescriberSpec("gmld", None, "cpu", "training"), 1)


def test_cuda_without_a_cuda_device_is_a_config_error() -> None:
    import torch

    from gmld_logs.errors import ConfigError
    from gmld_logs.model.describer import GmldDescriber

    if torch.cuda.is_available():
        pytest.skip("this machine has a CUDA device")
    with pytest.raises(ConfigError, match="no CUDA device"):
        GmldDescriber(device="cuda")


def test_turned_passes_store_one_reusable_table_per_hypothesis(work: Path, tmp_path: Path) -> None:
    from gmld_logs.stages.yaw_search import describe_session_turned, turned_method, yaw_rotations

    here = _copy(work, tmp_path / "turned")
    d = CountingDescriber()
    describe_session(here, "session_0", d)
    assert describe_session_turned(here, "session_0", d, 4) == (9, 0)  # 3 headings x 3
    assert describe_session_turned(here, "session_0", d, 4) == (0, 9)  # reused
    plain = dict(read_descriptions(descriptors_path(here, "session_0", "counting")))
    for h in (1, 2, 3):
        path = descriptors_path(here, "session_0", turned_method("counting", h, 4))
        for k, found in read_descriptions(path):
            # keypoints (the cloud's first points) come back in the sensor frame; descriptors
            # (their coordinates in the turned cloud) do not
            np.testing.assert_allclose(found.keypoints, plain[k].keypoints, atol=1e-4)
            turned = plain[k].keypoints.astype(np.float64) @ yaw_rotations(4)[h].T
            np.testing.assert_allclose(found.descriptors[:, :3], turned, atol=1e-4)


def test_cli_describe_with_yaws_writes_the_turned_table(work: Path, tmp_path: Path) -> None:
    from gmld_logs.cli.main import main
    from gmld_logs.stages.yaw_search import turned_method

    here = _copy(work, tmp_path / "cli")
    assert main(["describe", str(here), "--yaws", "2"]) == 0
    plain = read_descriptions(descriptors_path(here, "session_0", "gmld"))
    turned = read_descriptions(descriptors_path(here, "session_0", turned_method("gmld", 1, 2)))
    assert [k for k, _ in turned] == [k for k, _ in plain] == [0, 1, 2]
    from scipy.spatial import cKDTree

    for (_, a), (_, b) in zip(plain, turned, strict=True):
        # the keypoints of the cloud turned by 180 deg, turned back: near the plain ones
        near, _ = cKDTree(a.keypoints).query(b.keypoints)
        far, _ = cKDTree(a.keypoints).query(b.keypoints * np.array([-1.0, -1.0, 1.0]))
        assert np.median(near) < 0.5 < np.median(far), (np.median(near), np.median(far))


def test_cli_describe_with_a_yaw_average_redescribes_the_same_keypoints(
    work: Path, tmp_path: Path
) -> None:
    import pyarrow.parquet as pq

    from gmld_logs.cli.main import main

    here = _copy(work, tmp_path / "cli")
    path = descriptors_path(here, "session_0", "gmld")
    assert main(["describe", str(here)]) == 0
    plain = read_descriptions(path)
    assert main(["describe", str(here), "--yaw-average", "2"]) == 0
    models = set(pq.read_table(path, columns=["model_id"])["model_id"].to_pylist())
    assert len(models) == 1 and "yaw average 2" in models.pop()  # redescribed, not kept
    averaged = read_descriptions(path)
    assert [k for k, _ in averaged] == [k for k, _ in plain] == [0, 1, 2]
    for (_, a), (_, b) in zip(plain, averaged, strict=True):
        assert np.array_equal(a.keypoints, b.keypoints)  # the cloud as logged keeps them
        assert not np.allclose(a.descriptors, b.descriptors)
        assert np.allclose(np.linalg.norm(b.descriptors, axis=1), 1.0, atol=1e-5)
