"""The outputs of ``gmld merge``, written into ``OUT`` after the stages ran.

Files (all appear together or not at all, see :func:`write_merged_outputs`)::

    OUT/merged.mcap            ROS 2 MCAP (topics below)
    OUT/merged_poses.parquet   table ``merged_poses``: T_map_sensor of every keyframe
    OUT/loop_closures.parquet  table ``loop_closures`` as given (the graph, the markers and the
                               report use the rows whose ``status`` is ``used``)
    OUT/merged.g2o             the merged pose graph (vertex id = session index * 1e6 + keyframe)
    OUT/tum/<session>.tum      per session ``t x y z qx qy qz qw`` of T_map_sensor
    OUT/report.png             top view of the map, trajectories and loop closures

Topics and frames of ``merged.mcap`` (``<s>`` is the session name made a valid ROS 2 name
token by :func:`ros_token`; all merged messages are stamped and logged at the earliest keyframe
stamp of all sessions, so a player shows them from the start)::

    /gmld/<s>/path         nav_msgs/msg/Path: T_map_sensor of every keyframe, frame ``map``
                           (an unconnected session: frame ``<s>/<odom_frame>``)
    /tf_static             tf2_msgs/msg/TFMessage: ``map -> <s>/<odom_frame>`` per connected
                           session (none for an unconnected session)
    /gmld/loop_closures    visualization_msgs/msg/MarkerArray: one LINE_LIST in ``map``, a line
                           between the sensor positions of both keyframes of each loop closure
                           whose sessions are both connected
    /gmld/map              sensor_msgs/msg/PointCloud2 in ``map``: the clouds of the connected
                           sessions, voxelised (mean point per voxel of ``map_voxel`` m)
    /inputs/<s>/<topic>    with ``with_inputs``: every channel of the session's input log

The odometry frame is namespaced with the session (``<s>/odom``) because sessions of one robot
(and all simulated ones) share the frame name ``odom``: one tf tree cannot hold two of them.
Copied input channels keep their bytes and therefore their own frame ids; their tf topics go to
``/inputs/<s>/tf``, never ``/tf``, so they cannot clash with the merged tree.
"""

from __future__ import annotations

import os
import re
import shutil
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
from numpy.typing import NDArray

from gmld_logs.errors import LogReadError, OutputError, SchemaError, StageError
from gmld_logs.geometry import se3
from gmld_logs.geometry.voxel import cell_sums
from gmld_logs.io.g2o import PoseGraph, write_g2o
from gmld_logs.io.mcap_writer import Ros2McapWriter
from gmld_logs.io.messages import line_markers, marker_array, path_message, tf_message
from gmld_logs.io.messages import transform_stamped as make_transform_stamped
from gmld_logs.io.pointcloud2 import encode_pointcloud2
from gmld_logs.io.rosbag_log import ROSBAGS_READ_ERRORS
from gmld_logs.io.source import describe
from gmld_logs.io.typestore import ros2_typestore
from gmld_logs.sim.trajectory import Trajectory, write_tum
from gmld_logs.stages.report_plot import keyframe_rows, loop_segments, plot_report
from gmld_logs.tables import check_table, matrices_from_column, table_schema, write_table

F64 = NDArray[np.float64]
F32 = NDArray[np.float32]
I64 = NDArray[np.int64]

MAP_FRAME = "map"
PATH_TYPE = "nav_msgs/msg/Path"
TF_TYPE = "tf2_msgs/msg/TFMessage"
MARKERS_TYPE = "visualization_msgs/msg/MarkerArray"
CLOUD_TYPE = "sensor_msgs/msg/PointCloud2"
TF_TOPIC = "/tf_static"
LOOPS_TOPIC = "/gmld/loop_closures"
MAP_TOPIC = "/gmld/map"
INPUTS_PREFIX = "/inputs"
LOOP_COLOR = (1.0, 0.1, 0.1, 1.0)
LOOP_WIDTH = 0.3
#: g2o vertex id = session index * VERTEX_STRIDE + keyframe.
VERTEX_STRIDE = 1_000_000
#: Map points handed to the report plot at most (a stride subsample of the voxel map).
REPORT_POINTS = 200_000

