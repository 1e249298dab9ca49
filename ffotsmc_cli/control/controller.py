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

import json
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import NDArray

from ffotsmc_cli.control.base import Controller, per_joint, plain, register_kernels
from ffotsmc_cli.control.fractional import (
    PAPER_MEMORY,
    GLDerivative,
    GLState,
    gl_make_room,
    gl_past_all,
    gl_term_past,
)
from ffotsmc_cli.control.observer import (
    SlidingPerturbationObserver,
    SPOGains,
    SPOState,
    spo_start,
    spo_update,
)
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
#: The baselines (``control/pid.py``, ``control/adrc.py``), in the order their columns
#: follow the paper's five.
BASELINE_ORDER = ("PID", "ADRC")


def paper_rank(label: str) -> int:
    """Sort key of a table's column: Table 2's order, then the baselines, then any other label."""
    if label in PAPER_ORDER:
        return PAPER_ORDER.index(label)
    if label in BASELINE_ORDER:
        return len(PAPER_ORDER) + BASELINE_ORDER.index(label)
    return len(PAPER_ORDER) + len(BASELINE_ORDER)


def in_paper_order(labels: Iterable[str]) -> list[str]:
    """``labels`` without repeats, in :func:`paper_rank` order (stable among the others)."""
    return sorted(dict.fromkeys(labels), key=paper_rank)


def canonical_variant(name: str, custom: Any = ()) -> str:
    """Case-insensitive variant name -> canonical spelling; ValueError if unknown.

    ``custom``: the names of a config's own orders (``[controller.orders.NAME]``),
    which are variants too."""
    known = (*VARIANTS, *custom, CUSTOM)
    for v in known:
        if v.lower() == name.strip().lower():
            return v
    raise ValueError(f"unknown variant {name!r}; expected one of {', '.join(dict.fromkeys(known))}")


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


#: The signals the SPO sliding-mode controllers log per joint, in order (after the loop's own).
SMC_SIGNALS: dict[str, str] = {
    "e": "tracking error x - x_d, eq. (5)",
    "s": "sliding variable, eq. (18)",
    "u": "equivalent control input u, eq. (27)",
    "tau": "applied torque (N m) or force (N), eq. (14), after limits",
    "x1_hat": "SPO position estimate, eq. (16)",
    "x2_hat": "SPO velocity estimate, eq. (16)",
    "x3_hat": "SPO third state, eq. (16)",
    "psi_hat": "SPO perturbation estimate, eq. (16)",
}

# Rows of the controller's parameter table (SmcState.par), per joint.
# _H_R: h^-q of the reaching law's GL operator (order 2 - beta - alpha); the other two
# operators' scales are in their GL state.
(_LAMBDA1, _R1, _R2, _NEG_K1, _NEG_K2, _K3, _CO) = range(7)
(_INV_ETA, _MO_ETA, _INV_MO_ETA, _LIM) = range(7, 11)
_N_PAR = 11
# Rows of the output (SMC_SIGNALS' order).
(_E, _S, _U, _TAU, _X1, _X2, _X3, _PSI) = range(8)


class SmcState(NamedTuple):
    """What one step of :class:`SlidingModeController` reads and writes, for compiled code.

    ``par``: per-joint parameters (rows ``_LAMBDA1`` ...); ``gl``: the 3n-channel GL
    operator's state (:class:`GLDerivative`); ``spo``: the observer's
    (:class:`SlidingPerturbationObserver`); ``cx``: Co xdot of the last step;
    ``flags``: (started, torque limited); ``h``: the sample time; ``out``: the
    signals (``SMC_SIGNALS``, n)."""

    par: NDArray[np.float64]
    gl: GLState
    spo: SPOState
    cx: NDArray[np.float64]
    flags: NDArray[np.int64]
    h: float
    out: NDArray[np.float64]


