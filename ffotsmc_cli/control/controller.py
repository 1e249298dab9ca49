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

from ffotsmc_cli.control.fractional import PAPER_MEMORY, GLDerivative, gl_make_room, gl_past
from ffotsmc_cli.control.observer import SlidingPerturbationObserver, SPOGains, spo_start, spo_update
from ffotsmc_cli.jit import kernel, warm_up_with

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


# Rows of the controller's parameter table (SlidingModeController._par), per joint.
# _H_A, _H_G, _H_R: h^-q of the three GL operators (orders alpha, 2 - alpha, 2 - beta - alpha).
(_LAMBDA1, _R1, _R2, _NEG_K1, _NEG_K2, _K3, _CO) = range(7)
(_H_A, _H_G, _H_R, _INV_ETA, _MO_ETA, _INV_MO_ETA, _LIM) = range(7, 14)
_N_PAR = 14
# Rows of its per-run memory: e(0), g(0) (the Caputo origins), and Co xdot of the last step.
_E0, _G0, _CX = range(3)


@kernel
def control_step(
    x: NDArray[np.float64],
    xdot: NDArray[np.float64],
    x_d: NDArray[np.float64],
    xddot_d: NDArray[np.float64],
    par: NDArray[np.float64],
    mem: NDArray[np.float64],
    w_past: NDArray[np.float64],
    buf: NDArray[np.float64],
    pos: NDArray[np.int64],
    flags: NDArray[np.int64],
    h: float,
    spo_par: NDArray[np.float64],
    spo_z: NDArray[np.float64],
    u_slot: NDArray[np.float64],
    out: NDArray[np.float64],
) -> None:
    """One period of :class:`SlidingModeController` for every joint (its docstring
    and the module's name the equations). ``pos``: the GL buffer's next column;
    ``flags``: (started, torque limited); ``out`` = rows (e, s, u, tau, x^1, x^2,
    x^3, psi^), the order of the log's joint signals."""
    n = par.shape[1]
    if x.shape[0] != n or xdot.shape[0] != n or x_d.shape[0] != n or xddot_d.shape[0] != n:
        raise ValueError("controller step: x, xdot, x_d and xddot_d need one value per joint")
    started = flags[0] != 0
    # (16) with u of the last period; at t = 0 no period has passed, so the SPO
    # starts on the first measurement instead (SlidingPerturbationObserver.reset).
    if started:
        spo_update(x, u_slot, h, spo_par, spo_z)
    else:
        spo_start(x, xdot, np.zeros(n), spo_par, spo_z)
    p = gl_make_room(buf, pos, w_past.shape[1])
    limited = flags[1] != 0
    for j in range(n):
        e = x[j] - x_d[j]  # (5)
        a = abs(e) ** par[_R1, j]  # g = lambda1 sig(e)^r1
        g = (a if e >= 0.0 else -a) * par[_LAMBDA1, j]
        if not started:
            mem[_E0, j] = e
            mem[_G0, j] = g
        f_e = e - mem[_E0, j]  # Caputo: GL of e - e(0)
        f_g = g - mem[_G0, j]  # (A11)-(A12): GL of g - g(0)
        # GL sums, eq. (35): h^-q f_now + the past part (channels j, n + j, 2n + j)
        d_alpha = par[_H_A, j] * f_e + gl_past(w_past, buf, p, j)  # cD^alpha e
        d_g = par[_H_G, j] * f_g + gl_past(w_past, buf, p, n + j)  # D^(2-alpha)(g - g(0))
        s = d_alpha + g  # (18)
        b = abs(s) ** par[_R2, j]  # reach = -k1 s - k2 sig(s)^r2
        reach = (b if s >= 0.0 else -b) * par[_NEG_K2, j] + par[_NEG_K1, j] * s
        # (27): D^(2-beta-alpha)(reach) - D^(2-alpha)(g) - psi^ + xdd_d - k3 sgn(s)
        u = par[_H_R, j] * reach + gl_past(w_past, buf, p, 2 * n + j)
        sgn = 1.0 if s > 0.0 else (-1.0 if s < 0.0 else s)  # sgn(0) = 0, NaN stays NaN
        u = (u - d_g - spo_z[2, j] + xddot_d[j] - par[_K3, j] * sgn) * par[_INV_ETA, j]
        buf[j, p] = f_e
        buf[n + j, p] = f_g
        buf[2 * n + j, p] = reach
        cx = par[_CO, j] * xdot[j]
        tau = par[_MO_ETA, j] * u + cx  # (14)
        mem[_CX, j] = cx
        if limited:
            lim = par[_LIM, j]
            if tau > lim:
                tau = lim
            elif tau < -lim:
                tau = -lim
            # The observer must see the input actually applied (after the limit).
            u_slot[j] = (tau - cx) * par[_INV_MO_ETA, j]
        else:
            u_slot[j] = u
        out[0, j] = e
        out[1, j] = s
        out[2, j] = u
        out[3, j] = tau
        out[4, j] = spo_z[0, j]
        out[5, j] = spo_z[1, j]
        out[6, j] = spo_z[3, j]
        out[7, j] = spo_z[2, j]
    pos[0] = p + 1
    flags[0] = 1


