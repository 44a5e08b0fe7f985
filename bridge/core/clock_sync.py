"""Map a source clock onto the NUC's monotonic clock (docs/conventions.md, Time and clocks).

Two estimators, both pure (every local time comes in as an argument, seconds on the NUC clock):

* :class:`TimesyncEstimator` — MAVLink ``TIMESYNC`` with the flight controller, in the manner of
  PX4/MAVROS: we send ``tc1 = 0, ts1 = t_local`` [ns]; the FC answers ``tc1 = t_remote``,
  ``ts1`` echoed. With a symmetric link the remote stamp is taken at the midpoint of the round trip,
  so one sample of the offset ``θ = t_local − t_remote`` is ``(ts1 + t_now)/2 − tc1``. Samples with
  a long round trip are gated out (their asymmetry is unbounded), the rest feed an alpha-beta
  filter on offset and drift with large gains while converging, and the filter restarts on a jump
  (FC reboot, clock step).

* :class:`LatencyMapper` — OptiTrack Motive. A frame carries its transmit time on the mocap clock
  and the latency mid-exposure → transmit (both ends on the mocap clock, so the latency needs no
  sync). ``t_arrival − t_transmit = θ + d`` with the network delay ``d ≥ 0``: the offset is the
  *lower envelope* of those differences (a window of per-bin minima, a line fitted through them for
  the drift and shifted down to support them all), not their mean, which jitter would bias late.

Drift is part of both models: ``θ(t) = θ_ref + drift · (t_local − t_ref)``.
"""

from __future__ import annotations

import enum
import math
from collections import Counter, deque
from dataclasses import dataclass

from bridge.errors import InvalidInputError

NS = 1e-9


class SyncReject(enum.Enum):
    NON_FINITE = "non_finite"
    NOT_OURS = "not_ours"  # a TIMESYNC answer to a request we did not send (another node's)
    NEGATIVE_RTT = "negative_rtt"
    RTT_TOO_HIGH = "rtt_too_high"
    OUTLIER = "outlier"  # far from the filtered offset, but not (yet) a confirmed jump
    TIME_BACKWARDS = "time_backwards"
    FUTURE = "future"  # stamped far later than the clock model allows, not (yet) a confirmed step
    PAST = "past"  # stamped far earlier than the clock model allows, not (yet) a confirmed step


class ClockSampleRejected(InvalidInputError):
    """A clock sample the mapper cannot use (``reason``), or a query before the first sample."""

    def __init__(self, reason: SyncReject | None, detail: str = "") -> None:
        super().__init__(f"{reason.value if reason else 'not_synchronised'}: {detail}")
        self.reason = reason


@dataclass(frozen=True, slots=True)
class SyncResult:
    accepted: bool
    reason: SyncReject | None = None
    rtt_s: float = math.nan
    offset_s: float = math.nan  # the raw sample θ = t_local − t_remote
    reset: bool = False  # the filter restarted on this sample

    def __bool__(self) -> bool:
        return self.accepted


def _fin(*xs: float) -> bool:
    return all(math.isfinite(x) for x in xs)


# --- MAVLink TIMESYNC ---------------------------------------------------------------------------


@dataclass(frozen=True)
class TimesyncConfig:
    """Gains and gates. PX4's mavlink timesync uses a 10 ms RTT gate, a 100 ms deviation gate and
    a reset after 5 consecutive deviations; its gains suit 1 Hz exchanges over long runs, ours are
    larger for the 10 Hz exchange the bridge runs (time constant ≈ 5 s after convergence)."""

    max_rtt_s: float = 0.010
    rtt_rel_gate: float = 2.0  # also gate RTT above rtt_rel_gate × the recent minimum …
    rtt_abs_margin_s: float = 0.001  # … plus this margin (jitter of a quiet link)
    rtt_window: int = 32
    alpha_initial: float = 0.3
    alpha_final: float = 0.02
    convergence_samples: int = 50
    max_deviation_s: float = 0.100
    reset_after_deviations: int = 5
    pending_requests: int = 16


