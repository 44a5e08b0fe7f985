"""Rate- and attitude-loop gains from an identified plant and a stated design rule.

Plant: one axis of :mod:`bridge.core.sysid`, G(s) = b e^{−sd} / (s (τ_m s + 1)), in normalised
torque (PX4 units: b = M_fs / J). The controller is the FC's, as it runs at the sample period T
(:class:`bridge.core.attitude_control.Px4AttitudeController`, PX4 mc_rate_control)::

    u_k = P e_k + I T Σ_{j<k} e_j − D ω̇f_k,   e = ω_sp − ω,
    ω̇f_k = ω̇f_{k−1} + α ((ω_k − ω_{k−1}) / T − ω̇f_{k−1}),  α = T / (T + 1/(2π f_D))

(the integrator is updated after the output, D acts on the measured rate through the D-term
low-pass IMU_DGYRO_CUTOFF), and the attitude P above it, ω_sp = K_att (θ_sp − θ).

Loop at the plant input, evaluated at z = e^{jωT}:
``L = C_fb(z) · G_d(z)`` with C_fb = P + I T z⁻¹/(1 − z⁻¹) + D (1 − z⁻¹)/T · α/(1 − (1 − α) z⁻¹) and
G_d the zero-order-hold equivalent of G including its delay, by the aliasing sum
G_d(e^{jωT}) = (1 − e^{−jωT})/T · Σ_k G(s_k)/s_k, s_k = j(ω + 2πk/T), truncated at |k| ≤ 200 (the
terms fall as 1/k³).

Design rule (frequency domain, stated in :class:`RateLoopSpec`; not PX4's GMVC pole placement):

1. Integrator corner a fixed factor below crossover: I/P = ω_c / ``integrator_ratio`` (5: it
   costs ≈ 11° of phase at ω_c).
2. Derivative time T_d = D/P = τ_m: the PD zero sits on the identified motor pole, so that
   above it the loop is an integrator with the plant's delay (PI only if ``use_derivative`` is
   off). P then sets |L(jω_c)| = 1.
3. ω_c: the given ``crossover_rad_s``; or, if None, the fastest crossover at which the loop
   meets ``phase_margin_deg`` and ``gain_margin_db``, capped at ``crossover_max_rad_s`` (default
   a third of the D-term filter's corner, 2π·30 Hz / 3: the filter's phase stays out of the
   crossover region and gyro noise above the corner is not amplified by a fast loop).
4. Attitude P: the attitude loop K_att · T_r(jω)/(jω) (T_r the closed rate loop, setpoint to
   rate) crosses over at T_r's −3 dB bandwidth / ``attitude_separation`` (4); if that loop then
   misses the margins of step 3, K_att is lowered until it meets them.
5. Optional saturation cap (``rate_error_full_scale_rad_s``): the crossover is lowered until a
   rate error of that size commands no more than full torque (used for yaw, whose drag-torque
   authority is ~6 % of roll's on this airframe).

Margins are computed on the model for the PID (``px4`` profile) and for the same P, D without the
integrator (``px4-com``: the paper's rate PD). Everything here is pure numpy.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from bridge.core.sysid import RateAxisModel
from bridge.errors import InvalidInputError, TuningError
from bridge.types import F64

C128 = NDArray[np.complex128]

AXES = ("roll", "pitch", "yaw")
# PX4 parameter names per axis: (rate P, rate I, rate D, attitude P)
PX4_NAMES: dict[str, tuple[str, str, str, str]] = {
    "roll": ("MC_ROLLRATE_P", "MC_ROLLRATE_I", "MC_ROLLRATE_D", "MC_ROLL_P"),
    "pitch": ("MC_PITCHRATE_P", "MC_PITCHRATE_I", "MC_PITCHRATE_D", "MC_PITCH_P"),
    "yaw": ("MC_YAWRATE_P", "MC_YAWRATE_I", "MC_YAWRATE_D", "MC_YAW_P"),
}
_ALIASES = 200


@dataclass(frozen=True)
class RateLoopSpec:
    """The design rule's inputs (see the module docstring)."""

    crossover_rad_s: float | None = None  # None: the fastest meeting the margins (≤ max)
    crossover_max_rad_s: float = 2.0 * math.pi * 30.0 / 3.0  # a third of the D-filter corner
    phase_margin_deg: float = 45.0
    gain_margin_db: float = 6.0
    integrator_ratio: float = 5.0  # ω_c / (I/P)
    use_derivative: bool = True
    d_cutoff_hz: float = 30.0  # IMU_DGYRO_CUTOFF of the FC the gains are for
    sample_period_s: float = 0.004  # the FC's rate-loop period (250 Hz in the SITL)
    attitude_separation: float = 4.0  # rate-loop bandwidth / attitude crossover
    # Saturation cap: a rate error of this size [rad/s] may command at most full torque
    # (P <= 1 / value); None = no cap. The crossover is lowered until P fits.
    rate_error_full_scale_rad_s: float | None = None

    def validate(self) -> None:
        if self.crossover_rad_s is not None and not self.crossover_rad_s > 0.0:
            raise InvalidInputError(f"crossover_rad_s must be > 0, got {self.crossover_rad_s}")
        for name in ("crossover_max_rad_s", "integrator_ratio", "d_cutoff_hz",
                     "sample_period_s", "attitude_separation"):  # fmt: skip
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0.0):
                raise InvalidInputError(f"RateLoopSpec.{name} must be > 0, got {v}")
        if not 0.0 < self.phase_margin_deg < 90.0:
            raise InvalidInputError(f"phase_margin_deg in (0, 90), got {self.phase_margin_deg}")
        if not self.gain_margin_db > 0.0:
            raise InvalidInputError(f"gain_margin_db must be > 0, got {self.gain_margin_db}")


