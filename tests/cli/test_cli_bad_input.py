"""``gmld`` on bad input: one ``gmld: error:`` line naming the file, a non-zero exit, no traceback.

Most cases call ``main()`` in-process; one runs the real interpreter end to end.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import numpy as np
import polars as pl
import pytest
from mcap.writer import Writer

from gmld_logs.cli.main import main
from gmld_logs.geometry.se3 import from_translation_quaternion
from gmld_logs.io.log_writer import LogWriter
from gmld_logs.io.messages import odometry_message, tf_message, transform_stamped
from gmld_logs.io.pointcloud2 import encode_pointcloud2
from gmld_logs.io.typestore import ros2_typestore

T0 = 1_700_000_000_000_000_000
N = 5
PC2 = "sensor_msgs/msg/PointCloud2"
ODOM = "nav_msgs/msg/Odometry"
TF = "tf2_msgs/msg/TFMessage"
_RNG = np.random.default_rng(5)
CLOUDS = [_RNG.uniform(-5, 5, size=(100, 3)).astype(np.float32) for _ in range(N)]
POSES = from_translation_quaternion(
    np.column_stack([np.arange(N, dtype=np.float64), np.zeros((N, 2))]),
    np.tile([0.0, 0.0, 0.0, 1.0], (N, 1)),
)


def write_log(
    path: Path,
    fmt: str = "mcap",
    *,
    clouds: bool = True,
    poses: bool = True,
    pose_msg: Callable[[int, int], object] | None = None,
) -> Path:
    """A small session log; ``clouds``/``poses`` leave those topics out."""
    with LogWriter(path, fmt, chunk_threshold=2048) as w:
        static = tf_message([transform_stamped(T0, "base", "lidar", np.eye(4))])
        w.write("/tf_static", TF, static, T0)
        for i in range(N):
            stamp = T0 + i * 100_000_000
            if poses:
                msg = pose_msg(i, stamp) if pose_msg else None
                msg = msg or odometry_message(stamp, "odom", "base", POSES[i])
                w.write("/odom", ODOM, msg, stamp)
            if clouds:
                cloud = encode_pointcloud2(CLOUDS[i], stamp_ns=stamp, frame_id="lidar")
                w.write("/points", PC2, cloud, stamp)
    return path


def run_gmld(capsys: pytest.CaptureFixture[str], *argv: str | Path) -> tuple[int, str, str]:
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def assert_one_error_line(code: int, out: str, err: str, path: Path) -> None:
    assert code != 0
    assert code != 70, f"internal error instead of a clean one: {err}"
    assert "Traceback" not in out + err
    lines = err.splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("gmld: error: "), err
    assert str(path) in lines[0], err


def _text_mcap(tmp: Path) -> Path:
    path = tmp / "x.mcap"
    path.write_text("this is a text file, no log\n" * 10)
    return path


def _random_bag(tmp: Path) -> Path:
    path = tmp / "x.bag"
    path.write_bytes(np.random.default_rng(1).bytes(4096))
    return path


def _plain_dir(tmp: Path) -> Path:
    path = tmp / "not_a_bag"
    path.mkdir()
    (path / "notes.txt").write_text("hello\n")
    return path


def _db3_file(tmp: Path) -> Path:
    bag = write_log(tmp / "bag", "ros2-sqlite3")
    (db,) = bag.glob("*.db3")
    return db


def _zero_byte(tmp: Path) -> Path:
    path = tmp / "empty.mcap"
    path.touch()
    return path


def _truncated_mcap(tmp: Path) -> Path:
    full = write_log(tmp / "full.mcap").read_bytes()
    path = tmp / "cut.mcap"
    path.write_bytes(full[: len(full) * 2 // 3])
    return path


def _truncated_bag(tmp: Path) -> Path:
    full = write_log(tmp / "full.bag", "ros1").read_bytes()
    path = tmp / "cut.bag"
    path.write_bytes(full[: len(full) // 2])
    return path


def _no_poses(tmp: Path) -> Path:
    return write_log(tmp / "clouds_only.mcap", poses=False)


def _no_clouds(tmp: Path) -> Path:
    return write_log(tmp / "poses_only.bag", "ros1", clouds=False)


def _unknown_types(tmp: Path) -> Path:
    path = tmp / "strings_bag"
    string = ros2_typestore().types["std_msgs/msg/String"]
    with LogWriter(path, "ros2-sqlite3") as w:
        for i in range(3):
            w.write("/chatter", "std_msgs/msg/String", string(data=f"hello {i}"), T0 + i)
    return path


def _json_mcap(tmp: Path) -> Path:
    """An MCAP whose channels carry the needed types, but as JSON instead of CDR."""
    path = tmp / "json.mcap"
    with path.open("wb") as f:
        writer = Writer(f)
        writer.start(profile="", library="test")
        for topic, msgtype in (("/points", PC2), ("/odom", ODOM)):
            schema = writer.register_schema(msgtype, "jsonschema", b'{"type": "object"}')
            channel = writer.register_channel(topic, "json", schema)
            for i in range(3):
                writer.add_message(channel, T0 + i, b'{"header": {}}', T0 + i)
        writer.finish()
    return path


BAD_INPUTS: dict[str, Callable[[Path], Path]] = {
    "missing": lambda tmp: tmp / "missing.mcap",
    "text-as-mcap": _text_mcap,
    "random-bytes-bag": _random_bag,
    "dir-without-metadata": _plain_dir,
    "single-db3": _db3_file,
    "zero-byte": _zero_byte,
    "truncated-mcap": _truncated_mcap,
    "truncated-bag": _truncated_bag,
    "clouds-no-poses": _no_poses,
    "poses-no-clouds": _no_clouds,
    "unknown-types": _unknown_types,
    "json-encoded-mcap": _json_mcap,
}


@pytest.mark.parametrize("case", list(BAD_INPUTS))
def test_ingest_bad_input(case: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    log = BAD_INPUTS[case](tmp_path)
    capsys.readouterr()
    code, out, err = run_gmld(capsys, "ingest", log, "-o", tmp_path / "work")
    assert_one_error_line(code, out, err, log)
    assert code == 2
    keyframes = tmp_path / "work" / "keyframes"
    assert not keyframes.exists() or not any(keyframes.iterdir())


@pytest.mark.parametrize(
    "case",
    [c for c in BAD_INPUTS if c not in ("zero-byte", "clouds-no-poses", "poses-no-clouds")],
)
def test_inspect_bad_input(case: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """Inspect refuses what cannot be read; logs that read but lack topics are shown, exit 0."""
    log = BAD_INPUTS[case](tmp_path)
    capsys.readouterr()
    code, out, err = run_gmld(capsys, "inspect", log)
    if case in ("unknown-types", "json-encoded-mcap"):  # readable: inspect says what it holds
        assert code == 0, err
        assert "Traceback" not in out + err
        return
    assert_one_error_line(code, out, err, log)


@pytest.mark.parametrize("case", ["clouds-no-poses", "poses-no-clouds", "unknown-types"])
def test_inspect_explains_missing_topics(
    case: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    log = BAD_INPUTS[case](tmp_path)
    capsys.readouterr()
    code, out, err = run_gmld(capsys, "inspect", "--json", log)
    assert code == 0, err
    (report,) = json.loads(out)
    assert report["ingest"] is None
    assert report["note"], report


def test_inspect_zero_byte_file_is_empty(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    log = _zero_byte(tmp_path)
    code, out, err = run_gmld(capsys, "inspect", log)
    assert code == 0, err
    assert "empty" in out
    assert err == ""
    code, out, err = run_gmld(capsys, "inspect", "--json", log)
    assert code == 0
    (report,) = json.loads(out)
    assert report["empty"] is True
    assert report["message_count"] == 0


@pytest.mark.parametrize("fmt", ["mcap", "ros2-sqlite3", "ros2-mcap", "ros1"])
def test_inspect_json_counts(fmt: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    log = write_log(tmp_path / {"mcap": "s.mcap", "ros1": "s.bag"}.get(fmt, "s_bag"), fmt)
    code, out, err = run_gmld(capsys, "inspect", "--json", log)
    assert code == 0, err
    (report,) = json.loads(out)
    assert {t["name"]: t["count"] for t in report["topics"]} == {
        "/points": N,
        "/odom": N,
        "/tf_static": 1,
    }
    assert report["ingest"]["points_topic"] == "/points"
    assert report["ingest"]["pose_topic"] == "/odom"


def test_inspect_good_and_bad_logs_together(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    good, bad = write_log(tmp_path / "good.mcap"), _text_mcap(tmp_path)
    code, out, err = run_gmld(capsys, "inspect", "--json", good, bad)
    assert_one_error_line(code, out, err, bad)
    reports = json.loads(out)
    assert reports[0]["message_count"] == 2 * N + 1
    assert "error" in reports[1]


def test_ingest_good_log(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    log = write_log(tmp_path / "session_a.mcap")
    work = tmp_path / "work"
    code, out, err = run_gmld(capsys, "ingest", log, "-o", work)
    assert code == 0, err
    assert (work / "keyframes" / "session_a.parquet").is_file()
    assert "session_a" in out
    assert "Traceback" not in out + err


@pytest.mark.parametrize(
    ("option", "value"),
    [("--pose-tolerance", "-1"), ("--pose-tolerance", "abc"), ("--keyframe-distance", "0")],
)
def test_bad_option_values(
    option: str, value: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    log = write_log(tmp_path / "s.mcap")
    code, _, err = run_gmld(capsys, "ingest", log, "-o", tmp_path / "w", option, value)
    assert code == 2
    lines = err.splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("gmld: error: ")
    assert option in lines[0]
    assert not (tmp_path / "w").exists()


@pytest.mark.parametrize(
    "argv", [["ingest"], ["ingest", "x.mcap"], ["bogus"], ["inspect", "--bogus", "x.mcap"]]
)
def test_usage_errors_are_one_line(argv: list[str], capsys: pytest.CaptureFixture[str]) -> None:
    code, out, err = run_gmld(capsys, *argv)
    assert code == 2
    assert len(err.splitlines()) == 1, err
    assert err.startswith("gmld: error: ")
    assert "Traceback" not in out + err


def test_pose_graph_with_two_logs_is_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    a, b = write_log(tmp_path / "a.mcap"), write_log(tmp_path / "b.mcap")
    graph = tmp_path / "a.g2o"
    graph.write_text("")
    code, _, err = run_gmld(capsys, "ingest", a, b, "-o", tmp_path / "w", "--pose-graph", graph)
    assert code == 2
    assert len(err.splitlines()) == 1, err
    assert err.startswith("gmld: error: ") and "--pose-graph" in err
    assert not (tmp_path / "w").exists()


def _zero_quaternion_odometry(i: int, stamp: int) -> object:
    msg = odometry_message(stamp, "odom", "base", POSES[i])
    if i == 2:
        q = msg.pose.pose.orientation
        q.x = q.y = q.z = q.w = 0.0
    return msg


def test_pose_with_zero_quaternion(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """One broken pose is a per-message fault: skipped and counted, or a clean error."""
    log = write_log(tmp_path / "zq.mcap", pose_msg=_zero_quaternion_odometry)
    code, out, err = run_gmld(capsys, "ingest", log, "-o", tmp_path / "w")
    assert code == 0, err
    assert "1 pose/tf messages undecodable" in out
    session = pl.read_parquet(tmp_path / "w" / "sessions" / "zq.parquet")
    assert session["pose_undecodable"].item() == 1
    assert session["skipped_no_pose"].item() <= 1  # the cloud of the broken pose may be lost


def test_subprocess_truncated_mcap_no_traceback(tmp_path: Path) -> None:
    """End to end through the interpreter: a clean line on stderr, exit 2, nothing else."""
    log = _truncated_mcap(tmp_path)
    env = {**os.environ, "COLUMNS": "60"}  # a narrow terminal must not wrap the line either
    proc = subprocess.run(
        [sys.executable, "-m", "gmld_logs.cli.main", "ingest", str(log), "-o", str(tmp_path / "w")],
        capture_output=True,
        text=True,
        timeout=120,
        env=env,
        check=False,
    )
    assert proc.returncode == 2, proc.stderr
    assert "Traceback" not in proc.stdout + proc.stderr
    lines = proc.stderr.splitlines()
    assert len(lines) == 1, proc.stderr
    assert lines[0].startswith("gmld: error: ") and str(log) in lines[0]


@pytest.mark.parametrize(
    ("option", "value"),
    [
        ("--crop-radius", "-1"),
        ("--crop-radius", "far"),
        ("--batch", "0"),
        ("--yaws", "0"),
        ("--yaw-average", "0"),
    ],
)
def test_describe_bad_option_values(
    option: str, value: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    code, out, err = run_gmld(capsys, "describe", tmp_path, option, value)
    assert code != 0
    assert len(err.splitlines()) == 1, err
    assert option in err
    assert "Traceback" not in out + err


def test_describe_fpfh_with_a_yaw_average_is_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    code, out, err = run_gmld(
        capsys, "describe", tmp_path, "--method", "fpfh", "--yaw-average", "2"
    )
    assert code != 0
    assert len(err.splitlines()) == 1 and "--yaw-average" in err, err
    assert "Traceback" not in out + err
