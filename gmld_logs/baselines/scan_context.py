"""Scan Context (Kim and Kim, IROS 2018): a global place descriptor of one LiDAR scan.

Descriptor: the x/y plane around the sensor is split into ``rings`` (20) radial bins out to
``max_range`` (80 m) and ``sectors`` (60) azimuth bins (6 deg, counter-clockwise from the sensor
x axis); each cell holds the maximum point height ``z + height_offset`` (``height_offset`` puts
the ground near 0 for a sensor mounted that high), empty cells 0.

Distance between descriptors ``A`` and ``B``: for every column shift ``s`` of ``B``, one minus the
mean cosine similarity of the column pairs ``(A[:, j], B[:, (j + s) % S])`` in which both columns
hold points; the distance is the minimum over all ``S`` shifts. All shifts are searched at once:
both sums over columns are circular cross-correlations along the sectors (real FFTs, batched).

Yaw: with the best shift ``s``, ``yaw_deg = -s * 360 / S`` wrapped to (-180, 180] is the heading
of scan b's sensor in scan a's frame (the rotation part of ``T_a_b`` is ``Rz(yaw)``), good to one
sector.

Retrieval (:meth:`ScanContext.query`): the ring key (mean height per ring, rotation invariant)
goes into a KD-tree; the ``n_candidates`` (10) nearest *allowed* database keys of each query are
re-ranked by the full descriptor distance.
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

F64 = NDArray[np.float64]
I64 = NDArray[np.int64]

_PAIR_CHUNK = 4096  # descriptor pairs per batched distance
_QUERY_ROWS = 4_000_000  # KD-tree result entries per chunk


class ScanContext:
    """Scan Context descriptors, distances and retrieval (see the module docstring)."""

    def __init__(
        self,
        *,
        rings: int = 20,
        sectors: int = 60,
        max_range: float = 80.0,
        height_offset: float = 2.0,
        n_candidates: int = 10,
    ) -> None:
        if rings < 1 or sectors < 1 or not max_range > 0 or n_candidates < 1:
            raise ValueError("rings, sectors, n_candidates must be >= 1 and max_range > 0")
        self.rings, self.sectors = rings, sectors
        self.max_range, self.height_offset = float(max_range), float(height_offset)
        self.n_candidates = n_candidates

    # ---------------------------------------------------------------- descriptors

    def describe(self, points: NDArray[np.floating]) -> tuple[F64, F64]:
        """``(descriptor (rings, sectors), ring_key (rings,))`` of one scan ``(n, 3)``.

        Points are in the sensor frame (z up); those beyond ``max_range`` or non-finite are
        dropped.
        """
        pts = np.asarray(points, dtype=np.float64)
        if pts.ndim != 2 or pts.shape[1] != 3:
            raise ValueError(f"points must be (n, 3), got {pts.shape}")
        pts = pts[np.isfinite(pts).all(axis=1)]
        r = np.hypot(pts[:, 0], pts[:, 1])
        keep = r < self.max_range
        pts, r = pts[keep], r[keep]
        theta = np.mod(np.arctan2(pts[:, 1], pts[:, 0]), 2.0 * np.pi)
        ring = np.minimum((r / self.max_range * self.rings).astype(np.int64), self.rings - 1)
        sector = np.minimum(
            (theta / (2.0 * np.pi) * self.sectors).astype(np.int64), self.sectors - 1
        )
        flat = np.full(self.rings * self.sectors, -np.inf)
        np.maximum.at(flat, ring * self.sectors + sector, pts[:, 2] + self.height_offset)
        desc = np.where(np.isneginf(flat), 0.0, flat).reshape(self.rings, self.sectors)
        return desc, self.ring_key(desc)

    @staticmethod
    def ring_key(descriptor: NDArray[np.floating]) -> F64:
        """Rotation-invariant key ``(..., rings)``: the mean of each ring (row) over sectors."""
        return np.asarray(np.mean(np.asarray(descriptor, dtype=np.float64), axis=-1))

    def describe_many(self, clouds: Iterable[NDArray[np.floating]]) -> tuple[F64, F64]:
        """``(descriptors (N, rings, sectors), ring_keys (N, rings))`` of several scans."""
        out = [self.describe(c) for c in clouds]
        if not out:
            return np.zeros((0, self.rings, self.sectors)), np.zeros((0, self.rings))
        return np.stack([d for d, _ in out]), np.stack([k for _, k in out])

    # ---------------------------------------------------------------- distances

    def distance(
        self, desc_a: NDArray[np.floating], desc_b: NDArray[np.floating]
    ) -> tuple[float, float]:
        """``(distance in [0, 2], yaw_deg)`` of two descriptors; yaw of b's sensor in a's frame."""
        d, yaw = self.paired_distances(np.asarray(desc_a)[None], np.asarray(desc_b)[None])
        return float(d[0]), float(yaw[0])

    def paired_distances(
        self, descs_a: NDArray[np.floating], descs_b: NDArray[np.floating]
    ) -> tuple[F64, F64]:
        """Distances and yaws ``(M,)`` of the pairs ``(descs_a[m], descs_b[m])``, ``(M, R, S)``."""
        A = np.asarray(descs_a, dtype=np.float64)
        B = np.asarray(descs_b, dtype=np.float64)
        shape = (self.rings, self.sectors)
        if A.shape != B.shape or A.ndim != 3 or A.shape[1:] != shape:
            raise ValueError(f"descriptors must both be (M, {shape[0]}, {shape[1]})")
        dist = np.empty(len(A))
        shift = np.empty(len(A), dtype=np.int64)
        for lo in range(0, len(A), _PAIR_CHUNK):
            sl = slice(lo, lo + _PAIR_CHUNK)
            dist[sl], shift[sl] = self._shift_search(A[sl], B[sl])
        yaw = -shift * (360.0 / self.sectors)
        yaw = np.mod(yaw + 180.0, 360.0) - 180.0
        yaw = np.where(yaw == -180.0, 180.0, yaw)
        return dist, np.asarray(yaw, dtype=np.float64)

    def _shift_search(self, A: F64, B: F64) -> tuple[F64, I64]:
        """Best shift per pair: the sums over columns ``j`` of ``cos(A[:, j], B[:, j + s])`` and of
        the both-occupied indicator are circular cross-correlations, computed for all ``s`` at
        once with real FFTs along the sectors."""
        S = self.sectors
        na = np.linalg.norm(A, axis=1)  # (M, S) column norms
        nb = np.linalg.norm(B, axis=1)
        va, vb = (na > 0).astype(np.float64), (nb > 0).astype(np.float64)
        An = A / np.where(na > 0, na, 1.0)[:, None, :]  # empty columns stay 0
        Bn = B / np.where(nb > 0, nb, 1.0)[:, None, :]
        spec = np.einsum("mrk,mrk->mk", np.conj(np.fft.rfft(An, axis=-1)), np.fft.rfft(Bn, axis=-1))
        sim_sum = np.fft.irfft(spec, n=S, axis=-1)  # (M, shift)
        count = np.rint(
            np.fft.irfft(np.conj(np.fft.rfft(va, axis=-1)) * np.fft.rfft(vb, axis=-1), n=S)
        )
        mean_sim = np.divide(sim_sum, count, out=np.zeros(count.shape), where=count > 0)
        d = np.where(count > 0, 1.0 - mean_sim, 1.0)
        best = np.argmin(d, axis=1)
        return d[np.arange(len(d)), best], best.astype(np.int64)

    # ---------------------------------------------------------------- retrieval

    def candidates(
        self,
        query_keys: NDArray[np.floating],
        db_keys: NDArray[np.floating],
        allowed: NDArray[np.bool_] | None = None,
    ) -> I64:
        """``(Q, n_candidates)`` nearest allowed database ring keys per query (-1 pads).

        The KD-tree is asked for more neighbours (x4 a round) for the queries whose first hits
        are mostly excluded, until enough are allowed or the whole database has been seen.
        """
        qk = np.asarray(query_keys, dtype=np.float64)
        dk = np.asarray(db_keys, dtype=np.float64)
        Q, N = len(qk), len(dk)
        n_c = self.n_candidates
        out = np.full((Q, n_c), -1, dtype=np.int64)
        if Q == 0 or N == 0:
            return out
        mask = None if allowed is None else np.asarray(allowed, dtype=bool)
        if mask is not None and mask.shape != (Q, N):
            raise ValueError(f"allowed {mask.shape} must be (Q, N) = {(Q, N)}")
        tree = cKDTree(dk)
        pending = np.arange(Q) if mask is None else np.flatnonzero(mask.any(axis=1))
        k = min(N, n_c if mask is None else 4 * n_c)
        while len(pending):
            rows = max(1, _QUERY_ROWS // k)
            still: list[I64] = []
            for lo in range(0, len(pending), rows):
                chunk = pending[lo : lo + rows]
                _, idx = tree.query(qk[chunk], k=k)
                idx = np.asarray(idx, dtype=np.int64).reshape(len(chunk), k)
                ok = np.ones(idx.shape, bool) if mask is None else mask[chunk[:, None], idx]
                done = (ok.sum(axis=1) >= n_c) | (k >= N)
                rank = np.cumsum(ok, axis=1)
                sel = ok & (rank <= n_c) & done[:, None]
                r, c = np.nonzero(sel)
                out[chunk[r], rank[r, c] - 1] = idx[r, c]
                still.append(chunk[~done])
            pending = np.concatenate(still)
            k = min(N, 4 * k)
        return out

    def query(
        self,
        query_descs: NDArray[np.floating],
        query_keys: NDArray[np.floating],
        db_descs: NDArray[np.floating],
        db_keys: NDArray[np.floating],
        allowed: NDArray[np.bool_] | None = None,
    ) -> tuple[I64, F64, F64]:
        """Top-1 ``(index, distance, yaw_deg)`` per query among the allowed database scans.

        ``yaw_deg`` is the heading of the retrieved database scan's sensor in the query's frame
        (the rotation of ``T_query_db``), as :meth:`distance` with a = query, b = database.

        ``allowed (Q, N)`` excludes pairs (e.g. ``place_recognition.sequence_mask`` or
        ``cross_session_mask``); a query with nothing allowed gets index -1 and distance inf.
        """
        cand = self.candidates(query_keys, db_keys, allowed)
        Q = len(cand)
        qd = np.asarray(query_descs, dtype=np.float64)
        dd = np.asarray(db_descs, dtype=np.float64)
        if len(qd) != Q or len(dd) != len(np.asarray(db_keys)):
            raise ValueError("descriptors and ring keys must have the same number of scans")
        qi, ci = np.nonzero(cand >= 0)
        dist = np.full(cand.shape, np.inf)
        yaw = np.zeros(cand.shape)
        if len(qi):
            dist[qi, ci], yaw[qi, ci] = self.paired_distances(qd[qi], dd[cand[qi, ci]])
        best = np.argmin(dist, axis=1) if Q else np.zeros(0, np.int64)
        rows = np.arange(Q)
        top_d = dist[rows, best]
        top_i = np.where(np.isfinite(top_d), cand[rows, best], -1)
        return top_i.astype(np.int64), top_d, yaw[rows, best]