@kernel
def applied_input(
    tau: NDArray[np.float64],
    commanded: NDArray[np.float64],
    par: NDArray[np.float64],
    mem: NDArray[np.float64],
    u_slot: NDArray[np.float64],
) -> None:
    """SlidingModeController.applied: u of the applied torque, (14) inverted, where it
    differs from the commanded one."""
    if tau.shape[0] != par.shape[1] or commanded.shape[0] != par.shape[1]:
        raise ValueError("controller applied: tau needs one value per joint")
    for j in range(tau.shape[0]):
        if tau[j] != commanded[j]:
            u_slot[j] = (tau[j] - mem[_CX, j]) * par[_INV_MO_ETA, j]


class SlidingModeController:
    """One controller for all five variants: eqs. (5), (18), (27), (14) + SPO (16).

    The three GL operators of (18) and (27) run as one 3n-channel operator
    (:class:`GLDerivative`, whose buffer and weights the step uses): channels
    [0, n) carry e - e(0) at order alpha, [n, 2n) carry g - g(0),
    g = lambda1 sig(e)^r1, at order 2 - alpha, and [2n, 3n) carry the reaching
    law -k1 s - k2 sig(s)^r2 at order 2 - beta - alpha. Each output is
    h^-q f_now + the past part (:func:`gl_past`).

    The step is one compiled call (:func:`control_step`, ``ffotsmc_cli/jit.py``
    says why): the observer's update, then per joint the arithmetic of the
    module docstring in its order. ``benchmarks/bench_controller.py`` measures it.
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
        mo_eta = gains.mo * gains.eta
        par = np.empty((_N_PAR, n))
        par[_LAMBDA1], par[_R1], par[_R2] = gains.lambda1, self.r1, self.r2
        par[_NEG_K1], par[_NEG_K2], par[_K3], par[_CO] = -gains.k1, -gains.k2, gains.k3, gains.co
        par[_H_A], par[_H_G], par[_H_R] = scale[:n], scale[n : 2 * n], scale[2 * n :]
        par[_INV_ETA], par[_MO_ETA], par[_INV_MO_ETA] = 1.0 / gains.eta, mo_eta, 1.0 / mo_eta
        par[_LIM] = gains.torque_limit
        self._par = par
        self._mem = np.zeros((3, n))
        # [started, torque limited]: the first step starts the observer and the Caputo origins.
        self._flags = np.array([0, int(np.any(np.isfinite(gains.torque_limit)))], dtype=np.int64)
        self.bind_output(np.zeros((8, n)))

    def bind_output(self, out: NDArray[np.float64]) -> None:
        """Write every step's diagnostics into ``out``, a C-contiguous (8, n) float64 array
        whose rows are e, s, u, tau, x^1, x^2, x^3, psi^ (the log's order of these
        signals): the run session passes the rows of its log row, so the step writes
        them where the log reads them. :attr:`diag` becomes views of ``out``."""
        if out.shape != (8, self.n) or out.dtype != np.float64 or not out.flags.c_contiguous:
            raise ValueError(f"bind_output: expected a C-contiguous (8, {self.n}) float64 array")
        gl, spo = self._gl, self.spo
        #: What :func:`control_step` takes after (x, xdot, x_d, xddot_d), for a compiled
        #: loop that calls it itself (``run/lockstep.py``).
        self.kernel_args = (
            self._par,
            self._mem,
            gl._w_past,
            gl._buf,
            gl._pos,
            self._flags,
            self.h,
            spo.par,
            spo.z,
            spo.u_slot,
            out,
        )
        self.diag = Diagnostics(*out)

    def reset(self) -> None:
        self._gl.reset()
        self.spo.u_slot[:] = 0.0
        self._flags[0] = 0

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
        control_step(x, xdot, x_d, xddot_d, *self.kernel_args)
        return self.diag

    def applied(self, tau: NDArray[np.float64]) -> None:
        """The torque the plant really applied this period, after its own limits.

        The SPO's next update (16) takes the u of that torque, eq. (14) inverted:
        u = (tau - Co xdot) / (Mo eta). Where the plant applied what was asked,
        nothing changes (the u of the last :meth:`step` stands, to the bit).
        """
        d_tau = self.diag.tau
        if tau is not d_tau:
            applied_input(tau, d_tau, self._par, self._mem, self.spo.u_slot)


@warm_up_with
def _warm_up() -> None:
    one = np.ones(1)
    ctrl = SlidingModeController(
        VARIANTS["FFOTSMCSPO"], Gains(one, one, one, one, one, one, one, torque_limit=one), 0.002
    )
    d = ctrl.step(one, one, one, one)
    ctrl.applied(d.tau * 0.5)
