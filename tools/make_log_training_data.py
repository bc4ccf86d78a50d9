"""Make a training or validation data root from your own logs and their ground truth.

Usage: .venv/bin/python tools/make_log_training_data.py LOG [LOG ...] --truth FILE --out ROOT
       [--truth-sessions a=session_a,b=session_b] [--x-min X] [--x-max X] [--y-min Y] [--y-max Y]

Ingests the logs into ROOT/work (default ingest options; for others run `gmld ingest LOG -o
ROOT/work` yourself and put the ground truth beside it as ROOT/ground_truth.parquet or .csv) and
writes ROOT/ground_truth.parquet: the sensor poses of FILE (a csv or parquet with session,
stamp_ns, x, y, z, qx, qy, qz, qw in one world frame). Sessions are named after their logs;
`--truth-sessions` renames the file's. The bounds keep only the poses whose sensor lies in that
box of the world frame (a bound not given is open), so one log can give a training root and a
held-out one. `gmld train` takes ROOT in `train_data` or `val_data`; `tools/eval_registration.py
--sim ROOT` evaluates on it. The logs and FILE are only read.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from gmld_logs.errors import GmldError
from gmld_logs.model.data_roots import Region, make_log_root


def _session_map(text: str) -> dict[str, str]:
    pairs = [item.split("=", 1) for item in text.split(",") if item]
    if any(len(p) != 2 or not all(p) for p in pairs):
        raise argparse.ArgumentTypeError(f"{text!r}: give NAME_IN_FILE=LOG_SESSION,...")
    return {p[0]: p[1] for p in pairs}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("logs", type=Path, nargs="+")
    parser.add_argument("--truth", type=Path, required=True)
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--truth-sessions", type=_session_map, default=None)
    for side in ("x_min", "x_max", "y_min", "y_max"):
        flag = "--" + side.replace("_", "-")
        parser.add_argument(flag, type=float, default=None, help="region bound (m)")
    args = parser.parse_args()
    bounds = {s: getattr(args, s) for s in ("x_min", "x_max", "y_min", "y_max")}
    given = {s: v for s, v in bounds.items() if v is not None}
    region = Region(**given) if given else None
    try:
        ingested, matched = make_log_root(
            args.logs, args.truth, args.out, session_map=args.truth_sessions, region=region
        )
    except GmldError as err:
        print(f"error: {err}", file=sys.stderr)
        sys.exit(err.exit_code)
    print(f"{args.out}: {ingested} keyframes, {matched} of them with ground truth")


if __name__ == "__main__":
    main()
