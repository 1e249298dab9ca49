"""Grünwald–Letnikov calculus (section 3.4, eqs. (32)-(35)) against closed forms."""

from __future__ import annotations

import math

import mpmath as mp
import numpy as np
import pytest
from scipy.special import binom, gamma

from ffotsmc_cli.control.fractional import PAPER_MEMORY, GLDerivative, gl_derivative, gl_weights


def test_weights_match_gamma_form_of_eq_34():
    # Eq. (32): w_k = Gamma(k - q) / (Gamma(k + 1) Gamma(-q)); also (-1)^k binom(q, k).
    for q in (0.3, 0.4, 0.7, 0.9, 1.3, 1.7):
        w = gl_weights(q, 40)
        k = np.arange(40)
        ref_gamma = gamma(k - q) / (gamma(k + 1) * gamma(-q))
        ref_binom = (-1.0) ** k * binom(q, k)
        np.testing.assert_allclose(w, ref_gamma, rtol=1e-12, atol=1e-15)
        np.testing.assert_allclose(w, ref_binom, rtol=1e-12, atol=1e-15)


@pytest.mark.parametrize(
    "q, expected",
    [(0.0, [1, 0, 0, 0]), (1.0, [1, -1, 0, 0]), (2.0, [1, -2, 1, 0])],
)
def test_integer_orders_are_identity_and_backward_differences(q, expected):
    # Exact zeros, not merely small: order 0 must be the identity, order 1 the
    # backward difference the SMC variants rely on.
    assert gl_weights(q, 4).tolist() == expected


@pytest.mark.parametrize("p, q", [(1, 0.5), (2, 0.3), (2, 0.7), (1.5, 1.3), (3, 0.9), (2, 0.4)])
def test_gl_derivative_of_power_law_converges_to_gamma_formula(p, q):
    # D^q t^p = Gamma(p + 1) / Gamma(p + 1 - q) t^(p - q) (Riemann–Liouville from 0,
    # which the untruncated GL sum (32) approximates to first order in h).
    errors = []
    for h in (0.01, 0.005, 0.0025):
        t = np.arange(0.0, 1.0 + h / 2, h)
        d = gl_derivative(t**p, q, h)  # full memory
        exact = gamma(p + 1) / gamma(p + 1 - q) * t ** (p - q)
        m = t >= 0.5
        errors.append(np.max(np.abs(d[m] - exact[m]) / np.abs(exact[m])))
    # Measured: relative error 0.06 % .. 1.9 % at h = 10 ms, halving with h (O(h)).
    assert errors[0] < 0.02
    for coarse, fine in zip(errors, errors[1:], strict=False):
        assert 0.45 < fine / coarse < 0.55  # first order: halves when h halves


def test_streaming_operator_equals_batch_sum_for_every_memory():
    rng = np.random.default_rng(1)
    f = rng.standard_normal((1500, 3))
    orders = [0.3, 1.0, 1.3]
    for memory in (1, 2, 5, 50, 400, 1500):
        op = GLDerivative(orders, 0.002, memory)
        out = np.array([op.step(row).copy() for row in f])
        ref = np.stack([gl_derivative(f[:, j], q, 0.002, memory) for j, q in enumerate(orders)], 1)
        np.testing.assert_allclose(out, ref, rtol=1e-11, atol=1e-8)


def test_caputo_of_constant_is_zero_and_rl_is_power_law():
    h, c, q = 0.002, 3.0, 0.4
    cap = GLDerivative(q, h, memory=10_000, caputo=True)
    rl = GLDerivative(q, h, memory=10_000)
    t = np.arange(1, 1001) * h
    out_c = np.array([cap.step([c])[0] for _ in t])
    out_rl = np.array([rl.step([c])[0] for _ in t])
    assert np.all(out_c == 0.0)
    # RL derivative of a constant from t0: c t^-q / Gamma(1 - q). The GL sample at
    # t_n includes t0, i.e. time (n) h after the first sample at index 0.
    tt = (np.arange(1000)) * h
    exact = c * tt[100:] ** (-q) / gamma(1 - q)
    np.testing.assert_allclose(out_rl[100:], exact, rtol=0.01)


def _mittag_leffler(r: float, z: float) -> float:
    """E_r(z) = sum z^k / Gamma(r k + 1), eq. (A2), in 40-digit arithmetic.

    Plain float64 summation loses every digit for z = -10 (terms of 1e20 cancel).
    """
    with mp.workdps(40):
        z = mp.mpf(z)
        total, k = mp.mpf(0), 0
        while True:
            term = z**k / mp.gamma(r * k + 1)
            total += term
            k += 1
            if k > 10 and abs(term) < mp.mpf(10) ** -25:
                return float(total)


def _relaxation(r: float, a: float, h: float, n: int, memory: int | None) -> np.ndarray:
    """Solve cD^r e = a e, e(0) = 1, implicitly with the GL sum (32)/(35).

    With y = e - 1 (Caputo), h^-r (y_n + sum_{k>=1} w_k y_{n-k}) = a (1 + y_n).
    """
    w = gl_weights(r, n if memory is None else memory)
    c = h**-r
    y = np.zeros(n)
    for i in range(1, n):
        kmax = min(i, w.size - 1)
        past = np.dot(w[1 : kmax + 1], y[i - 1 :: -1][:kmax])
        y[i] = (a - c * past) / (c - a)
    return 1.0 + y


