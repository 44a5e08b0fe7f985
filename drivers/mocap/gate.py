"""Which mocap samples belong to the stream being followed: one :class:`BodyGate` per rigid body.

Sans-IO and clock-free (times come in as arguments). A sample continues the followed stream
when its frame number is newer than the last accepted one but no newer than Motive could have
counted in the time its own stamps say passed (``max_frame_rate_hz`` × the transmit-time gap,
plus ``frame_slack``; the clock mapper checks those stamps against arrival), and its position
is no farther from the last accepted one than ``max_speed_mps`` allows. Anything else — a frame
number that jumps ahead or falls behind (another publisher, a replay, or a restarted Motive), a
position jump — is rejected and becomes a *candidate* stream. A candidate is believed (a stream
restart) only once it has ``confirm_samples`` samples consistent with each other by the same
rules, while the followed stream has been silent for ``silence_s`` — or, when the candidate's
stamps do not fit the clock model (a replay, or a Motive that restarted its clock too), for
``restart_silence_s``: a foreign or replayed stream interleaved with the live one never takes
over, a real Motive restart does.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from bridge.types import F64


@dataclass(frozen=True)
class GateConfig:
    """Plausibility bounds; the bridge config's ``[mocap]`` section sets the first four."""

    workspace_min_I: tuple[float, float, float] = (-20.0, -20.0, -10.0)  # NED box [m]
    workspace_max_I: tuple[float, float, float] = (20.0, 20.0, 2.0)
    max_latency_s: float = 0.5  # reported latency, and capture → arrival age [s]
    max_speed_mps: float = 15.0  # between consecutive samples of one body [m/s]
    max_frame_rate_hz: float = 1000.0  # the fastest OptiTrack cameras
    frame_slack: int = 30  # frames of reordering/jitter allowed on top of the rate bound
    position_slack_m: float = 0.05  # marker noise and re-fits on top of the speed bound
    confirm_samples: int = 10
    silence_s: float = 0.25
    restart_silence_s: float = 2.0


@dataclass
class _Point:
    frame: int
    t_tx: float  # [s] transmit time on the mocap clock
    t_arrival: float  # [s] NUC clock
    p_I: F64 | None = None  # [m] NED, once known
    t_local: float = math.nan  # [s] capture time on the NUC clock, once known


class BodyGate:
    def __init__(self, cfg: GateConfig | None = None) -> None:
        self.cfg = cfg or GateConfig()
        self._last: _Point | None = None  # the followed stream's newest accepted sample
        self._cand: _Point | None = None  # the newest sample of the candidate stream
        self._cand_n = 0
        self._cand_clock_ok = True  # every sample of the candidate fit the clock model
        self._lo = tuple(float(c) for c in self.cfg.workspace_min_I)
        self._hi = tuple(float(c) for c in self.cfg.workspace_max_I)

    # -- the rules ---------------------------------------------------------------------------
    def _frame_follows(self, prev: _Point, frame: int, t_tx: float) -> bool:
        c = self.cfg
        dt = max(t_tx - prev.t_tx, 0.0)
        return prev.frame < frame <= prev.frame + c.frame_slack + c.max_frame_rate_hz * dt

    def _moves_plausibly(self, prev: _Point, p_I: F64, t_local: float) -> bool:
        if prev.p_I is None or not math.isfinite(prev.t_local):
            return True
        # Equal capture times happen (arrivals on a stepped clock); ordering is the frame's job.
        dt = max(t_local - prev.t_local, 0.0)
        c = self.cfg
        return (
            math.dist(p_I.tolist(), prev.p_I.tolist()) <= c.max_speed_mps * dt + c.position_slack_m
        )

    # -- the checks, in the order the backend runs them --------------------------------------
    def frame_problem(self, frame: int, t_tx: float) -> str | None:
        """None if ``frame`` continues the followed stream, else "out_of_order" (not newer) or
        "frame_jump" (newer than Motive could have counted)."""
        last = self._last
        if last is None or self._frame_follows(last, frame, t_tx):
            return None
        return "out_of_order" if frame <= last.frame else "frame_jump"

    def in_workspace(self, p_I: F64) -> bool:
        x, y, z = (float(c) for c in p_I.tolist())
        (x0, y0, z0), (x1, y1, z1) = self._lo, self._hi
        return x0 <= x <= x1 and y0 <= y <= y1 and z0 <= z <= z1

    def motion_problem(self, p_I: F64, t_local: float) -> str | None:
        """None if the move from the last accepted pose is plausible, else "too_fast"."""
        last = self._last
        if last is None or last.p_I is None or self._moves_plausibly(last, p_I, t_local):
            return None
        return "too_fast"

    def offer(
        self,
        frame: int,
        t_tx: float,
        t_arrival: float,
        p_I: F64 | None = None,
        t_local: float = math.nan,
        clock_ok: bool = True,
    ) -> bool:
        """Add a rejected sample to the candidate stream (``clock_ok``: its stamps fit the clock
        model); True once the candidate is believed (then the caller treats the sample as
        accepted, as a stream restart)."""
        pt = _Point(frame, t_tx, t_arrival, None if p_I is None else p_I.copy(), t_local)
        cand = self._cand
        follows = cand is not None and self._frame_follows(cand, frame, t_tx)
        if follows and cand is not None and p_I is not None and math.isfinite(t_local):
            follows = self._moves_plausibly(cand, p_I, t_local)
        self._cand_n = self._cand_n + 1 if follows else 1
        self._cand_clock_ok = clock_ok and (self._cand_clock_ok if follows else True)
        if cand is not None and follows and pt.p_I is None:
            pt.p_I, pt.t_local = cand.p_I, cand.t_local  # keep the last position it showed
        self._cand = pt
        c = self.cfg
        need = c.silence_s if self._cand_clock_ok else c.restart_silence_s
        silent = self._last is None or t_arrival - self._last.t_arrival >= need
        return self._cand_n >= c.confirm_samples and silent

    def accept(
        self,
        frame: int,
        t_tx: float,
        t_arrival: float,
        p_I: F64 | None = None,
        t_local: float = math.nan,
    ) -> None:
        """The sample is the followed stream's newest (poses only when tracking was valid)."""
        prev = self._last
        keep_p = prev is not None and p_I is None
        self._last = _Point(
            frame,
            t_tx,
            t_arrival,
            prev.p_I if keep_p and prev is not None else (None if p_I is None else p_I.copy()),
            prev.t_local if keep_p and prev is not None else t_local,
        )
        self._cand, self._cand_n = None, 0
