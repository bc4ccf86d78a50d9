"""``gmld merge --engine ray``: the same tables as the local engine, and one-line errors."""

from __future__ import annotations

import socket
import sys
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl
import pytest

from gmld_logs.cli.main import main
from gmld_logs.cli.merge_cmd import load_merge_config
from gmld_logs.errors import ConfigError, StageError
from gmld_logs.sim.simulate import SimulateOptions, simulate
from gmld_logs.stages.candidates import CandidatesConfig
from gmld_logs.stages.describe_workers import DescriberSpec
from gmld_logs.stages.engine import EngineConfig
from gmld_logs.stages.merge import run_merge

ROOT = Path(__file__).resolve().parents[2]
NO_RAY = "ray is not installed (pip install 'gmld-logs[ray]')"
TOLERANCE = 1e-6  # absolute (metres, radians, distances) or relative (information)


def _has_ray() -> bool:
    try:
        import ray  # noqa: F401
    except ImportError:
        return False
    return True


needs_ray = pytest.mark.skipif(not _has_ray(), reason=NO_RAY)


def _drive(path: Path, length_m: float = 66.0) -> Path:
    """A TUM trajectory: 25 m straight, a left turn of radius 20 m, then straight on."""
    rows = []
    for d in np.arange(0.0, length_m + 0.5, 1.0):
        turn = (d - 25.0) / 20.0
        if d < 25.0:
            x, y, yaw = d, 0.0, 0.0
        elif turn < np.pi / 2:
            x, y, yaw = 25.0 + 20.0 * np.sin(turn), 20.0 - 20.0 * np.cos(turn), turn
        else:
            x, y, yaw = 45.0, 20.0 + d - 25.0 - 10.0 * np.pi, np.pi / 2
        rows.append(
            f"{d / 10:.3f} {x:.6f} {y:.6f} 0 0 0 {np.sin(yaw / 2):.9f} {np.cos(yaw / 2):.9f}"
        )
    path.write_text("\n".join(rows) + "\n")
    return path


@pytest.fixture(scope="module")
def logs(tmp_path_factory: pytest.TempPathFactory) -> list[Path]:
    """Three HDL-64E sessions of 5-7 keyframes, each sharing 20 m of road with the next."""
    root = tmp_path_factory.mktemp("ray-merge-sim")
    outs = simulate(
        SimulateOptions(
            trajectory=str(_drive(root / "drive.tum")),
            sessions=3,
            overlap_m=20.0,
            reverse="none",
            keyframe_spacing_m=6.5,
            sensor="hdl64",
            seed=5,
            workers=1,
        ),
        root / "sim",
    )
    return [o.log for o in outs]


def _config(engine: dict[str, Any] | None = None) -> Any:
    return load_merge_config(ROOT / "pipelines" / "merge.yaml", {"engine": engine or {}})


def _sorted(path: Path, *keys: str) -> pl.DataFrame:
    return pl.read_parquet(path).sort(list(keys))


def _refuse_in_this_process(monkeypatch: pytest.MonkeyPatch) -> None:
    """The work of describe, candidates and verify fails if it is done in the test's own
    process (the Ray workers import these modules afresh, unpatched)."""
    from gmld_logs.stages import candidates, verify

    def refuse(*_args: object, **_kwargs: object) -> None:
        raise AssertionError("a distributed stage ran in the head process")

    monkeypatch.setattr(DescriberSpec, "build", refuse)
    monkeypatch.setattr(candidates, "_pair_table", refuse)
    monkeypatch.setattr(verify, "register_rows", refuse)
    monkeypatch.setattr(verify, "verification_table", refuse)