MCAP_NAME = "merged.mcap"
POSES_NAME = "merged_poses.parquet"
LOOPS_NAME = "loop_closures.parquet"
G2O_NAME = "merged.g2o"
REPORT_NAME = "report.png"
TUM_DIR = "tum"

#: ``clouds(session)`` yields ``(keyframe, points (n, 3) float32 in the sensor frame)``.
CloudSource = Callable[[str], Iterable[tuple[int, NDArray[np.floating[Any]]]]]


# --------------------------------------------------------------------------------------------
# The merge result of one session
# --------------------------------------------------------------------------------------------


def _chordal_mean_rotation(R: F64) -> F64:
    """The rotation nearest (Frobenius) to the sum of ``(N, 3, 3)`` rotations."""
    U, _, Vt = np.linalg.svd(R.sum(axis=0))
    D = np.diag([1.0, 1.0, float(np.sign(np.linalg.det(U @ Vt))) or 1.0])
    out: F64 = U @ D @ Vt
    return out


@dataclass(frozen=True, eq=False)
class MergedSession:
    """The merged poses of one session's keyframes.

    ``keyframes (n,)`` int ids, ``stamps_ns (n,)`` the clouds' header stamps (strictly
    increasing), ``T_map_sensor (n, 4, 4)`` the optimised poses (sensor = ``sensor_frame``, the
    clouds' frame), ``T_odom_sensor (n, 4, 4)`` the session's own odometry poses.
    ``connected``: the session is tied to the reference session by loop closures; when false,
    ``T_map_sensor`` is expected in the session's own odometry frame (normally equal to
    ``T_odom_sensor``) and no ``map`` transform is published for it. ``source_path`` is the
    input log (needed for ``with_inputs`` only).
    """

    name: str
    odom_frame: str
    sensor_frame: str
    keyframes: I64
    stamps_ns: I64
    T_map_sensor: F64
    T_odom_sensor: F64
    connected: bool
    source_path: Path | None = None

    def __post_init__(self) -> None:
        keyframes = np.asarray(self.keyframes, dtype=np.int64).reshape(-1)
        stamps = np.asarray(self.stamps_ns, dtype=np.int64).reshape(-1)
        T_map = np.asarray(self.T_map_sensor, dtype=np.float64)
        T_odom = np.asarray(self.T_odom_sensor, dtype=np.float64)
        n = len(keyframes)
        if stamps.shape != (n,) or T_map.shape != (n, 4, 4) or T_odom.shape != (n, 4, 4):
            raise StageError(
                f"session {self.name}: {n} keyframes but stamps {stamps.shape}, T_map_sensor "
                f"{T_map.shape}, T_odom_sensor {T_odom.shape}; pass one row per keyframe"
            )
        if n > 1 and not np.all(np.diff(stamps) > 0):
            raise StageError(
                f"session {self.name}: keyframe stamps are not strictly increasing; "
                "order the keyframes by stamp and drop duplicates"
            )
        if len(np.unique(keyframes)) != n:
            raise StageError(f"session {self.name}: keyframe ids repeat; give each a unique id")
        if not (np.isfinite(T_map).all() and np.isfinite(T_odom).all()):
            raise StageError(f"session {self.name}: a pose is NaN or infinite; check the optimiser")
        object.__setattr__(self, "keyframes", keyframes)
        object.__setattr__(self, "stamps_ns", stamps)
        object.__setattr__(self, "T_map_sensor", T_map)
        object.__setattr__(self, "T_odom_sensor", T_odom)
        if self.source_path is not None:
            object.__setattr__(self, "source_path", Path(self.source_path))

    def __len__(self) -> int:
        return len(self.keyframes)

    @cached_property
    def T_map_odom(self) -> F64 | None:
        """The one ``map -> odom`` transform of a connected session (``None`` when unconnected).

        After optimisation ``T_map_sensor_i @ inv(T_odom_sensor_i)`` differs a little from
        keyframe to keyframe (the optimiser corrected the odometry's drift), so a single tf is a
        least-squares fit: the rotation is the chordal L2 mean of the per-keyframe rotations
        (SVD projection of their sum), the translation the mean of
        ``p_map_i - R p_odom_i`` (the least-squares translation for that rotation). See
        :attr:`map_odom_residual_m` for how well it fits.
        """
        if not self.connected or len(self) == 0:
            return None
        per_kf = self.T_map_sensor @ se3.inverse(self.T_odom_sensor)
        R = _chordal_mean_rotation(per_kf[:, :3, :3])
        p_odom = self.T_odom_sensor[:, :3, 3]
        t = (self.T_map_sensor[:, :3, 3] - p_odom @ R.T).mean(axis=0)
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R, t
        return T

    @property
    def map_odom_residual_m(self) -> float:
        """Largest distance between ``T_map_odom @ T_odom_sensor`` and ``T_map_sensor`` (m)."""
        T = self.T_map_odom
        if T is None:
            return 0.0
        pred = self.T_odom_sensor[:, :3, 3] @ T[:3, :3].T + T[:3, 3]
        return float(np.linalg.norm(pred - self.T_map_sensor[:, :3, 3], axis=1).max())


