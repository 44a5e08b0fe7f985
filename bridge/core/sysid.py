"""Identification of a rate-loop plant (one body axis) from excitation data.

Model (per axis, Σ_B FRD, small angles around hover)::

    ω̇(t) = b · x(t) + c          b [rad/s² per unit normalised torque], c [rad/s²] a constant
    τ_m ẋ(t) = u(t − d) − x(t)    x: the torque the rotors actually make (normalised)

i.e. G(s) = b e^{−sd} / (s (τ_m s + 1)). ``u`` is the normalised torque command the FC's rate
controller hands the mixer (PX4 ``vehicle_torque_setpoint``), held constant over each sample
period (zero-order hold, as the FC applies it); ``ω`` is the gyro rate at the same instants. With
the allocator's full-scale torque M_fs [N·m] (one unit of normalised torque; see
:func:`bridge.core.attitude_control.max_torque_B`) the inertia about the true CoM is J = M_fs / b.
``c`` absorbs a constant disturbance (the CoM offset's trim torque, a residual gyro bias slope).

Method: an offline batch prediction-error fit on the rate *increments*, not PX4's online RLS.
mc_autotune_attitude_control fits a second-order discrete ARX model to band-passed torque and
rate with recursive least squares and keeps the black-box coefficients; here the physical
parameters are wanted, so the fit is separable least squares (variable projection): for each
(τ_m, d) the exact response of the lag to the held, delayed input is integrated over every sample
period, I_k = ∫ x dt, and the increments Δω_k = ω_{k+1} − ω_k = b I_k + c T are linear in (b, c).
The concentrated cost over (τ_m, d) is minimised on successively finer grids. The regressors come
from the input only, so gyro noise enters only the left-hand side (no errors-in-variables bias
from noisy regressors, unlike equation-error ARX on noisy rates). Closed-loop data work as long as
the excitation dominates the feedback's share of the noise.

Excitation signals (PX4's autotune uses steps and sine sweeps): :func:`prbs` (maximum-length
pseudo-random binary sequence) and :func:`log_chirp`.

Everything here is pure: arrays in, numbers out; no clocks, no I/O.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from bridge.errors import IdentificationError, InvalidInputError
from bridge.types import F64

# Feedback taps (1-based register stages) of maximum-length Fibonacci LFSRs: each is a primitive
# trinomial x^n + x^k + 1 over GF(2). ``prbs`` checks nothing at run time; tests/test_sysid.py
# checks that every entry has period 2^n − 1.
_LFSR_TAPS: dict[int, tuple[int, int]] = {
    5: (5, 3),
    6: (6, 5),
    7: (7, 6),
    9: (9, 5),
    10: (10, 7),
    11: (11, 9),
    15: (15, 14),
}


def prbs(order: int, n_samples: int, hold: int = 1, amplitude: float = 1.0, seed: int = 1) -> F64:
    """Maximum-length PRBS of ±``amplitude``, each bit held ``hold`` samples.

    Period (2^order − 1)·hold samples; with sample period T its power is flat to within 3 dB up
    to ≈ 0.44/(hold·T) Hz, so pick ``hold`` to place that edge above the crossover you design for.
    ``seed`` (non-zero, < 2^order) selects the phase of the sequence."""
    if order not in _LFSR_TAPS:
        raise InvalidInputError(f"prbs order must be one of {sorted(_LFSR_TAPS)}, got {order}")
    if n_samples < 1 or hold < 1:
        raise InvalidInputError(f"prbs: n_samples and hold must be >= 1 ({n_samples}, {hold})")
    mask = (1 << order) - 1
    state = seed & mask
    if state == 0:
        raise InvalidInputError(f"prbs seed must be non-zero modulo 2^{order}, got {seed}")
    a, b = _LFSR_TAPS[order]
    n_bits = -(-n_samples // hold)
    bits = np.empty(n_bits)
    for i in range(n_bits):
        bits[i] = 1.0 if state & 1 else -1.0
        fb = ((state >> (order - a)) ^ (state >> (order - b))) & 1
        state = (state >> 1) | (fb << (order - 1))
    return np.asarray(np.repeat(bits, hold)[:n_samples] * float(amplitude), dtype=float)


def log_chirp(
    f0_hz: float, f1_hz: float, duration_s: float, dt: float, amplitude: float = 1.0
) -> F64:
    """Logarithmic sine sweep from ``f0_hz`` to ``f1_hz`` over ``duration_s``, sampled every
    ``dt`` [s]: equal time per octave, so the low frequencies (where the integrator makes the
    response large) do not dominate the record."""
    if not (0.0 < f0_hz < f1_hz and duration_s > 0.0 and dt > 0.0):
        raise InvalidInputError(
            f"log_chirp needs 0 < f0 < f1, duration > 0, dt > 0 ({f0_hz}, {f1_hz}, "
            f"{duration_s}, {dt})"
        )
    t = np.arange(round(duration_s / dt)) * dt
    r = f1_hz / f0_hz
    phase = 2.0 * math.pi * f0_hz * duration_s * (r ** (t / duration_s) - 1.0) / math.log(r)
    return np.asarray(amplitude * np.sin(phase), dtype=float)


@dataclass(frozen=True)
class RateAxisModel:
    """Identified G(s) = b e^{−sd} / (s (τ_m s + 1)) of one axis (see the module docstring).

    ``*_std`` are nominal 1σ errors from the fit's Jacobian (white-residual assumption; the rate
    increments carry differenced gyro noise, so they are optimistic by up to ≈ √2).
    ``vaf`` is the share of the measured rate's motion the model reproduces when it is simulated
    from the input alone over windows of ``vaf_window_s`` (started from the measurement at each
    window start), 1 = perfect, ≤ 0 = no better than a constant rate. ``at_bound`` names a parameter that ended on its search bound."""

    b: float  # [rad/s² per unit normalised torque]
    tau_m_s: float  # [s] first-order motor/rotor lag
    delay_s: float  # [s] pure delay (beyond the zero-order hold of the command)
    bias_rad_s2: float  # [rad/s²] constant disturbance acceleration c
    sample_period_s: float  # [s] T of the data
    vaf: float
    vaf_window_s: float
    b_std: float = math.nan
    tau_m_std_s: float = math.nan
    delay_std_s: float = math.nan
    n_samples: int = 0
    at_bound: tuple[str, ...] = ()
    cross_b: tuple[float, ...] = ()  # [rad/s² per unit] of each ``u_other`` input, if given

    def inertia_kgm2(self, torque_full_scale_Nm: float) -> float:
        """Effective inertia about the system CoM [kg m²]: J = M_fs / b."""
        return float(torque_full_scale_Nm) / self.b

    def frequency_response(self, w_rad_s: F64) -> NDArray[np.complex128]:
        """Continuous G(jω) (no hold), for plots and checks."""
        s = 1j * np.asarray(w_rad_s, dtype=float)
        return np.asarray(self.b * np.exp(-s * self.delay_s) / (s * (self.tau_m_s * s + 1.0)))


# ---------------------------------------------------------------------------- the fit


def _lag_integrals(u: F64, T: float, taus: F64, delays: F64) -> F64:
    """I[k, g] = ∫_{kT}^{(k+1)T} x_g dt for the held input u delayed by ``delays[g]`` through
    the lag ``taus[g]`` (exact for a zero-order-held input), k = 0 … N−2; (N−1, G).

    Before the record the input is taken as u[0] and the lag as settled. Over one period the
    delayed held input switches once, at kT + δ (d = nT + δ, 0 ≤ δ < T): from u[k−n−1] to u[k−n].
    """
    N = u.shape[0]
    n = np.floor(delays / T + 1e-12).astype(int)
    delta = np.clip(delays - n * T, 0.0, T)
    k = np.arange(N)[:, None]
    W1 = u[np.clip(k - n[None, :] - 1, 0, N - 1)]
    W2 = u[np.clip(k - n[None, :], 0, N - 1)]
    e1 = np.exp(-delta / taus)
    e2 = np.exp(-(T - delta) / taus)
    c1 = taus * (1.0 - e1)
    c2 = taus * (1.0 - e2)
    h2 = T - delta
    x = np.full(taus.shape, float(u[0]))
    out = np.empty((N - 1, taus.shape[0]))
    for i in range(N - 1):
        w1 = W1[i]
        w2 = W2[i]
        d1 = x - w1
        acc = delta * w1 + d1 * c1  # ∫ over [kT, kT + δ): input w1
        x = w1 + d1 * e1
        d2 = x - w2
        out[i] = acc + h2 * w2 + d2 * c2  # … plus [kT + δ, (k+1)T): input w2
        x = w2 + d2 * e2
    return out


def _regressors(Is: list[F64], T: float, taus: F64) -> F64:
    """(G, N−1, p) regressors per candidate: the lag integrals of each input (the axis's own
    first), the bias (T) and the decay of an unknown initial lag state,
    ∫_{kT}^{(k+1)T} e^{−t/τ} dt (the record may start mid-motion)."""
    G, n = taus.shape[0], Is[0].shape[0]
    k = np.arange(n)[None, :]
    decay = (taus[:, None] * np.exp(-k * T / taus[:, None])) * (1.0 - np.exp(-T / taus[:, None]))
    return np.stack([*(ik.T for ik in Is), np.full((G, n), T), decay], axis=2)


def _leaky_sum(x: F64, rho: float) -> F64:
    """out[k] = Σ_{j≤k} ρ^{k−j} x[j] along axis 0 (a leaky integrator, 1/(1 − ρ z⁻¹))."""
    out = np.empty_like(x)
    acc = np.zeros(x.shape[1:])
    for k in range(x.shape[0]):
        acc = rho * acc + x[k]
        out[k] = acc
    return out


def _solve_bc(Is: list[F64], y: F64, T: float, taus: F64, rho: float) -> tuple[F64, F64, F64]:
    """Per candidate: least-squares (b, c) of y ≈ b I + c T + e₀ decay, and the residual sum of
    squares (e₀, the initial-state term, is fitted and dropped). Both sides pass the leaky
    integrator first: the increments' noise is differenced gyro noise, (1 − z⁻¹) n, and
    1/(1 − ρ z⁻¹) whitens it (ρ → 1) — a fit on high-passed rates, as PX4's autotune does."""
    X = _leaky_sum(np.moveaxis(_regressors(Is, T, taus), 1, 0), rho)  # (N−1, G, p)
    yf = _leaky_sum(y, rho)
    A = np.einsum("kgi,kgj->gij", X, X)
    r = np.einsum("kgi,k->gi", X, yf)
    p = A.shape[1]
    A += np.eye(p)[None] * (1e-12 * np.trace(A, axis1=1, axis2=2)[:, None, None])
    theta = np.linalg.solve(A, r[:, :, None])[:, :, 0]
    rss = float(yf @ yf) - np.einsum("gi,gi->g", theta, r)
    return theta[:, 0], theta[:, p - 2], rss