@kernel
def smc_step(
    x: NDArray[np.float64],
    xdot: NDArray[np.float64],
    x_d: NDArray[np.float64],
    xdot_d: NDArray[np.float64],
    xddot_d: NDArray[np.float64],
    st: SmcState,
) -> None:
    """One period of :class:`SlidingModeController` for every joint (its docstring
    and the module's name the equations), into ``st.out``."""
    par, gl, spo, out = st.par, st.gl, st.spo, st.out
    n = par.shape[1]
    if x.shape[0] != n or xdot.shape[0] != n or x_d.shape[0] != n or xddot_d.shape[0] != n:
        raise ValueError("controller step: x, xdot, x_d and xddot_d need one value per joint")
    started = st.flags[0] != 0
    z = spo.z
    # (16) with u of the last period; at t = 0 no period has passed, so the SPO
    # starts on the first measurement instead (SlidingPerturbationObserver.reset).
    if started:
        spo_update(x, spo.u_slot, st.h, spo.par, z)
    else:
        spo_start(x, xdot, np.zeros(n), spo.par, z)
    p = gl_make_room(gl)
    past = np.empty(3 * n)
    gl_past_all(gl, p, past)  # the three operators' past parts, eq. (35), every channel
    start = not started
    limited = st.flags[1] != 0
    for j in range(n):
        e = x[j] - x_d[j]  # (5)
        a = abs(e) ** par[_R1, j]  # g = lambda1 sig(e)^r1
        g = (a if e >= 0.0 else -a) * par[_LAMBDA1, j]
        # GL sums, eq. (35), on channels j, n + j, 2n + j of the one operator
        d_alpha = gl_term_past(gl, p, j, e, start, past[j])  # cD^alpha e: Caputo, GL of e - e(0)
        d_g = gl_term_past(gl, p, n + j, g, start, past[n + j])  # (A11)-(A12): D^(2-alpha) of g - g(0)
        s = d_alpha + g  # (18)
        b = abs(s) ** par[_R2, j]  # reach = -k1 s - k2 sig(s)^r2
        reach = (b if s >= 0.0 else -b) * par[_NEG_K2, j] + par[_NEG_K1, j] * s
        # (27): D^(2-beta-alpha)(reach) - D^(2-alpha)(g) - psi^ + xdd_d - k3 sgn(s)
        u = gl_term_past(gl, p, 2 * n + j, reach, start, past[2 * n + j])
        sgn = 1.0 if s > 0.0 else (-1.0 if s < 0.0 else s)  # sgn(0) = 0, NaN stays NaN
        u = (u - d_g - z[2, j] + xddot_d[j] - par[_K3, j] * sgn) * par[_INV_ETA, j]
        cx = par[_CO, j] * xdot[j]
        tau = par[_MO_ETA, j] * u + cx  # (14)
        st.cx[j] = cx
        if limited:
            lim = par[_LIM, j]
            if tau > lim:
                tau = lim
            elif tau < -lim:
                tau = -lim
            # The observer must see the input actually applied (after the limit).
            spo.u_slot[j] = (tau - cx) * par[_INV_MO_ETA, j]
        else:
            spo.u_slot[j] = u
        out[_E, j] = e
        out[_S, j] = s
        out[_U, j] = u
        out[_TAU, j] = tau
        out[_X1, j] = z[0, j]
        out[_X2, j] = z[1, j]
        out[_X3, j] = z[3, j]
        out[_PSI, j] = z[2, j]
    gl.pos[0] = p + 1
    st.flags[0] = 1


@kernel
def smc_applied(tau: NDArray[np.float64], commanded: NDArray[np.float64], st: SmcState) -> None:
    """SlidingModeController.applied: u of the applied torque, (14) inverted, where it
    differs from the commanded one."""
    par = st.par
    if tau.shape[0] != par.shape[1] or commanded.shape[0] != par.shape[1]:
        raise ValueError("controller applied: tau needs one value per joint")
    for j in range(tau.shape[0]):
        if tau[j] != commanded[j]:
            st.spo.u_slot[j] = (tau[j] - st.cx[j]) * par[_INV_MO_ETA, j]