# --------------------------------------------------------------------------------------------
# Names
# --------------------------------------------------------------------------------------------


def ros_token(name: str) -> str:
    """``name`` as one valid ROS 2 name token: ``[A-Za-z0-9_]``, no ``__``, no leading digit."""
    token = re.sub(r"_+", "_", re.sub(r"[^A-Za-z0-9_]", "_", name)).strip("_") or "session"
    return f"s_{token}" if token[0].isdigit() else token


def session_tokens(sessions: Sequence[MergedSession]) -> list[str]:
    """The topic/frame token of each session, unique (``_2``, ``_3`` ... on a clash)."""
    seen: dict[str, int] = {}
    out = []
    for s in sessions:
        base = ros_token(s.name)
        seen[base] = seen.get(base, 0) + 1
        out.append(base if seen[base] == 1 else f"{base}_{seen[base]}")
    if len(set(out)) != len(out):  # a "_2" suffix met a real name: number every one
        out = [f"{t}_{k}" for k, t in enumerate(out)]
    return out


def path_topic(token: str) -> str:
    """Topic of a session's Path."""
    return f"/gmld/{token}/path"


def odom_frame_of(token: str, session: MergedSession) -> str:
    """The session's (namespaced) odometry frame in ``merged.mcap``."""
    odom = session.odom_frame.strip("/") or "odom"
    return f"{token}/{odom}"


# --------------------------------------------------------------------------------------------
# The voxel map, accumulated cloud by cloud
# --------------------------------------------------------------------------------------------

_BITS = 21
_OFFSET = 1 << (_BITS - 1)


def _reduce(keys: I64, sums: F64, counts: F64) -> tuple[I64, F64, F64]:
    """Sum rows that share a key (vectorised)."""
    uniq, inverse = np.unique(keys, return_inverse=True)
    n = len(uniq)
    inverse = inverse.reshape(-1)
    summed: F64 = np.stack(
        [np.bincount(inverse, sums[:, k], n) for k in range(3)], axis=1, dtype=np.float64
    )
    total: F64 = np.bincount(inverse, counts, n).astype(np.float64)
    keys_out: I64 = uniq.astype(np.int64)
    return keys_out, summed, total