@pytest.mark.slow
@needs_ray
def test_ray_merge_gives_the_local_engines_tables(
    logs: list[Path], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import ray

    from gmld_logs.stages.ray_engine import RayEngine

    local = run_merge(logs, tmp_path / "local", _config())
    assert local.accepted > 0  # the comparison below compares loop closures, not empty tables
    _refuse_in_this_process(monkeypatch)
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        distributed = run_merge(logs, tmp_path / "ray", _config({"name": "ray"}))
        assert ray.is_initialized()  # the caller's cluster is left running
        # a user's error in a task comes back as itself, one line, not as Ray's traceback
        engine = RayEngine(EngineConfig(name="ray"))
        with pytest.raises(StageError, match="work directory is not there on Ray node"):
            engine.candidates(tmp_path / "missing", ["a", "b"], CandidatesConfig(), None)
        (tmp_path / "empty").mkdir()
        with pytest.raises(StageError, match="no descriptors for session a"):
            engine.candidates(tmp_path / "empty", ["a", "b"], CandidatesConfig(), None)
    finally:
        ray.shutdown()
    assert distributed.accepted == local.accepted
    assert distributed.reasons == local.reasons
    assert distributed.connected == local.connected
    keys = ("session_a", "keyframe_a", "session_b", "keyframe_b")
    worst: dict[str, float] = {}
    for table in ("loop_closures", "verification", "candidates"):
        a = _sorted(tmp_path / "local" / f"{table}.parquet", *keys)
        b = _sorted(tmp_path / "ray" / f"{table}.parquet", *keys)
        assert a.height == b.height, table
        for column in a.columns:
            x, y = a[column], b[column]
            if x.dtype.is_numeric() or isinstance(x.dtype, pl.List | pl.Array):
                worst[f"{table}.{column}"] = _difference(x, y)
            else:
                assert x.to_list() == y.to_list(), (table, column)
    a = _sorted(tmp_path / "local" / "merged_poses.parquet", "session", "keyframe")
    b = _sorted(tmp_path / "ray" / "merged_poses.parquet", "session", "keyframe")
    assert a.select("session", "keyframe").equals(b.select("session", "keyframe"))
    for column in ("x", "y", "z", "qx", "qy", "qz", "qw"):
        worst[f"merged_poses.{column}"] = _difference(a[column], b[column])
    print("largest differences, ray against local:", worst)


def _difference(x: pl.Series, y: pl.Series) -> float:
    """The largest absolute difference of two numeric columns, which must agree to
    ``TOLERANCE`` absolute or relative (torch's thread count moves descriptors by ~1e-7)."""
    u, v = np.asarray(x.to_list(), float), np.asarray(y.to_list(), float)
    np.testing.assert_allclose(u, v, rtol=TOLERANCE, atol=TOLERANCE, err_msg=str(x.name))
    return float(np.nanmax(np.abs(u - v), initial=0.0))


def test_engine_ray_without_ray_is_one_line(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray -> ImportError
    log = tmp_path / "a.mcap"
    code = main(["merge", str(log), "-o", str(tmp_path / "out"), "--engine", "ray"])
    err = capsys.readouterr().err
    assert code == 2
    assert len(err.strip().splitlines()) == 1
    assert "ray package is not installed" in err and "--engine local" in err


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@needs_ray
@pytest.mark.parametrize("address", ["127.0.0.1:{port}", "ray://127.0.0.1:{port}", "nowhere"])
def test_unreachable_address_is_one_line(
    address: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    import ray

    assert not ray.is_initialized()  # else the merge would use that cluster, not the address
    given = address.format(port=_free_port())
    log = tmp_path / "a.mcap"
    args = ["merge", str(log), "-o", str(tmp_path / "out"), "--engine", "ray", "--address", given]
    code = main(args)
    err = capsys.readouterr().err
    assert code == 2
    assert len(err.strip().splitlines()) == 1
    assert given in err
    assert not (tmp_path / "out").exists()  # refused before any stage ran


def test_engine_section_of_the_configuration(tmp_path: Path) -> None:
    path = tmp_path / "merge.yaml"
    path.write_text("merge:\n  engine:\n    name: ray\n    address: head:6379\n")
    cfg = load_merge_config(path, {})
    assert (cfg.engine.name, cfg.engine.address) == ("ray", "head:6379")
    assert load_merge_config(path, {"engine": {"name": "local"}}).engine.name == "local"
    assert load_merge_config(None, {}).engine.name == "local"  # the default
    path.write_text("merge:\n  engine:\n    name: spark\n")
    with pytest.raises(ConfigError, match="name"):
        load_merge_config(path, {})


@needs_ray
def test_pair_blocks_share_the_weight_and_keep_every_pair_once() -> None:
    from gmld_logs.stages.ray_engine import pair_blocks

    pairs = [(f"s{i}", f"s{j}") for i in range(5) for j in range(i + 1, 5)]
    even = pair_blocks(pairs, [1.0] * len(pairs), slots=2, most=8)
    assert [len(b) for b in even] == [5, 5]
    assert [p for b in even for p in b] == pairs  # in order, each once
    assert [len(b) for b in pair_blocks(pairs, [1.0] * len(pairs), 1, 4)] == [4, 4, 2]
    heavy = [100.0] + [1.0] * (len(pairs) - 1)
    assert [len(b) for b in pair_blocks(pairs, heavy, slots=2, most=8)] == [1, 8, 1]
    assert pair_blocks([], [], 4, 8) == []