class TimesyncEstimator:
    """Offset and drift of the FC clock against the NUC clock from TIMESYNC round trips."""

    def __init__(self, config: TimesyncConfig | None = None) -> None:
        self.cfg = config or TimesyncConfig()
        self.rejections: Counter[SyncReject] = Counter()
        self.resets = 0
        self.rtt_s = math.nan
        self._pending: deque[int] = deque(maxlen=self.cfg.pending_requests)
        self._rtts: deque[float] = deque(maxlen=self.cfg.rtt_window)
        self._restart()

    def _restart(self) -> None:
        self._n = 0
        self._theta = math.nan
        self._drift = 0.0
        self._t_ref = math.nan
        self._high_dev = 0
        self._last_tc1 = -1

    # --- wire side (the driver packs/unpacks the MAVLink message) -------------------------------

    def request(self, t_local_s: float) -> tuple[int, int]:
        """(tc1, ts1) [ns] of a TIMESYNC request to send now."""
        ts1 = round(t_local_s / NS)
        self._pending.append(ts1)
        return 0, ts1

    @staticmethod
    def reply(ts1_ns: int, t_local_s: float) -> tuple[int, int]:
        """(tc1, ts1) answering a request from the FC (``tc1 == 0`` on the wire)."""
        return round(t_local_s / NS), int(ts1_ns)

    def on_response(self, tc1_ns: int, ts1_ns: int, t_local_s: float) -> SyncResult:
        """Fuse the answer (``tc1`` remote stamp, ``ts1`` our echoed stamp, both ns) that arrived
        at ``t_local_s``."""
        if not _fin(t_local_s):
            return self._reject(SyncReject.NON_FINITE)
        ts1, tc1 = int(ts1_ns), int(tc1_ns)
        if ts1 not in self._pending:
            return self._reject(SyncReject.NOT_OURS)
        self._pending.remove(ts1)
        return self._fuse(ts1 * NS, tc1, t_local_s)

    def update(self, t_tx_local_s: float, t_remote_s: float, t_rx_local_s: float) -> bool:
        """Fuse one round trip already matched by the caller: request sent at ``t_tx_local_s``,
        remote stamp ``t_remote_s``, answer received at ``t_rx_local_s`` (all [s]). Same filter as
        :meth:`on_response`; the interface of the vehicle drivers' ``timesync`` object."""
        if not _fin(t_tx_local_s, t_remote_s, t_rx_local_s):
            return self._reject(SyncReject.NON_FINITE).accepted
        return self._fuse(t_tx_local_s, round(t_remote_s / NS), t_rx_local_s).accepted

    def _fuse(self, t_sent: float, tc1: int, t_local_s: float) -> SyncResult:
        rtt = t_local_s - t_sent
        self.rtt_s = rtt
        if rtt < 0:
            return self._reject(SyncReject.NEGATIVE_RTT, rtt)
        self._rtts.append(rtt)
        rtt_floor = min(self._rtts)
        gate = min(
            self.cfg.max_rtt_s,
            max(self.cfg.rtt_rel_gate * rtt_floor, rtt_floor + self.cfg.rtt_abs_margin_s),
        )
        if rtt > gate:
            return self._reject(SyncReject.RTT_TOO_HIGH, rtt)
        t_mid = 0.5 * (t_sent + t_local_s)
        z = t_mid - tc1 * NS
        remote_went_back = tc1 < self._last_tc1  # the FC rebooted
        self._last_tc1 = tc1
        if self._n == 0 or remote_went_back:
            res = self._start(z, t_mid, rtt, reset=remote_went_back)
            self._last_tc1 = tc1
            return res
        dt = t_mid - self._t_ref
        e = z - (self._theta + self._drift * dt)
        if abs(e) > self.cfg.max_deviation_s:
            self._high_dev += 1
            if self._high_dev >= self.cfg.reset_after_deviations:
                res = self._start(z, t_mid, rtt, reset=True)
                self._last_tc1 = tc1
                return res
            return self._reject(SyncReject.OUTLIER, rtt, z)
        self._high_dev = 0
        a = self._alpha()
        b = a * a / (2.0 - a)  # alpha-beta filter, critically damped pair
        self._theta += self._drift * dt + a * e
        if dt > 1e-3:
            self._drift += b * e / dt
        self._t_ref = t_mid
        self._n += 1
        return SyncResult(True, None, rtt, z)

    # --- mapping ------------------------------------------------------------------------------

    @property
    def synchronised(self) -> bool:
        return self._n > 0

    synced = synchronised  # the vehicle drivers' name

    @property
    def converged(self) -> bool:
        return self._n >= self.cfg.convergence_samples

    @property
    def offset_s(self) -> float:
        """θ = t_local − t_remote at the last accepted sample [s] (NaN before the first)."""
        return self._theta

    @property
    def drift(self) -> float:
        """dθ/dt_local [s/s] (×1e6 for ppm)."""
        return self._drift

    def to_local(self, t_remote_s: float) -> float:
        """A remote (FC) time [s] on the NUC clock."""
        self._need()
        return (t_remote_s + self._theta - self._drift * self._t_ref) / (1.0 - self._drift)

    def to_remote(self, t_local_s: float) -> float:
        """A NUC time [s] on the remote (FC) clock."""
        self._need()
        return t_local_s - self._theta - self._drift * (t_local_s - self._t_ref)

    def reset(self) -> None:
        self.resets += 1
        self._restart()
        self._rtts.clear()
        self._pending.clear()

    # --- internals ------------------------------------------------------------------------------

    def _need(self) -> None:
        if self._n == 0:
            raise ClockSampleRejected(None, "no TIMESYNC sample yet")

    def _alpha(self) -> float:
        c = self.cfg
        f = min(1.0, self._n / c.convergence_samples)
        return c.alpha_initial + f * (c.alpha_final - c.alpha_initial)

    def _start(self, z: float, t: float, rtt: float, *, reset: bool) -> SyncResult:
        keep_drift = self._drift if reset else 0.0  # the oscillator did not change
        if reset:
            self.resets += 1
        self._restart()
        self._theta, self._t_ref, self._n, self._drift = z, t, 1, keep_drift
        return SyncResult(True, None, rtt, z, reset)

    def _reject(self, reason: SyncReject, rtt: float = math.nan, z: float = math.nan) -> SyncResult:
        self.rejections[reason] += 1
        return SyncResult(False, reason, rtt, z)