class VoxelAccumulator:
    """Mean point per voxel of a point stream, in memory proportional to the occupied voxels.

    Voxels are the cells ``floor(p / voxel)`` (those of ``geometry.voxel.voxel_downsample``, which
    needs all points at once); each cloud is reduced to per-voxel sums and counts on arrival,
    and these are merged into the running totals whenever the pending ones outgrow them. The
    cell index is packed in one int64 (21 bits per axis: ±2**20 voxels from the origin).
    """

    def __init__(self, voxel: float) -> None:
        if not voxel > 0:
            raise StageError(f"map voxel must be > 0 m, got {voxel}; set map_voxel")
        self.voxel = float(voxel)
        self._keys: I64 = np.zeros(0, dtype=np.int64)
        self._sums: F64 = np.zeros((0, 3))
        self._counts: F64 = np.zeros(0)
        self._pending: list[tuple[I64, F64, F64]] = []
        self._pending_rows = 0
        self.points_added = 0

    def add(self, points: NDArray[np.floating[Any]]) -> None:
        """Add ``(n, 3)`` points (non-finite ones are dropped); ``ValueError`` outside the grid."""
        try:
            cells, sums, counts = cell_sums(points, self.voxel, limit=_OFFSET)
        except ValueError:
            pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
            far = np.abs(pts[np.isfinite(pts).all(axis=1)]).max()
            raise ValueError(
                f"points reach {far:.0f} m from the map origin, beyond the "
                f"{_OFFSET * self.voxel:.0f} m a {self.voxel} m voxel grid covers"
            ) from None
        if len(cells) == 0:
            return
        c = cells + _OFFSET
        keys = (c[:, 0] << (2 * _BITS)) | (c[:, 1] << _BITS) | c[:, 2]
        self._pending.append((keys, sums, counts))
        self._pending_rows += len(keys)
        self.points_added += int(counts.sum())
        if self._pending_rows > max(len(self._keys), 1 << 18):
            self._flush()

    def _flush(self) -> None:
        if not self._pending:
            return
        parts = [(self._keys, self._sums, self._counts), *self._pending]
        self._keys, self._sums, self._counts = _reduce(
            np.concatenate([p[0] for p in parts]),
            np.concatenate([p[1] for p in parts]),
            np.concatenate([p[2] for p in parts]),
        )
        self._pending, self._pending_rows = [], 0

    def __len__(self) -> int:
        self._flush()
        return len(self._keys)

    def points(self) -> F32:
        """``(M, 3)`` float32 mean point of each occupied voxel (ordered by voxel index)."""
        self._flush()
        return (self._sums / self._counts[:, None]).astype(np.float32)


# --------------------------------------------------------------------------------------------
# Tables, TUM, g2o
# --------------------------------------------------------------------------------------------


def merged_poses_table(sessions: Sequence[MergedSession]) -> pa.Table:
    """The ``merged_poses`` table: one row per keyframe of every session."""
    schema = table_schema("merged_poses")
    if not sessions or sum(len(s) for s in sessions) == 0:
        return schema.empty_table()
    T = np.concatenate([s.T_map_sensor for s in sessions])
    t, q = se3.to_translation_quaternion(T)
    names = [s.name for s in sessions for _ in range(len(s))]
    cols: dict[str, Any] = {
        "session": pa.array(names, pa.string()),
        "keyframe": pa.array(np.concatenate([s.keyframes for s in sessions]).astype(np.int32)),
        "stamp_ns": pa.array(np.concatenate([s.stamps_ns for s in sessions])),
        **{axis: pa.array(t[:, k]) for k, axis in enumerate("xyz")},
        **{axis: pa.array(q[:, k]) for k, axis in enumerate(("qx", "qy", "qz", "qw"))},
        "connected": pa.array(
            np.repeat([s.connected for s in sessions], [len(s) for s in sessions])
        ),
    }
    return pa.table(cols, schema=schema)


def _check_loop_closures(sessions: Sequence[MergedSession], loop_closures: pa.Table) -> pa.Table:
    """The loop closures cast to their schema; their stamps must be the keyframes' stamps."""
    try:
        table = check_table("loop_closures", loop_closures)
    except SchemaError as err:
        raise StageError(f"loop closures: {err}; build them with the loop_closures schema") from err
    by_name = {s.name: s for s in sessions}
    for end in ("a", "b"):
        names = np.asarray(table[f"session_{end}"].to_pylist(), dtype=object)
        kfs = np.asarray(table[f"keyframe_{end}"].to_numpy(), dtype=np.int64)
        stamps = np.asarray(table[f"stamp_ns_{end}"].to_numpy(), dtype=np.int64)
        for name in sorted(set(names.tolist())):
            if name not in by_name:
                raise StageError(
                    f"loop closure names session {name!r}, which is not among the merged "
                    f"sessions ({', '.join(sorted(by_name))}); pass the same sessions"
                )
            sel = names == name
            session = by_name[name]
            rows = keyframe_rows(session, kfs[sel])
            if not np.array_equal(session.stamps_ns[rows], stamps[sel]):
                raise StageError(
                    f"loop closures: stamp_ns_{end} of session {name} differ from its keyframe "
                    "stamps; the loop closures belong to another ingest of this session"
                )
    return table