@dataclass(frozen=True)
class PidGains:
    """Rate PID in PX4's normalised units: P [1/(rad/s)], I [1/rad], D [1/(rad/s²)]."""

    P: float
    I: float  # noqa: E741 (PX4's name)
    D: float


@dataclass(frozen=True)
class LoopMargins:
    """Margins of a loop on the model. ``crossover_rad_s``: gain crossover (the lowest, if
    several); ``phase_margin_deg``: the smallest over all gain crossovers; ``gain_margin_db``: the
    smallest upper gain margin over the phase crossovers (inf if none below Nyquist);
    ``bandwidth_rad_s``: where the closed loop from setpoint to output falls 3 dB below its DC gain
    (NaN for the attitude loop's own report); ``peak_db``: the closed loop's resonance peak."""

    crossover_rad_s: float
    phase_margin_deg: float
    phase_crossover_rad_s: float
    gain_margin_db: float
    bandwidth_rad_s: float = math.nan
    peak_db: float = math.nan

    def meets(self, phase_margin_deg: float, gain_margin_db: float) -> bool:
        return self.phase_margin_deg >= phase_margin_deg and self.gain_margin_db >= gain_margin_db


@dataclass(frozen=True)
class AxisTune:
    """Gains of one axis with their margins on the model."""

    axis: str
    gains: PidGains
    attitude_p: float  # [1/s] MC_*_P
    rate: LoopMargins  # PID loop (px4 profile)
    rate_pd: LoopMargins  # same P, D without I (px4-com profile)
    attitude: LoopMargins  # attitude loop over the closed PID rate loop
    derivative_time_s: float  # T_d = D / P

    def px4_params(self) -> dict[str, float]:
        kp, ki, kd, ka = PX4_NAMES[self.axis]
        return {kp: self.gains.P, ki: self.gains.I, kd: self.gains.D, ka: self.attitude_p}


@dataclass(frozen=True)
class Tune:
    axes: dict[str, AxisTune] = field(default_factory=dict)

    def px4_params(self) -> dict[str, float]:
        out: dict[str, float] = {}
        for a in AXES:
            if a in self.axes:
                out.update(self.axes[a].px4_params())
        return out


# ---------------------------------------------------------------------------- responses


