"""Real logs from other recorders: every one inspects; the message types ingest needs decode."""

from __future__ import annotations

import collections
import json
from pathlib import Path

import numpy as np
import pytest

from gmld_logs.ingest.inspect import inspect_log
from gmld_logs.io.formats import open_log
from gmld_logs.io.pointcloud2 import decode_pointcloud2
from gmld_logs.io.ros_poses import pose_samples, transform_records

EMPTY = {"empty-file.bag", "no-messages.bag", "empty_bag"}


def _logs(root: Path) -> list[Path]:
    logs = [
        p
        for p in root.rglob("*")
        if p.is_file()
        and p.suffix in (".mcap", ".bag")
        and not (p.parent / "metadata.yaml").exists()
    ]
    logs += [p.parent for p in root.rglob("metadata.yaml")]
    return sorted(logs)


def test_every_shared_log_inspects(shared_data: Path) -> None:
    logs = _logs(shared_data / "logs")
    assert len(logs) == 16
    for path in logs:
        report = inspect_log(path)
        assert report["empty"] == (path.name in EMPTY), path
        if not report["empty"]:
            assert report["message_count"] == sum(t["count"] for t in report["topics"]) > 0


@pytest.mark.parametrize("bag", ["test_bag_mcap", "test_bag_sqlite3"])
def test_rosbags_rs_messages_decode(shared_data: Path, bag: str) -> None:
    path = shared_data / "logs" / "rosbags-rs" / bag
    wanted = {
        "/test/sensor_msgs/point_cloud2": "cloud",
        "/test/nav_msgs/odometry": "pose",
        "/test/nav_msgs/path": "pose",
        "/test/geometry_msgs/pose_stamped": "pose",
        "/test/geometry_msgs/pose_with_covariance_stamped": "pose",
        "/test/tf2_msgs/tf_message": "tf",
    }
    seen: collections.Counter[str] = collections.Counter()
    with open_log(path) as log:
        for raw in log.messages(wanted):
            msg = log.decode(raw)
            kind = wanted[raw.topic]
            if kind == "cloud":
                cloud = decode_pointcloud2(msg)
                assert cloud.xyz.ndim == 2
                assert cloud.xyz.shape[1] == 3
            elif kind == "pose":
                for _, _, _, T, _ in pose_samples(raw.msgtype, msg):
                    assert np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-9)
            else:
                records = transform_records(msg, is_static=False)
                assert all(r.T_parent_child.shape == (4, 4) for r in records)
            seen[raw.topic] += 1
    assert seen == dict.fromkeys(wanted, 2)


def _expected_counts(spec: Path) -> dict[str, int]:
    records = json.loads(spec.read_text())["records"]
    topics: dict[str, str] = {}
    counts: collections.Counter[str] = collections.Counter()
    for record in records:
        fields = dict(record["fields"])
        if record["type"] == "Channel":
            topics[fields["id"]] = fields["topic"]
        elif record["type"] == "Message":
            counts[topics[fields["channel_id"]]] += 1
    return dict(counts)


def test_mcap_conformance_counts(shared_data: Path) -> None:
    specs = sorted((shared_data / "mcap-conformance").glob("*/*.json"))
    assert len(specs) > 400
    for spec in specs:
        report = inspect_log(spec.with_suffix(".mcap"))
        got = {t["name"]: t["count"] for t in report["topics"] if t["count"]}
        assert got == _expected_counts(spec), spec.name