def _components(sessions: Sequence[MergedSession], loop_closures: pa.Table) -> list[int]:
    """Connected component (smallest session index) of each session under the loop closures."""
    index = {s.name: k for k, s in enumerate(sessions)}
    parent = list(range(len(sessions)))

    def root(k: int) -> int:
        while parent[k] != k:
            parent[k] = parent[parent[k]]
            k = parent[k]
        return k

    pairs = set(
        zip(
            loop_closures["session_a"].to_pylist(),
            loop_closures["session_b"].to_pylist(),
            strict=True,
        )
    )
    for a, b in pairs:
        ra, rb = root(index[a]), root(index[b])
        parent[max(ra, rb)] = min(ra, rb)
    return [root(k) for k in range(len(sessions))]


def merged_graph(
    sessions: Sequence[MergedSession],
    loop_closures: pa.Table,
    edges: Mapping[str, pa.Table] | None,
) -> PoseGraph:
    """The merged pose graph: vertices ``T_map_sensor``, edges = sessions' edges + loop closures.

    Vertex ``session_index * VERTEX_STRIDE + keyframe``. ``edges[session]`` is that session's
    ``edges`` table (``from_keyframe``, ``to_keyframe``, ``T_from_to``, ``information``); loop
    closures go from keyframe a to keyframe b with ``T_a_b``. The first vertex of the first
    session of each connected component (under the loop closures) is FIXed, so the graph is
    well posed for a re-optimisation.
    """
    edges = edges or {}
    unknown = sorted(set(edges) - {s.name for s in sessions})
    if unknown:
        raise StageError(f"edges given for sessions {unknown} that are not merged; drop them")
    for k, s in enumerate(sessions):
        if len(s) and (s.keyframes.min() < 0 or s.keyframes.max() >= VERTEX_STRIDE):
            raise StageError(
                f"session {s.name}: keyframe ids must be in 0..{VERTEX_STRIDE - 1} for the g2o "
                f"vertex ids (session index {k} * {VERTEX_STRIDE} + keyframe)"
            )
    index = {s.name: k for k, s in enumerate(sessions)}
    v_ids = np.concatenate(
        [k * VERTEX_STRIDE + s.keyframes for k, s in enumerate(sessions)] + [np.zeros(0, np.int64)]
    ).astype(np.int64)
    v_poses = np.concatenate([s.T_map_sensor for s in sessions] + [np.zeros((0, 4, 4))])
    e_from, e_to, e_T, e_info = [], [], [], []
    for s in sessions:
        table = edges.get(s.name)
        if table is None or table.num_rows == 0:
            continue
        k = index[s.name]
        frm = np.asarray(table["from_keyframe"].to_numpy(), dtype=np.int64)
        to = np.asarray(table["to_keyframe"].to_numpy(), dtype=np.int64)
        keyframe_rows(s, np.concatenate([frm, to]))  # StageError for an unknown keyframe
        e_from.append(k * VERTEX_STRIDE + frm)
        e_to.append(k * VERTEX_STRIDE + to)
        e_T.append(matrices_from_column(table["T_from_to"]))
        e_info.append(matrices_from_column(table["information"], 6))
    if loop_closures.num_rows:
        ia = np.array([index[n] for n in loop_closures["session_a"].to_pylist()], dtype=np.int64)
        ib = np.array([index[n] for n in loop_closures["session_b"].to_pylist()], dtype=np.int64)
        e_from.append(ia * VERTEX_STRIDE + loop_closures["keyframe_a"].to_numpy().astype(np.int64))
        e_to.append(ib * VERTEX_STRIDE + loop_closures["keyframe_b"].to_numpy().astype(np.int64))
        e_T.append(matrices_from_column(loop_closures["T_a_b"]))
        e_info.append(matrices_from_column(loop_closures["information"], 6))
    order = np.argsort(v_ids, kind="stable")
    comp = _components(sessions, loop_closures)
    fixed = frozenset(
        int(k * VERTEX_STRIDE + s.keyframes[0])
        for k, s in enumerate(sessions)
        if comp[k] == k and len(s)
    )
    return PoseGraph(
        vertex_ids=v_ids[order],
        poses=v_poses[order],
        edges_from=np.concatenate([*e_from, np.zeros(0, np.int64)]).astype(np.int64),
        edges_to=np.concatenate([*e_to, np.zeros(0, np.int64)]).astype(np.int64),
        T_from_to=np.concatenate([*e_T, np.zeros((0, 4, 4))]),
        information=np.concatenate([*e_info, np.zeros((0, 6, 6))]),
        fixed=fixed,
    )