def plant_response_d(model: RateAxisModel, w_rad_s: F64, T: float) -> C128:
    """G_d(e^{jωT}): the model behind a zero-order hold of period T, sampled (aliasing sum)."""
    w = np.asarray(w_rad_s, dtype=float)
    k = np.arange(-_ALIASES, _ALIASES + 1)
    s = 1j * (w[:, None] + (2.0 * math.pi / T) * k[None, :])
    g_over_s = model.b * np.exp(-s * model.delay_s) / (s * s * (model.tau_m_s * s + 1.0))
    hold = (1.0 - np.exp(-1j * w * T)) / T
    return np.asarray(hold * g_over_s.sum(axis=1))


def _terms(w: F64, T: float, d_cutoff_hz: float) -> tuple[C128, C128]:
    """(integral, derivative) operators of the FC's discrete PID at z = e^{jωT}."""
    zi = np.exp(-1j * np.asarray(w, dtype=float) * T)
    integ = T * zi / (1.0 - zi)
    rc = 1.0 / (2.0 * math.pi * d_cutoff_hz)
    a = T / (rc + T)
    deriv = (1.0 - zi) / T * a / (1.0 - (1.0 - a) * zi)
    return np.asarray(integ), np.asarray(deriv)


def controller_response(g: PidGains, w: F64, T: float, d_cutoff_hz: float) -> tuple[C128, C128]:
    """(C_fb, C_ff): the rate controller on the measured rate and on the setpoint."""
    integ, deriv = _terms(w, T, d_cutoff_hz)
    c_ff = g.P + g.I * integ
    return np.asarray(c_ff + g.D * deriv), np.asarray(c_ff)


class _AxisFreq:
    """The model's sampled response on a fixed grid, reused across candidate gains."""

    def __init__(self, model: RateAxisModel, spec: RateLoopSpec, n: int = 4000) -> None:
        self.model = model
        self.spec = spec
        T = spec.sample_period_s
        self.w = np.geomspace(1e-2, 0.999 * math.pi / T, n)
        self.Gd = plant_response_d(model, self.w, T)
        self.integ, self.deriv = _terms(self.w, T, spec.d_cutoff_hz)

    def at(self, w: F64) -> tuple[C128, C128, C128]:
        T = self.spec.sample_period_s
        integ, deriv = _terms(w, T, self.spec.d_cutoff_hz)
        return plant_response_d(self.model, w, T), integ, deriv


def _crossings(x: F64, level: float) -> NDArray[np.intp]:
    """Indices i with x[i] − level and x[i+1] − level of opposite sign (or x[i] on it)."""
    s = x - level
    return np.nonzero((s[:-1] == 0.0) | (s[:-1] * s[1:] < 0.0))[0]


def _unwrapped_phase_deg(L: C128) -> F64:
    ph = np.degrees(np.unwrap(np.angle(L)))
    # Anchor the low-frequency end in (−360, 0]: −90° for a type-1 loop, −180°+ for type 2.
    ph -= 360.0 * math.ceil(ph[0] / 360.0)
    return np.asarray(ph)


def margins_on_grid(w: F64, L: C128, Tcl: C128 | F64 | None = None) -> LoopMargins:
    """Margins of loop L sampled on the increasing grid w (refined by linear interpolation in
    log ω). ``Tcl``: the closed loop setpoint → output, for bandwidth and peak."""
    lw = np.log(w)
    mag_db = 20.0 * np.log10(np.abs(L))
    ph = _unwrapped_phase_deg(L)
    wc, pm = math.nan, math.inf
    for i in _crossings(mag_db, 0.0):
        f = mag_db[i] / (mag_db[i] - mag_db[i + 1]) if mag_db[i] != mag_db[i + 1] else 0.0
        w_i = math.exp(lw[i] + f * (lw[i + 1] - lw[i]))
        p_i = ph[i] + f * (ph[i + 1] - ph[i])
        pm_i = 180.0 + p_i
        pm_i -= 360.0 * math.floor((pm_i + 180.0) / 360.0)  # into [−180, 180)
        if math.isnan(wc):
            wc = w_i
        pm = min(pm, pm_i)
    if math.isnan(wc):
        pm = math.nan
    w180, gm = math.inf, math.inf
    k_lo = math.floor((float(ph.min()) + 180.0) / 360.0)
    k_hi = math.ceil((float(ph.max()) + 180.0) / 360.0)
    for k in range(k_lo, k_hi + 1):
        for i in _crossings(ph, -180.0 + 360.0 * k):
            lvl = -180.0 + 360.0 * k
            f = (ph[i] - lvl) / (ph[i] - ph[i + 1]) if ph[i] != ph[i + 1] else 0.0
            m = mag_db[i] + f * (mag_db[i + 1] - mag_db[i])
            if m < 0.0 and -m < gm:
                gm = -m
                w180 = math.exp(lw[i] + f * (lw[i + 1] - lw[i]))
    bw, peak = math.nan, math.nan
    if Tcl is not None:
        tm = 20.0 * np.log10(np.abs(Tcl))
        peak = float(tm.max() - tm[0])
        below = np.nonzero(tm < tm[0] - 3.0)[0]
        if below.size:
            i = int(below[0]) - 1
            lvl = tm[0] - 3.0
            f = (tm[i] - lvl) / (tm[i] - tm[i + 1])
            bw = math.exp(lw[i] + f * (lw[i + 1] - lw[i]))
    return LoopMargins(wc, pm, w180, gm, bw, peak)


