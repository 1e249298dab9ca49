"""Sliding perturbation observer (SPO), eq. (16) of the paper, per joint.

Continuous form, with the estimation error x~1 = x^1 - x1 and the boundary-layer
saturation sat(v) = clip(v / eps, -1, 1):

    x^1' = x^2 - g1 sat(x~1)
    x^2' = eta u - g2 sat(x~1) + psi^
    x^3' = eta^2 (u + eta x^2 - x^3)
    psi^ = eta (eta x^2 - x^3)

Change of state (no approximation)
-----------------------------------
Differentiating psi^ = eta (eta x^2 - x^3) with the equations above gives

    psi^' = -eta^2 g2 sat(x~1),

so the observer is the integrator chain (x^1, x^2, psi^) driven by the injection
sat(x~1); x^3 = eta x^2 - psi^ / eta is recovered for the log (eq. (15)). In x^3
coordinates the state has a self-loop of rate eta^2 (10 000 1/s at eta = 100)
that cancels exactly in psi^; integrating it explicitly at h = 2 ms would diverge
for eta > sqrt(2/h) = 31.6. Working in psi^ removes that stiffness from the
equations rather than fighting it numerically.

Discretisation: pole-matched, consistent with the sampled plant
----------------------------------------------------------------
The plant side of (13) is a double integrator driven by eta u + psi with u held
over each period (zero-order hold). Over one period, with psi^ held, it moves
exactly as

    x^1- = x^1 + h x^2 + h^2/2 (eta u + psi^),  x^2- = x^2 + h (eta u + psi^),
    psi^- = psi^                                                     (prediction)

and the new measurement y corrects that prediction through the saturated
innovation, as sat(x~1) does in (16):

    z = z- + L clip(y - x^1-, -eps, eps),     z = (x^1, x^2, psi^).  (correction)

The gains L are chosen (Ackermann's formula) so that, inside the boundary layer,
the discrete estimation error has the poles exp(lambda_i h), where lambda_i are
the poles of the continuous SPO (16): the roots of
p^3 + (g1/eps) p^2 + (g2/eps) p + eta^2 g2/eps (the error system of (16) with
the change of state above). So the observer reproduces the continuous SPO's
error dynamics at the sample instants, whatever eta, and

* it is stable for every eta: |exp(lambda h)| < 1 for any stable lambda. At
  eta = 100 the continuous poles lie near -1.4e4 1/s, far beyond what 2 ms can
  resolve; exp(lambda h) ~ 1e-13 (the gains, rounded to float64, place them at
  ~1.5e-8), i.e. the observer becomes
  dead-beat (psi^ from three samples), the best a 2 ms loop can do. Integrating (16)
  explicitly would diverge above eta = sqrt(2/h) = 31.6;
* it is consistent: when the estimate equals the sampled true state, the
  innovation is zero and it stays equal. (An exact zero-order hold of (16) with
  y held over the period is not: it leaves a bias proportional to the velocity,
  which grows without bound on a moving joint -- we measured it, and rejected it.)

Each step uses the newest measurement y_k with the input u_{k-1} applied over the
last period, so psi^_k already reflects y_k when the controller computes u_k.

Start (k = 0)
-------------
(16) is an initial-value problem; its error dynamics inside the boundary layer are
linear in (x~1, x~2, psi~), and (17) is their transfer from psi to psi~ with zero
initial estimation error in x~1 and x~2. The start that matches (17) is therefore
x^1(0) = x(0), x^2(0) = xdot(0) (the measured velocity): then x~1(0) = x~2(0) = 0,
and the only initial error is psi~(0) = -psi(0), which (17) removes at its double
pole -2 eta^2 without ever leaving the boundary layer. psi^(0) = 0 (nothing is known
of psi before a period has passed), so x^3(0) = eta x^2(0) by (15).
:meth:`SlidingPerturbationObserver.reset` sets exactly that, and the first
:meth:`update` comes at k = 1: an update spans one period, and at k = 0 none has
passed. (Running it at k = 0 as well predicted x^1- = x + h xdot from the reset
state, an innovation of -h xdot that saturates the layer as soon as |xdot| > eps/h
= 0.5 rad/s, and put psi^(0) = -30 at eta = 10, -250 at eta = 100, from which the
loop diverged on a joint started moving. From rest both starts are the same
numbers, to the bit.)

Design rule for g1, g2, eps (defaults), from eq. (17)
------------------------------------------------------
(17) is the reduced error dynamics, valid when x~1 sits on its boundary layer:

    psi~/psi = -p (p + g2/g1) / (p^2 + (g2/g1) p + (g2/g1) eta^2).

Its denominator has natural frequency eta sqrt(g2/g1) and damping
sqrt(g2/g1) / (2 eta). We pick critical damping, g2/g1 = 4 eta^2 (a double pole at
-2 eta^2, no overshoot in psi^). For (17) to describe the observer, the boundary
layer dynamics x~1' = x~2 - (g1/eps) x~1 must be faster than those poles; we set
g1/eps = 10 eta^2 (five times 2 eta^2). eps is the one free scale: the width of
the boundary layer in position units, which must exceed the measurement
resolution (an encoder quantum) so that sat does not chatter; default 1e-3.
Then g1 = 10 eta^2 eps and g2 = 4 eta^2 g1. Inside the layer the dynamics do not
depend on eps at all (a = 10 eta^2, b = 40 eta^4); eps only sets where the
injection saturates. Note from (17) that at low frequency psi~/psi ~ -p / eta^2
whatever g1, g2: the estimation accuracy is set by eta, which is why the paper
pushes eta as high as the sample time allows.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ffotsmc_cli.jit import kernel

#: Default boundary-layer width eps (position units, rad for a revolute joint).
DEFAULT_EPS = 1e-3
#: g2/g1 = CRITICAL_G2_OVER_G1 * eta^2 gives critical damping in eq. (17).
CRITICAL_G2_OVER_G1 = 4.0
#: g1/eps = LAYER_SPEED_FACTOR * eta^2: boundary layer 5x faster than (17)'s poles.
LAYER_SPEED_FACTOR = 10.0


@dataclass(frozen=True)
class SPOGains:
    """Per-joint SPO gains of eq. (16)."""

    eta: NDArray[np.float64]
    g1: NDArray[np.float64]
    g2: NDArray[np.float64]
    eps: NDArray[np.float64]

    @classmethod
    def design(
        cls,
        eta: ArrayLike,
        eps: ArrayLike = DEFAULT_EPS,
        g1: ArrayLike | None = None,
        g2: ArrayLike | None = None,
    ) -> SPOGains:
        """Gains from the design rule in the module docstring, eq. (17).

        ``g1 = 10 eta^2 eps`` and ``g2 = 4 eta^2 g1`` unless given explicitly.
        """
        eta = np.atleast_1d(np.asarray(eta, dtype=np.float64))
        eps_a = np.broadcast_to(np.asarray(eps, dtype=np.float64), eta.shape).copy()
        for name, v in (("eta", eta), ("eps", eps_a)):
            if not np.all(np.isfinite(v)) or np.any(v <= 0):
                raise ValueError(f"SPO {name} must be finite and > 0, got {v.tolist()}")

        def given(v: ArrayLike) -> NDArray[np.float64]:
            return np.broadcast_to(np.asarray(v, dtype=np.float64), eta.shape).copy()

        with np.errstate(over="ignore", under="ignore", invalid="ignore"):
            g1_a = LAYER_SPEED_FACTOR * eta**2 * eps_a if g1 is None else given(g1)
            g2_a = CRITICAL_G2_OVER_G1 * eta**2 * g1_a if g2 is None else given(g2)
        for name, v in (("g1", g1_a), ("g2", g2_a)):
            if not np.all(np.isfinite(v)) or np.any(v <= 0):
                raise ValueError(
                    f"SPO {name} = {v.tolist()} (from eta = {eta.tolist()}, eps = {eps_a.tolist()}) "
                    "must be finite and > 0: eta or eps is out of range"
                )
        # Routh-Hurwitz on p^3 + a p^2 + b p + eta^2 b (a = g1/eps, b = g2/eps):
        # stable iff a > eta^2. The defaults have a = 10 eta^2.
        unstable = g1_a / eps_a <= eta**2
        if np.any(unstable):
            j = int(np.argmax(unstable))
            raise ValueError(
                f"SPO (16) unstable on joint {j + 1}: it needs g1/eps > eta^2, "
                f"got g1 = {g1_a[j]:.6g}, eps = {eps_a[j]:.6g}, eta = {eta[j]:.6g}"
            )
        return cls(eta=eta, g1=g1_a, g2=g2_a, eps=eps_a)


def spo_error_transfer(p: ArrayLike, eta: float, g1: float, g2: float) -> NDArray[np.complex128]:
    """psi~/psi of eq. (17) at the complex frequencies ``p``."""
    p = np.asarray(p, dtype=np.complex128)
    c = g2 / g1
    return -p * (p + c) / (p**2 + c * p + c * eta**2)


def _cubic_real_root(a: float, b: float, d: float) -> float:
    """A real root of p^3 + a p^2 + b p + d, by Newton's method without overshoot.

    The cubic f is concave left of its inflection point w = -a/3 (f'' = 6 p + 2 a)
    and convex right of it. If f(w) >= 0, the smallest real root r lies left of w,
    where f is concave and increasing: Newton's method started left of r (where
    f < 0) rises monotonically to r, every iterate staying <= r. If f(w) < 0, the
    largest real root lies right of w, where f is convex and increasing, and
    Newton's method started right of it (f > 0) falls monotonically to it. The start
    is w -+ s with s = max(|a|, 1) doubled until f has the right sign there. The
    loop ends when an iterate no longer moves towards the root (there to the last
    bit), so every operation is an IEEE add, multiply or divide in a fixed order:
    the same bits on every CPU.
    """

    def f(p: float) -> float:
        return ((p + a) * p + b) * p + d  # Horner

    w = -a / 3.0
    left = f(w) >= 0.0  # the root is left of the inflection point
    step = max(abs(a), 1.0)
    x = w - step if left else w + step
    while (f(x) >= 0.0) if left else (f(x) <= 0.0):
        step *= 2.0
        x = w - step if left else w + step
    for _ in range(10_000):
        fx = f(x)
        if fx == 0.0:
            break
        x_new = x - fx / ((3.0 * x + 2.0 * a) * x + b)
        if not (x_new > x if left else x_new < x):
            break
        x = x_new
    return x


def _cubic_roots(a: float, b: float, d: float) -> tuple[float, float, float, bool]:
    """Roots of p^3 + a p^2 + b p + d, without LAPACK (``np.roots`` takes the
    eigenvalues of the companion matrix, whose last bits depend on the CPU's kernel).

    Returns (r, u, v, complex_pair): the real root r of :func:`_cubic_real_root`; the
    other two are u +- i v if ``complex_pair``, else the real u and v. They are the
    roots of the deflated quadratic p^2 + B p + C with B = a + r (the roots sum to -a)
    and C = -d / r (they multiply to -d; for r = 0, C = b). A real pair is taken in the
    cancellation-free form q = -(B + sign(B) sqrt(B^2 - 4 C)) / 2, roots q and C / q.
    """
    r = _cubic_real_root(a, b, d)
    B = a + r
    C = -d / r if r != 0.0 else b
    disc = B * B - 4.0 * C
    if disc < 0.0:
        return r, -0.5 * B, 0.5 * math.sqrt(-disc), True
    sq = math.sqrt(disc)
    q = -0.5 * (B + sq) if B >= 0.0 else -0.5 * (B - sq)
    return (r, q, C / q, False) if q != 0.0 else (r, 0.0, 0.0, False)


def continuous_poles(eta: float, g1: float, g2: float, eps: float) -> NDArray[np.complex128]:
    """Poles of the continuous SPO (16) inside its boundary layer.

    Error system of (16) in (x~1, x~2, psi^) coordinates: the roots of
    p^3 + a p^2 + b p + eta^2 b with a = g1/eps, b = g2/eps (:func:`_cubic_roots`).
    """
    a, b = g1 / eps, g2 / eps
    r, u, v, pair = _cubic_roots(a, b, eta * eta * b)
    return np.array([r, complex(u, v), complex(u, -v)] if pair else [r, u, v], dtype=np.complex128)


def discrete_gains(eta: float, g1: float, g2: float, eps: float, h: float) -> NDArray[np.float64]:
    """Correction gains L (3,) placing the discrete error poles at exp(lambda h).

    Error dynamics of predict-then-correct: e+ = (I - L C) F e, C = [1, 0, 0];
    Ackermann's formula for the pair (F, C F): L = p(F) O^-1 [0, 0, 1]^T with
    O = [C F; C F^2; C F^3] and p(z) = (z - mu_1)(z - mu_2)(z - mu_3) the desired
    characteristic polynomial, mu_i = exp(lambda_i h).

    Written out (no matrix products or solves, so no BLAS/LAPACK): F = I + h N +
    (h^2/2) N^2 with the shift N, so F^k = I + k h N + (k^2 h^2/2) N^2,
    C F^k = [1, k h, k^2 h^2 / 2] and O^-1 [0, 0, 1]^T = [1, -3/(2h), 1/h^2].
    With e_i = 1 - mu_i, p(1 + t) = t^3 + s1 t^2 + s2 t + s3 (s1 = sum e_i,
    s2 = sum e_i e_j, s3 = e_1 e_2 e_3), so p(F) = s3 I + s2 h N + (2 s1 + s2) (h^2/2) N^2
    and

        L1 = s1 - s2 + s3 = 1 - mu_1 mu_2 mu_3,   L2 = (s2 - 3 s3 / 2) / h,   L3 = s3 / h^2.

    The e_i are formed directly (e = -expm1(lambda h); for a complex pair
    u +- i v, e_2 + e_2* = 2 (-expm1(u h) + 2 m sin^2(v h / 2)) and
    e_2 e_2* = |e_2|^2 with m = exp(u h)), not as 1 + c1 + c2 + c3 from the
    polynomial's coefficients: at small eta the poles lie near z = 1 and that sum
    would lose half the digits.
    """
    a, b = g1 / eps, g2 / eps
    r, u, v, pair = _cubic_roots(a, b, eta * eta * b)
    e1 = -math.expm1(r * h)
    if pair:
        m = math.exp(u * h)
        half = math.sin(0.5 * v * h)
        re = -math.expm1(u * h) + 2.0 * m * half * half  # Re(1 - m exp(i v h))
        im = m * math.sin(v * h)
        pair_sum, pair_prod = 2.0 * re, re * re + im * im
        mu_prod = math.exp(r * h) * (m * m)
    else:
        e2, e3 = -math.expm1(u * h), -math.expm1(v * h)
        pair_sum, pair_prod = e2 + e3, e2 * e3
        mu_prod = math.exp(r * h) * (math.exp(u * h) * math.exp(v * h))
    s2 = e1 * pair_sum + pair_prod
    s3 = e1 * pair_prod
    return np.array([1.0 - mu_prod, (s2 - 1.5 * s3) / h, s3 / (h * h)])


@kernel
def spo_update(
    y: NDArray[np.float64], u: NDArray[np.float64], h: float, par: NDArray[np.float64], z: NDArray[np.float64]
) -> None:
    """One period of the discrete SPO (module docstring), per joint, in place on
    ``z`` = rows (x^1, x^2, psi^, x^3): predict with ``u`` held, correct by the
    saturated innovation of the new measurement ``y``. ``par`` = rows
    (eta, L_1, L_2, L_3, eps). NaN passes through the saturation, so a diverging
    loop is seen as diverged."""
    if y.shape[0] != par.shape[1] or u.shape[0] != par.shape[1]:
        raise ValueError("SPO update: y and u need one value per joint")
    hh = 0.5 * h * h
    for j in range(y.shape[0]):
        eta, eps = par[0, j], par[4, j]
        x1, x2, psi = z[0, j], z[1, j], z[2, j]
        drive = eta * u[j]
        # prediction: the double integrator of (13), eta u + psi^ held over the period
        x1p = x1 + h * x2 + hh * psi + hh * drive
        x2p = x2 + h * psi + h * drive
        # correction: sat of (16), the innovation clipped to the boundary layer
        d = y[j] - x1p
        if d > eps:
            d = eps
        elif d < -eps:
            d = -eps
        x2n = x2p + par[2, j] * d
        psin = psi + par[3, j] * d
        z[0, j] = x1p + par[1, j] * d
        z[1, j] = x2n
        z[2, j] = psin
        z[3, j] = eta * x2n - psin / eta  # x^3, eq. (15)


@kernel
def spo_start(
    x1: NDArray[np.float64],
    x2: NDArray[np.float64],
    psi: NDArray[np.float64],
    par: NDArray[np.float64],
    z: NDArray[np.float64],
) -> None:
    """The estimates at t = 0 (see "Start" in the module docstring): x^1 = x1, x^2 = x2,
    psi^ = psi, x^3 = eta x^2 - psi^ / eta, eq. (15)."""
    if x1.shape[0] != par.shape[1] or x2.shape[0] != par.shape[1] or psi.shape[0] != par.shape[1]:
        raise ValueError("SPO start: one value per joint")
    for j in range(x1.shape[0]):
        eta = par[0, j]
        z[0, j] = x1[j]
        z[1, j] = x2[j]
        z[2, j] = psi[j]
        z[3, j] = eta * x2[j] - psi[j] / eta


class SPOState(NamedTuple):
    """The discrete SPO's state as compiled code takes it: ``par`` = rows (eta, L_1,
    L_2, L_3, eps), ``z`` = rows (x^1, x^2, psi^, x^3), ``u_slot`` = u of the last period."""

    par: NDArray[np.float64]
    z: NDArray[np.float64]
    u_slot: NDArray[np.float64]


class SlidingPerturbationObserver:
    """SPO of eq. (16) for n joints, discretised as in the module docstring.

    One step is :func:`spo_update`: per joint, the prediction over one period from
    (x^1, x^2, psi^, u), then the correction by delta = clip(y - x^1-, -eps, eps)
    through the gains L, and x^3 by eq. (15). The controller's compiled step
    calls the same function.
    """

    def __init__(self, gains: SPOGains, h: float, estimate_perturbation: bool = True) -> None:
        self.gains = gains
        self.h = float(h)
        n = gains.eta.size
        self.n = n
        self.L = np.stack(
            [discrete_gains(gains.eta[j], gains.g1[j], gains.g2[j], gains.eps[j], h) for j in range(n)]
        )  # (n, 3)
        #: False: the ablation (``[observer] enabled = false``). L_3 = 0, so psi^ keeps its
        #: start value 0 at every update; x^1, x^2 follow (16) with psi^ = 0, and x^3 = eta x^2
        #: by (15). The same compiled update runs, so nothing else changes.
        self.estimate_perturbation = bool(estimate_perturbation)
        if not self.estimate_perturbation:
            self.L[:, 2] = 0.0
        #: Per joint: eta, the correction gains L_1..L_3, eps (rows).
        self.par = np.ascontiguousarray(np.vstack([gains.eta, self.L.T, gains.eps]))
        #: The estimates, rows x^1, x^2, psi^, x^3.
        self.z = np.zeros((4, n))
        #: Where the caller may write u of the last period directly (see update).
        self.u_slot = np.zeros(n)
        #: The same arrays, for compiled code (the sliding-mode controller's step).
        self.state = SPOState(self.par, self.z, self.u_slot)

    def reset(
        self, x1: ArrayLike, x2: ArrayLike | None = None, psi: ArrayLike | None = None
    ) -> NDArray[np.float64]:
        """Start the estimate on the first measurement (t = 0; see "Start" in the module docstring).

        x^1 = x1, x^2 = x2 (the measured velocity; 0 if unknown), psi^ = psi (0
        unless known) and x^3 = eta x^2 - psi^ / eta, eq. (15). No update follows at
        t = 0: :meth:`update` spans a period, and none has passed. Returns psi^.
        """
        n = self.n

        def per_joint(v: ArrayLike | None) -> NDArray[np.float64]:
            return np.zeros(n) if v is None else np.broadcast_to(np.asarray(v, dtype=np.float64), (n,)).copy()

        spo_start(per_joint(x1), per_joint(x2), per_joint(psi), self.par, self.z)
        return self.psi_hat

    def update(self, y: ArrayLike, u_prev: ArrayLike) -> NDArray[np.float64]:
        """Advance one period with input ``u_prev`` and the new measurement ``y``.

        Returns psi^ (a view into the state). Passing :attr:`u_slot` as ``u_prev``
        (after writing u into it) saves a copy.
        """
        if u_prev is not self.u_slot:
            self.u_slot[:] = u_prev
        spo_update(np.asarray(y, dtype=np.float64), self.u_slot, self.h, self.par, self.z)
        return self.psi_hat

    @property
    def x1_hat(self) -> NDArray[np.float64]:
        return self.z[0]

    @property
    def x2_hat(self) -> NDArray[np.float64]:
        return self.z[1]

    @property
    def psi_hat(self) -> NDArray[np.float64]:
        return self.z[2]

    @property
    def x3_hat(self) -> NDArray[np.float64]:
        """x^3 = eta x^2 - psi^ / eta, eq. (15) applied to the estimates."""
        return self.z[3]
