"""``gmld calibrate``: the candidates stage's Scan Context threshold from the training worlds."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

TRAINING_WORLDS = ["urban-1", "urban-2", "suburban-3", "forest-4"]


def calibrate(
    worlds: Annotated[
        list[str] | None,
        typer.Argument(
            help=f"Worlds under --data, each two ingested simulated sessions (default "
            f"{' '.join(TRAINING_WORLDS)}).",
            show_default=False,
        ),
    ] = None,
    data: Annotated[
        Path, typer.Option(help="Folder of the training worlds (gmld dataset sim).")
    ] = Path("data/train"),
    every: Annotated[int, typer.Option(help="Query every this many-th keyframe.", min=1)] = 6,
) -> int:
    """Calibrate candidates.scan_context_threshold on training worlds (never the benchmarks).

    Every --every-th keyframe of each session is matched to the other session as the
    candidates stage does it (the 10 nearest ring keys, then the smallest Scan Context
    distance); a best match within 5 m of the truth is true, one beyond 20 m false. Prints the
    distance quantiles of both, how many fall below each threshold, and the recommended one:
    the 95 % quantile of the true matches' distances, rounded up to 0.05.
    Example: gmld calibrate --data data/train
    """
    import numpy as np

    from gmld_logs.training.scan_context_threshold import QUANTILES, THRESHOLDS
    from gmld_logs.training.scan_context_threshold import calibrate as run_calibration

    found = run_calibration(data, list(worlds or TRAINING_WORLDS), every)
    print(f"queries {found.queries}: true best matches {len(found.true)}, false {len(found.false)}")
    for label, values in (("true", found.true), ("false", found.false)):
        if len(values):
            q = np.quantile(values, QUANTILES)
            print(f"{label:5s} quantiles 5/25/50/75/95 %: " + " ".join(f"{v:.3f}" for v in q))
    print(f"recommended scan_context_threshold: {found.recommended:.2f}")
    print("| threshold | true below | false below | precision |")
    print("|---|---|---|---|")
    for threshold in THRESHOLDS:
        t, f = found.below(threshold)
        precision = f"{t / (t + f):.2f}" if t + f else "-"
        share_f = f"{f / len(found.false):.0%}" if len(found.false) else "-"
        print(
            f"| {threshold:.2f} | {t} ({t / len(found.true):.0%}) | {f} ({share_f}) | {precision} |"
        )
    return 0