def rate_loop_margins(
    model: RateAxisModel, gains: PidGains, spec: RateLoopSpec, *, _f: _AxisFreq | None = None
) -> LoopMargins:
    """Margins of the FC's rate PID ``gains`` on the identified ``model``."""
    f = _f or _AxisFreq(model, spec)
    c_ff = gains.P + gains.I * f.integ
    c_fb = c_ff + gains.D * f.deriv
    L = c_fb * f.Gd
    return margins_on_grid(f.w, L, c_ff * f.Gd / (1.0 + L))


def attitude_loop_margins(
    model: RateAxisModel,
    gains: PidGains,
    attitude_p: float,
    spec: RateLoopSpec,
    *,
    _f: _AxisFreq | None = None,
) -> LoopMargins:
    """Margins of the attitude P over the closed rate loop: L = K_att T_r(jω) / (jω)."""
    f = _f or _AxisFreq(model, spec)
    c_ff = gains.P + gains.I * f.integ
    L_r = (c_ff + gains.D * f.deriv) * f.Gd
    T_r = c_ff * f.Gd / (1.0 + L_r)
    L = attitude_p * T_r / (1j * f.w)
    return margins_on_grid(f.w, L, L / (1.0 + L))


# ---------------------------------------------------------------------------- the design


def _check_model(model: RateAxisModel, axis: str) -> None:
    if not (math.isfinite(model.b) and model.b > 0.0):
        raise TuningError(
            f"{axis}: identified b = {model.b:.4g} rad/s² per unit torque is not positive: a "
            "positive torque command does not accelerate the body positively about this axis "
            "(motor order, spin directions or a mixer sign are wrong); refusing to tune"
        )
    if not (model.tau_m_s > 0.0 and model.delay_s >= 0.0):
        raise TuningError(f"{axis}: implausible model tau_m={model.tau_m_s}, d={model.delay_s}")


def _design_at(
    f: _AxisFreq, wc: float, spec: RateLoopSpec
) -> tuple[PidGains, LoopMargins, float] | None:
    """Steps 1–2 of the rule at crossover ``wc``; None if the margins are not met there."""
    (gd_c,), (integ_c,), (deriv_c,) = (x for x in f.at(np.array([wc])))
    ki_over_kp = wc / spec.integrator_ratio
    td = f.model.tau_m_s if spec.use_derivative else 0.0
    P = 1.0 / abs((1.0 + ki_over_kp * integ_c + td * deriv_c) * gd_c)
    g = PidGains(P=float(P), I=float(P * ki_over_kp), D=float(P * td))
    m = rate_loop_margins(f.model, g, spec, _f=f)
    cap = spec.rate_error_full_scale_rad_s
    if cap is not None and P * cap > 1.0 + 1e-9:
        return None
    if not (m.meets(spec.phase_margin_deg, spec.gain_margin_db)
            and abs(m.crossover_rad_s / wc - 1.0) < 0.02):  # fmt: skip
        return None
    return g, m, td


