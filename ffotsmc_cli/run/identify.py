"""Identification of the per-joint diagonal Mo and Co of eq. (2).

Eq. (2) models each joint j as  xdd_j = (tau_j - Co_j xd_j) / Mo_j + Psi_j,  i.e.

    tau_j = Mo_j xdd_j + Co_j xd_j - Mo_j Psi_j,

with everything the diagonal model leaves out (gravity, coupling, Coulomb
friction) in Psi. This module fits Mo_j and Co_j by linear least squares from an
excitation experiment on any lock-step backend (it only uses ``measure`` and
``apply``):

1. The arm moves (quintic, 2 s) from where it stands to the identification pose
   q_c and settles (1 s); by default q_c is the time average of the config's
   trajectory, the pose the task spends its time around.
2. All joints then follow q_c + A w(t) m_j(t) at once, where m_j is a multisine
   of its own five frequencies and w a smooth window. Joint j gets the odd
   multiples (2 (7 i + j) + 3) f0 of f0 = 0.025 Hz, i = 0..4 (0.075 ... 1.78 Hz
   for seven joints): no two joints share a line, and because every excited
   line is an odd multiple of f0, the arm's second-order nonlinearities
   (centrifugal and Coriolis products of velocities, the change of M and of
   gravity with the pose) fall on even lines and do not bias the fit. Schroeder
   phases, peak 1. The default peak of 8 deg keeps the joint speeds below about
   1 rad/s, the order of the task's. A decentralised PID with acceleration feed-forward tracks it;
   its gains are scaled by an inertia guess, so a rough guess is enough (the fit
   uses the applied torque and the measured motion, not the controller's model).
   The first pass takes the config's Mo, Co as the guess, each further pass
   (three in all by default) the previous pass's result; a joint whose fit
   failed (Mo <= 0 or R^2 < 0.8) gets a 4 times smaller guess instead, since a
   guess far above the joint's inertia makes the sampled PID ring, and up to
   three more passes are run until every joint fits.
3. xd and xdd are central differences of the lightly smoothed positions; every
   regressor and the torque then pass through the same zero-phase low-pass
   (4th-order Butterworth at 8 Hz, forwards and backwards), and for each joint

       tau_j = sum_k M_jk xdd_k + Co xd_j + Fc tanh(xd_j / v_s) + g0 + sum_k G_jk (x_k - q_c,k)

   is solved by least squares. Mo_j = M_jj, the diagonal of the inertia matrix
   at q_c (links plus reflected rotor): the off-diagonal M_jk, the Coulomb
   term and the local gravity slopes G_jk are nuisance terms that would
   otherwise bias it (on a strongly coupled arm, such as the iiwa near its home
   pose, a one-joint regression gives anything between the "locked" and the
   "free" inertia, depending on how stiffly the other joints are held). Because
   every joint has its own frequencies, the accelerations are not collinear and
   each row of M is identifiable. The strongest normalised coupling
   |M_jk| / sqrt(M_jj M_kk) is reported: it tells how far a diagonal Mo is from
   the arm. The torque is held over each period, so the central second
   difference of the position at sample k sees w tau_k + (1 - w) tau_(k-1):
   w = 1/2 for continuous physics (a real arm, the SISO plant's RK4), and
   w = (n + 1) / (2 n) for PyBullet's semi-implicit Euler with n sub-steps
   (the backend says which, as ``torque_weight``); with a measurement delay of
   d samples the position is taken at k + d. Both are exact for a held torque.
   d is an input (the backend's configured delay by default): the residual is
   dominated by model error, not by d, and a search for the d with the
   smallest residual picks a wrong one (we tried).

Fit quality: R^2 of each joint's torque fit and the residual RMS (N m).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

#: Frequency grid (Hz) of the multisines; joint j uses the odd lines 2 (n i + j) + 3, i < 5.
FREQUENCY_STEP_HZ = 0.025
SINES_PER_JOINT = 5
#: Smooth ramp at both ends of the excitation (s); excluded from the fit.
RAMP_S = 1.0
#: Velocity scale of the Coulomb regressor tanh(xd / v_s) (rad/s).
COULOMB_VS = 0.01


def joint_frequencies(j: int, n: int) -> list[float]:
    """The multisine frequencies (Hz) of joint j (0-based) among n joints.

    The lines are interleaved over max(n, 7) slots, so an arm with fewer joints
    keeps the same band (0.075 ... 1.78 Hz) instead of crowding the low end.
    """
    slots = max(n, 7)
    return [(2 * (slots * i + j) + 3) * FREQUENCY_STEP_HZ for i in range(SINES_PER_JOINT)]


@dataclass
class JointFit:
    """Least-squares result of one joint (units: kg m^2, N m s/rad, N m)."""

    Mo: float
    Co: float
    coulomb: float
    r2: float
    residual_rms: float
    samples: int
    #: The identified row of the inertia matrix at the pose (M_j1 ... M_jn).
    inertia_row: list[float] = field(default_factory=list)


@dataclass
class Identification:
    pose: NDArray[np.float64]
    amplitude: NDArray[np.float64]
    duration_s: float
    delay_samples: int
    h: float
    fits: list[JointFit]
    joint_names: list[str]
    saturated_fraction: float = 0.0
    notes: list[str] = field(default_factory=list)

    @property
    def coupling(self) -> tuple[float, int, int]:
        """Strongest |M_jk| / sqrt(M_jj M_kk) of the identified (symmetrised) M, and j, k (1-based)."""
        M = np.array([f.inertia_row for f in self.fits])
        M = 0.5 * (M + M.T)
        d = np.sqrt(np.abs(np.diag(M)))
        C = np.abs(M) / np.outer(d, d)
        np.fill_diagonal(C, 0.0)
        j, k = np.unravel_index(int(np.argmax(C)), C.shape)
        return float(C[j, k]), int(min(j, k)) + 1, int(max(j, k)) + 1

    def toml_snippet(self, source: str = "") -> str:
        """The [controller] lines to paste into an experiment config."""
        mo = ", ".join(_fmt(f.Mo) for f in self.fits)
        co = ", ".join(_fmt(f.Co) for f in self.fits)
        pose = ", ".join(f"{math.degrees(v):.2f}" for v in self.pose)
        rho, j, k = self.coupling
        lines = [
            f"# Identified by `ffotsmc identify{' ' + source if source else ''}` (eq. (2), least squares):",
            f"# pose [{pose}] deg, {self.duration_s:g} s of excitation, "
            f"measurement delay {self.delay_samples} sample(s);",
            "# R^2 per joint: " + ", ".join(f"{f.r2:.4f}" for f in self.fits),
            f"# strongest inertial coupling: joints {j} and {k}, |M{j}{k}|/sqrt(M{j}{j} M{k}{k}) = {rho:.2f}",
            "[controller]",
            f"Mo = [{mo}]",
            f"Co = [{co}]",
        ]
        return "\n".join(lines) + "\n"

    def table(self) -> str:
        head = (
            f"{'joint':>7} {'Mo kg m^2':>12} {'Co N m s':>12} {'Fc N m':>9} {'R^2':>8} {'resid N m':>10} "
            f"{'samples':>8}"
        )
        rows = [head, "-" * len(head)]
        for j, f in enumerate(self.fits):
            rows.append(
                f"{j + 1:>7} {_fmt(f.Mo):>12} {_fmt(f.Co):>12} {f.coulomb:>9.3g} {f.r2:>8.4f} "
                f"{f.residual_rms:>10.3g} {f.samples:>8}"
            )
        return "\n".join(rows) + "\n"


def _fmt(v: float) -> str:
    return f"{v:.4g}"


def multisine(t: NDArray[np.float64], freqs_hz: list[float]) -> NDArray[np.float64]:
    """Sum of equal-amplitude sines with Schroeder phases, scaled to peak 1."""
    K = len(freqs_hz)
    phases = [-math.pi * k * (k - 1) / K for k in range(1, K + 1)]
    m = sum(np.sin(2 * math.pi * f * t + ph) for f, ph in zip(freqs_hz, phases, strict=True))
    return m / np.max(np.abs(m)) if t.size else m


def _window(t: NDArray[np.float64], T: float, ramp: float) -> NDArray[np.float64]:
    """1 in the middle, raised-cosine ramps of ``ramp`` s at both ends of [0, T]."""
    w = np.ones_like(t)
    a = t < ramp
    w[a] = 0.5 - 0.5 * np.cos(math.pi * t[a] / ramp)
    b = t > T - ramp
    w[b] = 0.5 - 0.5 * np.cos(math.pi * (T - t[b]) / ramp)
    return w


def excitation_reference(
    q_start: NDArray[np.float64],
    pose: NDArray[np.float64],
    amplitude: NDArray[np.float64],
    duration_s: float,
    h: float,
    move_s: float = 2.0,
    settle_s: float = 1.0,
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64], slice]:
    """Sampled reference (x, xd, xdd, each (N, n)) and the slice of the excitation."""
    n = pose.size
    k_move, k_settle = round(move_s / h), round(settle_s / h)
    k_exc = round(duration_s / h)
    N = k_move + k_settle + k_exc
    x = np.empty((N, n))
    s = np.arange(k_move) / k_move
    blend = 10 * s**3 - 15 * s**4 + 6 * s**5  # quintic, zero velocity/acceleration at both ends
    x[:k_move] = q_start + blend[:, None] * (pose - q_start)
    x[k_move:] = pose
    t = np.arange(k_exc) * h
    w = _window(t, duration_s, RAMP_S)
    a = k_move + k_settle
    for j in range(n):
        x[a:, j] += amplitude[j] * w * multisine(t, joint_frequencies(j, n))
    xd = np.gradient(x, h, axis=0)
    xdd = np.gradient(xd, h, axis=0)
    return x, xd, xdd, slice(a, N)


def run_excitation(
    backend,  # noqa: ANN001 - any lock-step Backend
    pose: NDArray[np.float64],
    amplitude: NDArray[np.float64],
    duration_s: float,
    mo_guess: NDArray[np.float64],
    co_guess: NDArray[np.float64],
    bandwidth_hz: float = 2.0,
    torque_limit: NDArray[np.float64] | None = None,
) -> dict[str, NDArray]:
    """Drive the excitation with a decentralised PID; return x, tau (+ reference)."""
    h = backend.h
    x0, _ = backend.measure()
    ref_x, ref_v, ref_a, exc = excitation_reference(np.array(x0, dtype=float), pose, amplitude, duration_s, h)
    N, n = ref_x.shape
    w = 2 * math.pi * bandwidth_hz
    # Poles (s + w)^2 (s + w/10), scaled by the inertia guess: the slow integral
    # keeps the loop stable for a true inertia from 1/25 to about 15 times the
    # guess (Routh: 2.52 Mo_guess/J > 0.1; sampling: 2.1 w h Mo_guess/J < 1).
    kd, kp, ki = mo_guess * 2.1 * w, mo_guess * 1.2 * w * w, mo_guess * 0.1 * w**3
    lim = np.full(n, np.inf) if torque_limit is None else np.asarray(torque_limit, dtype=float)
    xs = np.empty((N, n))
    taus = np.empty((N, n))
    integ = np.zeros(n)
    saturated = 0
    for k in range(N):
        x, xdot = backend.measure()
        xs[k] = x
        e = ref_x[k] - x
        tau = mo_guess * ref_a[k] + co_guess * ref_v[k] + kp * e + kd * (ref_v[k] - xdot) + ki * integ
        if not np.all(np.isfinite(tau)) or not np.all(np.isfinite(x)):
            raise FloatingPointError(f"excitation diverged at sample {k} (t = {k * h:.3f} s)")
        clipped = np.clip(tau, -lim, lim)
        sat = clipped != tau
        integ += np.where(sat, 0.0, e * h)  # no integral wind-up while saturated
        saturated += int(np.any(sat))
        taus[k] = clipped
        backend.apply(clipped)
    return {"x": xs, "tau": taus, "ref_x": ref_x, "excitation": exc, "saturated": saturated}


def _lowpass(sig: NDArray[np.float64], h: float, cutoff_hz: float) -> NDArray[np.float64]:
    from scipy.signal import butter, sosfiltfilt

    sos = butter(4, cutoff_hz, fs=1.0 / h, output="sos")
    return sosfiltfilt(sos, sig, axis=0)


def fit(
    x: NDArray[np.float64],
    tau: NDArray[np.float64],
    h: float,
    pose: NDArray[np.float64],
    delay: int,
    trim: int,
    torque_weight: float = 0.5,
    derivative_cutoff_hz: float = 30.0,
    fit_cutoff_hz: float = 8.0,
) -> list[JointFit]:
    """Least squares of every joint's torque (module docstring, step 3): the
    motion measured at k + delay against w tau[k] + (1 - w) tau[k-1], w =
    ``torque_weight``. x, tau: (N, n).

    The positions are smoothed lightly (``derivative_cutoff_hz``) before the
    central differences; then every regressor column and the torque pass through
    the same zero-phase low-pass (``fit_cutoff_hz``). Filtering both sides alike
    keeps the nonlinear Coulomb regressor consistent with the torque it explains
    (filtering only the signals before the tanh would not).
    """
    N, n = x.shape
    lo, hi = trim, N - trim - delay
    if hi - lo < 10 * (2 * n + 3):
        raise ValueError(f"too few samples to fit ({max(hi - lo, 0)}); excite longer")
    xf = _lowpass(x, h, derivative_cutoff_hz)
    xd = np.gradient(xf, h, axis=0)
    xdd = np.empty_like(xf)
    xdd[1:-1] = (xf[2:] - 2 * xf[1:-1] + xf[:-2]) / (h * h)
    xdd[0], xdd[-1] = xdd[1], xdd[-2]
    # Regressors at the measurement instants k + delay, torque at k.
    m = slice(delay, N)
    ones = np.ones(N - delay)
    held = torque_weight * tau
    held[1:] += (1.0 - torque_weight) * tau[:-1]
    held[0] += (1.0 - torque_weight) * tau[0]
    tf = _lowpass(held[: N - delay], h, fit_cutoff_hz)
    shared = _lowpass(np.column_stack([xdd[m], ones, xf[m] - pose]), h, fit_cutoff_hz)
    keep = slice(lo, hi)
    fits = []
    for j in range(n):
        own = _lowpass(np.column_stack([xd[m, j], np.tanh(xd[m, j] / COULOMB_VS)]), h, fit_cutoff_hz)
        A = np.column_stack([shared[:, :n], own, shared[:, n:]])[keep]
        y = tf[keep, j]
        theta, *_ = np.linalg.lstsq(A, y, rcond=None)
        res = y - A @ theta
        ss_tot = float(np.sum((y - y.mean()) ** 2))
        r2 = 1.0 - float(np.sum(res**2)) / ss_tot if ss_tot > 0 else 0.0
        fits.append(
            JointFit(
                Mo=float(theta[j]),
                Co=float(theta[n]),
                coulomb=float(theta[n + 1]),
                r2=r2,
                residual_rms=float(np.sqrt(np.mean(res**2))),
                samples=hi - lo,
                inertia_row=[float(v) for v in theta[:n]],
            )
        )
    return fits


def fit_excitation(
    data: dict[str, NDArray], pose: NDArray[np.float64], h: float, delay: int = 0, torque_weight: float = 0.5
) -> list[JointFit]:
    """Fit on the excitation part of a run (the ramps at both ends left out)."""
    exc = data["excitation"]
    return fit(data["x"][exc], data["tau"][exc], h, pose, delay, round(RAMP_S / h), torque_weight)


def identify(
    exp,  # noqa: ANN001 - a validated Experiment
    *,
    pose: NDArray[np.float64] | None = None,
    amplitude_rad: float | NDArray[np.float64] = math.radians(8.0),
    duration_s: float = 40.0,
    bandwidth_hz: float = 4.0,
    delay_samples: int | None = None,
    passes: int = 3,
) -> Identification:
    """Run the excitation on the experiment's backend and fit Mo, Co (module docstring)."""
    from ffotsmc_cli.run.setup import make_gains, make_trajectory
    from ffotsmc_cli.config.types import ConfigError

    n = exp.n_joints
    h = exp.run.sample_time_s
    if duration_s < 4 * RAMP_S:
        raise ConfigError(f"--duration: at least {4 * RAMP_S:g} s, got {duration_s:g}")
    gains = make_gains(exp)
    if pose is None:
        traj = make_trajectory(exp)
        T = traj.duration_s if traj.duration_s is not None else 5.0
        ts = np.arange(0.0, T, max(h, T / 2000))
        pose = np.mean([traj.sample(float(t))[0] for t in ts], axis=0)
    pose = np.asarray(pose, dtype=np.float64)
    if pose.shape != (n,):
        raise ConfigError(f"--pose: expected {n} values (one per joint), got {pose.size}")
    amp = np.broadcast_to(np.asarray(amplitude_rad, dtype=np.float64), (n,)).copy()
    mo_guess, co_guess = gains.mo.copy(), gains.co.copy()
    result = None
    done = 0
    while True:
        result = _one_pass(exp, pose, amp, duration_s, mo_guess, co_guess, bandwidth_hz, delay_samples, gains)
        done += 1
        mo = np.array([f.Mo for f in result.fits])
        co = np.array([f.Co for f in result.fits])
        bad = (mo <= 0) | (np.array([f.r2 for f in result.fits]) < 0.8)
        if done >= max(1, passes) and (not bad.any() or done >= max(1, passes) + 3):
            break
        # The next pass tracks with what this one found; where the fit failed,
        # the PID was most likely too stiff for the joint (a guess far above its
        # inertia makes the sampled loop ring), so that joint's guess drops 4x.
        mo_guess = np.where(bad, mo_guess / 4.0, mo)
        co_guess = np.where(bad | (co < 0), co_guess, co)
    assert result is not None
    return result


