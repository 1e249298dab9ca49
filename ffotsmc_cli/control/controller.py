"""The SPO sliding-mode controller family of the paper, one implementation.

Per joint j, with sample time h, the controller computes at every step

    e    = x - x_d                                                       (5)
    s    = cD^alpha e + lambda1 sig(e)^r1                                (18)
    u    = (1/eta) [ D^(2-beta-alpha)(-k1 s - k2 sig(s)^r2)
                     - D^1 D^-alpha D^1 (lambda1 sig(e)^r1)
                     - psi^ + xdd_d - k3 sgn(s) ]                        (27)
    tau  = Mo eta u + Co xdot                                            (14)

with sig(v)^r = sign(v) |v|^r and psi^ from the SPO, eq. (16). All derivatives
are Grünwald–Letnikov sums, eq. (35) (section 3.4):

* cD^alpha e is the GL derivative of e - e(0) (Caputo, section 3.4);
* D^1 D^-alpha D^1 g is the GL derivative of order 2 - alpha of g - g(0)
  (the composition D^1 D^-alpha D^1 g = D^(2-alpha)(g - g(0)); Appendix B, (A11)-(A12));
* D^(2-beta-alpha) acts on the reaching law as a Riemann–Liouville derivative from
  t0, as written in (27).

Order 0 is the identity and order 1 a backward difference, so with
beta = alpha = r1 = r2 = 1 (SMCSPO) the law is the classical
u = (1/eta)[-(k1 + k2) s - lambda1 de - psi^ + xdd_d - k3 sgn(s)].

The five controllers of the paper differ only in (beta, alpha, r1, r2), Table 1;
a variant is data (:class:`Orders`), not a subclass.

The torque is limited to +-torque_limit after (14); the observer is then fed the
equivalent input of the torque actually applied, u = (tau - Co xdot) / (Mo eta),
so that saturation does not corrupt psi^.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from ffotsmc_cli.control.fractional import PAPER_MEMORY, GLDerivative
from ffotsmc_cli.control.observer import SlidingPerturbationObserver, SPOGains

# ufuncs bound at module level: the hot path calls them ~40 times per step.
absolute, add, copysign, maximum, minimum, multiply, power, sign, subtract = (
    np.absolute,
    np.add,
    np.copysign,
    np.maximum,
    np.minimum,
    np.multiply,
    np.power,
    np.sign,
    np.subtract,
)


@dataclass(frozen=True)
class Orders:
    """Fractional orders and terminal exponents (beta, alpha, r1, r2) of (18), (27)."""

    beta: float | tuple[float, ...]
    alpha: float | tuple[float, ...]
    r1: float | tuple[float, ...]
    r2: float | tuple[float, ...]

    def per_joint(self, n: int) -> dict[str, NDArray[np.float64]]:
        out = {}
        for name in ("beta", "alpha", "r1", "r2"):
            v = np.asarray(getattr(self, name), dtype=np.float64)
            v = np.broadcast_to(v, (n,)).copy() if v.ndim == 0 or v.size == 1 else v.copy()
            if v.shape != (n,):
                raise ValueError(f"{name}: expected {n} values, got {v.size}")
            if not np.all((v > 0) & (v <= 1)):
                raise ValueError(f"{name} must lie in (0, 1], got {v.tolist()}")
            out[name] = v
        return out


#: Table 1 of the paper: the five controllers, as (beta, alpha, r1, r2).
VARIANTS: dict[str, Orders] = {
    "SMCSPO": Orders(beta=1.0, alpha=1.0, r1=1.0, r2=1.0),
    "TSMCSPO": Orders(beta=1.0, alpha=1.0, r1=0.9, r2=0.9),
    "FOSMCSPO": Orders(beta=1.0, alpha=0.7, r1=1.0, r2=1.0),
    "FOTSMCSPO": Orders(beta=1.0, alpha=0.7, r1=0.9, r2=0.9),
    "FFOTSMCSPO": Orders(beta=0.9, alpha=0.7, r1=0.9, r2=0.9),
}
#: The order in which the paper's tables list them (best first in Table 2).
PAPER_ORDER = ("FFOTSMCSPO", "FOTSMCSPO", "TSMCSPO", "FOSMCSPO", "SMCSPO")
CUSTOM = "custom"


def canonical_variant(name: str) -> str:
    """Case-insensitive variant name -> canonical spelling; ValueError if unknown."""
    for v in (*VARIANTS, CUSTOM):
        if v.lower() == name.strip().lower():
            return v
    raise ValueError(f"unknown variant {name!r}; expected one of {', '.join((*VARIANTS, CUSTOM))}")


@dataclass
class Gains:
    """Per-joint gains of (18), (27), (14), (16). Arrays of length n."""

    lambda1: NDArray[np.float64]
    eta: NDArray[np.float64]
    k1: NDArray[np.float64]
    k2: NDArray[np.float64]
    k3: NDArray[np.float64]
    mo: NDArray[np.float64]
    co: NDArray[np.float64]
    torque_limit: NDArray[np.float64] = field(default=None)  # type: ignore[assignment]

    def __post_init__(self) -> None:
        n = np.asarray(self.eta).size
        for name in ("lambda1", "eta", "k1", "k2", "k3", "mo", "co", "torque_limit"):
            v = getattr(self, name)
            if v is None:
                v = np.inf
            v = np.asarray(v, dtype=np.float64)
            v = np.broadcast_to(v, (n,)).copy() if v.ndim == 0 or v.size == 1 else v.astype(np.float64)
            if v.shape != (n,):
                raise ValueError(f"{name}: expected {n} values, got {v.size}")
            setattr(self, name, v)


def sig(
    v: NDArray[np.float64], r: NDArray[np.float64], out: NDArray[np.float64] | None = None
) -> NDArray[np.float64]:
    """sig(v)^r = sign(v) |v|^r, elementwise (defined after (18))."""
    a = np.abs(v, out=out)
    np.power(a, r, out=a)
    return np.copysign(a, v, out=a)


@dataclass
class Diagnostics:
    """What one controller step computed, for the log. Arrays of length n.

    The arrays are owned by the controller and overwritten on the next step.
    """

    e: NDArray[np.float64]
    s: NDArray[np.float64]
    u: NDArray[np.float64]
    tau: NDArray[np.float64]
    x1_hat: NDArray[np.float64]
    x2_hat: NDArray[np.float64]
    x3_hat: NDArray[np.float64]
    psi_hat: NDArray[np.float64]


class SlidingModeController:
    """One controller for all five variants: eqs. (5), (18), (27), (14) + SPO (16).

    The three GL operators of (18) and (27) run as one 3n-channel operator:
    channels [0, n) carry e - e(0) at order alpha, [n, 2n) carry
    g - g(0), g = lambda1 sig(e)^r1, at order 2 - alpha, and [2n, 3n) carry the
    reaching law -k1 s - k2 sig(s)^r2 at order 2 - beta - alpha. Their past parts
    are one ``vecdot`` at the start of the step; each output is then
    h^-q f_now + past (see :meth:`GLDerivative.history`). The hot path is about
    forty small numpy calls on preallocated arrays (see benchmarks/).
    """

    def __init__(
        self,
        orders: Orders,
        gains: Gains,
        h: float,
        spo: SPOGains | None = None,
        memory: int = PAPER_MEMORY,
    ) -> None:
        n = gains.eta.size
        self.n = n
        self.h = float(h)
        self.gains = gains
        o = orders.per_joint(n)
        self.beta, self.alpha, self.r1, self.r2 = o["beta"], o["alpha"], o["r1"], o["r2"]
        self.memory = memory
        self._gl = GLDerivative(
            np.concatenate([self.alpha, 2.0 - self.alpha, 2.0 - self.beta - self.alpha]), h, memory
        )
        self.spo = SlidingPerturbationObserver(spo or SPOGains.design(gains.eta), h)
        scale = self._gl.scale
        self._scale_2n = scale[: 2 * n].copy()
        self._scale_r = scale[2 * n :].copy()
        self._f = np.zeros(3 * n)  # the operator's newest samples
        self._e0 = np.zeros(n)
        self._g0 = np.zeros(n)
        self._dd = np.zeros(2 * n)  # [cD^alpha e, D^(2-alpha)(g - g0)]
        self._g = np.zeros(n)
        self._t = np.zeros(n)
        self._cx = np.zeros(n)
        self._started = False
        self._inv_eta = 1.0 / gains.eta
        self._mo_eta = gains.mo * gains.eta
        self._inv_mo_eta = 1.0 / self._mo_eta
        self._neg_k1 = -gains.k1
        self._neg_k2 = -gains.k2
        self._lim = gains.torque_limit
        self._neg_lim = -gains.torque_limit
        self._limited = bool(np.any(np.isfinite(gains.torque_limit)))
        # Views and constants of the hot path, bound once (slicing and attribute
        # look-ups cost as much as the arithmetic on 7-element arrays).
        f, past, dd = self._f, self._gl.history(), self._dd
        self._hot = (
            f,
            f[:n],
            f[n : 2 * n],
            f[: 2 * n],
            f[2 * n :],
            past[: 2 * n],
            past[2 * n :],
            dd,
            dd[:n],
            dd[n:],
            self._g,
            self._t,
            self._cx,
            gains.lambda1,
            self.r1,
            self.r2,
            self._neg_k1,
            self._neg_k2,
            gains.k3,
            gains.co,
            self._scale_2n,
            self._scale_r,
            self._inv_eta,
            self._mo_eta,
        )
        z, spo_ = np.zeros, self.spo
        self.diag = Diagnostics(
            e=z(n),
            s=z(n),
            u=z(n),
            tau=z(n),
            x1_hat=spo_.x1_hat,
            x2_hat=spo_.x2_hat,
            x3_hat=spo_.x3_hat,
            psi_hat=spo_.psi_hat,
        )

    def reset(self) -> None:
        self._gl.reset()
        self.spo.u_slot[:] = 0.0
        self._started = False

    def step(
        self,
        x: NDArray[np.float64],
        xdot: NDArray[np.float64],
        x_d: NDArray[np.float64],
        xddot_d: NDArray[np.float64],
    ) -> Diagnostics:
        """One control period: measured x, xdot and the reference -> torque + diagnostics.

        The returned :class:`Diagnostics` arrays are overwritten by the next step.
        """
        d = self.diag
        (
            f,
            f_e,
            f_g,
            f_2n,
            reach,
            past_2n,
            past_r,
            dd,
            dd_a,
            dd_g,
            gv,
            t,
            cx,
            lambda1,
            r1,
            r2,
            neg_k1,
            neg_k2,
            k3,
            co,
            scale_2n,
            scale_r,
            inv_eta,
            mo_eta,
        ) = self._hot
        spo = self.spo
        self._gl.history()  # past parts of all three GL sums (fills past_2n, past_r)
        u_prev = spo.u_slot
        # (16) with u of the last period; at t = 0 no period has passed, so the SPO
        # starts on the first measurement instead (SlidingPerturbationObserver.reset).
        psi_hat = spo.update(x, u_prev) if self._started else spo.reset(x, xdot)
        e = subtract(x, x_d, out=d.e)  # (5)
        absolute(e, out=gv)  # g = lambda1 sig(e)^r1
        power(gv, r1, out=gv)
        copysign(gv, e, out=gv)
        gv *= lambda1
        if not self._started:
            self._e0[:] = e
            self._g0[:] = gv
            self._started = True
        subtract(e, self._e0, out=f_e)  # Caputo: GL of e - e(0)
        subtract(gv, self._g0, out=f_g)  # (A11)-(A12): GL of g - g(0)
        multiply(scale_2n, f_2n, out=dd)  # [cD^alpha e, D^(2-alpha) g] = h^-q f + past
        dd += past_2n
        s = add(dd_a, gv, out=d.s)  # (18)
        absolute(s, out=reach)  # reach = -k1 s - k2 sig(s)^r2
        power(reach, r2, out=reach)
        copysign(reach, s, out=reach)
        reach *= neg_k2
        multiply(neg_k1, s, out=t)
        reach += t
        self._gl.push(f)
        # (27): D^(2-beta-alpha)(reach) - D^(2-alpha)(g) - psi^ + xdd_d - k3 sgn(s)
        u = multiply(scale_r, reach, out=d.u)
        u += past_r
        u -= dd_g
        u -= psi_hat
        u += xddot_d
        sign(s, out=t)
        t *= k3
        u -= t
        u *= inv_eta
        tau = multiply(mo_eta, u, out=d.tau)  # (14)
        multiply(co, xdot, out=cx)
        tau += cx
        if self._limited:
            minimum(tau, self._lim, out=tau)
            maximum(tau, self._neg_lim, out=tau)
            # The observer must see the input actually applied (after the limit).
            subtract(tau, cx, out=u_prev)
            u_prev *= self._inv_mo_eta
        else:
            u_prev[:] = u
        return d

    def applied(self, tau: NDArray[np.float64]) -> None:
        """The torque the plant really applied this period, after its own limits.

        The SPO's next update (16) takes the u of that torque, eq. (14) inverted:
        u = (tau - Co xdot) / (Mo eta). Where the plant applied what was asked,
        nothing changes (the u of the last :meth:`step` stands, to the bit).
        """
        d_tau = self.diag.tau
        if tau is d_tau or not (tau != d_tau).any():
            return
        u_prev = self.spo.u_slot
        np.subtract(tau, self._cx, out=u_prev)
        u_prev *= self._inv_mo_eta