def _attitude_p(f: _AxisFreq, g: PidGains, rate: LoopMargins, spec: RateLoopSpec) -> float:
    """Step 4: attitude crossover at the rate loop's bandwidth / separation, lowered (bisection
    on the gain) until the attitude loop meets the same margins as the rate loop."""
    wa = rate.bandwidth_rad_s / spec.attitude_separation
    gd, integ, deriv = f.at(np.array([wa]))
    c_ff = g.P + g.I * integ
    T_r = c_ff * gd / (1.0 + (c_ff + g.D * deriv) * gd)
    k = float(wa / abs(T_r[0]))

    def ok(kk: float) -> bool:
        m = attitude_loop_margins(f.model, g, kk, spec, _f=f)
        return m.meets(spec.phase_margin_deg, spec.gain_margin_db)

    if ok(k):
        return k
    lo, hi = 0.0, k
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if ok(mid) else (lo, mid)
    return lo


def design_axis(
    model: RateAxisModel, spec: RateLoopSpec | None = None, axis: str = "roll"
) -> AxisTune:
    """Gains of one axis by the rule of the module docstring; :class:`TuningError` if the model
    has the wrong sign or no crossover meets the margins."""
    spec = spec or RateLoopSpec()
    spec.validate()
    _check_model(model, axis)
    f = _AxisFreq(model, spec)
    if spec.crossover_rad_s is not None:
        wc = float(spec.crossover_rad_s)
        res = _design_at(f, wc, spec)
        if res is None:
            raise TuningError(
                f"{axis}: no {'PID' if spec.use_derivative else 'PI'} crosses over at "
                f"{wc:.3g} rad/s with PM >= {spec.phase_margin_deg} deg and GM >= "
                f"{spec.gain_margin_db} dB on this plant (tau_m={model.tau_m_s:.3g} s, "
                f"d={model.delay_s:.3g} s); lower the crossover"
            )
    else:
        lo, hi = 0.5, spec.crossover_max_rad_s
        res = _design_at(f, hi, spec)
        wc = hi
        if res is None:
            if _design_at(f, lo, spec) is None:
                raise TuningError(f"{axis}: no crossover above {lo} rad/s meets the margins")
            for _ in range(30):  # bisection on feasibility (lower is easier)
                mid = math.sqrt(lo * hi)
                if _design_at(f, mid, spec) is None:
                    hi = mid
                else:
                    lo = mid
                if hi / lo < 1.005:
                    break
            wc = lo
            res = _design_at(f, wc, spec)
            assert res is not None
    g, m, td = res
    kp_att = _attitude_p(f, g, m, spec)
    return AxisTune(
        axis=axis,
        gains=g,
        attitude_p=kp_att,
        rate=m,
        rate_pd=rate_loop_margins(model, PidGains(g.P, 0.0, g.D), spec, _f=f),
        attitude=attitude_loop_margins(model, g, kp_att, spec, _f=f),
        derivative_time_s=td,
    )


def evaluate_axis(
    model: RateAxisModel,
    gains: PidGains,
    attitude_p: float,
    spec: RateLoopSpec | None = None,
    axis: str = "roll",
) -> AxisTune:
    """Margins of given gains (e.g. the current defaults) on the model, in the same form."""
    spec = spec or RateLoopSpec()
    f = _AxisFreq(model, spec)
    return AxisTune(
        axis=axis,
        gains=gains,
        attitude_p=float(attitude_p),
        rate=rate_loop_margins(model, gains, spec, _f=f),
        rate_pd=rate_loop_margins(model, PidGains(gains.P, 0.0, gains.D), spec, _f=f),
        attitude=attitude_loop_margins(model, gains, attitude_p, spec, _f=f),
        derivative_time_s=gains.D / gains.P if gains.P else math.nan,
    )


