"""The paper's evaluation figures (section 6), exactly as ``specs/outputs.md`` defines them.

- **Percentile Hausdorff distance** of two vertex sets P, Q:
  ``d_l(P, Q) = max(pct_l over p of min_q |p - q|, pct_l over q of min_p |p - q|)``,
  with ``pct_l`` numpy's default (linear) percentile.
- **Drift**: correspondences (a, b) pair every vertex a of the tracked mesh with its
  nearest ground-truth vertex b at the first frame; the drift of a pair from frame t to
  t+1 is ``d(a_t+1, b_t+1) - d(a_t, b_t)``; the sequence figure is the mean of its
  absolute value over pairs and transitions.

Nearest neighbours come from pykdtree (exact search, float64: the distances equal a
brute-force ``sqrt(sum((p - q)**2))`` bit for bit, see tests/test_eval_metrics.py).
Every array here is in one common frame (the camera frame, metres); nothing depends on
which frame it is, only that both sets share it.
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from functools import partial
from typing import Mapping, Sequence

import numpy as np
from pykdtree.kdtree import KDTree

PERCENTILES: tuple[int, ...] = (50, 75, 95)


def _points(a: np.ndarray, name: str) -> np.ndarray:
    p = np.ascontiguousarray(a, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"{name} must be (N, 3), got shape {p.shape}")
    if len(p) == 0:
        raise ValueError(f"{name} is empty (shape {p.shape}); distances need at least one point")
    if not np.isfinite(p).all():
        raise ValueError(f"{name} has {int((~np.isfinite(p)).sum())} non-finite coordinates")
    return p


def nearest_distance(query: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Distance from each query point to its nearest point of a set.

    Parameters
    ----------
    query : (M, 3) float, metres
    points : (N, 3) float, metres, same frame as ``query``

    Returns
    -------
    (M,) float64, metres: ``min_j |query_i - points_j|``
    """
    q = _points(query, "query")
    p = _points(points, "points")
    dist, _ = KDTree(p).query(q, k=1)
    return np.asarray(dist, dtype=np.float64)