A_RELAX = -5.0  # Fig. A1: e0 = 1, A = -5


@pytest.mark.parametrize("r", [0.5, 0.7, 0.9, 1.0])
def test_fractional_relaxation_matches_mittag_leffler_fig_a1(r):
    h, T = 0.002, 2.0
    n = round(T / h) + 1
    t = np.arange(n) * h
    e = _relaxation(r, A_RELAX, h, n, memory=None)
    idx = np.arange(0, n, 25)
    exact = np.array([_mittag_leffler(r, A_RELAX * t[i] ** r) for i in idx])
    # Measured max |error| over 0..2 s at h = 2 ms, full memory: 3.0e-3 (r = 0.5),
    # 3.4e-3 (0.7), both at t = 50 ms where e falls steepest; 2.1e-3 (0.9), 1.8e-3
    # (1.0, the backward-Euler error of exp(-5 t)). That is the O(h) error of the GL
    # scheme (the power-law test above shows the O(h) rate); 5e-3 = 0.5 % of e0.
    assert np.max(np.abs(e[idx] - exact)) < 5e-3
    if r == 0.5:
        # Independent closed form: E_1/2(-x) = exp(x^2) erfc(x), x = 5 sqrt(t).
        from scipy.special import erfcx

        np.testing.assert_allclose(exact, erfcx(5 * np.sqrt(t[idx])), rtol=1e-9, atol=1e-12)


def test_appendix_a_fractional_decays_faster_first_then_slower():
    # Appendix A / Fig. A1: 0 < r < 1 decays faster than r = 1 at the beginning and
    # more slowly near the equilibrium.
    h, n = 0.002, 1001
    e_int = _relaxation(1.0, A_RELAX, h, n, None)
    for r in (0.5, 0.7, 0.9):
        e_frac = _relaxation(r, A_RELAX, h, n, None)
        assert e_frac[10] < e_int[10]  # t = 20 ms
        assert e_frac[-1] > e_int[-1]  # t = 2 s


@pytest.mark.parametrize("r", [0.5, 0.7, 0.9])
def test_truncation_to_50_terms_is_measured_not_hidden(r):
    """What eq. (35)'s 50-term memory does to the relaxation of Fig. A1.

    Truncated, the operator keeps its fractional character only over the memory
    window (50 x 2 ms = 0.1 s); beyond it, a constant signal's derivative no
    longer decays to zero but stays at h^-r S_M f with S_M = sum_{k<M} w_k =
    Gamma(M - r) / (Gamma(1 - r) Gamma(M)) ~ (M h)^-r / (h^-r Gamma(1 - r)).
    So the truncated relaxation settles at the closed-form plateau
    e* = c_M / (c_M - A), c_M = h^-r S_M, instead of decaying to 0. Measured at
    h = 2 ms, A = -5, t = 2 s:

        r     exact E_r(-5 t^r)   full memory   50 terms (= e*)
        0.5   0.0790              0.0790        0.264
        0.7   0.0453              0.0453        0.253
        0.9   0.0140              0.0140        0.145

    and the maximum |error| over 0..2 s grows from ~2e-3 (full) to 0.19, 0.21,
    0.13 (50 terms). r = 1 is unaffected (two non-zero weights). This is the
    operator the paper's robot ran (eq. (35)), so the controller keeps 50 as the
    default; `controller.memory` raises it for studies.
    """
    h, M = 0.002, PAPER_MEMORY
    n = 3001  # 6 s: long enough to settle on the plateau
    e = _relaxation(r, A_RELAX, h, n, memory=M)
    c_m = h**-r * gl_weights(r, M).sum()
    s_closed = math.gamma(M - r) / (math.gamma(1 - r) * math.gamma(M))
    assert c_m == pytest.approx(h**-r * s_closed, rel=1e-10)
    plateau = c_m / (c_m - A_RELAX)
    assert e[-1] == pytest.approx(plateau, rel=1e-3)
    exact_end = _mittag_leffler(r, A_RELAX * (2.0**r))
    assert abs(e[1000] - exact_end) > 0.1  # the truncation error is large and real


def test_streaming_operator_on_mittag_leffler_solution_returns_a_e():
    # Apply the streaming Caputo operator to the exact solution of cD^r e = A e:
    # the output must be A e (to the O(h) accuracy of the GL sum, full memory).
    r, h, n = 0.7, 0.002, 1001
    t = np.arange(n) * h
    e = np.array([_mittag_leffler(r, A_RELAX * tt**r) for tt in t])
    op = GLDerivative(r, h, memory=n, caputo=True)
    d = np.array([op.step([v])[0] for v in e])
    m = t >= 0.2
    assert np.max(np.abs(d[m] - A_RELAX * e[m])) < 0.02 * np.max(np.abs(A_RELAX * e[m]))


def test_invalid_arguments_are_rejected():
    with pytest.raises(ValueError):
        gl_weights(-0.1, 5)
    with pytest.raises(ValueError):
        gl_weights(0.5, 0)
    with pytest.raises(ValueError):
        GLDerivative(0.5, 0.0)
    with pytest.raises(ValueError):
        GLDerivative(0.5, 0.002, memory=0)
