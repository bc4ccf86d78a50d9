"""Iterations of verify's coarse GICP: what accepted candidates need, what rejected ones cost.

Usage: .venv/bin/python tools/coarse_iterations.py OUT [OUT ...] [--max-per-pair 60] [--threads N]
For every session pair of each finished `gmld merge` output OUT (at most --max-per-pair
selected candidates each), registers the candidates again with the merge's own verify
configuration but a coarse iteration cap of ``max_iterations``, recording each coarse GICP's
iterations and time. Prints the iterations of the coarse GICP of every accepted candidate's
accepted guess, and for a range of caps how many accepted candidates a cap would lose (a
coarse GICP out of iterations is ``gicp_failed``) and the share of coarse time spent past it.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow.compute as pc

from gmld_logs.geometry.gicp import GicpResult
from gmld_logs.stages import verify
from gmld_logs.stages.candidates import candidates_path
from gmld_logs.tables import read_table

CAPS = (5, 8, 10, 12, 15, 20, 25)


class CoarseRecorder:
    """Wraps verify's ``gicp_align``: (iterations, seconds) of each coarse call since reset."""

    def __init__(self, coarse_distance: float) -> None:
        self.coarse_distance, self.calls = coarse_distance, []  # type: ignore[var-annotated]
        self._align = verify.gicp_align

    def __call__(self, *args: Any, **kwargs: Any) -> GicpResult:
        t0 = time.perf_counter()
        res = self._align(*args, **kwargs)
        if kwargs.get("max_correspondence_distance") == self.coarse_distance:
            self.calls.append((res.iterations, time.perf_counter() - t0))
        return res


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out", type=Path, nargs="+")
    parser.add_argument("--max-per-pair", type=int, default=60)
    parser.add_argument("--threads", type=int, default=None, help="Default: the merge's.")
    args = parser.parse_args()
    accepted_iters: list[int] = []
    runs: list[tuple[int, float]] = []  # every coarse call: (iterations, seconds)
    for out in args.out:
        work = out / "work"
        merged = json.loads((out / "config.json").read_text())
        cfg = verify.VerifyConfig(**merged["merge"]["verify"])
        if args.threads is not None:
            cfg = cfg.model_copy(update={"num_threads": args.threads})
        method = merged["merge"]["describe"]["method"]
        recorder = CoarseRecorder(cfg.coarse_max_correspondence_distance)
        verify.gicp_align = recorder  # type: ignore[assignment]
        for path in sorted((work / "candidates").glob(f"*__*-{method}.parquet")):
            sa, sb = path.name.removesuffix(f"-{method}.parquet").split("__")
            table = read_table("candidates", candidates_path(work, sa, sb, method))
            sel = table.filter(pc.equal(table["selected"], True)).slice(0, args.max_per_pair)
            ka, kb = sel["keyframe_a"].to_pylist(), sel["keyframe_b"].to_pylist()
            a = verify.load_session_inputs(work, sa, method, ka, cfg)
            b = verify.load_session_inputs(work, sb, method, kb, cfg)
            for i, j in zip(ka, kb, strict=True):
                recorder.calls = []
                places = (a.places[i], b.places[j]) if a.places else None
                reg = verify.register_candidate(
                    a.descriptions[i], b.descriptions[j], a.clouds[i], b.clouds[j], cfg, places
                )
                runs.extend(recorder.calls)
                if reg.reason == "accepted" and recorder.calls:
                    accepted_iters.append(recorder.calls[-1][0])  # the accepted guess's
        verify.gicp_align = recorder._align  # type: ignore[assignment]
        print(f"{out}: {len(accepted_iters)} accepted so far, {len(runs)} coarse GICP runs")
    acc = np.array(accepted_iters)
    it = np.array([r[0] for r in runs])
    sec = np.array([r[1] for r in runs])
    if len(acc):
        print(
            f"accepted candidates: {len(acc)}, coarse iterations of the accepted guess: "
            f"median {np.median(acc):.0f}, 99th percentile {np.quantile(acc, 0.99):.0f}, "
            f"max {acc.max()}"
        )
    print(f"coarse GICP runs: {len(it)}, {sec.sum():.1f} s in all")
    print("| cap | accepted lost | coarse runs reaching the cap | coarse time past the cap |")
    print("|---|---|---|---|")
    per_iter = sec / np.maximum(it, 1)
    for cap in CAPS:
        lost = int(np.sum(acc >= cap - 1))  # out of iterations at the cap: gicp_failed
        past = float(np.sum(np.maximum(it - cap, 0) * per_iter)) / max(float(sec.sum()), 1e-9)
        print(f"| {cap} | {lost} | {np.mean(it >= cap - 1) * 100:.0f} % | {past * 100:.0f} % |")


if __name__ == "__main__":
    main()
