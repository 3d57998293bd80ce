"""Sliding-window kernels along the last (time) axis, vectorised over all leading axes.

Windows are in samples and clipped at the end of the trace: ``window_min(x, lo, hi)[..., t]``
is the minimum of ``x[..., t + lo : t + hi + 1]``, +inf where that slice is empty. Callers that
need a trace to end earlier (ragged batches) fill the samples past its end with the neutral
element (+inf for min, -inf for max) before calling.

Complexity per call, for T samples and any window: ``window_min``/``window_max`` O(T) (van
Herk/Gil-Werman, or one suffix scan when the window reaches the end); ``until`` O(T log w)
work in O(log w) vectorised passes (a doubling scan).
"""

from __future__ import annotations

import numpy as np


def shift(x: np.ndarray, offset: int, fill: float) -> np.ndarray:
    """``x[..., t + offset]``, with ``fill`` where ``t + offset`` is past the end.

    :param x: array (..., T).
    :param offset: non-negative number of samples.
    :param fill: value past the end.
    """
    if offset == 0:
        return x
    out = np.full(x.shape, fill)
    if offset < x.shape[-1]:
        out[..., : x.shape[-1] - offset] = x[..., offset:]
    return out


def _suffix_min(x: np.ndarray) -> np.ndarray:
    return np.minimum.accumulate(x[..., ::-1], axis=-1)[..., ::-1]


def _block_min(x: np.ndarray, width: int) -> np.ndarray:
    """van Herk/Gil-Werman: ``min(x[..., t : t + width])``, +inf past the end, in O(T).

    In blocks of ``width`` samples, a window starting at t is the suffix of t's block joined
    with the prefix of the next block up to t + width - 1, so two in-block scans suffice.
    """
    n = x.shape[-1]
    n_blocks = -(-(n + width - 1) // width)
    padded = np.full((*x.shape[:-1], n_blocks * width), np.inf)
    padded[..., :n] = x
    blocks = padded.reshape(*x.shape[:-1], n_blocks, width)
    prefix = np.minimum.accumulate(blocks, axis=-1).reshape(padded.shape)
    suffix = np.minimum.accumulate(blocks[..., ::-1], axis=-1)[..., ::-1].reshape(padded.shape)
    return np.minimum(suffix[..., :n], prefix[..., width - 1 : width - 1 + n])


def window_min(x: np.ndarray, lo: int, hi: int) -> np.ndarray:
    """Minimum over the window ``[t + lo, t + hi]`` clipped to the trace; +inf if it is empty.

    :param x: array (..., T).
    :param lo: first offset in samples, >= 0.
    :param hi: last offset in samples; ``hi >= T - 1`` means "until the end", ``hi < lo`` is
        an empty window.
    """
    n = x.shape[-1]
    if hi < lo:
        return np.full(x.shape, np.inf)
    shifted = shift(x, lo, np.inf)
    if hi >= n - 1:
        return _suffix_min(shifted)
    if hi == lo:
        return shifted
    return _block_min(shifted, hi - lo + 1)


def window_max(x: np.ndarray, lo: int, hi: int) -> np.ndarray:
    """Maximum over the window (see :func:`window_min`); -inf if it is empty."""
    return -window_min(-x, lo, hi)


def _compose(
    first: tuple[np.ndarray, np.ndarray], then: tuple[np.ndarray, np.ndarray]
) -> tuple[np.ndarray, np.ndarray]:
    # A step of the until recursion u(t) = max(b(t), min(a(t), u(t+1))) is the map
    # u -> max(B, min(A, u)); such maps compose to one of the same form, associatively.
    (a1, b1), (a2, b2) = first, then
    return np.minimum(a1, a2), np.maximum(b1, np.minimum(a1, b2))


def _shifted_pair(pair: tuple[np.ndarray, np.ndarray], offset: int) -> tuple[np.ndarray, ...]:
    # Past the end, the identity map (A = +inf, B = -inf): a window clipped at the end.
    return shift(pair[0], offset, np.inf), shift(pair[1], offset, -np.inf)


def _until_from_zero(a: np.ndarray, b: np.ndarray, width: int) -> np.ndarray:
    """max over 0 <= k < width of min(b[t + k], min(a[t : t + k])), clipped at the end.

    Binary doubling: ``level`` holds the composition of 2**j consecutive steps from each t;
    the window is the composition of the levels in the binary expansion of ``width``.
    """
    level = (a, b)
    window = None
    covered = 0
    j = 0
    while True:
        if width >> j & 1:
            piece = _shifted_pair(level, covered)
            window = piece if window is None else _compose(window, piece)
            covered += 1 << j
        if covered == width:
            return window[1]
        level = _compose(level, _shifted_pair(level, 1 << j))
        j += 1


def until(a: np.ndarray, b: np.ndarray, lo: int, hi: int) -> np.ndarray:
    """rtamt's discrete until ``a U[lo, hi] b``, clipped at the end; -inf if the window is empty.

    rho(t) = max over k in [lo, hi] (t + k < T) of min(b[t + k], min(a[t : t + k])), i.e. ``a``
    must hold from t up to but excluding the sample where ``b`` is taken.

    :param a: robustness of the left operand (..., T), broadcastable with ``b``.
    :param b: robustness of the right operand.
    :param lo: first offset in samples.
    :param hi: last offset in samples (``hi >= T - 1`` means "until the end").
    """
    a, b = np.broadcast_arrays(a, b)
    n = a.shape[-1]
    if hi < lo or lo >= n:
        return np.full(a.shape, -np.inf)
    # Offsets past the end add nothing, so the window never needs more than the trace.
    tail = _until_from_zero(a, b, min(hi, n - 1) - lo + 1)
    if lo == 0:
        return tail
    # k >= lo: a must hold on [t, t + lo) and then the until from 0 must hold at t + lo.
    return np.minimum(window_min(a, 0, lo - 1), shift(tail, lo, -np.inf))
