"""Sliding-window kernels along the first (time) axis, vectorised over all other axes.

Arrays are time-major, (T, ...): one time step ``x[t]`` is a contiguous block of every trace
and valuation, so a step of a scan is one vectorised NumPy call across the batch.

Windows are in samples and clipped at the end of the trace: ``window_min(x, lo, hi)[t]`` is
the minimum of ``x[t + lo : t + hi + 1]``, +inf where that slice is empty. Callers that need a
trace to end earlier (ragged batches) fill the samples past its end with the neutral element
(+inf for min, -inf for max) before calling.

Complexity per call, for T samples and any window: ``scan`` O(T); ``window_min``/``window_max``
O(T) (van Herk/Gil-Werman, or one suffix scan when the window reaches the end); ``until``
O(T log w) work in O(log w) vectorised passes (a doubling scan). The kernels make few
full-size temporaries, because on a virtual machine the page faults of fresh memory can cost
more than the arithmetic on it.
"""

from __future__ import annotations

import numpy as np

# Up to this many values per time step, np.minimum.accumulate is the faster scan; above it, a
# loop over time whose steps each cover the whole batch (where they break even: docs/design.md,
# "Why the defaults are what they are").
SCAN_LOOP_WIDTH = 100


def shift(x: np.ndarray, offset: int, fill: float) -> np.ndarray:
    """``x[t + offset]``, with ``fill`` where ``t + offset`` is past the end.

    :param x: array (T, ...).
    :param offset: non-negative number of samples.
    :param fill: value past the end.
    """
    if offset == 0:
        return x
    out = np.full(x.shape, fill)
    out[: max(len(x) - offset, 0)] = x[offset:]
    return out


def _neutral(op: np.ufunc) -> float:
    return np.inf if op is np.minimum else -np.inf


def scan(
    x: np.ndarray,
    op: np.ufunc,
    axis: int = 0,
    reverse: bool = False,
    out: np.ndarray | None = None,
) -> np.ndarray:
    """Running ``op`` (np.minimum or np.maximum) along ``axis``; from the end if ``reverse``.

    O(n) work either way; the method depends on how many values one step covers (see
    ``SCAN_LOOP_WIDTH``).

    :param out: array of ``x``'s shape to write to; default a new one.
    """
    out = np.empty(x.shape) if out is None else out
    source, target = (np.flip(x, axis), np.flip(out, axis)) if reverse else (x, out)
    if x.size <= SCAN_LOOP_WIDTH * x.shape[axis]:
        op.accumulate(source, axis=axis, out=target)
        return out
    source, target = np.moveaxis(source, axis, 0), np.moveaxis(target, axis, 0)
    target[0] = source[0]
    for t in range(1, len(source)):
        op(target[t - 1], source[t], out=target[t])
    return out


def _block_window(x: np.ndarray, width: int, op: np.ufunc) -> np.ndarray:
    """van Herk/Gil-Werman: ``op`` over ``x[t : t + width]``, clipped at the end, in O(T).

    In blocks of ``width`` samples, a window starting at t is the suffix of t's block joined
    with the prefix of the next block up to t + width - 1, so two in-block scans suffice. The
    last block may be partial; it is scanned on its own rather than padded, to save memory.
    """
    n = len(x)
    whole = n - n % width
    prefix, suffix = np.empty(x.shape), np.empty(x.shape)
    for part, n_blocks in ((slice(0, whole), whole // width), (slice(whole, n), 1)):
        shape = (n_blocks, -1, *x.shape[1:])
        blocks = x[part].reshape(shape)
        scan(blocks, op, axis=1, out=prefix[part].reshape(shape))
        scan(blocks, op, axis=1, reverse=True, out=suffix[part].reshape(shape))
    joined = n - width + 1  # the windows that end inside the trace start before this
    op(suffix[:joined], prefix[width - 1 :], out=suffix[:joined])
    if whole < n:  # the others before the partial last block take in all of it
        op(suffix[joined:whole], prefix[-1], out=suffix[joined:whole])
    return suffix


def _window(x: np.ndarray, lo: int, hi: int, op: np.ufunc) -> np.ndarray:
    if hi < lo:
        return np.full(x.shape, _neutral(op))
    shifted = shift(x, lo, _neutral(op))
    if hi >= len(x) - 1:
        return scan(shifted, op, reverse=True)
    if hi == lo:
        return shifted
    return _block_window(shifted, hi - lo + 1, op)


def window_min(x: np.ndarray, lo: int, hi: int) -> np.ndarray:
    """Minimum over the window ``[t + lo, t + hi]`` clipped to the trace; +inf if it is empty.

    :param x: array (T, ...).
    :param lo: first offset in samples, >= 0.
    :param hi: last offset in samples; ``hi >= T - 1`` means "until the end", ``hi < lo`` is
        an empty window.
    """
    return _window(x, lo, hi, np.minimum)


def window_max(x: np.ndarray, lo: int, hi: int) -> np.ndarray:
    """Maximum over the window (see :func:`window_min`); -inf if it is empty."""
    return _window(x, lo, hi, np.maximum)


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

    :param a: robustness of the left operand (T, ...), broadcastable with ``b``.
    :param b: robustness of the right operand.
    :param lo: first offset in samples.
    :param hi: last offset in samples (``hi >= T - 1`` means "until the end").
    """
    a, b = np.broadcast_arrays(a, b)
    n = len(a)
    if hi < lo or lo >= n:
        return np.full(a.shape, -np.inf)
    # Offsets past the end add nothing, so the window never needs more than the trace.
    tail = _until_from_zero(a, b, min(hi, n - 1) - lo + 1)
    if lo == 0:
        return tail
    # k >= lo: a must hold on [t, t + lo) and then the until from 0 must hold at t + lo.
    return np.minimum(window_min(a, 0, lo - 1), shift(tail, lo, -np.inf))