@kernel
def smc_named(t: Any) -> SmcState:
    """The :class:`SmcState` of its plain form (``control.base.plain``)."""
    return SmcState(
        t[0],
        GLState(t[1], t[2], t[3], t[4], t[5], t[6]),
        SPOState(t[7], t[8], t[9]),
        t[10],
        t[11],
        t[12],
        t[13],
    )


def _example() -> SmcState:
    one = np.ones(1)
    return SlidingModeController(
        VARIANTS["SMCSPO"], Gains(one, one, one, one, one, one, one), 0.002
    ).compiled_part()


register_kernels(SmcState, smc_step, smc_applied, smc_named, _example)


@kernel
def _smc_entry(
    x: Any, xdot: Any, x_d: Any, xddot_d: Any,
    par: Any, w_past: Any, scale: Any, buf: Any, pos: Any, caputo: Any, f0: Any,
    spo_par: Any, z: Any, u_slot: Any, cx: Any, flags: Any, h: float, out: Any,
) -> None:  # fmt: skip
    """:func:`smc_step` from Python, its state's leaves as arguments (``control/base.py``)."""
    gl = GLState(w_past, scale, buf, pos, caputo, f0)
    smc_step(x, xdot, x_d, x_d, xddot_d, SmcState(par, gl, SPOState(spo_par, z, u_slot), cx, flags, h, out))


@kernel
def _smc_applied_entry(
    tau: Any, commanded: Any,
    par: Any, w_past: Any, scale: Any, buf: Any, pos: Any, caputo: Any, f0: Any,
    spo_par: Any, z: Any, u_slot: Any, cx: Any, flags: Any, h: float, out: Any,
) -> None:  # fmt: skip
    """:func:`smc_applied` from Python, its state's leaves as arguments."""
    gl = GLState(w_past, scale, buf, pos, caputo, f0)
    smc_applied(tau, commanded, SmcState(par, gl, SPOState(spo_par, z, u_slot), cx, flags, h, out))


