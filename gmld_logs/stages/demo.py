"""``gmld demo``: simulate small overlapping sessions, merge them, evaluate against the truth.

Everything lands in one directory (default ``./gmld-demo``): ``logs/`` (the simulated MCAP logs
and their ground truth), the merge outputs (``merged.mcap``, Parquet tables, ``report.png``) and
``eval/``. The logs are made again only when the demo's simulation options changed.
"""

from __future__ import annotations

import json
import shutil
import time
from dataclasses import dataclass
from pathlib import Path

from gmld_logs.sim.simulate import SimulateOptions, simulate
from gmld_logs.stages.evaluate import EvalSummary, evaluate
from gmld_logs.stages.merge import MergeSummary, Progress, run_merge
from gmld_logs.stages.merge_config import MergeConfig

#: Seed 39 (never trained on) gives the shortest procedural drive of seeds 0-59 (874 m, since the
#: route runs until it has revisited streets); three sessions with a keyframe every 10 m hold
#: 34 + 39 + 34 keyframes, and every session pair has 10-14 keyframe pairs within 5 m (checked by
#: ``tests/test_demo.py``). Whole sessions, never truncated: a cut session loses its overlaps.
DEMO_SIMULATION = SimulateOptions(
    world="urban",
    trajectory="procedural",
    procedural_length_m=300.0,
    sessions=3,
    sensor="hdl64",
    seed=39,
    keyframe_spacing_m=10.0,
    overlap_m=80.0,
    workers=2,
)


@dataclass
class DemoResult:
    """What the demo made."""

    out: Path
    merge: MergeSummary
    evaluation: EvalSummary
    seconds: dict[str, float]


def _logs(out: Path, options: SimulateOptions) -> list[Path]:
    """The demo's logs in ``out/logs``, simulated unless the same options made them before."""
    logs = out / "logs"
    stamp = logs / "demo-options.json"
    wanted = json.loads(options.model_dump_json())
    if stamp.is_file() and json.loads(stamp.read_text()) == wanted:
        found = sorted(logs.glob("*.mcap"))
        if len(found) == options.sessions:
            return found
    if logs.exists():
        shutil.rmtree(logs)
    outputs = simulate(options, logs)
    stamp.write_text(json.dumps(wanted, indent=2) + "\n")
    return [o.log for o in outputs]


def run_demo(
    out: Path,
    cfg: MergeConfig | None = None,
    options: SimulateOptions = DEMO_SIMULATION,
    progress: Progress | None = None,
) -> DemoResult:
    """Simulate (or reuse) the demo logs, merge them into ``out`` and evaluate the merge."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    seconds: dict[str, float] = {}
    t0 = time.perf_counter()
    logs = _logs(out, options)
    seconds["simulate"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    merge = run_merge(logs, out, cfg or MergeConfig(), progress=progress)
    seconds["merge"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    truth = out / "logs" / "ground_truth" / "ground_truth.parquet"
    evaluation = evaluate(out, truth, max_pairs=40)
    seconds["eval"] = time.perf_counter() - t0
    return DemoResult(out, merge, evaluation, seconds)