# --- mocap latency fields -------------------------------------------------------------------------


@dataclass(frozen=True)
class LatencyMapperConfig:
    window_s: float = 10.0  # lower-envelope window (drift fit span)
    bin_s: float = 0.5  # one minimum per bin
    min_bins_for_drift: int = 4
    # A sample below the envelope by more than this is impossible with d ≥ 0: the offset fell.
    jump_down_tol_s: float = 0.002
    # Every sample above the envelope by more than this for jump_confirm_s: the offset rose.
    jump_up_tol_s: float = 0.005
    jump_confirm_s: float = 0.3
    # A step larger than these is believed only after jump_confirm_s and jump_confirm_samples of
    # samples that agree with each other within step_agree_s; until then each such sample is
    # rejected (FUTURE / PAST) and leaves the envelope alone. Below them a step down re-seeds at
    # once (the envelope learned a lower network delay) and one up is mapped on the old envelope.
    future_tol_s: float = 0.05
    past_tol_s: float = 0.5
    # For this long after the first frame every step down re-seeds at once: the first frames'
    # network delays (a session starting up) may sit far above the true envelope.
    startup_s: float = 2.0
    jump_confirm_samples: int = 10
    step_agree_s: float = 0.05
    # The smallest network delay (subtracted: the envelope sits at θ + d_min). 0 on a LAN.
    min_network_delay_s: float = 0.0


