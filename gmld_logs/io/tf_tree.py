"""Fixed transforms between frames (sensor extrinsics) from recorded tf."""

from __future__ import annotations

from collections import deque

import numpy as np
from numpy.typing import NDArray

from gmld_logs.geometry.se3 import inverse
from gmld_logs.records import TransformRecord


class TfTree:
    """Frame graph of ``/tf_static`` (preferred) and the first ``/tf`` transform of each edge."""

    def __init__(self, records: list[TransformRecord]) -> None:
        self._edges: dict[tuple[str, str], NDArray[np.float64]] = {}
        for rec in sorted(records, key=lambda r: (not r.is_static, r.stamp_ns)):
            self._edges.setdefault((rec.parent, rec.child), rec.T_parent_child)
        self._neighbours: dict[str, list[str]] = {}
        for parent, child in self._edges:
            self._neighbours.setdefault(parent, []).append(child)
            self._neighbours.setdefault(child, []).append(parent)

    @property
    def frames(self) -> list[str]:
        """Every frame named by a transform."""
        return sorted(self._neighbours)

    def lookup(self, target: str, source: str) -> NDArray[np.float64] | None:
        """``T_target_source`` through the frame graph, or ``None`` when they are not linked."""
        if target == source:
            return np.eye(4)
        previous: dict[str, str] = {target: target}
        queue = deque([target])
        while queue:
            frame = queue.popleft()
            for nxt in self._neighbours.get(frame, []):
                if nxt not in previous:
                    previous[nxt] = frame
                    queue.append(nxt)
        if source not in previous:
            return None
        T = np.eye(4)
        frame = source
        while frame != target:  # walk source -> target, composing T_parent_frame on the left
            parent = previous[frame]
            if (parent, frame) in self._edges:
                step = self._edges[(parent, frame)]
            else:
                step = inverse(self._edges[(frame, parent)])
            T = step @ T
            frame = parent
        return T