def _write_g2o_with_header(path: Path, graph: PoseGraph, sessions: Sequence[MergedSession]) -> None:
    """``write_g2o``, then prepend ``#`` lines naming each session index (read_g2o skips them)."""
    write_g2o(path, graph)
    header = [
        "# gmld merge: vertex id = session index * 1000000 + keyframe; pose = T_map_sensor\n",
        *(f"# session {k} {s.name} connected={s.connected}\n" for k, s in enumerate(sessions)),
    ]
    path.write_text("".join(header) + path.read_text(encoding="utf-8"), encoding="utf-8")


# --------------------------------------------------------------------------------------------
# merged.mcap
# --------------------------------------------------------------------------------------------


def _ros2_store_for_ros1(reader_store: Any) -> Any:
    """The ROS 1 bag's types with the ROS 2 ``std_msgs/msg/Header`` (no ``seq``).

    ``Typestore.ros1_to_cdr`` drops the ROS 1 header's ``seq`` when it converts a message with
    this store (what ``rosbags-convert`` does); its ``generate_msgdef(ros_version=2)`` then gives
    the ros2msg schema.
    """
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.EMPTY)
    header = ros2_typestore().fielddefs["std_msgs/msg/Header"]
    store.register({**reader_store.fielddefs, "std_msgs/msg/Header": header})
    return store


def _input_messages(reader: Any, path: Path, session: str) -> Iterator[tuple[Any, int, bytes]]:
    """The reader's messages; its library errors become one-line ``LogReadError``."""
    try:
        yield from reader.messages()
    except ROSBAGS_READ_ERRORS as err:
        raise LogReadError(
            f"{path}: cannot read the input log of session {session} to copy it "
            f"({describe(err)}); rerun without --with-inputs or repair the log"
        ) from err


def copy_input_channels(writer: Ros2McapWriter, session: MergedSession, token: str) -> int:
    """Copy every channel of ``session.source_path`` to ``/inputs/<token><topic>``; the count.

    One reader for every format: ``rosbags.highlevel.AnyReader`` opens bare MCAP files, ROS 2
    bag directories and ROS 1 bags, and its typestore holds the log's own message definitions
    (ROS 2 Humble's when a bag embeds none). CDR messages (MCAP, ROS 2) are copied byte for
    byte; ROS 1 messages are converted to CDR (``ros1_to_cdr``, header ``seq`` dropped). The
    ros2msg schema of each channel is generated from that typestore.
    """
    from rosbags.highlevel import AnyReader

    path = session.source_path
    if path is None or not Path(path).exists():
        raise StageError(
            f"session {session.name}: its input log {path} is missing; "
            "rerun without --with-inputs or restore the log"
        )
    try:
        reader = AnyReader([Path(path)], default_typestore=ros2_typestore())
        reader.open()
    except ROSBAGS_READ_ERRORS as err:
        raise LogReadError(
            f"{path}: cannot open the input log of session {session.name} to copy it "
            f"({describe(err)}); rerun without --with-inputs or repair the log"
        ) from err
    try:
        store = reader.typestore if reader.is2 else _ros2_store_for_ros1(reader.typestore)
        schemas: dict[str, str] = {}
        topics: dict[str, str] = {}
        for conn in reader.connections:
            if conn.msgtype not in schemas:
                schemas[conn.msgtype] = store.generate_msgdef(conn.msgtype, ros_version=2)[0]
            topics[conn.topic] = f"{INPUTS_PREFIX}/{token}/{conn.topic.lstrip('/')}"
            writer.register(topics[conn.topic], conn.msgtype, schemas[conn.msgtype])
        count = 0
        for conn, log_time, data in _input_messages(reader, Path(path), session.name):
            raw = data if reader.is2 else store.ros1_to_cdr(data, conn.msgtype)
            writer.write_raw(
                topics[conn.topic], conn.msgtype, bytes(raw), int(log_time), schemas[conn.msgtype]
            )
            count += 1
    finally:
        reader.close()
    return count