def nearest_index(query: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Index of each query point's nearest point of a set.

    Parameters
    ----------
    query : (M, 3) float, metres
    points : (N, 3) float, metres, same frame as ``query``

    Returns
    -------
    (M,) int64, indices into ``points``
    """
    q = _points(query, "query")
    p = _points(points, "points")
    _, idx = KDTree(p).query(q, k=1)
    return np.asarray(idx, dtype=np.int64)


def hausdorff_from_distances(d_pq: np.ndarray, d_qp: np.ndarray,
                             percentiles: Sequence[float] = PERCENTILES) -> np.ndarray:
    """Percentile Hausdorff distances from the two directed nearest-distance vectors.

    Parameters
    ----------
    d_pq : (M,) float, metres, ``min_q |p - q|`` for every p of P
    d_qp : (N,) float, metres, ``min_p |p - q|`` for every q of Q
    percentiles : K values in [0, 100]

    Returns
    -------
    (K,) float64, metres: ``max(pct_l(d_pq), pct_l(d_qp))`` per percentile l
    """
    pct = np.asarray(percentiles, dtype=np.float64)
    if pct.ndim != 1 or len(pct) == 0 or (pct < 0).any() or (pct > 100).any():
        raise ValueError(f"percentiles must be a non-empty list in [0, 100], got {percentiles!r}")
    a = np.asarray(d_pq, dtype=np.float64)
    b = np.asarray(d_qp, dtype=np.float64)
    if a.ndim != 1 or b.ndim != 1 or len(a) == 0 or len(b) == 0:
        raise ValueError(f"directed distances must be non-empty 1-d, got shapes {a.shape} and {b.shape}")
    return np.maximum(np.percentile(a, pct), np.percentile(b, pct))


def percentile_hausdorff(P: np.ndarray, Q: np.ndarray,
                         percentiles: Sequence[float] = PERCENTILES) -> np.ndarray:
    """Percentile Hausdorff distance of two vertex sets (outputs.md, paper section 6).

    Parameters
    ----------
    P : (M, 3) float, metres
    Q : (N, 3) float, metres, same frame as ``P``
    percentiles : K values in [0, 100]; 100 gives the classic Hausdorff distance

    Returns
    -------
    (K,) float64, metres
    """
    p = _points(P, "P")
    q = _points(Q, "Q")
    d_pq, _ = KDTree(q).query(p, k=1)
    d_qp, _ = KDTree(p).query(q, k=1)
    return hausdorff_from_distances(d_pq, d_qp, percentiles)


def _part_means(d: np.ndarray, labels: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """(n_parts,) mean of ``d`` over each part's vertices; NaN for a part with none."""
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.bincount(labels, weights=d, minlength=len(counts)) / counts


def _check_parts(parts: np.ndarray, n_parts: int) -> tuple[np.ndarray, np.ndarray]:
    """Vertex labels as int64 and each part's vertex count (float64), or ValueError."""
    labels = np.asarray(parts, dtype=np.int64)
    if labels.ndim != 1 or (labels.size and (labels.min() < 0 or labels.max() >= n_parts)):
        raise ValueError(f"parts must be (N,) in [0, {n_parts}), got shape {labels.shape}")
    return labels, np.bincount(labels, minlength=n_parts).astype(np.float64)


def _frame_figures(tracked: Mapping[str, Sequence[np.ndarray]], reference: Sequence[np.ndarray],
                   percentiles: Sequence[float], parts: Mapping[str, tuple[np.ndarray, np.ndarray]],
                   t: int) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    r = _points(reference[t], f"reference[{t}]")
    ref_tree = KDTree(r)
    hd, pm = {}, {}
    for name, frames in tracked.items():
        p = _points(frames[t], f"{name}[{t}]")
        d_pr, _ = ref_tree.query(p, k=1)
        d_rp, _ = KDTree(p).query(r, k=1)
        hd[name] = hausdorff_from_distances(d_pr, d_rp, percentiles)
        if name in parts:
            labels, counts = parts[name]
            if len(p) != len(labels):
                raise ValueError(f"{name}[{t}] has {len(p)} vertices, its parts {len(labels)}")
            pm[name] = _part_means(np.asarray(d_pr, np.float64), labels, counts)
    return hd, pm


def sequence_figures(tracked: Mapping[str, Sequence[np.ndarray]], reference: Sequence[np.ndarray],
                     percentiles: Sequence[float] = PERCENTILES, workers: int = 2,
                     parts: Mapping[str, tuple[np.ndarray, int]] | None = None
                     ) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """Percentile Hausdorff distance per frame of one or more tracked sequences and, for the
    sets named in ``parts``, where each is off: per frame and part, the mean distance from
    the part's tracked vertices to the nearest reference vertex (the tracked -> reference
    direction of the Hausdorff distance, part by part, from the same nearest-neighbour
    queries).

    The reference's k-d tree is built once per frame and shared by every tracked set.
    Frames are independent and run on ``workers`` threads (pykdtree and numpy release the
    GIL); the result does not depend on ``workers``. Measured on the shared 2-core machine,
    2 threads took a third less wall and CPU time than 1 (bench/evaluate.py).

    Parameters
    ----------
    tracked : {name: T arrays (N_t, 3) float, metres}; vertex counts may change per frame
    reference : T arrays (M_t, 3) float, metres, same frames as every tracked sequence
    percentiles : K values in [0, 100]
    workers : threads, >= 1
    parts : {name: ((N,) int labels in [0, n_parts), n_parts)} for tracked sets of fixed
        vertex count N; None for none

    Returns
    -------
    hausdorff : {name: (T, K) float64, metres}
    part_means : {name in parts: (T, n_parts) float64, metres; NaN for a part with no vertex}
    """
    for name, frames in tracked.items():
        if len(frames) != len(reference):
            raise ValueError(f"{name} has {len(frames)} frames but the reference has {len(reference)}")
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    checked: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    for name, (labels, n_parts) in (parts or {}).items():
        if name not in tracked:
            raise ValueError(f"parts names {name!r}, which is not a tracked set ({sorted(tracked)})")
        checked[name] = _check_parts(labels, n_parts)
    T = len(reference)
    hd_out = {name: np.zeros((T, len(percentiles)), np.float64) for name in tracked}
    pm_out = {name: np.zeros((T, len(counts)), np.float64) for name, (_, counts) in checked.items()}
    with ThreadPoolExecutor(max_workers=workers) as pool:
        per_frame = pool.map(partial(_frame_figures, tracked, reference, percentiles, checked), range(T))
        for t, (hd, pm) in enumerate(per_frame):
            for name, row in hd.items():
                hd_out[name][t] = row
            for name, row in pm.items():
                pm_out[name][t] = row
    return hd_out, pm_out


def sequence_hausdorff(tracked: Mapping[str, Sequence[np.ndarray]], reference: Sequence[np.ndarray],
                       percentiles: Sequence[float] = PERCENTILES, workers: int = 2) -> dict[str, np.ndarray]:
    """Percentile Hausdorff distance per frame of one or more tracked sequences:
    :func:`sequence_figures`' first result, {name: (T, K) float64, metres}, with the same
    parameters and no parts."""
    return sequence_figures(tracked, reference, percentiles, workers)[0]


def drift_per_pair(tracked: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """Signed drift of every correspondence at every transition.

    Correspondences pair each tracked vertex with its nearest reference vertex at frame 0
    and stay fixed; ``drift[t, i] = d(a_i(t+1), b_i(t+1)) - d(a_i(t), b_i(t))``.

    Parameters
    ----------
    tracked : (T, N, 3) float, metres, fixed topology (vertex i is one body point)
    reference : (T, M, 3) float, metres, fixed topology, same frames

    Returns
    -------
    (T - 1, N) float64, metres (empty when T == 1)
    """
    a = np.asarray(tracked, dtype=np.float64)
    b = np.asarray(reference, dtype=np.float64)
    if a.ndim != 3 or a.shape[2] != 3 or b.ndim != 3 or b.shape[2] != 3:
        raise ValueError(f"tracked and reference must be (T, N, 3), got {a.shape} and {b.shape}")
    if len(a) != len(b) or len(a) == 0:
        raise ValueError(f"tracked has {len(a)} frames and reference {len(b)}; need the same, at least 1")
    corr = nearest_index(a[0], b[0])
    diff = a - b[:, corr]
    d = np.sqrt(np.einsum("tni,tni->tn", diff, diff))
    return np.diff(d, axis=0)


def mean_abs_drift(tracked: np.ndarray, reference: np.ndarray) -> tuple[float, np.ndarray]:
    """Mean absolute drift, for the sequence and per transition.

    Parameters
    ----------
    tracked : (T, N, 3) float, metres, fixed topology
    reference : (T, M, 3) float, metres, fixed topology, same frames

    Returns
    -------
    sequence : float, metres, mean of |drift| over pairs and transitions (0.0 when T == 1)
    per_transition : (T - 1,) float64, metres; element t is the transition t -> t+1
    """
    drift = np.abs(drift_per_pair(tracked, reference))
    if drift.size == 0:
        return 0.0, np.zeros(0, np.float64)
    return float(drift.mean()), drift.mean(axis=1)
