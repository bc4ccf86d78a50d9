"""Tests for the g2o 3-D pose graph reader and writer."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from gmld_logs.errors import LogReadError, OutputError
from gmld_logs.geometry import se3
from gmld_logs.io.g2o import PoseGraph, read_g2o, write_g2o

DATA = (Path(__file__).resolve().parents[2] / ".." / "shared" / "data").resolve()
GARAGE = DATA / "pose_graphs" / "parking-garage.g2o"


@pytest.fixture(scope="module")
def garage() -> PoseGraph:
    if not GARAGE.is_file():
        pytest.skip(f"shared data set not present: {GARAGE}")
    return read_g2o(GARAGE)


def test_garage_loads_every_vertex_and_edge(garage: PoseGraph) -> None:
    tags = [line.split()[0] for line in GARAGE.read_text().splitlines() if line.strip()]
    n_vertices = tags.count("VERTEX_SE3:QUAT")
    n_edges = tags.count("EDGE_SE3:QUAT")
    assert (n_vertices, n_edges) == (1661, 6275)
    assert garage.vertex_ids.shape == (n_vertices,)
    assert garage.poses.shape == (n_vertices, 4, 4)
    assert garage.edges_from.shape == garage.edges_to.shape == (n_edges,)
    assert garage.T_from_to.shape == (n_edges, 4, 4)
    assert garage.information.shape == (n_edges, 6, 6)
    assert garage.vertex_ids.dtype == np.int64
    assert np.all(np.diff(garage.vertex_ids) > 0)
    assert garage.fixed == frozenset()


def test_garage_vertices_compose_odometry_edges(garage: PoseGraph) -> None:
    # The vertices of this data set are the initial guess, i.e. chained odometry, so each
    # odometry edge matches the relative pose of its vertices up to the file's 6 digits.
    odo = garage.edges_to == garage.edges_from + 1
    assert odo.sum() == len(garage.vertex_ids) - 1
    pose_from = garage.poses[garage.indices(garage.edges_from[odo])]
    pose_to = garage.poses[garage.indices(garage.edges_to[odo])]
    err = se3.inverse(garage.T_from_to[odo]) @ se3.inverse(pose_from) @ pose_to
    trans_err = np.linalg.norm(err[:, :3, 3], axis=1)
    rot_err = se3.rotation_angle(err)
    assert np.median(trans_err) < 1e-4
    assert trans_err.max() < 1e-3
    assert np.median(rot_err) < 1e-4
    assert rot_err.max() < 1e-3
    # Loop closures, by contrast, disagree with the unoptimised vertices.
    loop = ~odo
    pose_from = garage.poses[garage.indices(garage.edges_from[loop])]
    pose_to = garage.poses[garage.indices(garage.edges_to[loop])]
    err = se3.inverse(garage.T_from_to[loop]) @ se3.inverse(pose_from) @ pose_to
    assert np.median(np.linalg.norm(err[:, :3, 3], axis=1)) > 0.1


def test_garage_information_is_symmetric_positive_definite(garage: PoseGraph) -> None:
    info = garage.information
    np.testing.assert_array_equal(info, np.swapaxes(info, 1, 2))
    # Some edges of this data set are nearly singular in yaw (eigenvalue ~1e-10) but all are > 0.
    assert np.linalg.eigvalsh(info).min() > 0
    np.linalg.cholesky(info)
    # g2o stores rotation information ~4 over q_xyz; over the rotation vector it is ~1.
    first = info[0]
    np.testing.assert_allclose(np.diag(first), [1, 1, 1, 1.000183, 0.999925, 1.000295], rtol=1e-5)


def _random_graph(seed: int = 0) -> PoseGraph:
    rng = np.random.default_rng(seed)
    ids = np.array([2, 5, 7, 11, 40], dtype=np.int64)
    quats = rng.normal(size=(len(ids), 4))
    poses = se3.from_translation_quaternion(rng.normal(scale=10, size=(len(ids), 3)), quats)
    edges_from = np.array([2, 5, 7, 11, 40, 2], dtype=np.int64)
    edges_to = np.array([5, 7, 11, 40, 2, 2], dtype=np.int64)
    rel = se3.from_translation_quaternion(
        rng.normal(size=(len(edges_from), 3)), rng.normal(size=(len(edges_from), 4))
    )
    a = rng.normal(size=(len(edges_from), 6, 6))
    info = a @ np.swapaxes(a, 1, 2) + 6 * np.eye(6)
    return PoseGraph(ids, poses, edges_from, edges_to, rel, info, frozenset({2, 11}))


def test_round_trip_synthetic(tmp_path: Path) -> None:
    graph = _random_graph()
    path = tmp_path / "graph.g2o"
    write_g2o(path, graph)
    again = read_g2o(path)
    np.testing.assert_array_equal(again.vertex_ids, graph.vertex_ids)
    np.testing.assert_array_equal(again.edges_from, graph.edges_from)
    np.testing.assert_array_equal(again.edges_to, graph.edges_to)
    np.testing.assert_allclose(again.poses, graph.poses, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(again.T_from_to, graph.T_from_to, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(again.information, graph.information, rtol=1e-9, atol=1e-12)
    assert again.fixed == {2, 11}
    assert [p.name for p in tmp_path.iterdir()] == ["graph.g2o"]  # no temp file left
    # Writing over an existing file replaces it.
    write_g2o(path, again)
    np.testing.assert_allclose(read_g2o(path).poses, graph.poses, rtol=1e-9, atol=1e-12)


def test_information_convention(tmp_path: Path) -> None:
    """info_r = J^T info_q J with J = diag(1, 1, 1, 0.5, 0.5, 0.5)."""
    upper = np.array([2.0] * 21)  # all-2 upper triangle in the q parametrisation
    path = tmp_path / "conv.g2o"
    path.write_text(
        "# comment\n\nVERTEX_SE3:QUAT 0 0 0 0 0 0 0 1\nVERTEX_SE3:QUAT 1 1 0 0 0 0 0 1\n"
        "EDGE_SE3:QUAT 0 1 1 0 0 0 0 0 1 " + " ".join(map(str, upper)) + "\n"
    )
    graph = read_g2o(path)
    j = np.array([1, 1, 1, 0.5, 0.5, 0.5])
    np.testing.assert_allclose(graph.information[0], 2.0 * np.outer(j, j))
    np.testing.assert_allclose(graph.indices([1, 0]), [1, 0])
    with pytest.raises(KeyError):
        graph.indices([3])


def test_vertices_sorted_and_edges_in_file_order(tmp_path: Path) -> None:
    path = tmp_path / "order.g2o"
    path.write_text(
        "VERTEX_SE3:QUAT 9 9 0 0 0 0 0 1\nVERTEX_SE3:QUAT 3 3 0 0 0 0 0 1\n"
        + "".join(
            f"EDGE_SE3:QUAT {i} {j} 0 0 0 0 0 0 1 " + " ".join(["1"] * 21) + "\n"
            for i, j in [(9, 3), (3, 9)]
        )
        + "FIX 9\n"
    )
    graph = read_g2o(path)
    np.testing.assert_array_equal(graph.vertex_ids, [3, 9])
    np.testing.assert_allclose(graph.poses[:, 0, 3], [3, 9])
    np.testing.assert_array_equal(graph.edges_from, [9, 3])
    assert graph.fixed == {9}


_V0 = "VERTEX_SE3:QUAT 0 0 0 0 0 0 0 1\n"
_INFO = " ".join(["1"] * 21)


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("", r"bad\.g2o: empty pose graph"),
        ("# only a comment\n\n", r"bad\.g2o: empty pose graph"),
        (_V0 + "VERTEX_SE2 1 0 0 0\n", r"bad\.g2o:2: unsupported g2o tag 'VERTEX_SE2'.*3-D SE3"),
        (_V0 + "EDGE_SE2 0 1 0 0 0 1 0 0 1 0 1\n", r"bad\.g2o:2: .*'EDGE_SE2'"),
        (_V0 + "VERTEX_SE3:QUAT 1 0 0 0 0 0 1\n", r"bad\.g2o:2: .*7 fields, expected 8"),
        (_V0 + "VERTEX_SE3:QUAT 1 0 zero 0 0 0 0 1\n", r"bad\.g2o:2: .*field 'y' is 'zero'"),
        (_V0 + "VERTEX_SE3:QUAT 1.5 0 0 0 0 0 0 1\n", r"bad\.g2o:2: .*'id' is '1.5'.*integer"),
        (_V0 + "VERTEX_SE3:QUAT 1 nan 0 0 0 0 0 1\n", r"bad\.g2o:2: .*non-finite"),
        (_V0 + "VERTEX_SE3:QUAT 1 0 0 0 0 0 0 0\n", r"bad\.g2o:2: .*zero quaternion"),
        (_V0 + "\n" + _V0, r"bad\.g2o:3: vertex id 0 is defined twice \(first on line 1\)"),
        (
            _V0 + "EDGE_SE3:QUAT 0 1 0 0 0 0 0 0 1 " + _INFO + "\n",
            r"bad\.g2o:2: .*references vertex 1",
        ),
        (_V0 + "EDGE_SE3:QUAT 0 0 0 0 0 0 0 0 1 1 1\n", r"bad\.g2o:2: .*11 fields, expected 30"),
        (
            _V0 + "EDGE_SE3:QUAT 0 0 0 0 0 0 0 0 1 " + _INFO.replace("1", "x", 1) + "\n",
            r"bad\.g2o:2: .*'information\[0\]' is 'x'",
        ),
        (_V0 + "FIX 4\n", r"bad\.g2o:2: FIX names vertex 4"),
        (_V0 + "FIX\n", r"bad\.g2o:2: FIX line names no vertex"),
    ],
)
def test_malformed_input_raises(tmp_path: Path, text: str, match: str) -> None:
    path = tmp_path / "bad.g2o"
    path.write_text(text)
    with pytest.raises(LogReadError, match=match):
        read_g2o(path)


def test_missing_and_binary_files(tmp_path: Path) -> None:
    with pytest.raises(LogReadError, match=r"nope\.g2o: file not found"):
        read_g2o(tmp_path / "nope.g2o")
    binary = tmp_path / "bin.g2o"
    binary.write_bytes(b"\xff\xfe\x00\x01")
    with pytest.raises(LogReadError, match=r"bin\.g2o: not a text file"):
        read_g2o(binary)


def test_write_to_missing_folder_raises_output_error(tmp_path: Path) -> None:
    with pytest.raises(OutputError, match=r"out\.g2o"):
        write_g2o(tmp_path / "no" / "such" / "out.g2o", _random_graph())
