"""tools/bench.py builds its tables from run records, and says which cases never ran."""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path
from types import ModuleType

import polars as pl
import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture
def bench(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> ModuleType:
    spec = importlib.util.spec_from_file_location("bench_tool", ROOT / "tools" / "bench.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    monkeypatch.setitem(sys.modules, "bench_tool", module)
    spec.loader.exec_module(module)
    monkeypatch.setattr(module, "RUNS", tmp_path / "runs")
    monkeypatch.setattr(module, "DOC", tmp_path / "benchmarks.md")
    return module


def _metrics(path: Path, rows: list[tuple[str, str, str | None, float]]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    pl.DataFrame(
        {
            "stage": [r[0] for r in rows],
            "metric": [r[1] for r in rows],
            "session": [r[2] for r in rows],
            "value": [r[3] for r in rows],
            "unit": [""] * len(rows),
        },
        schema={
            "stage": pl.Utf8,
            "metric": pl.Utf8,
            "session": pl.Utf8,
            "value": pl.Float64,
            "unit": pl.Utf8,
        },
    ).write_parquet(path)


def _fake_run(bench: ModuleType) -> None:
    out = bench.RUNS / "balm"
    _metrics(
        out / "metrics.parquet",
        [
            ("ingest", "keyframes", "a", 89.0),
            ("ingest", "keyframes", "b", 88.0),
            ("describe", "seconds", None, 120.5),
            ("verify", "reason/accepted", None, 4.0),
            ("verify", "reason/distance", None, 6.0),
            ("optimize", "connected", "a", 1.0),
            ("optimize", "connected", "b", 0.0),
        ],
    )
    _metrics(
        out / "eval" / "metrics.parquet",
        [
            ("eval", "ate_rmse", None, 0.0712),
            ("eval", "ate_rmse/without_scan_matching", None, 0.0498),
            ("eval", "ate_rmse_odometry", "a", 0.25),
            ("eval", "ate_rmse_odometry", "b", 0.125),
            ("eval", "loop_closures", None, 4.0),
            ("eval", "loop_closures_false", None, 0.0),
            ("eval", "pr_f1_max", None, 0.16),
            ("eval", "reg_recall/svd", None, 0.0167),
        ],
    )
    command = {"command": "gmld merge x", "seconds": 200.0, "peak_rss_bytes": 2e9, "rc": 0}
    meta = {
        "case": "balm",
        "started": "2026-12-14T22:00:00+00:00",
        "commit": "abc1234",
        "machine": "test machine, 2 cores",
        "reused_cache": False,
        "commands": [command, {**command, "command": "gmld eval x", "seconds": 30.0}],
    }
    (out / "bench.json").write_text(json.dumps(meta))


def test_report_without_runs_names_every_case(bench: ModuleType) -> None:
    text = bench.report()
    assert "Not run yet" in text
    for name in bench.CASES:
        assert f"`{name}`" in text
    assert "| balm |" not in text  # nothing is filled in


def test_report_rows_come_from_the_records(bench: ModuleType) -> None:
    _fake_run(bench)
    text = bench.report()
    assert "| balm | 1 / 2 | - | 4 (0) | 0.125 | 0.050 | **0.071** |" in text
    assert "abc1234" in text and "test machine, 2 cores" in text
    assert "1.7 %" in text  # registration recall of the plain SVD
    assert "| balm | 177 | - | 120.5 |" in text  # keyframes, ingest missing, describe
    assert "`balm`" not in text.split("Not run yet", 1)[1].split("\n", 1)[0]


def test_write_report_replaces_only_its_section(bench: ModuleType) -> None:
    bench.DOC.write_text("# Benchmarks\n\nhand-written\n")
    assert bench.write_report(check=False) == 0
    first = bench.DOC.read_text()
    assert first.startswith("# Benchmarks\n\nhand-written\n") and bench.END in first
    _fake_run(bench)
    assert bench.write_report(check=True) == 1  # out of date now
    assert bench.write_report(check=False) == 0
    second = bench.DOC.read_text()
    assert second.count(bench.BEGIN) == 1 and "hand-written" in second
    assert bench.write_report(check=True) == 0


def test_lattice_cases_pair_dev_and_test_seeds_and_lay_out_as_titled(
    bench: ModuleType, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Each lattice case's simulate command parses (through the CLI, simulation stubbed out),
    and its sessions overlap in a chain or cross, with the disjoint one overlapping none."""
    import numpy as np

    import gmld_logs.sim.simulate as sim
    from gmld_logs.cli.main import main
    from gmld_logs.sim.sessions import overlap_graph_connected, session_overlaps

    seen: list[sim.SimulateOptions] = []

    def record(options: sim.SimulateOptions, out: Path, progress: object = None) -> list[object]:
        seen.append(options)
        return []

    monkeypatch.setattr(sim, "simulate", record)
    lattice = {n: c for n, c in bench.CASES.items() if n.startswith("lattice-")}
    assert {n.rsplit("-", 1)[1] for n in lattice} == {"dev", "test"}
    seeds = {}
    for name, case in lattice.items():
        (args,) = case.simulate
        assert main(["simulate", *args]) == 0
        options = seen[-1]
        dev = name.endswith("-dev")
        assert (400 <= options.seed < 410) if dev else (600 <= options.seed < 610)
        assert ("DEV" in case.title) == dev and f"seed {options.seed}" in case.title
        seeds[name] = options.seed
        out = args[args.index("-o") + 1]
        assert case.truth == f"{out}/ground_truth/ground_truth.parquet"
        layout = sim.session_layout(options)
        assert len(case.logs) == len(layout.plans) == options.sessions + 1
        assert options.max_keyframes is not None and options.max_keyframes <= 80
        main_plans = layout.plans[:-1]
        near = session_overlaps(layout.plans, radius_m=5.0)
        assert overlap_graph_connected(near[:-1, :-1]), name
        np.fill_diagonal(near, 0)
        assert near[-1].sum() == near[:, -1].sum() == 0, name
        if options.layout == "chain":
            assert any(p.reversed for p in main_plans)
    assert len(set(seeds.values())) == len(seeds)
    for name, case in lattice.items():  # a dev case and its test twin: only seed, output differ
        if name.endswith("-dev"):
            twin = lattice[name.removesuffix("-dev") + "-test"]
            assert _without_seed_and_output(case) == _without_seed_and_output(twin)


def _without_seed_and_output(case: object) -> list[str]:
    (args,) = case.simulate  # type: ignore[attr-defined]
    skip = {args.index("--seed"), args.index("--seed") + 1, args.index("-o"), args.index("-o") + 1}
    return [a for k, a in enumerate(args) if k not in skip]
