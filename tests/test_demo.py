"""The demo's embedded data: sessions that overlap, small enough for the time budget."""

from __future__ import annotations

from itertools import combinations

import numpy as np

from gmld_logs.sim.sessions import split_sessions
from gmld_logs.sim.simulate import session_poses, source_trajectory
from gmld_logs.stages.demo import DEMO_SIMULATION


def _keyframe_positions() -> list[np.ndarray]:
    options = DEMO_SIMULATION
    plans = split_sessions(
        source_trajectory(options), options.sessions, options.seed, overlap_m=options.overlap_m
    )
    return [session_poses(plan, options).T_world_base[:, :3, 3] for plan in plans]


def test_every_demo_session_pair_shares_keyframes_within_5m() -> None:
    positions = _keyframe_positions()
    assert len(positions) == DEMO_SIMULATION.sessions >= 2
    for a, b in combinations(positions, 2):
        d = np.linalg.norm(a[:, None, :2] - b[None, :, :2], axis=2)
        assert int((d.min(axis=1) < 5.0).sum()) >= 5  # revisits to find, not one lucky pair


def test_demo_stays_small() -> None:
    # about 1.1 s of describe per keyframe on 2 cores: the 5-minute budget allows ~120 in all
    assert sum(len(p) for p in _keyframe_positions()) <= 120
