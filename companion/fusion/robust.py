"""The ground fit's numeric kernels: numpy's answers (bit for bit, or to rounding where said) at a
fraction of their per-call overhead."""

from __future__ import annotations

import math

import cv2
import numpy as np


def log_or_nan(z: np.ndarray) -> np.ndarray:
    """ln z where z is finite and positive, else NaN; the logarithm only where it is needed (in the
    dark most of the image has no depth, and np.log of NaN is not free)."""
    out = np.full(z.shape, np.nan, dtype=z.dtype)
    ok = np.isfinite(z) & (z > 0)
    out[ok] = np.log(z[ok])
    return out


def median(x: np.ndarray) -> float:
    """np.median of a 1-D array, bit for bit (NaN if any is NaN), from one partial sort: np.median's
    overhead was a third of the IRLS loops' time."""
    n = x.size
    if n == 0 or np.isnan(x).any():
        return float("nan")
    k = n // 2
    if n % 2:
        return float(np.partition(x, k)[k])
    part = np.partition(x, (k - 1, k))
    return float((part[k - 1] + part[k]) / 2)


def relative_spread(x: np.ndarray) -> float:
    """(p90 - p10) / max(median, 1e-6) of a 1-D array without NaN: np.percentile's linear
    interpolation and np.median's middle from one partial sort (np.percentile's overhead alone was a
    twentieth of a ground fit); the same to rounding."""
    n = x.size
    idx = [(q * (n - 1), math.floor(q * (n - 1))) for q in (0.1, 0.9)]
    kth = {k for _, lo in idx for k in (lo, min(lo + 1, n - 1))} | {n // 2, max(n // 2 - (n % 2 == 0), 0)}
    part = np.partition(x, sorted(kth))
    p10, p90 = (part[lo] + (part[min(lo + 1, n - 1)] - part[lo]) * (v - lo) for v, lo in idx)
    med = part[n // 2] if n % 2 else 0.5 * (part[n // 2 - 1] + part[n // 2])
    return float((p90 - p10) / max(float(med), 1e-6))


def nanmedian3(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """np.nanmedian of three arrays element by element (NaN where all three are): the median of
    three, or the mean of the two or the one that are not NaN. np.nanmedian takes 20x as long."""
    na, nb, nc = np.isnan(a), np.isnan(b), np.isnan(c)
    nan_count = na.view(np.uint8) + nb.view(np.uint8) + nc.view(np.uint8)
    some = nan_count < 3
    if np.count_nonzero(some) < some.size // 2:       # mostly empty (the dark): only where there is a value
        out = np.full(a.shape, np.nan, dtype=np.result_type(a, b, c))
        out[some] = nanmedian3(a[some], b[some], c[some])
        return out
    with np.errstate(invalid="ignore"):                    # inf - inf: NaN, as np.nanmedian gives
        med = np.maximum(np.minimum(a, b), np.minimum(np.maximum(a, b), c))
        total = np.where(na, 0.0, a) + np.where(nb, 0.0, b) + np.where(nc, 0.0, c)   # the NaNs as 0
    total[nan_count == 1] *= 0.5
    total[nan_count == 3] = np.nan
    return np.where(nan_count == 0, med, total)


def nanmedian3x3(a: np.ndarray, where: np.ndarray | None = None) -> np.ndarray:
    """Median of the finite values in each pixel's 3x3 neighbourhood of ``a`` (finite or NaN; NaN where
    there are none), computed only where ``where`` is True (NaN elsewhere). A sort of the nine
    neighbours: np.nanmedian costs four times as much here."""
    h, w = a.shape
    p = np.full((h + 2, w + 2), np.nan, dtype=a.dtype)
    p[1:-1, 1:-1] = a
    p = p.ravel()
    # A neighbourhood without a finite value is NaN by definition: in the dark that is most of them.
    some = cv2.dilate(np.isfinite(a).view(np.uint8), np.ones((3, 3), np.uint8)).view(bool)
    idx = np.flatnonzero(some & where if where is not None else some)
    centre = (idx // w + 1) * (w + 2) + idx % w + 1          # the pixel in the padded image
    offsets = np.array([i * (w + 2) + j for i in (-1, 0, 1) for j in (-1, 0, 1)])
    nb = p[offsets[:, None] + centre[None, :]]              # 9 x N: the neighbours, one row each
    missing = np.isnan(nb)
    n = 9 - np.count_nonzero(missing, axis=0)
    nb[missing] = np.inf                                    # sorted last; only the first n are read
    st = sort9(nb)
    lo = np.take_along_axis(st, np.maximum((n - 1) // 2, 0)[None, :], 0)[0]
    hi = np.take_along_axis(st, (n // 2)[None, :], 0)[0]
    out = np.full(h * w, np.nan, dtype=a.dtype)
    out[idx] = np.where(n > 0, 0.5 * (lo + hi), np.nan)
    return out.reshape(h, w)


# An optimal 9-input sorting network (25 comparators); tests/test_fusion.py checks it sorts every 0-1
# input, so it sorts every input. np.sort along a 9-wide axis spent 100 ns a row on overheads.
_SORT9 = ((0, 3), (1, 7), (2, 5), (4, 8), (0, 7), (2, 4), (3, 8), (5, 6), (0, 2), (1, 3), (4, 5), (7, 8),
          (1, 4), (3, 6), (5, 7), (0, 1), (2, 4), (3, 5), (6, 8), (2, 3), (4, 5), (6, 7), (1, 2), (3, 4), (5, 6))


def sort9(v: np.ndarray) -> np.ndarray:
    """Each column of a 9 x N array sorted (no NaN: min and max would spread it), as a new array."""
    rows = list(v)
    for i, j in _SORT9:
        low = np.minimum(rows[i], rows[j])
        rows[j] = np.maximum(rows[i], rows[j])
        rows[i] = low
    return np.stack(rows)


def weighted_normal(cols: list, w: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The weighted least-squares normal equations ``(A^T W A, A^T W y)`` of the columns ``cols``
    (None = a column of ones) from dot products: ``aw.T @ a`` on an n x 3 array took twice as long."""
    wc = [w if c is None else w * c for c in cols]
    k = len(cols)
    m, rhs = np.empty((k, k)), np.empty(k)
    for i in range(k):
        for j in range(i, k):
            m[i, j] = m[j, i] = float(wc[i].sum()) if cols[j] is None else float(wc[i] @ cols[j])
        rhs[i] = float(wc[i] @ y)
    return m, rhs


def solve(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """x with ``a @ x = b`` for the fits' 2x2 and 3x3 weighted normal equations (``a`` symmetric
    positive semi-definite), by Cramer's rule in Python floats: the same x as np.linalg.lstsq to
    rounding at a tenth of its cost (numpy's per-call overhead was a tenth of a ground fit). Where ``a``
    is close to singular (det / prod(diag) < 1e-9: ground points on nearly one line) the explicit
    inverse and lstsq's truncated SVD part ways, so lstsq answers there."""
    m, v = a.tolist(), b.tolist()
    if len(m) == 2:
        (p, q), (_, r) = m
        det, diag = p * r - q * q, p * r
        if diag > 0.0 and abs(det) > 1e-9 * diag:
            return np.array([(r * v[0] - q * v[1]) / det, (p * v[1] - q * v[0]) / det])
    elif len(m) == 3:
        (a0, a1, a2), (_, b1, b2), (_, _, c2) = m          # symmetric: the upper triangle
        co0, co1, co2 = b1 * c2 - b2 * b2, a2 * b2 - a1 * c2, a1 * b2 - a2 * b1   # cofactors of row 0
        det, diag = a0 * co0 + a1 * co1 + a2 * co2, a0 * b1 * c2
        if diag > 0.0 and abs(det) > 1e-9 * diag:
            co4, co5, co8 = a0 * c2 - a2 * a2, a1 * a2 - a0 * b2, a0 * b1 - a1 * a1
            return np.array([co0 * v[0] + co1 * v[1] + co2 * v[2], co1 * v[0] + co4 * v[1] + co5 * v[2],
                             co2 * v[0] + co5 * v[1] + co8 * v[2]]) / det
    return np.linalg.lstsq(a, b, rcond=None)[0]


def histogram(x: np.ndarray, weights: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """np.histogram(x, bins=edges, weights=weights)[0] (bins [e_k, e_k+1), the last one closed; values
    outside dropped) by one binary search and np.bincount: np.histogram sorts the data when given
    edges, a sixth of the scale fit's time. The sums may differ from its in the last bit."""
    inside = (x >= edges[0]) & (x <= edges[-1])
    if not inside.all():
        x, weights = x[inside], weights[inside]
    idx = np.searchsorted(edges, x, side="right") - 1
    np.minimum(idx, edges.size - 2, out=idx)            # x == the last edge: the last bin
    return np.bincount(idx, weights=weights, minlength=edges.size - 1)
