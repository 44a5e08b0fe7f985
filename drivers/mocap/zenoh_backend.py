"""Mocap backend ``"zenoh"``: rigid-body samples (payload v1) from Zenoh → NED poses.

Subscribes to ``aerograsp/mocap/v1/rigid_body/<name>`` for each configured body
(:mod:`drivers.mocap.payload`), published either by ``aerograsp natnet-relay`` next to Motive or by
the SITL OptiTrack emulator.

Threading: Zenoh calls back on its own thread. The callback only stamps the arrival time (the
service's clock), copies the bytes and hands them to the event loop with
``loop.call_soon_threadsafe``; decoding, validation and the frame transform run on the loop.

Per sample, on the loop:

1. decode strictly (bad length/magic/version/reserved bits, NaN/Inf, non-unit quaternion → counted
   in ``rejected[reason]`` and logged, rate-limited); a reported latency above
   ``gate.max_latency_s`` is ``"latency"``;
2. follow one stream per body (:mod:`drivers.mocap.gate`): a frame number not newer than the last
   accepted one is ``"out_of_order"``, one newer than Motive could have counted in the time its
   stamps say passed is ``"frame_jump"``; such samples become a candidate stream, followed (``counters
   ["stream_restarts"]``) only after a run of consistent samples while the old stream is silent;
3. map the capture time: ``LatencyMapper.map(t_transmit, latency, t_arrival)`` (bridge.core.
   clock_sync) gives the mid-exposure instant on the NUC clock — the sample's ``stamp.t_local``;
   ``stamp.t_source`` is the mid-exposure time on the mocap clock. Stamps far off the clock
   model are ``"clock_future"`` / ``"clock_past"`` and leave the mapper alone until a run of
   them confirms a real step; a capture older than ``max_latency_s`` at arrival is
   ``"too_old"``;
4. convert Motive → NED with the configured alignment (up axis from the payload's flag, which must
   match ``up_axis`` when that is configured) and move the pivot to O / T
   (:mod:`drivers.mocap.frames`); a position outside the NED workspace box is
   ``"outside_workspace"``, a move faster than ``max_speed_mps`` from the last accepted pose
   ``"too_fast"`` (a candidate too, as in 2);
5. store as ``latest(name)`` and push to a bounded newest-wins queue (oldest dropped and counted in
   ``dropped``) that ``next_pose()`` reads.

Tracking lost (flag bit 0 clear): counted in ``counters["invalid_tracking"]``; ``latest(name)``
then returns the last valid pose with ``tracking_valid=False`` (and its old stamp, so its age
grows); ``next_pose()`` never returns it. ``is_stale(name, now)`` says whether the newest valid
pose is older than ``stale_after_s``.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import logging
import math
import time
from collections import Counter, deque
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

import numpy as np

from bridge.clock import Clock, MonotonicClock, lockstep_of
from bridge.core.clock_sync import ClockSampleRejected, LatencyMapper, LatencyMapperConfig
from bridge.errors import ConfigError, InvalidInputError
from bridge.types import F64, RigidBodyPose, Stamp
from drivers.mocap import payload as pl
from drivers.mocap.base import MOCAP_STALE_S, Mocap, MocapSection
from drivers.mocap.frames import MotiveAlignment, RigidBodyMount, UpAxis, motive_to_ned
from drivers.mocap.gate import BodyGate, GateConfig
from drivers.registry import register

log = logging.getLogger(__name__)


def _mount(cfg: object) -> RigidBodyMount:
    if isinstance(cfg, RigidBodyMount):
        return cfg
    if cfg is None:
        return RigidBodyMount()
    if isinstance(cfg, Mapping):
        unknown = set(cfg) - {"r_po_B", "q_RB"}
        if unknown:
            raise ConfigError(f"mocap body keys {sorted(unknown)} unknown (r_po_B, q_RB)")
        try:
            return RigidBodyMount(
                np.asarray(cfg.get("r_po_B", (0.0, 0.0, 0.0)), dtype=float),
                None if cfg.get("q_RB") is None else np.asarray(cfg["q_RB"], dtype=float),
            )
        except (InvalidInputError, ValueError, TypeError) as e:
            raise ConfigError(f"mocap body mount: {e}") from None
    raise ConfigError(f"mocap body config {cfg!r} is not a table")


@dataclasses.dataclass(frozen=True, slots=True)
class _Parsed:
    """A payload decoded (or why not) and, for a valid pose, in NED: what needs no clock."""

    sample: pl.MocapSample | None
    error: pl.PayloadError | None = None
    up: UpAxis | None = None
    pose: tuple[F64, F64] | None = None  # (p_I [m], q_IB)
    pose_error: InvalidInputError | None = None


@register("mocap", "zenoh")
class ZenohMocap(Mocap):
    """See the module docstring. ``bodies`` maps rigid-body names to their mount
    (``{"r_po_B": [x, y, z], "q_RB": [w, x, y, z]}`` or a :class:`RigidBodyMount`), or is a list of
    names (no pivot offset)."""

    def __init__(
        self,
        bodies: Mapping[str, object] | Sequence[str],
        *,
        mode: str = "peer",
        connect: Iterable[str] = (),
        listen: Iterable[str] = (),
        session: Any = None,
        up_axis: str | None = None,
        yaw_align: float = 0.0,
        origin_I: Sequence[float] = (0.0, 0.0, 0.0),
        queue_size: int = 32,
        stale_after_s: float = MOCAP_STALE_S,
        clock: Clock | None = None,
        mapper: LatencyMapper | None = None,
        mapper_config: LatencyMapperConfig | None = None,
        zenoh_extra: Mapping[str, Any] | None = None,
        gate: GateConfig | None = None,
    ) -> None:
        super().__init__()
        items = bodies.items() if isinstance(bodies, Mapping) else ((n, None) for n in bodies)
        self._mounts: dict[str, RigidBodyMount] = {}
        for name, cfg in items:
            try:
                pl.key_for(name)
            except ValueError as e:
                raise ConfigError(str(e)) from None
            self._mounts[name] = _mount(cfg)
        if not self._mounts:
            raise ConfigError("mocap: no rigid bodies configured")
        if queue_size < 1:
            raise ConfigError("mocap queue_size must be >= 1")
        self._up_cfg = None if up_axis is None else UpAxis(up_axis.lower())
        try:
            self._align = {
                up: MotiveAlignment(up, float(yaw_align), np.asarray(origin_I, dtype=float))
                for up in UpAxis
            }
        except InvalidInputError as e:
            raise ConfigError(f"mocap alignment: {e}") from None
        self._mode, self._connect_eps, self._listen_eps = mode, list(connect), list(listen)
        self._zenoh_extra = dict(zenoh_extra or {})
        self._session = session
        self._owns_session = session is None
        self._subs: list[Any] = []
        self._clock: Clock = clock or MonotonicClock()
        self._lockstep = lockstep_of(self._clock)
        self._mapper = mapper or LatencyMapper(mapper_config)
        self.stale_after_s = stale_after_s
        self._queue_size = queue_size
        self._queue: asyncio.Queue[RigidBodyPose] | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._newest: dict[str, RigidBodyPose] = {}
        self._last_valid: dict[str, RigidBodyPose] = {}
        self.counters: Counter[str] = Counter()
        self.dropped = 0
        self.recent_age_s: deque[float] = deque(maxlen=1024)  # capture → arrival [s], newest last
        self._last_log = 0.0
        self._gate_cfg = gate or GateConfig()
        self._gates: dict[str, BodyGate] = {}

    @classmethod
    def from_config(
        cls,
        section: MocapSection,
        *,
        clock: Clock | None = None,
        session: Any = None,
        stale_after_s: float = MOCAP_STALE_S,
    ) -> ZenohMocap:
        """The backend from its config section (``[mocap]``); ``session``: an open Zenoh session
        to share (None: its own), ``stale_after_s``: the pose age that counts as stale (the
        service's ``failsafe.mocap_stale_s``)."""
        bodies = {
            section.vehicle_body: {"r_po_B": list(section.vehicle_pivot_B)},
            section.target_body: {"r_po_B": list(section.target_pivot_T)},
        }
        return cls(
            bodies, mode=section.mode, connect=section.connect, listen=section.listen,
            session=session, up_axis=section.up_axis,
            yaw_align=math.radians(section.yaw_offset_deg), clock=clock,
            stale_after_s=stale_after_s,
            gate=GateConfig(
                workspace_min_I=section.workspace_min_I, workspace_max_I=section.workspace_max_I,
                max_latency_s=section.max_latency_s, max_speed_mps=section.max_speed_mps,
            ),
        )  # fmt: skip

    # --- Mocap hooks ------------------------------------------------------------------------

    async def _connect(self) -> None:
        if self._subs:
            return
        self._loop = asyncio.get_running_loop()
        self._queue = asyncio.Queue(maxsize=self._queue_size)
        if self._session is None:
            from drivers.zenoh_session import open_session

            self._session = await self._loop.run_in_executor(
                None,
                lambda: open_session(
                    self._mode, self._listen_eps, self._connect_eps, self._zenoh_extra
                ),
            )
            self._owns_session = True
        for name in self._mounts:
            self._subs.append(
                self._session.declare_subscriber(pl.key_for(name), self._callback(name))
            )
            self._lockstep.open_channel(pl.key_for(name))

    async def _close(self) -> None:
        for name in self._mounts:
            self._lockstep.close_channel(pl.key_for(name))
        for s in self._subs:
            try:
                s.undeclare()
            except Exception:  # already gone with its session
                log.debug("undeclare failed", exc_info=True)
        self._subs.clear()
        if self._owns_session and self._session is not None:
            self._session.close()
            self._session = None

    async def _next_pose(self) -> RigidBodyPose:
        if self._queue is None:
            raise RuntimeError("mocap not connected")
        return await self._queue.get()

    def _latest(self, name: str) -> RigidBodyPose | None:
        return self._newest.get(name)

    # --- extras -----------------------------------------------------------------------------

    def is_stale(self, name: str, now: float | None = None) -> bool:
        """True if there is no valid pose of ``name`` newer than ``stale_after_s``."""
        p = self._last_valid.get(name)
        t = self._clock.now() if now is None else now
        return p is None or t - p.stamp.t_local > self.stale_after_s

    @property
    def mapper(self) -> LatencyMapper:
        return self._mapper

    # --- Zenoh thread → loop ----------------------------------------------------------------

    def _callback(self, name: str) -> Any:
        key = pl.key_for(name)
        stamp_here = not self._lockstep.active

        def cb(sample: Any) -> None:
            # Hardware: the arrival time is taken here, before the loop's latency. Lockstep: it
            # is the sim time the sample is handed over at (drivers.simclock).
            t_arrival = self._clock.now() if stamp_here else None
            raw = sample.payload.to_bytes()
            loop = self._loop
            if loop is None:
                return
            with contextlib.suppress(RuntimeError):  # loop closed during shutdown
                loop.call_soon_threadsafe(self._arrive, key, name, raw, t_arrival)

        return cb

    def _arrive(self, key: str, name: str, raw: bytes, t_arrival: float | None) -> None:
        # Decoding and the frame transform depend on the bytes alone: done on arrival, so in
        # lockstep they overlap the world's stepping; what depends on time waits for delivery.
        self._lockstep.deliver(key, self._take, name, raw, t_arrival, self._parse(name, raw))

    def _take(self, name: str, raw: bytes, t_arrival: float | None, parsed: _Parsed) -> None:
        self._ingest(name, raw, self._clock.now() if t_arrival is None else t_arrival, parsed)

    def _parse(self, name: str, raw: bytes) -> _Parsed:
        """The time-free part of taking a sample in: decode, up axis, pose in NED."""
        try:
            s = pl.decode(raw)
        except pl.PayloadError as e:
            return _Parsed(None, e)
        up = UpAxis.Z if s.z_up else UpAxis.Y
        if not s.tracking_valid or (self._up_cfg is not None and up is not self._up_cfg):
            return _Parsed(s, None, up)
        try:
            p_I, q_IB = motive_to_ned(
                s.position, s.quaternion_wxyz, self._align[up], self._mounts[name]
            )
        except InvalidInputError as e:
            return _Parsed(s, None, up, None, e)
        return _Parsed(s, None, up, (p_I, q_IB))

    def _count_restart(self, restart: bool, name: str, frame: int) -> None:
        if restart:
            self.counters["stream_restarts"] += 1
            log.warning("mocap %s: followed a new stream from frame %d (restart)", name, frame)

    def _reject(self, reason: str, name: str, detail: object = "") -> None:
        self.rejected[reason] = self.rejected.get(reason, 0) + 1
        now = time.monotonic()
        if now - self._last_log > 1.0:  # rate-limited: a broken publisher must not flood the log
            self._last_log = now
            log.warning(
                "mocap %s: rejected sample (%s) %s; totals %s", name, reason, detail, self.rejected
            )

    def _ingest(
        self, name: str, raw: bytes, t_arrival: float, parsed: _Parsed | None = None
    ) -> None:
        self.counters["received"] += 1
        if parsed is None:
            parsed = self._parse(name, raw)
        s, up = parsed.sample, parsed.up
        if s is None or up is None:
            e = parsed.error
            assert e is not None
            self._reject(e.reason, name, e)
            return
        if self._up_cfg is not None and up is not self._up_cfg:
            self._reject("up_axis_mismatch", name, up)
            return
        gate = self._gates.get(name)
        if gate is None:
            gate = self._gates[name] = BodyGate(self._gate_cfg)
        if s.latency > self._gate_cfg.max_latency_s:
            self._reject("latency", name, f"{s.latency:.3f} s")
            return
        restart = False
        why = gate.frame_problem(s.frame_number, s.t_transmit)
        if why is not None:
            clock_ok = self._mapper.agrees(s.t_transmit, t_arrival)
            restart = gate.offer(s.frame_number, s.t_transmit, t_arrival, clock_ok=clock_ok)
            if not restart:
                self._reject(why, name, f"frame {s.frame_number}")
                return
        try:
            t_local = self._mapper.map(s.t_transmit, s.latency, t_arrival)
        except ClockSampleRejected as e:
            self._reject(f"clock_{e.reason.value if e.reason else 'unsynchronised'}", name, e)
            return
        if t_arrival - t_local > self._gate_cfg.max_latency_s:
            self._reject("too_old", name, f"captured {t_arrival - t_local:.3f} s before arrival")
            return
        if not s.tracking_valid:
            self._count_restart(restart, name, s.frame_number)
            gate.accept(s.frame_number, s.t_transmit, t_arrival)
            self.recent_age_s.append(t_arrival - t_local)
            self.counters["invalid_tracking"] += 1
            prev = self._last_valid.get(name)
            if prev is not None:
                self._newest[name] = dataclasses.replace(prev, tracking_valid=False)
            return
        if parsed.pose is None:
            self._reject("bad_pose", name, parsed.pose_error)
            return
        p_I, q_IB = parsed.pose
        if not gate.in_workspace(p_I):
            self._reject("outside_workspace", name, np.round(p_I, 2).tolist())
            return
        why = None if restart else gate.motion_problem(p_I, t_local)
        if why is not None:
            restart = gate.offer(s.frame_number, s.t_transmit, t_arrival, p_I, t_local)
            if not restart:
                self._reject(why, name, np.round(p_I, 2).tolist())
                return
        self._count_restart(restart, name, s.frame_number)
        gate.accept(s.frame_number, s.t_transmit, t_arrival, p_I, t_local)
        self.recent_age_s.append(t_arrival - t_local)
        pose = RigidBodyPose(
            name=name,
            stamp=Stamp(t_source=s.t_exposure, t_local=t_local),
            p_I=p_I,
            q_IB=q_IB,
            tracking_valid=True,
            mean_marker_error=s.mean_marker_error,
            frame_number=s.frame_number,
        )
        self.counters["accepted"] += 1
        self._newest[name] = pose
        self._last_valid[name] = pose
        q = self._queue
        if q is not None:
            if q.full():  # newest wins: a slow consumer sees fresh poses, not a backlog
                q.get_nowait()
                self.dropped += 1
            q.put_nowait(pose)
