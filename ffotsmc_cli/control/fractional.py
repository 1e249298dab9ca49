"""Grünwald–Letnikov fractional calculus, section 3.4 of the paper.

The GL derivative of order q of a sampled signal f (sample time h) is, eq. (32),

    D^q f(t_n) ~= h^-q * sum_{k=0}^{K} w_k f(t_n - k h),

with the binomial weights w_k = (-1)^k binom(q, k). The paper writes them as
Gamma(k - q) / (Gamma(k + 1) Gamma(-q)) and evaluates them with the product of
eq. (34), which is the recursion w_0 = 1, w_k = w_{k-1} (1 - (q + 1) / k).
Eq. (35) truncates the sum to a fixed memory (50 terms on the paper's robot).

Order 0 gives the identity (w = [1, 0, 0, ...]), order 1 the backward difference
(w = [1, -1, 0, ...]) and order 2 the second backward difference; the recursion
produces those exactly, so integer and fractional orders share one code path.

The Caputo derivative of eq. (18) is obtained, as in section 3.4, as the GL
(= Riemann–Liouville) derivative of f - f(0); :class:`GLDerivative` does that when
built with ``caputo=True``.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ffotsmc_cli.jit import kernel

#: Memory length of eq. (35): the paper truncates the GL sum after 50 terms.
PAPER_MEMORY = 50


def gl_weights(order: float, count: int) -> NDArray[np.float64]:
    """The first ``count`` Grünwald–Letnikov weights of ``order``, eq. (34).

    ``w_0 = 1`` and ``w_k = w_{k-1} * (1 - (order + 1) / k)``, so that
    ``h**-order * sum_k w_k f(t - k h)`` approximates ``D^order f(t)`` (eq. (32)).
    The weights are unscaled (no ``h**-order``).
    """
    if count < 1:
        raise ValueError(f"count must be >= 1, got {count}")
    if not np.isfinite(order) or order < 0:
        raise ValueError(f"order must be a finite number >= 0, got {order}")
    k = np.arange(1, count, dtype=np.float64)
    w = np.empty(count, dtype=np.float64)
    w[0] = 1.0
    w[1:] = np.cumprod(1.0 - (order + 1.0) / k)
    return w


# --- the streaming sum, compiled (ffotsmc_cli/jit.py); the controllers' steps use these too ---


class GLState(NamedTuple):
    """The state of a streaming GL operator (:class:`GLDerivative`), as compiled code takes it.

    Time runs down the rows and the channels across them, so that one instant of
    every channel is one contiguous row (:func:`gl_past_all` reads it as such).
    ``w_past``: row i holds every channel's pre-scaled past weight h^-q w_{m-1-i}
    (oldest sample first, shape (m - 1, channels)); ``scale``: h^-q (the weight of
    the newest sample); ``buf``: the samples, one row per instant, the last
    ``m - 1`` contiguous before row ``pos[0]``;
    ``caputo``: 1 on a channel that takes the GL derivative of f - f(0) (section 3.4),
    whose f(0) is kept in ``f0``."""

    w_past: NDArray[np.float64]
    scale: NDArray[np.float64]
    buf: NDArray[np.float64]
    pos: NDArray[np.int64]
    caputo: NDArray[np.int64]
    f0: NDArray[np.float64]


@kernel
def gl_make_room(gl: GLState) -> int:
    """The row this step's samples go to. When the buffer is full, its last
    m - 1 samples move back to its start first (once every few hundred steps)."""
    buf, past_len = gl.buf, gl.w_past.shape[0]
    p = gl.pos[0]
    if p == buf.shape[0]:
        buf[:past_len] = buf[p - past_len : p]
        p = past_len
        gl.pos[0] = p
    return p


@kernel
def gl_past(gl: GLState, p: int, c: int) -> float:
    """sum_{k>=1} h^-q w_k f(t_n - k h) of channel ``c``: the pre-scaled past weights
    (oldest first) against the samples just before row ``p``."""
    w_past, buf = gl.w_past, gl.buf
    m1 = w_past.shape[0]
    base = p - m1
    acc = 0.0
    for i in range(m1):
        acc += w_past[i, c] * buf[base + i, c]
    return acc


@kernel
def gl_past_all(gl: GLState, p: int, out: NDArray[np.float64]) -> None:
    """:func:`gl_past` of every channel into ``out``, each channel's sum in the same
    order (oldest sample first, from 0.0), so each is :func:`gl_past`'s to the bit.
    The loop runs over the terms and, inside, over the channels: the channels' sums
    are independent, so the CPU works on all of them at once instead of waiting on
    one sum's additions in turn (a sum's adds depend on each other; IEEE order is
    kept, nothing is reassociated), and the inner loop runs along a row of ``buf``
    and of ``w_past``. ``benchmarks/bench_controller.py`` measures the step."""
    w_past, buf = gl.w_past, gl.buf
    m1, nc = w_past.shape[0], w_past.shape[1]
    base = p - m1
    for c in range(nc):
        out[c] = 0.0
    for i in range(m1):
        w, f = w_past[i], buf[base + i]
        for c in range(nc):
            out[c] += w[c] * f[c]


@kernel
def gl_term_past(gl: GLState, p: int, c: int, f: float, start: bool, past: float) -> float:
    """:func:`gl_term` with the past part of channel ``c`` given (:func:`gl_past_all`)."""
    if gl.caputo[c] != 0:
        if start:
            gl.f0[c] = f
        f = f - gl.f0[c]
    gl.buf[p, c] = f
    return gl.scale[c] * f + past


@kernel
def gl_term(gl: GLState, p: int, c: int, f: float, start: bool) -> float:
    """D^q f on channel ``c`` now, eq. (35): h^-q f(t_n) + the past part, with the
    newest sample stored at row ``p`` (Caputo-shifted on a Caputo channel; at the
    first step, ``start``, f(0) is taken as the origin)."""
    return gl_term_past(gl, p, c, f, start, gl_past(gl, p, c))  # the past: rows before p only


@kernel
def _gl_step(gl: GLState, f: NDArray[np.float64], start: bool, out: NDArray[np.float64]) -> None:
    if f.shape[0] != gl.buf.shape[1]:
        raise ValueError("GL step: one sample per channel")
    p = gl_make_room(gl)
    for c in range(f.shape[0]):
        out[c] = gl_term(gl, p, c, f[c], start)
    gl.pos[0] = p + 1


class GLDerivative:
    """Streaming GL derivative of eq. (35), vectorised over channels (joints).

    Each channel ``j`` has its own order ``q_j >= 0``. One call to :meth:`step`
    pushes the newest sample of every channel and returns ``D^q f`` at that instant,
    scaled by ``h**-q``. The cost is O(memory) per step and the state never grows:
    the last ``memory - 1`` samples sit contiguously at the end of a fixed buffer,
    one row per instant (when the buffer is full they are moved back to its
    start, once every few hundred steps), so each channel's sum is one dot product
    over the same rows (compiled: :func:`gl_past`, or :func:`gl_past_all` for
    every channel at once, as the controller's step takes them).

    Samples before the first call are zero, which is the GL/Riemann–Liouville
    derivative from the initial time t0 (eq. (32) sums from t0). With
    ``caputo=True`` (or per channel) the first sample f(t0) is subtracted from
    every sample, giving the Caputo derivative (section 3.4; Property 2, eq. (10),
    for 0 < q <= 1).

    ``memory`` is the number of terms kept, eq. (35) (the paper uses 50). For an
    accuracy study pass ``memory`` >= the number of steps to get the full sum.

    The operator owns its state (:attr:`state`, a :class:`GLState`); the
    sliding-mode controller's compiled step works on that same state through
    :func:`gl_make_room` and :func:`gl_term`, the kernels :meth:`step` uses.
    """

    def __init__(
        self,
        orders: ArrayLike,
        h: float,
        memory: int = PAPER_MEMORY,
        caputo: bool | ArrayLike = False,
    ) -> None:
        self.orders = np.atleast_1d(np.asarray(orders, dtype=np.float64)).copy()
        if self.orders.ndim != 1:
            raise ValueError("orders must be a scalar or a 1-D array")
        if not h > 0:
            raise ValueError(f"sample time h must be > 0, got {h}")
        if memory < 1:
            raise ValueError(f"memory must be >= 1, got {memory}")
        self.h = float(h)
        self.memory = int(memory)
        n = self.orders.size
        # h^-q per joint by the C library's pow (np.power's SIMD form differs on AVX-512 CPUs)
        scale = np.array([self.h ** (-q) for q in self.orders.tolist()])
        w = np.stack([gl_weights(q, self.memory) for q in self.orders])
        self._weights = w
        past_len = self.memory - 1
        self._past_len = past_len
        self.state = GLState(
            # Past weights w_{m-1} ... w_1 (oldest sample first), pre-scaled by h^-q,
            # one row per term.
            w_past=np.ascontiguousarray((w[:, 1:] * scale[:, None])[:, ::-1].T),
            scale=scale,
            buf=np.zeros((past_len + max(256, 4 * self.memory), n)),
            # [next write column]; samples before t0 are zero. An array, so that compiled
            # code moves it on.
            pos=np.array([past_len], dtype=np.int64),
            caputo=np.broadcast_to(np.asarray(caputo, dtype=np.int64), (n,)).copy(),
            f0=np.zeros(n),
        )
        self._started = False
        self._out = np.empty(n)

    @property
    def caputo(self) -> NDArray[np.int64]:
        """Per channel: 1 where the operator is the Caputo derivative (of f - f(0))."""
        return self.state.caputo

    @property
    def weights(self) -> NDArray[np.float64]:
        """Unscaled weights w_0 ... w_{memory-1}, shape (channels, memory)."""
        return self._weights.copy()

    @property
    def scale(self) -> NDArray[np.float64]:
        """h^-q per channel (the weight of the newest sample)."""
        return self.state.scale

    def reset(self) -> None:
        """Forget the history (the next sample becomes t0)."""
        self.state.buf[:] = 0.0
        self.state.pos[0] = self._past_len
        self._started = False

    def step(self, f: ArrayLike) -> NDArray[np.float64]:
        """Push the newest sample ``f`` (one value per channel); return D^q f now.

        The returned array is reused by the next call; copy it to keep it.
        """
        f = np.ascontiguousarray(f, dtype=np.float64)
        _gl_step(self.state, f, not self._started, self._out)
        self._started = True
        return self._out


def gl_derivative(f: ArrayLike, order: float, h: float, memory: int | None = None) -> NDArray[np.float64]:
    """GL derivative of a whole sampled signal ``f`` (1-D), eq. (32) or (35).

    ``memory=None`` keeps every term (the untruncated sum from t0). Samples before
    ``f[0]`` are taken as zero.
    """
    f = np.asarray(f, dtype=np.float64)
    n = f.size
    m = n if memory is None else min(int(memory), n)
    w = gl_weights(order, m) * h ** (-order)
    return np.convolve(f, w)[:n]
