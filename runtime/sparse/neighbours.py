"""Exact nearest-neighbour queries (a KD-tree) and a queue that answers them on free threads."""

from __future__ import annotations

import threading

import numpy as np

from ..errors import InputError

#: Points per leaf of ``NearestIndex``'s KD-tree.
TREE_LEAF = 32


class NearestIndex:
    """Exact nearest-neighbour queries against a fixed point set (e.g. the condition voxels).

    Built once per scan, queried every sampler step (points move, the condition does not).
    Uses ``scipy.spatial.cKDTree`` (exact, compiled); ties are resolved by the tree. ``workers``
    threads split the queries (each query is answered alone, so any count gives the same rows).
    The tree is balanced, with shrunk node boxes and 32 points per leaf: it is built once and
    queried at every step, and the first-step query of the shipped model's 48k points takes
    38 ms of CPU time against 49 ms for the quicker-to-build unbalanced tree with 16 per leaf
    (``TREE_LEAF``; 20 runs each, interleaved).
    """

    def __init__(self, targets: np.ndarray, workers: int = 1) -> None:
        from scipy.spatial import cKDTree

        targets = np.asarray(targets, dtype=np.float64)
        if targets.ndim != 2 or targets.shape[0] == 0:
            raise InputError(f"nearest-neighbour targets must be a non-empty [M, D] array, got {targets.shape}")
        if not np.isfinite(targets).all():
            raise InputError("nearest-neighbour targets contain NaN/Inf")
        self.num_targets = targets.shape[0]
        self.workers = int(workers)
        self._tree = cKDTree(targets, leafsize=TREE_LEAF)

    def query(self, queries: np.ndarray, workers: int | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Nearest target row ``[Q]`` int64 and distance ``[Q]`` float64 for each query, on
        ``workers`` threads (default the index's)."""
        queries = np.asarray(queries, dtype=np.float64)
        if queries.shape[0] == 0:
            return np.zeros(0, np.int64), np.zeros(0)
        dist, idx = self._tree.query(queries, k=1, workers=self.workers if workers is None else workers)
        return idx.astype(np.int64, copy=False), dist


#: Queries per chunk of a ``QueryQueue`` (the unit a free thread takes).
QUERY_CHUNK = 8192


class QueryQueue:
    """Nearest-neighbour queries of one ``NearestIndex``, answered in chunks by whichever thread
    is free.

    ``add`` enqueues queries and returns the row array ``[Q]`` that ``drain`` fills. Helper
    threads call ``drain`` first and take chunks as they come; the thread that adds them calls
    ``close`` when it has added all, then ``drain`` to join in, then waits for the helpers. Each
    query is answered alone, so the rows are those of one ``NearestIndex.query`` call whatever
    the threads or chunks.
    """

    def __init__(self, index: NearestIndex, chunk: int | None = None) -> None:
        self.index = index
        self.chunk = int(QUERY_CHUNK if chunk is None else chunk)
        self._chunks: list[tuple[np.ndarray, np.ndarray]] = []  # (queries [q, D], their rows [q]) views
        self._next = 0
        self._closed = False
        self._cv = threading.Condition()

    def add(self, queries: np.ndarray) -> np.ndarray:
        """Enqueue ``queries`` ``[Q, D]``; returns their rows ``[Q]`` int64, filled once every
        ``drain`` has returned."""
        queries = np.asarray(queries, dtype=np.float64)
        rows = np.empty(queries.shape[0], dtype=np.int64)
        with self._cv:
            self._chunks += [(queries[a:a + self.chunk], rows[a:a + self.chunk])
                             for a in range(0, queries.shape[0], self.chunk)]
            self._cv.notify_all()
        return rows

    def close(self) -> None:
        """No more queries: ``drain`` returns once the queue is empty."""
        with self._cv:
            self._closed = True
            self._cv.notify_all()

    def drain(self) -> None:
        """Answer chunks until the queue is closed and empty (on one thread of the index)."""
        while True:
            with self._cv:
                while self._next == len(self._chunks) and not self._closed:
                    self._cv.wait()
                if self._next == len(self._chunks):
                    return
                queries, rows = self._chunks[self._next]
                self._next += 1
            rows[...] = self.index.query(queries, 1)[0]