class SlidingModeController(Controller):
    """One controller for all five variants: eqs. (5), (18), (27), (14) + SPO (16).

    The three GL operators of (18) and (27) run as one 3n-channel operator
    (:class:`GLDerivative`, which owns their state): channels [0, n) carry
    e - e(0) at order alpha, [n, 2n) carry g - g(0), g = lambda1 sig(e)^r1, at
    order 2 - alpha (both Caputo), and [2n, 3n) carry the reaching law
    -k1 s - k2 sig(s)^r2 at order 2 - beta - alpha (from t0). Each output is
    h^-q f_now + the past part (:func:`gl_term`).

    The step is one compiled call (:func:`smc_step`, ``ffotsmc_cli/jit.py`` says
    why): the observer's update, then per joint the arithmetic of the module
    docstring in its order. ``benchmarks/bench_controller.py`` measures it.
    """

    signals = SMC_SIGNALS

    def __init__(
        self,
        orders: Orders,
        gains: Gains,
        h: float,
        spo: SPOGains | None = None,
        memory: int = PAPER_MEMORY,
        label: str = "FFOTSMCSPO",
        estimate_perturbation: bool = True,
    ) -> None:
        n = gains.eta.size
        self.gains = gains
        o = orders.per_joint(n)
        self.orders = orders
        self.beta, self.alpha, self.r1, self.r2 = o["beta"], o["alpha"], o["r1"], o["r2"]
        self.memory = memory
        self._gl = GLDerivative(
            np.concatenate([self.alpha, 2.0 - self.alpha, 2.0 - self.beta - self.alpha]),
            h,
            memory,
            caputo=np.repeat([1, 1, 0], n),
        )
        self.spo = SlidingPerturbationObserver(spo or SPOGains.design(gains.eta), h, estimate_perturbation)
        mo_eta = gains.mo * gains.eta
        par = np.empty((_N_PAR, n))
        par[_LAMBDA1], par[_R1], par[_R2] = gains.lambda1, self.r1, self.r2
        par[_NEG_K1], par[_NEG_K2], par[_K3], par[_CO] = -gains.k1, -gains.k2, gains.k3, gains.co
        par[_INV_ETA], par[_MO_ETA], par[_INV_MO_ETA] = 1.0 / gains.eta, mo_eta, 1.0 / mo_eta
        par[_LIM] = gains.torque_limit
        self._par = par
        self._cx = np.zeros(n)
        # [started, torque limited]: the first step starts the observer and the Caputo origins.
        self._flags = np.array([0, int(np.any(np.isfinite(gains.torque_limit)))], dtype=np.int64)
        super().__init__(n, h, label)

    @classmethod
    def from_config(cls, exp: Any, label: str | None = None) -> SlidingModeController:
        """The variant ``label`` (default: the table's ``variant``) of an experiment's
        ``[controller]`` and ``[observer]`` tables."""
        c, n = exp.controller, exp.n_joints
        variant = canonical_variant(label or c.variant, c.orders)
        gains = Gains(
            lambda1=per_joint(c.lambda1, n),
            eta=per_joint(c.eta, n),
            k1=per_joint(c.k1, n),
            k2=per_joint(c.k2, n),
            k3=per_joint(c.k3, n),
            mo=per_joint(c.Mo, n),
            co=per_joint(c.Co, n),
            torque_limit=per_joint(c.torque_limit, n, np.inf),
        )
        o = exp.observer
        spo = SPOGains.design(
            gains.eta,
            eps=per_joint(o.eps, n),
            g1=None if o.g1 is None else per_joint(o.g1, n),
            g2=None if o.g2 is None else per_joint(o.g2, n),
        )
        return cls(
            c.orders_for(variant), gains, exp.run.sample_time_s, spo, c.memory, label=variant,
            estimate_perturbation=o.enabled,
        )  # fmt: skip

    @classmethod
    def labels(cls, cfg: Any) -> tuple[str, ...]:
        own = canonical_variant(cfg.variant, cfg.orders)
        return tuple(dict.fromkeys((own, *PAPER_ORDER, *cfg.orders)))

    def _bound(self, out: NDArray[np.float64]) -> None:
        self._state = SmcState(self._par, self._gl.state, self.spo.state, self._cx, self._flags, self.h, out)
        self._plain = plain(self._state)

    def reset(self) -> None:
        self._gl.reset()
        self.spo.u_slot[:] = 0.0
        self._flags[0] = 0

    def step(
        self,
        x: NDArray[np.float64],
        xdot: NDArray[np.float64],
        x_d: NDArray[np.float64],
        xdot_d: NDArray[np.float64],
        xddot_d: NDArray[np.float64],
    ) -> Any:
        """One control period: measured x, xdot and the reference -> torque + signals.

        ``xdot_d`` is not used: (27) differentiates the error itself. The returned
        signals are overwritten by the next step.
        """
        _smc_entry(x, xdot, x_d, xddot_d, *self._plain)
        return self.diag

    def applied(self, tau: NDArray[np.float64]) -> None:
        """The torque the plant really applied this period, after its own limits.

        The SPO's next update (16) takes the u of that torque, eq. (14) inverted:
        u = (tau - Co xdot) / (Mo eta). Where the plant applied what was asked,
        nothing changes (the u of the last :meth:`step` stands, to the bit).
        """
        d_tau = self.diag.tau
        if tau is not d_tau:
            _smc_applied_entry(tau, d_tau, *self._plain)

    def compiled_part(self) -> SmcState:
        return self._state

    def metadata(self) -> dict[str, str]:
        o = self.orders.per_joint(self.n)
        out = {"orders": json.dumps({k: v.tolist() for k, v in o.items()})}
        if not self.spo.estimate_perturbation:
            out["observer"] = "psi_hat held at 0 ([observer] enabled = false)"
        return out


@warm_up_with
def _warm_up() -> None:
    one = np.ones(1)
    ctrl = SlidingModeController(
        VARIANTS["FFOTSMCSPO"], Gains(one, one, one, one, one, one, one, torque_limit=one), 0.002
    )
    d = ctrl.step(one, one, one, one, one)
    ctrl.applied(d.tau * 0.5)