def _write_mcap(
    path: Path,
    sessions: Sequence[MergedSession],
    tokens: Sequence[str],
    loop_closures: pa.Table,
    voxel_map: VoxelAccumulator,
    clouds: CloudSource,
    *,
    with_inputs: bool,
) -> None:
    stamps = [int(s.stamps_ns[0]) for s in sessions if len(s)]
    t0 = min(stamps) if stamps else 0
    with Ros2McapWriter(path) as w:
        for s, token in zip(sessions, tokens, strict=True):
            frame = MAP_FRAME if s.connected else odom_frame_of(token, s)
            w.write(
                path_topic(token),
                PATH_TYPE,
                path_message(s.stamps_ns, s.T_map_sensor, frame, t0),
                t0,
            )
        transforms = [
            make_transform_stamped(t0, MAP_FRAME, odom_frame_of(token, s), s.T_map_odom)
            for s, token in zip(sessions, tokens, strict=True)
            if s.T_map_odom is not None
        ]
        w.write(TF_TOPIC, TF_TYPE, tf_message(transforms), t0)
        segments, drawable = loop_segments(sessions, loop_closures)
        markers = (
            line_markers(
                t0,
                MAP_FRAME,
                segments[drawable],
                "loop_closures",
                color=LOOP_COLOR,
                width=LOOP_WIDTH,
            )
            if drawable.any()
            else marker_array([])
        )
        w.write(LOOPS_TOPIC, MARKERS_TYPE, markers, t0)
        for s in sessions:
            if s.connected:
                _accumulate(voxel_map, s, clouds)
        cloud = encode_pointcloud2(voxel_map.points(), stamp_ns=t0, frame_id=MAP_FRAME)
        w.write(MAP_TOPIC, CLOUD_TYPE, cloud, t0)
        if with_inputs:
            for s, token in zip(sessions, tokens, strict=True):
                copy_input_channels(w, s, token)


def _accumulate(voxel_map: VoxelAccumulator, session: MergedSession, clouds: CloudSource) -> None:
    """Stream the session's clouds into the voxel map, each moved by its ``T_map_sensor``."""
    rows = {int(k): r for r, k in enumerate(session.keyframes.tolist())}
    for keyframe, points in clouds(session.name):
        row = rows.get(int(keyframe))
        if row is None:
            raise StageError(
                f"session {session.name}: a cloud for keyframe {keyframe}, which has no merged "
                "pose; pass the clouds of the same keyframes"
            )
        pts = np.asarray(points)
        if pts.ndim != 2 or pts.shape[1] != 3:
            raise StageError(
                f"session {session.name} keyframe {keyframe}: points of shape {pts.shape}, "
                "expected (n, 3)"
            )
        try:
            voxel_map.add(se3.transform_points(session.T_map_sensor[row], pts))
        except ValueError as err:
            raise StageError(
                f"session {session.name} keyframe {keyframe}: {err}; raise map_voxel"
            ) from err


# --------------------------------------------------------------------------------------------
# Everything
# --------------------------------------------------------------------------------------------


