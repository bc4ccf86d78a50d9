"""``gmld eval registration`` and ``gmld eval compare``: registration from descriptors alone."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Annotated, Any

import typer

from gmld_logs.benchmarks.defaults import (
    DEFAULT_BALM,
    DEFAULT_REAL,
    ORIENTATIONS,
)

METHODS = ("gmld", "fpfh", "fpfh-ransac", "kiss-matcher")


def _number(value: float) -> str:
    return "-" if math.isnan(value) else f"{value:.3f}"


def _percent(value: float) -> str:
    return "-" if math.isnan(value) else f"{value * 100:.1f} %"


def _given(path: Path, what: str) -> Path | None:
    """``path``, or None with a note when it is ``none`` or absent."""
    if path.name == "none":
        return None
    if not path.exists():
        print(f"note: {path} absent: {what} left out")
        return None
    return path


def _methods(text: str) -> list[str]:
    from gmld_logs.errors import ConfigError

    chosen = [m for m in text.split(",") if m]
    unknown = [m for m in chosen if m not in METHODS]
    if unknown or not chosen:
        raise ConfigError(
            f"--methods {unknown[0] if unknown else repr(text)}: choose among {', '.join(METHODS)}"
        )
    return chosen


def registration(
    roots: Annotated[
        list[Path] | None,
        typer.Argument(
            help="Data roots with ground truth, or folders of them (gmld dataset sim | logs, "
            "e.g. data/val); none: only the --balm and --real data.",
            show_default=False,
        ),
    ] = None,
    model: Annotated[Path | None, typer.Option(help="Weights file (default: shipped).")] = None,
    balm: Annotated[
        Path, typer.Option(help="The real BALM pair's directory; none: leave it out.")
    ] = DEFAULT_BALM,
    real: Annotated[
        list[Path] | None,
        typer.Option(
            help="Raw real recordings (clouds only) or directories of them, repeatable; none: "
            f"leave out. Default {DEFAULT_REAL}.",
            show_default=False,
        ),
    ] = None,
    real_min_distance: Annotated[
        float, typer.Option(help="Real recordings: pairs of scans at least this far apart (m).")
    ] = 10.0,
    max_pairs: Annotated[
        int, typer.Option(help="Pairs per data set (a fixed sample).", min=1)
    ] = 200,
    methods: Annotated[
        str, typer.Option(help=f"Comma-separated, of {', '.join(METHODS)}.")
    ] = "gmld,fpfh",
    crop_radius: Annotated[
        float, typer.Option(help="Describe points within this radius (m); 0: all.", min=0)
    ] = 40.0,
    s: Annotated[int, typer.Option("-s", help="Best correspondences per pair.", min=1)] = 256,
    noise: Annotated[
        float,
        typer.Option(help="Gaussian noise (m, per axis) added to every cloud first.", min=0),
    ] = 0.0,
    pairs_out: Annotated[
        Path | None,
        typer.Option(
            help="Also write every pair's errors to this Parquet file (gmld eval compare)."
        ),
    ] = None,
    orient: Annotated[
        str,
        typer.Option(
            help=f"Turn every cloud before describing it ({', '.join(ORIENTATIONS)}): a "
            "diagnostic; the true-* choices read the ground truth."
        ),
    ] = "sensor",
    yaws: Annotated[
        int,
        typer.Option(
            help="Describe each pair's source cloud at this many yaws and keep the pose its "
            "consensus prefers.",
            min=1,
        ),
    ] = 1,
    yaw_average: Annotated[
        int,
        typer.Option(
            help="Average every keypoint's learned descriptor over this many headings.", min=1
        ),
    ] = 1,
) -> int:
    """Registration from descriptors alone (no GICP) on every pair within 5 m in the truth.

    Prints per data set, method and estimator the pairs, recall (RE < 5 deg and TE < 2 m),
    mean TE and RE of the registered pairs, the inlier ratio of the s best correspondences
    (0.6 m) and the time, as a Markdown table. Estimators: svd (the paper's), svd+clique (the
    verify stage's coarse pose), global (fpfh-ransac, kiss-matcher on the clouds as logged).
    Example: gmld eval registration data/val --methods gmld --pairs-out a.parquet
    """
    import polars as pl

    from gmld_logs.benchmarks import registration as bench
    from gmld_logs.benchmarks.registration_data import data_sets, real_sets, reorient
    from gmld_logs.errors import ConfigError
    from gmld_logs.model.describer import GmldDescriber
    from gmld_logs.stages.describe import Describer
    from gmld_logs.stages.fpfh import FpfhDescriber
    from gmld_logs.stages.yaw_search import averaged_over_yaws

    if orient not in ORIENTATIONS:
        raise ConfigError(f"--orient {orient}: choose among {', '.join(ORIENTATIONS)}")
    chosen = _methods(methods)
    recordings = [p for p in (real or [DEFAULT_REAL]) if _given(p, "real recording")]
    if recordings and orient != "sensor":
        print(
            "note: the real recordings are left out under --orient (their pairs' reference "
            "is not turned with the clouds)"
        )
        recordings = []
    gmld = GmldDescriber(model, crop_radius=crop_radius or None)
    describers: dict[str, Describer] = {
        "gmld": averaged_over_yaws(gmld, yaw_average),
        "fpfh": FpfhDescriber(gmld),
    }
    sets: list[tuple[str, Any, Any]] = [
        (name, reorient(keyframes, orient), None)
        for name, keyframes in data_sets(list(roots or []), _given(balm, "BALM"))
    ]
    for name, keyframes, pairs, dropped in real_sets(recordings, real_min_distance):
        print(
            f"{name}: {keyframes.height} scans, {pairs.height} pairs ({dropped} dropped: the "
            "refinement disagrees with the odometry or fits badly)",
            flush=True,
        )
        sets.append((name, keyframes, pairs))
    if not sets:
        raise ConfigError("no data set: give data roots, --balm or --real")
    print(
        "| data | method | estimator | pairs | recall | TE (m) | RE (deg) "
        "| inlier ratio of the s best (0.6 m) | time (s) | s / pair |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|")
    tables = []
    for name, keyframes, pairs in sets:
        for method in chosen:
            if method in bench.GLOBAL:
                summaries, rows = bench.evaluate_global(
                    keyframes, bench.GLOBAL[method], max_pairs, noise=noise, pairs=pairs
                )
            else:
                summaries, rows = bench.evaluate(
                    keyframes, describers[method], max_pairs, s, noise=noise, yaws=yaws,
                    pairs=pairs,
                )  # fmt: skip
            tables.append(rows.with_columns(data=pl.lit(name), method=pl.lit(method)))
            for estimator, r in summaries.items():
                print(
                    f"| {name} | {method} | {estimator} | {r['pairs']} | "
                    f"{_percent(r['recall'])} | {_number(r['te'])} | {_number(r['re'])} | "
                    f"{_percent(r['inlier_ratio'])} | {r['seconds']:.0f} | "
                    f"{r['seconds_per_pair']:.2f} |",
                    flush=True,
                )
    if pairs_out is not None and tables:
        bench.write_pair_rows(bench.pair_table(tables), pairs_out)
        print(f"wrote {pairs_out}")
    return 0


def compare(
    a: Annotated[Path, typer.Argument(help="Pairs table of run A (--pairs-out).")],
    b: Annotated[Path, typer.Argument(help="Pairs table of run B, of the same pairs.")],
) -> int:
    """Two registration runs of the same pairs, pair by pair, with an exact McNemar p-value.

    A and B are `gmld eval registration --pairs-out` tables of the same pairs (the same data,
    --max-pairs and seed). Prints per data set, method and estimator each run's recall, the
    pairs only A registers, those only B registers and the two-sided McNemar p-value; pairs
    sharing a keyframe are not independent, so read only small p-values.
    Example: gmld eval compare a.parquet b.parquet
    """
    import polars as pl

    from gmld_logs.benchmarks.compare import compare as compare_runs
    from gmld_logs.errors import SchemaError

    tables = []
    for path in (a, b):
        try:
            tables.append(pl.read_parquet(path))
        except (OSError, pl.exceptions.PolarsError) as err:
            raise SchemaError(
                f"{path}: not a pairs table ({type(err).__name__}); write one with "
                "`gmld eval registration --pairs-out FILE`"
            ) from None
    try:
        result = compare_runs(*tables)
    except pl.exceptions.ColumnNotFoundError as err:
        raise SchemaError(
            f"{a} or {b}: a column is missing ({str(err).splitlines()[0]}); write both with "
            "`gmld eval registration --pairs-out FILE`"
        ) from None
    print(
        f"| data | method | estimator | pairs | recall A ({a.name}) | "
        f"recall B ({b.name}) | only A | only B | McNemar p |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    for row in result.iter_rows(named=True):
        print(
            f"| {row['data']} | {row['method']} | {row['estimator']} | {row['pairs']} | "
            f"{row['recall_a'] * 100:.1f} % | {row['recall_b'] * 100:.1f} % | "
            f"{row['only_a']} | {row['only_b']} | {row['p_value']:.2g} |"
        )
    return 0