def _windowed_vaf(omega: F64, inc: F64, window: int) -> float:
    """Share of the rate's motion within windows of ``window`` samples that the model, simulated
    from the input alone from the measured rate at each window start, reproduces:
    1 − Σ(ω − ω̂)² / Σ(ω − ω_start)²."""
    N = omega.shape[0]
    sim = np.empty(N)
    ref = np.empty(N)
    for start in range(0, N, window):
        stop = min(start + window, N)
        sim[start] = omega[start]
        ref[start:stop] = omega[start]
        if stop - start > 1:
            sim[start + 1 : stop] = omega[start] + np.cumsum(inc[start : stop - 1])
    den = float(np.sum((omega - ref) ** 2))
    if den <= 0.0:
        return 0.0
    return 1.0 - float(np.sum((omega - sim) ** 2)) / den


def identify_rate_axis(
    u: F64,
    omega_rad_s: F64,
    dt: float,
    *,
    tau_bounds_s: tuple[float, float] = (0.003, 0.3),
    delay_bounds_s: tuple[float, float] = (0.0, 0.06),
    vaf_window_s: float = 0.5,
    min_vaf: float = 0.7,
    highpass_tau_s: float = 0.5,
    u_other: F64 | None = None,
) -> RateAxisModel:
    """Fit b, τ_m, d (and the bias c) of one axis to uniformly sampled data.

    ``u`` (N,): normalised torque command, held over each sample period; ``omega_rad_s`` (N,): the
    measured body rate of the same axis at the same instants; ``dt`` [s]: the sample period.
    Raises :class:`IdentificationError` when the input is not excited or the fitted model
    explains less than ``min_vaf`` of the rate's variance; a negative ``b`` is returned as found
    (a wrong-sign plant is a finding, and the tuning refuses it).

    ``u_other`` (N, m): the other axes' torque commands, fitted as further inputs through the same
    lag and delay. With products of inertia (an arm reaching forward couples roll and yaw) the
    other loops' reactions otherwise leak into this axis's fit; with them, b is the direct term
    (J⁻¹)_ii · M_fs and the inertia J = M_fs / b is the free-body 1/(J⁻¹)_ii."""
    u = np.asarray(u, dtype=float)
    w = np.asarray(omega_rad_s, dtype=float)
    if u.ndim != 1 or u.shape != w.shape:
        raise InvalidInputError(f"u and omega must be 1-D of one length: {u.shape}, {w.shape}")
    if not (np.isfinite(u).all() and np.isfinite(w).all()):
        raise InvalidInputError("u and omega: NaN/Inf rejected")
    if not (math.isfinite(dt) and dt > 0.0):
        raise InvalidInputError(f"dt must be > 0 [s], got {dt}")
    (t_lo, t_hi), (d_lo, d_hi) = tau_bounds_s, delay_bounds_s
    if not (0.0 < t_lo < t_hi and 0.0 <= d_lo < d_hi):
        raise InvalidInputError(f"bad bounds: tau {tau_bounds_s}, delay {delay_bounds_s}")
    N = u.shape[0]
    if N < 200:
        raise IdentificationError(f"{N} samples: at least 200 are needed")
    if float(np.std(u)) < 1e-9:
        raise IdentificationError("the torque command is constant: nothing excites the plant")
    inputs = [u]
    if u_other is not None:
        uo = np.asarray(u_other, dtype=float)
        uo = uo[:, None] if uo.ndim == 1 else uo
        if uo.ndim != 2 or uo.shape[0] != N or not np.isfinite(uo).all():
            raise InvalidInputError(f"u_other must be finite (N, m) with N = {N}: {uo.shape}")
        inputs += [uo[:, j] for j in range(uo.shape[1])]
    y = np.diff(w)
    rho = math.exp(-dt / highpass_tau_s)

    # Successively finer grids over (log τ_m, d), centred on the best point so far.
    lt_lo, lt_hi = math.log(t_lo), math.log(t_hi)
    lt_c, d_c = 0.5 * (lt_lo + lt_hi), 0.5 * (d_lo + d_hi)
    lt_half, d_half = 0.5 * (lt_hi - lt_lo), 0.5 * (d_hi - d_lo)
    n_grid = 17
    best = (math.inf, math.exp(lt_c), d_c)
    for _ in range(6):
        lts = np.clip(np.linspace(lt_c - lt_half, lt_c + lt_half, n_grid), lt_lo, lt_hi)
        ds = np.clip(np.linspace(d_c - d_half, d_c + d_half, n_grid), d_lo, d_hi)
        LT, D = np.meshgrid(lts, ds, indexing="ij")
        taus, delays = np.exp(LT.ravel()), D.ravel()
        Is = [_lag_integrals(x, dt, taus, delays) for x in inputs]
        _, _, rss_g = _solve_bc(Is, y, dt, taus, rho)
        g = int(np.argmin(rss_g))
        if rss_g[g] < best[0]:
            best = (float(rss_g[g]), float(taus[g]), float(delays[g]))
        lt_c, d_c = math.log(best[1]), best[2]
        lt_half *= 3.0 / (n_grid - 1)
        d_half *= 3.0 / (n_grid - 1)
    _, tau, d = best

    # (b, c) at the optimum and a Jacobian for nominal standard errors.
    h_lt, h_d = 1e-4, max(1e-6, 1e-3 * dt)
    taus = np.array([tau, tau * math.exp(h_lt), tau * math.exp(-h_lt), tau, tau])
    delays = np.array([d, d, d, d + h_d, max(0.0, d - h_d)])
    I_own = _lag_integrals(u, dt, taus, delays)
    I_other = [_lag_integrals(x, dt, taus[:1], delays[:1]) for x in inputs[1:]]
    b_arr, c_arr, rss_arr = _solve_bc([I_own[:, :1], *I_other], y, dt, taus[:1], rho)
    b, c, rss = float(b_arr[0]), float(c_arr[0]), float(rss_arr[0])
    dI_dtau = (I_own[:, 1] - I_own[:, 2]) / (2.0 * h_lt * tau)
    dI_dd = (I_own[:, 3] - I_own[:, 4]) / (delays[3] - delays[4])
    X0 = _regressors([I_own[:, :1], *I_other], dt, taus[:1])[0]
    theta0 = np.linalg.lstsq(_leaky_sum(X0, rho), _leaky_sum(y, rho), rcond=None)[0]
    Jm = _leaky_sum(np.column_stack([X0, b * dI_dtau, b * dI_dd]), rho)
    n_par = Jm.shape[1]
    sigma2 = max(rss, 0.0) / max(N - 1 - n_par, 1)
    try:
        cov = sigma2 * np.linalg.inv(Jm.T @ Jm)
        std = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    except np.linalg.LinAlgError:
        std = np.full(n_par, math.nan)

    inc = X0 @ theta0
    window = max(2, round(vaf_window_s / dt))
    vaf = _windowed_vaf(w, inc, window)
    tol = 1e-3
    bounds = []
    if tau <= t_lo * (1 + tol) or tau >= t_hi * (1 - tol):
        bounds.append("tau_m")
    if d <= d_lo + tol * dt or d >= d_hi - tol * dt:
        bounds.append("delay")
    model = RateAxisModel(
        b=b,
        tau_m_s=tau,
        delay_s=d,
        bias_rad_s2=c,
        sample_period_s=float(dt),
        vaf=vaf,
        vaf_window_s=window * dt,
        b_std=float(std[0]),
        tau_m_std_s=float(std[-2]),
        delay_std_s=float(std[-1]),
        cross_b=tuple(float(x) for x in theta0[1 : len(inputs)]),
        n_samples=N,
        at_bound=tuple(bounds),
    )
    if vaf < min_vaf:
        raise IdentificationError(
            f"the model explains only {vaf:.2f} of the rate's motion (need {min_vaf}): "
            f"b={b:.4g}, tau_m={tau:.4g} s, d={d:.4g} s; more excitation or less disturbance"
        )
    return model


__all__ = ["RateAxisModel", "identify_rate_axis", "log_chirp", "prbs"]