def output_names(sessions: Sequence[MergedSession]) -> list[str]:
    """The files ``write_merged_outputs`` writes, relative to ``OUT``."""
    return [
        MCAP_NAME,
        POSES_NAME,
        LOOPS_NAME,
        G2O_NAME,
        REPORT_NAME,
        *(f"{TUM_DIR}/{s.name}.tum" for s in sessions),
    ]


def _check_sessions(sessions: Sequence[MergedSession]) -> None:
    names = [s.name for s in sessions]
    if len(set(names)) != len(names):
        raise StageError(f"sessions {names} repeat a name; merge each session once")
    for s in sessions:
        if not s.name or "/" in s.name or s.name.startswith("."):
            raise StageError(f"session name {s.name!r} cannot name a file; rename the session")


def write_merged_outputs(
    out: Path,
    sessions: Sequence[MergedSession],
    loop_closures: pa.Table,
    clouds: CloudSource,
    edges: Mapping[str, pa.Table] | None = None,
    *,
    map_voxel: float = 0.5,
    with_inputs: bool = False,
    overwrite: bool = False,
) -> dict[str, Path]:
    """Write every output of ``gmld merge`` into ``out``; return ``{relative name: path}``.

    ``sessions`` in merge order (their index makes the g2o vertex ids); ``loop_closures`` a
    ``loop_closures`` table over them; ``clouds(session)`` streams a connected session's keyframe
    clouds (sensor frame), which are voxel-accumulated one by one, never held together;
    ``edges[session]`` the session's ``edges`` table for the g2o graph. See the module docstring
    for the files, topics and frames.

    All-or-nothing: everything is written into a hidden staging folder inside ``out`` and moved
    into place only when all of it succeeded; any failure (a cloud source that raises, an
    unreadable input log) removes the staging folder and leaves ``out`` as it was. Existing
    outputs raise ``OutputError`` unless ``overwrite``.
    """
    out = Path(out)
    _check_sessions(sessions)
    everything = _check_loop_closures(sessions, loop_closures)
    loop_closures = everything.filter(pc.equal(everything["status"], "used"))  # in the map
    graph = merged_graph(sessions, loop_closures, edges)  # checks the edges before any work
    names = output_names(sessions)
    if not overwrite:
        existing = [n for n in names if (out / n).exists()]
        if existing:
            raise OutputError(
                f"{out}: {', '.join(existing[:3])} exist already; choose another output "
                "folder or pass --overwrite"
            )
    try:
        out.mkdir(parents=True, exist_ok=True)
        stage = out / f".gmld-export-{os.getpid()}"
        if stage.exists():
            shutil.rmtree(stage)
        (stage / TUM_DIR).mkdir(parents=True)
    except OSError as err:
        raise OutputError(f"cannot write into {out} ({err}); check the folder") from err
    tokens = session_tokens(sessions)
    try:
        voxel_map = VoxelAccumulator(map_voxel)
        _write_mcap(
            stage / MCAP_NAME,
            sessions,
            tokens,
            loop_closures,
            voxel_map,
            clouds,
            with_inputs=with_inputs,
        )
        write_table("merged_poses", merged_poses_table(sessions), stage / POSES_NAME)
        write_table("loop_closures", everything, stage / LOOPS_NAME)
        for s in sessions:
            write_tum(
                Trajectory(s.stamps_ns, s.T_map_sensor, s.name), stage / TUM_DIR / f"{s.name}.tum"
            )
        _write_g2o_with_header(stage / G2O_NAME, graph, sessions)
        map_pts = voxel_map.points()
        stride = max(1, int(np.ceil(len(map_pts) / REPORT_POINTS)))
        plot_report(stage / REPORT_NAME, sessions, loop_closures, map_pts[::stride, :2])
        (out / TUM_DIR).mkdir(exist_ok=True)
        for name in names:
            (stage / name).replace(out / name)
    except OSError as err:
        raise OutputError(f"cannot write the merge outputs into {out} ({err})") from err
    finally:
        shutil.rmtree(stage, ignore_errors=True)
    return {name: out / name for name in names}