class LatencyMapper:
    """Mocap frame times → capture (mid-exposure) time on the NUC clock."""

    def __init__(self, config: LatencyMapperConfig | None = None) -> None:
        self.cfg = config or LatencyMapperConfig()
        self.rejections: Counter[SyncReject] = Counter()
        self.resets = 0
        self._t_first = math.nan  # arrival of the first frame ever [s]
        self._prev_model: tuple[float, float, float] | None = None  # (a, b, t_ref) before a step
        self._restart()

    def _restart(self) -> None:
        self._bins: deque[tuple[int, float, float]] = deque()  # (bin index, t_local, y_min)
        self._slope_stale = True  # the completed bins changed: refit the drift
        self._a = math.nan  # envelope θ at t_ref
        self._b = 0.0  # drift [s/s]
        self._t_ref = 0.0
        self._last_arrival = -math.inf
        self._above_since = math.nan
        self._above: list[tuple[float, float]] = []  # samples of a streak above the envelope
        self._below: list[tuple[float, float]] = []  # a streak of samples far below it

    @property
    def synchronised(self) -> bool:
        return math.isfinite(self._a)

    @property
    def drift(self) -> float:
        return self._b

    def offset_at(self, t_local_s: float) -> float:
        """Envelope θ = t_local − t_mocap at NUC time ``t_local_s`` [s]."""
        if not self.synchronised:
            raise ClockSampleRejected(None, "no mocap frame yet")
        return self._a + self._b * (t_local_s - self._t_ref) - self.cfg.min_network_delay_s

    def to_local(self, t_remote_s: float) -> float:
        """A mocap time [s] on the NUC clock."""
        guess = t_remote_s + self.offset_at(self._t_ref)
        return t_remote_s + self.offset_at(guess)

    def agrees(self, t_transmit_remote_s: float, t_arrival_local_s: float) -> bool:
        """Whether a frame's stamps fit the current clock model within ``future_tol_s`` /
        ``past_tol_s`` (True before the first frame). Changes nothing."""
        if not _fin(t_transmit_remote_s, t_arrival_local_s):
            return False
        if not self.synchronised:
            return True
        c = self.cfg
        y = t_arrival_local_s - t_transmit_remote_s
        env = self._a + self._b * (t_arrival_local_s - self._t_ref)
        return env - c.future_tol_s <= y <= env + c.past_tol_s

    def observe(self, t_transmit_remote_s: float, t_arrival_local_s: float) -> bool:
        """Add one frame's (transmit time on the mocap clock, arrival on the NUC clock). Returns
        True if the envelope restarted (a clock step). Raises :class:`ClockSampleRejected`."""
        if not _fin(t_transmit_remote_s, t_arrival_local_s):
            self.rejections[SyncReject.NON_FINITE] += 1
            raise ClockSampleRejected(SyncReject.NON_FINITE)
        if t_arrival_local_s < self._last_arrival:
            self.rejections[SyncReject.TIME_BACKWARDS] += 1
            raise ClockSampleRejected(
                SyncReject.TIME_BACKWARDS, f"{t_arrival_local_s} < {self._last_arrival}"
            )
        self._last_arrival = t_arrival_local_s
        t, y = t_arrival_local_s, t_arrival_local_s - t_transmit_remote_s
        c = self.cfg
        if not math.isfinite(self._t_first):
            self._t_first = t
        if self.synchronised:
            env = self._a + self._b * (t - self._t_ref)
            if y < env - c.future_tol_s and t - self._t_first >= c.startup_s:
                self._above.clear()
                if self._fits_previous(t, y):
                    # back on the model before the last step up (delays that looked like a
                    # step are over): known good, believed at once
                    self._jump(t, y)
                    return True
                if self._confirmed(self._below, t, y):
                    self._jump(*min(self._below, key=lambda s: s[1]))
                    return True
                return self._refuse(SyncReject.FUTURE, y - env)
            self._below.clear()
            if y < env - c.jump_down_tol_s:
                self._jump(t, y)
                return True
            if y > env + c.jump_up_tol_s:
                if not self._above:
                    self._above_since = t
                self._above.append((t, y))
                if t - self._above_since >= c.jump_confirm_s and (
                    y <= env + c.past_tol_s or self._agreeing(self._above)
                ):
                    # Seed from the second half of the streak only: a frame sent before the step
                    # and delayed by about the step size would fake a too-low envelope.
                    t_half = self._above_since + 0.5 * c.jump_confirm_s
                    self._jump(*min((s for s in self._above if s[0] >= t_half), key=lambda s: s[1]))
                    return True
                if y > env + c.past_tol_s:
                    return self._refuse(SyncReject.PAST, y - env)
            else:
                self._above.clear()
        self._add(t, y)
        return False

    def _fits_previous(self, t: float, y: float) -> bool:
        if self._prev_model is None:
            return False
        a, b, t_ref = self._prev_model
        return abs(y - (a + b * (t - t_ref))) <= self.cfg.future_tol_s

    def _confirmed(self, streak: list[tuple[float, float]], t: float, y: float) -> bool:
        """Add (t, y) to a streak of far-off samples that must agree with each other; True once
        it is long enough, in time and in samples, to be a real clock step."""
        c = self.cfg
        if streak and abs(y - streak[0][1]) > c.step_agree_s:
            streak.clear()  # not the same step: start over from this sample
        streak.append((t, y))
        return len(streak) >= c.jump_confirm_samples and t - streak[0][0] >= c.jump_confirm_s

    def _agreeing(self, streak: list[tuple[float, float]]) -> bool:
        c = self.cfg
        ys = [y for _, y in streak]
        return len(ys) >= c.jump_confirm_samples and max(ys) - min(ys) <= c.step_agree_s

    def _refuse(self, reason: SyncReject, dy: float) -> bool:
        self.rejections[reason] += 1
        raise ClockSampleRejected(reason, f"{dy:+.3f} s off the clock model")

    def map(self, t_transmit_remote_s: float, latency_s: float, t_arrival_local_s: float) -> float:
        """Capture (mid-exposure) time of a frame on the NUC clock [s]: observe the frame, then map
        ``t_transmit − latency``. Never later than ``t_arrival − latency``."""
        if not _fin(latency_s) or latency_s < 0:
            self.rejections[SyncReject.NON_FINITE] += 1
            raise ClockSampleRejected(SyncReject.NON_FINITE, f"latency {latency_s!r}")
        self.observe(t_transmit_remote_s, t_arrival_local_s)
        t_cap = self.to_local(t_transmit_remote_s - latency_s)
        return min(t_cap, t_arrival_local_s - latency_s)

    def reset(self) -> None:
        self.resets += 1
        self._restart()

    # --- internals ------------------------------------------------------------------------------

    def _jump(self, t: float, y: float) -> None:
        last = self._last_arrival
        if self.synchronised:
            self._prev_model = (self._a, self._b, self._t_ref)
        self.reset()
        self._last_arrival = last
        self._add(t, y)

    def _add(self, t: float, y: float) -> None:
        c = self.cfg
        k = math.floor(t / c.bin_s)
        if self._bins and self._bins[-1][0] == k:
            if y < self._bins[-1][2]:
                self._bins[-1] = (k, t, y)
        else:
            self._bins.append((k, t, y))
            self._slope_stale = True
        while self._bins and self._bins[0][0] <= k - round(c.window_s / c.bin_s):
            self._bins.popleft()
            self._slope_stale = True
        self._fit()

    def _fit(self) -> None:
        bins = self._bins
        t_ref = bins[-1][1]
        # The slope depends only on the completed bins: refit it when they change (once per
        # bin), not on every frame.
        b = self._b if not self._slope_stale and math.isfinite(self._b) else self._slope()
        self._slope_stale = False
        a = min(y - b * (t - t_ref) for _, t, y in bins)
        self._a, self._b, self._t_ref = a, b, t_ref

    def _slope(self) -> float:
        """Least-squares slope (the drift) through the completed bins' minima; 0 with too few."""
        done = list(self._bins)[:-1]  # the current bin's minimum is still poor: no vote
        if len(done) < self.cfg.min_bins_for_drift:
            return 0.0
        n = len(done)
        mt = sum(t for _, t, _ in done) / n
        my = sum(y for _, _, y in done) / n
        stt = sum((t - mt) ** 2 for _, t, _ in done)
        return sum((t - mt) * (y - my) for _, t, y in done) / stt if stt > 0 else 0.0