def default_specs(
    sample_period_s: float = 0.004, d_cutoff_hz: float = 30.0
) -> dict[str, RateLoopSpec]:
    """The rule as applied to the SITL vehicle: roll/pitch PID at the fastest crossover meeting
    PM >= 45°, GM >= 6 dB (at most a third of the D-filter corner); yaw PI (PX4's yaw D is 0)
    with the same margins and full yaw torque at a 1 rad/s yaw-rate error."""
    rp = RateLoopSpec(sample_period_s=sample_period_s, d_cutoff_hz=d_cutoff_hz)
    yaw = RateLoopSpec(
        sample_period_s=sample_period_s,
        d_cutoff_hz=d_cutoff_hz,
        use_derivative=False,
        rate_error_full_scale_rad_s=1.0,
    )
    return {"roll": rp, "pitch": rp, "yaw": yaw}


def tune(models: dict[str, RateAxisModel], specs: dict[str, RateLoopSpec]) -> Tune:
    """:func:`design_axis` for each axis in ``models`` (its spec from ``specs``)."""
    unknown = set(models) - set(AXES)
    if unknown:
        raise InvalidInputError(f"unknown axes {sorted(unknown)}; expected {AXES}")
    return Tune({a: design_axis(models[a], specs.get(a), a) for a in AXES if a in models})


# ---------------------------------------------------------------------------- time domain


def simulate_closed_loop(
    model: RateAxisModel,
    gains: PidGains,
    spec: RateLoopSpec,
    duration_s: float,
    *,
    rate_sp_rad_s: float = 1.0,
    attitude_p: float | None = None,
    gain_scale: float = 1.0,
    extra_delay_s: float = 0.0,
) -> tuple[F64, F64, F64]:
    """Step response of the sampled loop on the model: (t [s], ω [rad/s], u) at the FC samples.

    With ``attitude_p`` the step is an attitude setpoint of ``rate_sp_rad_s`` [rad] through the
    attitude P; else a rate setpoint step. ``gain_scale`` multiplies the plant's b and
    ``extra_delay_s`` adds to its delay (to probe the margins). The plant is integrated exactly
    per sample (the lag under the held, delayed command); the attitude by the trapezoid rule."""
    T = spec.sample_period_s
    b = model.b * gain_scale
    tau = model.tau_m_s
    d = model.delay_s + extra_delay_s
    n_del = math.floor(d / T + 1e-12)
    delta = d - n_del * T
    e1, e2 = math.exp(-delta / tau), math.exp(-(T - delta) / tau)
    c1, c2 = tau * (1.0 - e1), tau * (1.0 - e2)
    rc = 1.0 / (2.0 * math.pi * spec.d_cutoff_hz)
    alpha = T / (rc + T)
    N = round(duration_s / T)
    hist = [0.0] * (n_del + 2)  # u_{k−n−1}, u_{k−n} at the end
    x = w = th = 0.0
    integ = dfilt = 0.0
    w_prev: float | None = None
    ts, ws, us = np.empty(N), np.empty(N), np.empty(N)
    for k in range(N):
        w_sp = rate_sp_rad_s if attitude_p is None else attitude_p * (rate_sp_rad_s - th)
        e = w_sp - w
        if w_prev is not None:
            dfilt += alpha * ((w - w_prev) / T - dfilt)
        w_prev = w
        u = gains.P * e + integ - gains.D * dfilt
        integ += gains.I * e * T
        ts[k], ws[k], us[k] = k * T, w, u
        hist.append(u)
        hist.pop(0)
        w1, w2 = hist[-2 - n_del], hist[-1 - n_del]
        d1 = x - w1
        area = delta * w1 + d1 * c1
        x = w1 + d1 * e1
        d2 = x - w2
        area += (T - delta) * w2 + d2 * c2
        x = w2 + d2 * e2
        w_new = w + b * area
        th += 0.5 * (w + w_new) * T
        w = w_new
    return ts, ws, us


__all__ = [
    "AXES",
    "PX4_NAMES",
    "AxisTune",
    "LoopMargins",
    "PidGains",
    "RateLoopSpec",
    "Tune",
    "attitude_loop_margins",
    "controller_response",
    "default_specs",
    "design_axis",
    "evaluate_axis",
    "margins_on_grid",
    "plant_response_d",
    "rate_loop_margins",
    "simulate_closed_loop",
    "tune",
]