def _one_pass(
    exp,
    pose,
    amp,
    duration_s,
    mo_guess,
    co_guess,
    bandwidth_hz,
    delay,  # noqa: ANN001
    gains,
) -> Identification:  # noqa: ANN001
    from ffotsmc_cli.config.types import ConfigError
    from ffotsmc_cli.run.setup import make_lockstep_plant

    h = exp.run.sample_time_s
    notes: list[str] = []
    backend = make_lockstep_plant(exp)
    try:
        limits = backend.joint_limits()
        if limits is not None:
            lo, hi = limits
            out = (pose < lo) | (pose > hi)
            if out.any():
                j = int(np.argmax(out))
                raise ConfigError(
                    f"--pose: joint {j + 1} at {math.degrees(pose[j]):.2f} deg is outside its limits "
                    f"[{math.degrees(lo[j]):.1f}, {math.degrees(hi[j]):.1f}] deg"
                )
            # Keep 5 deg away from the limits.
            room = np.minimum(pose - lo, hi - pose) - math.radians(5.0)
            shrink = amp > room
            if shrink.any():
                amp = np.minimum(amp, np.maximum(room, 0.0))
                notes.append(
                    "amplitude reduced near the joint limits on joints "
                    + ", ".join(str(j + 1) for j in np.nonzero(shrink)[0])
                )
        lim = backend.torque_limit
        if lim is None and exp.controller.torque_limit is not None:
            lim = gains.torque_limit
        if delay is None:
            d = np.asarray(backend.delay_samples)
            if d.size > 1 and np.any(d != d.flat[0]):
                notes.append(f"joints have different delays {d.tolist()}; using the largest")
            delay = int(d.max())
        weight = float(backend.torque_weight)
        data = run_excitation(backend, pose, amp, duration_s, mo_guess, co_guess, bandwidth_hz, lim)
        names = list(backend.joint_names)
    finally:
        backend.close()
    fits = fit_excitation(data, pose, h, delay, weight)
    sat = data["saturated"] / data["x"].shape[0]
    if sat > 0:
        notes.append(f"torque limit reached in {100 * sat:.2f} % of the samples")
    for j, f in enumerate(fits):
        if f.Mo <= 0 or f.Co < 0:
            notes.append(
                f"joint {j + 1}: the fit is not physical (Mo = {f.Mo:.4g}, Co = {f.Co:.4g}); "
                "excite more (--amplitude-deg, --duration)"
            )
        elif f.r2 < 0.9:
            notes.append(f"joint {j + 1}: poor fit (R^2 = {f.r2:.3f})")
    return Identification(
        pose=pose,
        amplitude=amp,
        duration_s=duration_s,
        delay_samples=delay,
        h=h,
        fits=fits,
        joint_names=names,
        saturated_fraction=sat,
        notes=notes,
    )
