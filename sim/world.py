"""The SITL world: one clock, one loop, every simulated device (``aerograsp world``).

Per physics step (``dt`` = 1 ms of sim time), in this order::

    servos   (servo_rate_hz)  poll the pty, integrate the servo models; arm q, q̇, q̈ → FDM point
                              masses and recoil; gripper capture / release; joint load torques
    FC       (fc_rate_hz)     poll MAVLink, step the FC on the FDM truth → motor commands
    FDM      (1/dt)           JSBSim step with the motor commands (+ pull-out force, wind)
    target   (1/dt)           carrier path, or carried by the gripper once grasped
    mocap    (1/dt)           the OptiTrack emulator samples at its own rate and latency
    clock                     sim time published on Zenoh; real-time pacing or lockstep wait

Parts that are disabled in the config or whose package is missing are left out (``parts`` says
which ran); the world still runs with the rest.

Grasp: while the gripper closes, the world checks with the true joint angles (arm FK) and the true
FDM pose whether the cylinder is inside the closing gap (:meth:`sim.target.GroundTarget.
gripper_encloses` at the current opening) and, when the fingers reach its diameter, still within
``CENTERING_SLACK_M`` of the gap's middle (the fingers centre it). Then the fingers stall on it, the cylinder joins
the FDM as a payload point mass riding with Σ_E, and the holder resists the pull-out
(:class:`sim.target.PullOutModel`, along z_T, plus a saturated lateral spring) until it is free.
Opening the gripper wider than the cylinder releases it (it stays where it was let go).

Fault injection (:mod:`sim.faults`): the world subscribes to ``aerograsp/sim/fault`` (endpoints
``"fault_key"``) for small UTF-8 JSON commands and takes scripted ones from ``--fault T:NAME[=ARG]``
(repeatable, ``T`` in sim seconds); each is applied at the start of the next step and announced on
``aerograsp/sim/fault/applied`` (``"fault_applied_key"``) and on stdout::

    {"fault": "mocap_off"} / "mocap_on"        the mocap emulator stops / resumes sampling
    {"fault": "fc_link_off"} / "fc_link_on"    the FC neither reads nor sends MAVLink; it keeps
                                               flying on its own failsafes (offboard loss, …)
    {"fault": "battery_low"[, "remaining": x]} the FC's battery drops to x (default: between
                                               BAT_EMERGEN_THR and BAT_CRIT_THR, so COM_LOW_BAT_ACT
                                               makes the FC leave OFFBOARD)
    {"fault": "rc_override"} / "rc_release"    the pilot flips the RC mode switch
    {"fault": "servo_silent", "id": i}         Dynamixel i stops answering (still obeys writes)
    {"fault": "servo_ok"[, "id": i]}           muted servos answer again
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import signal
import sys
import time
from collections.abc import Iterator, Mapping, Sequence
from typing import Any

import numpy as np

from bridge.core.frames import quat_to_rot, rot_to_quat
from bridge.core.params import CARRIER_SPEED_CEILING_MPS, CARRIERS, HexParams, TargetParams
from bridge.types import F64
from drivers.vehicle.mavlink_link import LOCKSTEP_CHANNEL as MAVLINK_CHANNEL
from sim.clock import SimClock
from sim.faults import (
    FAULT_APPLIED_KEY,
    FAULT_KEY,
    FAULTS,
    Fault,
    FaultError,
    FaultInbox,
    parse_scripted,
)
from sim.fdm import HexFDM, TruthState, WindConfig, WindModel
from sim.fdm.hexfdm import floor_start_I
from sim.scenario import (
    FC_GAIN_SETS,
    SCENARIOS,
    ClockConfig,
    WorldConfig,
    scenario_path,
    vehicle_start_offset,
)
from sim.target import TargetPath

# How far off the gap's middle the closing fingers still pull the cylinder in [m, on the opening].
CENTERING_SLACK_M = 0.02


def _gravity_B(q_IB: F64, g: float) -> F64:
    """R_IBᵀ (0, 0, g): gravity in Σ_B [m/s²] (the third row of R_IB, scaled)."""
    return np.asarray(g * quat_to_rot(q_IB)[2], dtype=np.float64)


class _Poses(Mapping[str, tuple[Any, Any]]):
    """The true poses the mocap emulator samples (``"hex"``: O in Σ_I and q_IB; ``"target"``:
    T and q_IT), read from the world when the emulator asks (it does only at an exposure)."""

    def __init__(self, world: World) -> None:
        self._w = world

    def _names(self) -> list[str]:
        return ["hex", "target"] if self._w.target is not None else ["hex"]

    def __getitem__(self, name: str) -> tuple[Any, Any]:
        w = self._w
        if name == "hex":
            tr = w.truth
            return tr.p_I, tr.q_IB
        if name == "target" and w.target is not None:
            return tuple(w.target.pose())
        raise KeyError(name)

    def __iter__(self) -> Iterator[str]:
        return iter(self._names())

    def __len__(self) -> int:
        return len(self._names())


class World:
    """In-process world: ``World(config).start()``, then :meth:`step` / :meth:`run_for`, then
    :meth:`stop`. Not thread-safe: one thread drives it."""

    def __init__(
        self,
        config: WorldConfig | None = None,
        faults: Sequence[tuple[float, Fault]] = (),
    ) -> None:
        self.config = config or WorldConfig()
        self.config.validate()
        self.parts: dict[str, bool] = {}
        self.missing: dict[str, str] = {}  # part → why it is left out
        self.session: Any = None
        self.zenoh_listen: tuple[str, ...] = ()
        self.fdm: HexFDM | None = None
        self.fc: Any = None
        self.chain: Any = None
        self.arm: Any = None
        self.emu: Any = None
        self.target: Any = None
        self.clock: SimClock | None = None
        self.u = np.zeros(6)
        self._truth: TruthState | None = None
        self._poses = _Poses(self)
        # grasp state
        self.captured = False
        self._attempt_logged = False
        self.pulled_out = False
        self.released = False
        self.capture_t: float | None = None
        self._r_T_E: F64 | None = None  # cylinder centre in Σ_E at capture
        self._R_ET: F64 | None = None  # Σ_T → Σ_E at capture
        self._holder_p_I: F64 | None = None
        self._s_prev = 0.0
        self._opening_prev = math.inf
        self._inside = False
        self._tau_load = np.zeros(7)
        self._pull_out = dataclasses.replace(self.config.pull_out)  # it keeps state
        self._started = False
        self._k = 0
        c = self.config
        self._every_fc = max(1, round(1.0 / (c.fc_rate_hz * c.dt)))
        self._every_servo = max(1, round(1.0 / (c.servo_rate_hz * c.dt)))
        self._every_arm = max(1, round(1.0 / (c.arm_rate_hz * c.dt)))
        self._v_full = c.hex.battery_cells * 4.2
        # fault injection (sim.faults): scripted (sim time) and live (Zenoh, any thread)
        self.faults = FaultInbox(
            list(faults), on_reject=lambda why: print(f"world: fault rejected: {why}", flush=True)
        )
        self.faults_applied: list[tuple[float, Fault]] = []
        self.mocap_off = False
        self.fc_link_off = False
        self.muted_servos: set[int] = set()
        self._fault_sub: Any = None
        self._mute_installed = False

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> World:
        if self._started:
            return self
        c = self.config
        if c.with_zenoh:
            from drivers.zenoh_session import LOCKSTEP_EXTRA, free_tcp_endpoint, open_session

            # "tcp/HOST:0" → a concrete free port, so the printed endpoint is usable.
            listen = [
                free_tcp_endpoint(ep[4:].rsplit(":", 1)[0])
                if ep.startswith("tcp/") and ep.endswith(":0")
                else ep
                for ep in c.zenoh_listen
            ]
            self.zenoh_listen = tuple(listen)
            self.session = open_session(
                "peer",
                listen=listen,
                connect=list(c.zenoh_connect),
                extra=LOCKSTEP_EXTRA if c.clock.lockstep else None,
            )
            inbox = self.faults
            self._fault_sub = self.session.declare_subscriber(
                FAULT_KEY, lambda sample: inbox.put_payload(bytes(sample.payload.to_bytes()))
            )
        self.parts["zenoh"] = self.session is not None
        self.clock = SimClock(
            dt=c.dt,
            mode="lockstep" if c.clock.lockstep else "realtime",
            rate=c.clock.rate,
            session=self.session,
            publish_period_s=c.clock.publish_period_s,
            max_gap_s=c.clock.max_gap_s,
            wait_for_follower=c.clock.wait_for_follower,
            ack_timeout_s=c.clock.ack_timeout_s,
        )
        if c.with_arm:
            try:
                from bridge.core.arm_model import ArmModel

                self.arm = ArmModel.load(hex_params=c.hex)
            except ImportError as e:
                self.missing["arm"] = f"bridge.core.arm_model not importable: {e}"
        self.parts["arm"] = self.arm is not None
        try:  # one local origin for everyone: the FC reports it as HOME_POSITION
            from sim.fc.fc import ORIGIN_LAT_DEG, ORIGIN_LON_DEG

            origin = (float(ORIGIN_LAT_DEG), float(ORIGIN_LON_DEG))
        except ImportError:
            origin = (47.397742, 8.545594)  # PX4 SITL's default home
        self.fdm = HexFDM(
            origin_lat_deg=origin[0],
            origin_lon_deg=origin[1],
            params=c.hex,
            dt=c.dt,
            seed=c.seed,
            p0_I=self._p0_I(),
            yaw0_rad=c.yaw0_rad,
            arm=self.arm,
            wind=WindModel(c.wind, seed=c.seed + 101) if c.wind is not None else None,
        )
        self._start_servos()
        self._start_fc()
        self._start_target()
        self._start_mocap()
        if self.arm is not None:
            q = self._arm_q()
            self.fdm.set_arm(q, np.zeros_like(q), np.zeros_like(q))
        self._truth = self.fdm.state()
        self._wire_lockstep()
        self._started = True
        return self

    # ------------------------------------------------------------------ lockstep channels
    def _wire_lockstep(self) -> None:
        """What the clock counts per channel (drivers.simclock): MAVLink datagrams to and from
        the bridge, mocap samples per key; and how it takes in what the bridge sent."""
        clock = self.clock
        if clock is None or clock.mode != "lockstep":
            return
        peer = self.config.mav_peer

        def tx_counts() -> dict[str, int]:
            out: dict[str, int] = {}
            if self.fc is not None:
                out[MAVLINK_CHANNEL] = self.fc.link.datagrams_to(peer)
            if self.emu is not None:
                out.update(self.emu.published)
            return out

        def rx_counts() -> dict[str, int]:
            if self.fc is None:
                return {}
            return {MAVLINK_CHANNEL: self.fc.link.datagrams_from(peer)}

        def prepare(channel: str) -> bool:
            if channel == MAVLINK_CHANNEL:
                return self.fc is not None
            if self.emu is None or channel not in self.emu.published:
                return False
            # The publisher must know the new subscriber, or samples would be counted that it
            # never gets. The world is blocked here (the follower waits for us): a few ms.
            t_end = time.monotonic() + 2.0
            while not self.emu.has_subscriber(channel):
                if time.monotonic() > t_end:
                    return False
                time.sleep(0.001)
            return True

        def pump(channel: str) -> None:
            if channel != MAVLINK_CHANNEL or self.fc is None:
                return
            if self.fc_link_off:
                self.fc.link.discard()
            else:
                self.fc.poll_io(clock.t)

        def pump_fd(channel: str) -> int | None:
            return self.fc.link.sock.fileno() if channel == MAVLINK_CHANNEL and self.fc else None

        clock.tx_counts = tx_counts
        clock.rx_counts = rx_counts
        clock.prepare = prepare
        clock.pump = pump
        clock.pump_fd = pump_fd
        if self.chain is not None:
            self.chain.end_marker = True  # the bridge's transport waits for it (no wall timeout)

    def _arm_q(self) -> F64:
        if self.chain is not None:
            return np.asarray(self.chain.joint_positions(), dtype=float)
        from bridge.core.arm_model import Q_STOW

        return np.asarray(Q_STOW, dtype=float).copy()

    def _start_servos(self) -> None:
        c = self.config
        if not c.with_servos:
            return
        try:
            from sim.servos import ServoChain
        except ImportError as e:
            self.missing["servos"] = f"sim.servos not importable: {e}"
            return
        kw: dict[str, Any] = {}
        if self.arm is not None:
            from bridge.core.arm_model import Q_STOW

            kw = {"q_min": self.arm.q_lower, "q_max": self.arm.q_upper, "initial_q": Q_STOW}
        self.chain = ServoChain(**kw)
        self.parts["servos"] = True
        if self.clock is not None:
            # the bus answers while the world waits for the bridge (its timing is wall time)
            self.clock.on_wait = self.chain.poll_io
            self.clock.wait_fd = self.chain.fileno()

    def _start_fc(self) -> None:
        c = self.config
        if not c.with_fc:
            return
        try:
            from sim.fc import FcClock, FlightController
            from sim.fc.params import GAIN_SETS
        except ImportError as e:
            self.missing["fc"] = f"sim.fc not importable: {e}"
            return
        assert self.fdm is not None
        from sim.fc.mixer import hover_thrust

        # The airframe as flown carries the arm: its hover thrust is the all-up vehicle's (as a
        # lab sets MPC_THR_HOVER for its vehicle), not the bare hex-rotor's.
        all_up_kg = c.hex.mass_kg + (self.arm.arm_mass_kg if self.arm is not None else 0.0)
        self.fc = FlightController(
            profile=c.profile,
            params=c.hex,
            mav_port=c.mav_port,
            peer=c.mav_peer,
            clock=FcClock(c.fc_clock.offset_s, c.fc_clock.drift_ppm),
            seed=c.seed,
            bind_host=c.mav_host,
            signing_key_file=c.fc_signing_key_file,
            g=self.fdm.gravity_mps2,
            param_overrides={
                **GAIN_SETS[c.fc_gains],
                "MPC_THR_HOVER": round(hover_thrust(c.hex, all_up_kg), 3),
            },
        )
        self.parts["fc"] = True

    def _start_target(self) -> None:
        c = self.config
        if not c.with_target:
            return
        try:
            from sim.target import GroundTarget
        except ImportError as e:
            self.missing["target"] = f"sim.target not importable: {e}"
            return
        self.target = GroundTarget(self._target_path(), params=c.target)
        self.parts["target"] = True

    def _target_path(self) -> TargetPath:
        c = self.config
        return c.target_path or scenario_path(c.scenario, c.seed, c.target_speed_mps, c.target)

    def _p0_I(self) -> tuple[float, float, float] | None:
        """The vehicle's start: as configured, else on the floor at the scenario's seeded offset
        (a hand-made target path or no target: at the origin)."""
        c = self.config
        if c.p0_I is not None or c.target_path is not None or not c.with_target:
            return c.p0_I
        n, e = vehicle_start_offset(c.seed)
        return tuple(float(x) for x in floor_start_I(c.hex, n, e))  # type: ignore[return-value]

    def _target_summary(self) -> dict[str, Any] | None:
        """What the target drives (for the run's records): carrier limits and the path."""
        if self.target is None:
            return None
        path = dataclasses.asdict(self.target.path)
        path["kind"] = self.target.kind.value
        return {"carrier": dataclasses.asdict(self.config.target), "path": path}

    def _start_mocap(self) -> None:
        c = self.config
        if not c.with_mocap:
            return
        try:
            from drivers.mocap.frames import RigidBodyMount
            from sim.mocap import EmulatedBody, OptiTrackEmulator
        except ImportError as e:
            self.missing["mocap"] = f"sim.mocap not importable: {e}"
            return
        bodies = [EmulatedBody("hex", 1, RigidBodyMount(r_po_B=np.array(c.vehicle_pivot_B)))]
        if self.target is not None:
            bodies.append(EmulatedBody("target", 2))
        self.emu = OptiTrackEmulator(
            bodies,
            rate_hz=c.mocap_rate_hz,
            dropout_prob=c.mocap_dropout_prob,
            seed=c.seed + 7,
            clock_offset_s=c.mocap_clock.offset_s,
            clock_drift_ppm=c.mocap_clock.drift_ppm,
            natnet_port=c.natnet_port,
            zenoh_session=self.session,
            zenoh_block=c.clock.lockstep,
        )
        self.emu.start()
        self.parts["mocap"] = True

    def stop(self) -> None:
        if self._fault_sub is not None:
            try:
                self._fault_sub.undeclare()
            except Exception as e:
                print(f"world: undeclaring the fault subscriber failed: {e}", file=sys.stderr)
            self._fault_sub = None
        for obj, meth in (
            (self.emu, "close"),
            (self.fc, "close"),
            (self.chain, "close"),
            (self.clock, "close"),
            (self.fdm, "close"),
        ):
            if obj is not None:
                try:
                    getattr(obj, meth)()
                except Exception as e:  # keep closing the rest
                    print(f"world: closing {type(obj).__name__} failed: {e}", file=sys.stderr)
        if self.session is not None:
            try:
                self.session.close()
            except Exception as e:
                print(f"world: closing the Zenoh session failed: {e}", file=sys.stderr)
            self.session = None
        self._started = False

    def __enter__(self) -> World:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def counters(self) -> dict[str, Any]:
        """What the devices counted (mocap frames and dropouts, bus errors, lockstep waits): the
        first place to look when a run ended in a failsafe."""
        out: dict[str, Any] = {}
        if self.emu is not None:
            c = self.emu.counters
            out["mocap"] = {
                "frames_emitted": c.frames_emitted,
                "frames_skipped": c.frames_skipped,
                "dropouts": c.dropouts,
                "zenoh_samples": c.zenoh_samples_published,
            }
        if self.fc is not None:
            out["mavlink"] = self.fc.io.link_counters()
        if self.chain is not None:
            out["servo_bus"] = {
                "rx_packets": self.chain.rx_packets,
                "rx_errors": self.chain.rx_errors,
                "tx_dropped": self.chain.tx_dropped,
            }
        if self.clock is not None:
            ck = self.clock
            out["clock"] = {
                "waited_s": round(ck.waited_s, 3),
                "handshakes": ck.handshakes,
                "followers": ck.followers,
                "bad_acks": ck.bad_acks,
                "foreign_acks": ck.foreign_acks,
                "data_timeouts": ck.data_timeouts,
                "follower_gone": ck.follower_gone,
            }
        return out

    # ------------------------------------------------------------------ endpoints
    def endpoints(self) -> dict[str, Any]:
        """Where the world's devices can be reached (all loopback)."""
        from drivers.simclock import ACK_KEY, CLOCK_KEY

        c = self.config
        ep: dict[str, Any] = {
            "mavlink": None,
            "arm_pty": self.chain.port if self.chain is not None else None,
            "natnet": None,
            "zenoh_listen": list(self.zenoh_listen) if self.session is not None else [],
            "zenoh_connect": list(c.zenoh_connect) if self.session is not None else [],
            "clock_key": CLOCK_KEY if self.session is not None else None,
            "clock_ack_key": ACK_KEY if self.session is not None else None,
            "mocap_keys": [],
            "fault_key": FAULT_KEY if self.session is not None else None,
            "fault_applied_key": FAULT_APPLIED_KEY if self.session is not None else None,
            "faults": list(FAULTS),
            "lockstep": c.clock.lockstep,
            "waits_for_follower": c.clock.lockstep and c.clock.wait_for_follower,
            "profile": c.profile,
            "fc_gains": c.fc_gains,
            "scenario": c.scenario,
            "seed": c.seed,
            "target": self._target_summary(),
            "parts": {k: v for k, v in self.parts.items() if v},
            "missing": dict(self.missing),
            # what a lab measures once and writes into the bridge's config: the rigid-body pivot
            # of the vehicle relative to O (Σ_B), and Motive's up axis
            "calibration": {"vehicle_pivot_B": list(c.vehicle_pivot_B), "up_axis": "y"},
        }
        if self.fc is not None:
            ep["mavlink"] = {
                "fc_udp": f"{c.mav_host}:{self.fc.port}",
                "sends_to": f"{c.mav_peer[0]}:{c.mav_peer[1]}" if c.mav_peer else None,
                "bridge_url": f"udpin:{c.mav_peer[0]}:{c.mav_peer[1]}" if c.mav_peer else None,
                "signing": self.fc.link.sign.active,
            }
        if self.emu is not None:
            if c.natnet_port is not None:
                host, port = self.emu.natnet_address
                ep["natnet"] = f"{host}:{port}"
            if self.session is not None:
                from drivers.mocap.payload import key_for

                ep["mocap_keys"] = [key_for(b.name) for b in self.emu.bodies]
        return ep

    # ------------------------------------------------------------------ the loop
    @property
    def truth(self) -> TruthState:
        """The FDM's true state after the last step (computed once per step, on first use)."""
        if self._truth is None:
            if self.fdm is None:
                raise RuntimeError("World.start() first")
            self._truth = self.fdm.state()
        return self._truth

    @property
    def t(self) -> float:
        assert self.clock is not None
        return self.clock.t

    def step(self) -> None:
        """One physics step of ``dt`` (and whatever runs at this step)."""
        if not self._started:
            raise RuntimeError("World.start() first")
        fdm, clock = self.fdm, self.clock
        assert fdm is not None and clock is not None
        c = self.config
        t = clock.t
        k = self._k
        for f in self.faults.due(t):
            self._apply_fault(f, t)
        arm_due = self.chain is not None and k % self._every_arm == 0
        fc_due = self.fc is not None and k % self._every_fc == 0
        holder = self.captured and not self.pulled_out
        # The truth after the last physics step, taken before anything here changes the FDM
        # (set_arm moves the CoM). Computed only on steps that use it (see ``truth``).
        truth = self.truth if arm_due or fc_due or holder else None
        if self.chain is not None and k % self._every_servo == 0:
            self.chain.poll_io()
            self.chain.step(t + self._every_servo * c.dt, self._every_servo * c.dt)
        if arm_due:
            assert truth is not None
            self._arm_tick(truth)
        if fc_due:
            assert truth is not None
            if self.fc_link_off:
                self._drop_fc_datagrams()
            else:
                self.fc.poll_io()
            self.u = np.asarray(self.fc.step(t, truth), dtype=float)
            v = float(self.fc.battery.voltage_V)
            fdm.battery_factor = min(1.0, max(0.5, v / self._v_full))  # sag (estimate: ∝ V)
        if holder:
            assert truth is not None
            self._apply_holder(truth)
        fdm.step(self.u)
        self._truth = None  # stale: taken again when someone needs it
        t1 = t + c.dt
        if self.target is not None:
            self.target.step(t1, c.dt)
            if self.captured and not self.released:
                self._carry_target(self.truth)
        if self.emu is not None and not self.mocap_off:
            # The emulator reads the poses only when a camera exposure is due (~1 step in 4).
            self.emu.step(t1, self._poses)
        self._k += 1
        clock.tick()

    def run_for(self, seconds: float) -> None:
        n = round(seconds / self.config.dt)
        for _ in range(n):
            self.step()

    # ------------------------------------------------------------------ fault injection
    def _apply_fault(self, f: Fault, t: float) -> None:
        try:
            self._apply_fault_now(f)
        except FaultError as e:
            print(f"world: fault {f.name} not applied at t = {t:.3f} s: {e}", flush=True)
            return
        self.faults_applied.append((t, f))
        arg = "" if f.arg is None else f"={f.arg}"
        print(f"world: fault {f.name}{arg} at t = {t:.3f} s ({self._where()})", flush=True)
        if self.session is not None:
            try:
                self.session.put(FAULT_APPLIED_KEY, json.dumps({**f.as_dict(), "t": t}).encode())
            except Exception as e:  # the announcement is best effort; the fault is applied
                print(f"world: publishing the applied fault failed: {e}", file=sys.stderr)

    def _apply_fault_now(self, f: Fault) -> None:
        n = f.name
        if n in ("mocap_off", "mocap_on"):
            if self.emu is None:
                raise FaultError("no mocap in this world")
            self.mocap_off = n == "mocap_off"
        elif n in ("fc_link_off", "fc_link_on", "battery_low", "rc_override", "rc_release"):
            if self.fc is None:
                raise FaultError("no flight controller in this world")
            fc = self.fc
            if n == "fc_link_off":
                self._set_fc_link(False)
            elif n == "fc_link_on":
                self._set_fc_link(True)
            elif n == "battery_low":
                frac = (
                    float(f.arg)
                    if f.arg is not None
                    else 0.5 * (fc.p("BAT_CRIT_THR") + fc.p("BAT_EMERGEN_THR"))
                )
                b = fc.battery
                b.remaining = frac  # both: the drain model (SIM_BAT_DRAIN) and the current one
                b.consumed_mAh = (1.0 - frac) * b.capacity_Ah * 1000.0
                b.voltage_V = b.ocv() - b.r_int * b.current_A
            else:
                fc.rc_override(n == "rc_override")
        elif n in ("servo_silent", "servo_ok"):
            if self.chain is None:
                raise FaultError("no servo chain in this world")
            if f.arg is not None and all(s.id != f.arg for s in self.chain.servos):
                raise FaultError(f"no servo with id {f.arg} on the chain")
            if n == "servo_silent":
                self._install_servo_mute()
                self.muted_servos.add(int(f.arg))  # type: ignore[arg-type]
            elif f.arg is None:
                self.muted_servos.clear()
            else:
                self.muted_servos.discard(int(f.arg))
        else:  # pragma: no cover - parse_command only makes known names
            raise FaultError(f"unknown fault {n!r}")

    def _where(self) -> str:
        """The vehicle's truth, for the log lines a tester reads."""
        if self.fdm is None:
            return "vehicle: no state"
        tr = self.truth
        p = tr.p_I
        ground = ", on the ground" if tr.on_ground else ""
        armed = ""
        if self.fc is not None:
            armed = f", FC {'armed' if self.fc.armed else 'disarmed'} in {self.fc.mode.value}"
        return f"vehicle at N {p[0]:.2f} E {p[1]:.2f} D {p[2]:.2f} m{ground}{armed}"

    def _set_fc_link(self, up: bool) -> None:
        link = self.fc.link
        if up and self.fc_link_off:
            del link.send  # back to the class's method
        elif not up and not self.fc_link_off:
            link.send = lambda msg: None  # the FC's own sends (streams, STATUSTEXT) are lost
        self.fc_link_off = not up

    def _drop_fc_datagrams(self) -> None:
        """Link down: whatever the bridge sends is lost (read and discard, so nothing stale
        arrives when the link comes back)."""
        self.fc.link.discard()

    def _install_servo_mute(self) -> None:
        """Filter the chain's reply queue by servo id (the muted servo still obeys writes)."""
        if self._mute_installed:
            return
        ch = self.chain
        send = ch._send
        muted = self.muted_servos

        def _send(servo: Any, pkt: bytes, t_ready: float) -> float:
            if servo.id in muted:
                return float(t_ready)  # no reply: the bus stays free
            return float(send(servo, pkt, t_ready))

        ch._send = _send
        self._mute_installed = True

    # ------------------------------------------------------------------ arm and grasp
    def _arm_tick(self, truth: TruthState) -> None:
        ch = self.chain
        if self.arm is None or self.fdm is None:
            return
        if self.config.arm_sag and not truth.on_ground:
            self._sag_limp_joints()
        q = np.asarray(ch.joint_positions(), dtype=float)
        dq = np.asarray(ch.joint_velocities(), dtype=float)
        ddq = np.asarray(ch.joint_accelerations(), dtype=float)
        self.fdm.set_arm(q, dq, ddq)
        g_B = _gravity_B(truth.q_IB, self.fdm.gravity_mps2)
        # Load torques for the servo current model: gravity + the arm's own inertia, in Σ_B
        # (the hex's acceleration is left out: small at hover).
        self._tau_load = np.asarray(self.arm.joint_torques(q, dq, ddq, g_B), dtype=float)
        ch.set_load_torques(self._tau_load)
        self._grasp_logic(q, truth)

    def _sag_limp_joints(self) -> None:
        """Joints without holding torque (after REBOOT, a hardware error) sag under gravity,
        back-driven through their gearbox: q̇ = −τ_hold / b (viscous, b estimated). On the ground
        the stowed arm rests on its bracket, so this runs only in the air."""
        ch = self.chain
        limp = ~np.asarray(ch.torque_enabled(), dtype=bool)[: len(self._tau_load)]
        if not limp.any():
            return
        dt = self._every_arm * self.config.dt
        q = ch.joint_positions()
        # Quasi-static back-drive: gravity torque only. The full load torque contains the
        # inertia term (ddq), and ddq comes from this very rate: that algebraic loop diverged.
        assert self.arm is not None and self.fdm is not None
        g_B = _gravity_B(self.fdm.state().q_IB, self.fdm.gravity_mps2)
        tau_g = np.asarray(self.arm.joint_torques(q, np.zeros(len(q)), np.zeros(len(q)), g_B))
        for i in np.flatnonzero(limp):
            rate = -float(tau_g[i]) / self.config.backdrive_damping_Nms
            qi = min(max(float(q[i]) + rate * dt, self.arm.q_lower[i]), self.arm.q_upper[i])
            ch.set_joint_state(int(i), qi, rate)

    def _ee_I(self, q: F64, truth: TruthState) -> tuple[F64, F64, F64, F64]:
        p_E_B, R_BE = self.arm.fk(q)
        R_IB = quat_to_rot(truth.q_IB)
        return truth.p_I + R_IB @ p_E_B, R_IB @ R_BE, p_E_B, R_BE

    def _grasp_logic(self, q: F64, truth: TruthState) -> None:
        if self.target is None or self.fdm is None:
            return
        opening = float(self.chain.gripper_opening_m())
        d = self.config.target.diameter_m
        if not self.captured:
            closing = opening < self._opening_prev - 1e-6
            if closing:
                p_ee_I, R_IE, p_E_B, R_BE = self._ee_I(q, truth)
                if opening > d and self.target.gripper_encloses(p_ee_I, R_IE, opening):
                    self._inside = True  # the cylinder is in the closing gap
                if opening <= d + 0.002 and not self._attempt_logged:
                    # one line per closing: where the fingers met the cylinder (observability)
                    self._attempt_logged = True
                    p_T, q_IT = self.target.pose()
                    a_I = quat_to_rot(q_IT)[:, 2]
                    rel = p_ee_I - p_T
                    h = float(rel @ a_I)
                    r = float(np.linalg.norm(rel - h * a_I))
                    tilt = float((R_IE @ np.array([0.0, 1.0, 0.0])) @ a_I)
                    print(
                        f"world: grasp attempt at t = {self.t:.2f} s: radial {r * 1e3:.1f} mm, "
                        f"axial {h * 1e3:.1f} mm, closing axis · cylinder axis {tilt:.3f}, "
                        f"{'in' if self._inside else 'not in'} the gap",
                        flush=True,
                    )
                if self._inside and opening <= d + 0.002:
                    # The closing fingers centre the cylinder (as the real under-actuated
                    # gripper does): it must still be within a centimetre of the gap's middle.
                    if self.target.gripper_encloses(p_ee_I, R_IE, d + CENTERING_SLACK_M):
                        self._capture(p_ee_I, R_IE, p_E_B, R_BE)
                    self._inside = False
            elif opening > self._opening_prev + 1e-6:
                self._inside = False
                self._attempt_logged = False
        elif not self.released and opening > d + 0.01:
            self._release()
        self._opening_prev = opening
        if self.captured and not self.released:
            assert self._r_T_E is not None
            p_E_B, R_BE = self.arm.fk(q)
            self.fdm.attach_payload(self.config.target.mass_kg, p_E_B + R_BE @ self._r_T_E)

    def _capture(self, p_ee_I: F64, R_IE: F64, p_E_B: F64, R_BE: F64) -> None:
        assert self.fdm is not None and self.clock is not None
        p_T, q_IT = self.target.pose()
        self._r_T_E = R_IE.T @ (p_T - p_ee_I)
        self._R_ET = R_IE.T @ quat_to_rot(q_IT)
        self._holder_p_I = np.asarray(p_T, dtype=float).copy()
        self.chain.set_obstacle_width(self.config.target.diameter_m)
        self.fdm.attach_payload(self.config.target.mass_kg, p_E_B + R_BE @ self._r_T_E)
        self.captured = True
        self.capture_t = self.clock.t
        self._s_prev = 0.0

    def _release(self) -> None:
        assert self.fdm is not None
        self.released = True
        self.chain.set_obstacle_width(None)
        self.fdm.detach_payload()
        self.fdm.clear_applied_force()

    def _gripped_pose_I(self, truth: TruthState) -> tuple[F64, F64]:
        assert self._r_T_E is not None and self._R_ET is not None
        q = self._arm_q()
        p_ee_I, R_IE, _, _ = self._ee_I(q, truth)
        return p_ee_I + R_IE @ self._r_T_E, R_IE @ self._R_ET

    def _carry_target(self, truth: TruthState) -> None:
        p_T, R_IT = self._gripped_pose_I(truth)
        self.target.hold(p_T, rot_to_quat(R_IT))

    def _apply_holder(self, truth: TruthState) -> None:
        """While the cylinder is still in its holder on the carrier: pull-out resistance along
        z_T (+D), the holder carrying its weight while pushed in, and a saturated side spring."""
        assert self.fdm is not None and self._r_T_E is not None
        c = self.config
        # The holder moves with the carrier (its path keeps running underneath).
        tg = self.target
        p_h = np.array([tg.x, tg.y, tg.height_T])
        p_T, _ = self._gripped_pose_I(truth)
        s = float(p_h[2] - p_T[2])  # upward displacement out of the holder [m]
        s_dot = (s - self._s_prev) / c.dt
        self._s_prev = s
        f_I = self._pull_out.force_I(s, s_dot)
        if self._pull_out.released:
            self.pulled_out = True
            self.fdm.clear_applied_force()
            return
        if s < 0.0:  # pushed down into the holder: it carries the weight and resists
            # (−D is up; s < 0 here, so the spring term is upward too)
            w = c.target.mass_kg * self.fdm.gravity_mps2
            f_I = f_I + np.array([0.0, 0.0, -w + c.pull_out.stiffness_N_per_m * s])
        lat = (p_h - p_T)[:2] * c.holder_lateral_N_per_m
        n = float(np.linalg.norm(lat))
        if n > c.holder_lateral_max_N:
            lat *= c.holder_lateral_max_N / n
        f_I[:2] += lat
        p_E_B, R_BE = self.arm.fk(self._arm_q())
        self.fdm.apply_force_I(f_I, p_E_B + R_BE @ self._r_T_E)


# ---------------------------------------------------------------------- CLI
def _parse(argv: Sequence[str] | None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(
        prog="aerograsp world",
        description="Start the SITL world (FDM, flight controller, servo chain, mocap, target) "
        "and print its endpoints; runs until Ctrl-C or --duration.",
    )
    ap.add_argument("--lockstep", action="store_true", help="run as fast as the bridge acks")
    ap.add_argument("--rate", type=float, default=1.0, help="real-time factor (default 1)")
    ap.add_argument(
        "--profile",
        choices=("px4", "px4-com"),
        default="px4",
        help="FC profile: stock PX4 rate PID, or the paper's PD + CoM torque (default px4)",
    )
    ap.add_argument(
        "--fc-gains",
        choices=FC_GAIN_SETS,
        default="tuned",
        help="FC rate/attitude gains: the SITL vehicle's tune (default) or PX4's stock ones",
    )
    ap.add_argument("--scenario", choices=SCENARIOS, default="circle", help="the target's path")
    ap.add_argument("--seed", type=int, default=0, help="scenario, noise and gust seed")
    ap.add_argument("--target-speed", type=float, default=0.3, help="[m/s]")
    ap.add_argument(
        "--carrier",
        choices=sorted(CARRIERS),
        default="turtlebot2",
        help="the target's carrier: its speed, acceleration and yaw-rate limits (docs/parameters.md)",
    )
    ap.add_argument(
        "--carrier-max-speed",
        type=float,
        default=None,
        help=f"override the carrier's top speed [m/s], up to {CARRIER_SPEED_CEILING_MPS}",
    )
    ap.add_argument(
        "--carrier-max-accel", type=float, default=None, help="override its acceleration [m/s²]"
    )
    ap.add_argument("--mav-port", type=int, default=14580, help="FC's UDP port (0 = any)")
    ap.add_argument("--mav-peer", default="127.0.0.1:14540", help="where the FC sends")
    ap.add_argument(
        "--signing-key-file",
        default=None,
        metavar="FILE",
        help="the FC's signing key storage (PX4: on its SD card; 64 hex digits, mode 0600): read "
        "at boot, written by SETUP_SIGNING. Without it the FC starts unsigned",
    )
    ap.add_argument("--zenoh-listen", action="append", default=None, help="tcp/127.0.0.1:7447")
    ap.add_argument(
        "--zenoh-connect", action="append", default=None, help="Zenoh endpoint to connect to"
    )
    ap.add_argument("--natnet-port", type=int, default=0, help="NatNet command port (0 = any)")
    ap.add_argument("--no-natnet", action="store_true", help="no NatNet server (Zenoh only)")
    ap.add_argument(
        "--mocap-rate", type=float, default=240.0, help="mocap frame rate [Hz] (default 240)"
    )
    ap.add_argument(
        "--mocap-dropout",
        type=float,
        default=WorldConfig.mocap_dropout_prob,
        help=f"probability that a body is untracked in a frame (default "
        f"{WorldConfig.mocap_dropout_prob})",
    )
    ap.add_argument("--duration", type=float, default=math.inf, help="sim seconds")
    ap.add_argument("--wind", action="store_true", help="seeded gusts (sim.fdm.wind defaults)")
    ap.add_argument("--wind-mean", default="0,0", help="mean wind N,E [m/s] (with --wind)")
    ap.add_argument(
        "--no-wait-for-bridge",
        action="store_true",
        help="lockstep: start without waiting for the first clock ack",
    )
    ap.add_argument(
        "--fault",
        action="append",
        default=[],
        metavar="T:NAME[=ARG]",
        help="scripted fault at sim time T [s], repeatable: e.g. 12:mocap_off, 8:servo_silent=4, "
        f"20:battery_low (names: {', '.join(FAULTS)}); live ones on Zenoh key {FAULT_KEY}",
    )
    for part in ("fc", "servos", "mocap", "target", "arm"):
        ap.add_argument(f"--no-{part}", action="store_true", help=f"leave the {part} out")
    return ap.parse_args(list(argv) if argv is not None else None)


def config_from_args(a: argparse.Namespace) -> WorldConfig:
    host, _, port = a.mav_peer.rpartition(":")
    return WorldConfig(
        seed=a.seed,
        profile=a.profile,
        fc_gains=a.fc_gains,
        scenario=a.scenario,
        target_speed_mps=a.target_speed,
        target=carrier_from_args(a),
        clock=ClockConfig(
            lockstep=a.lockstep, rate=a.rate, wait_for_follower=not a.no_wait_for_bridge
        ),
        hex=HexParams(),
        with_fc=not a.no_fc,
        with_servos=not a.no_servos,
        with_mocap=not a.no_mocap,
        with_target=not a.no_target,
        with_arm=not a.no_arm,
        mav_port=a.mav_port,
        mav_peer=(host or "127.0.0.1", int(port)),
        fc_signing_key_file=a.signing_key_file,
        mocap_rate_hz=a.mocap_rate,
        mocap_dropout_prob=a.mocap_dropout,
        natnet_port=None if a.no_natnet else a.natnet_port,
        zenoh_listen=tuple(a.zenoh_listen) if a.zenoh_listen else ("tcp/127.0.0.1:7447",),
        zenoh_connect=tuple(a.zenoh_connect or ()),
        wind=_wind(a) if a.wind else None,
    )


def carrier_from_args(a: argparse.Namespace) -> TargetParams:
    """The carrier preset named by ``--carrier`` with the ``--carrier-max-*`` overrides."""
    over: dict[str, float] = {}
    if a.carrier_max_speed is not None:
        over["carrier_max_speed_mps"] = a.carrier_max_speed
    if a.carrier_max_accel is not None:
        over["carrier_max_accel_mps2"] = a.carrier_max_accel
    return dataclasses.replace(CARRIERS[a.carrier], **over)


def _wind(a: argparse.Namespace) -> WindConfig:
    n, e = (float(x) for x in a.wind_mean.split(","))
    return WindConfig(mean_I=(n, e, 0.0))


def describe(ep: dict[str, Any]) -> str:
    lines = ["aerograsp SITL world"]
    if ep["mavlink"]:
        m = ep["mavlink"]
        lines.append(
            f"  MAVLink 2 (UDP): FC at {m['fc_udp']}, sending to {m['sends_to']} "
            f"(bridge vehicle url: {m['bridge_url']}); "
            + ("signed" if m.get("signing") else "unsigned (no key)")
        )
    if ep["arm_pty"]:
        lines.append(f"  Dynamixel chain (Protocol 2.0, IDs 1-7 + gripper 8): {ep['arm_pty']}")
    if ep["natnet"]:
        lines.append(f"  NatNet command port (unicast): {ep['natnet']}")
    if ep["zenoh_listen"] or ep["zenoh_connect"]:
        lines.append(
            f"  Zenoh peer listening on {', '.join(ep['zenoh_listen']) or '-'}"
            + (f", connecting to {', '.join(ep['zenoh_connect'])}" if ep["zenoh_connect"] else "")
        )
        lines.append(
            f"    sim clock: {ep['clock_key']} (8-byte LE float64 s), acks on {ep['clock_ack_key']}"
        )
        for key in ep["mocap_keys"]:
            lines.append(f"    mocap: {key}")
        if ep.get("fault_key"):
            lines.append(
                f'    faults: {ep["fault_key"]} (JSON, e.g. {{"fault": "mocap_off"}}), '
                f"applied ones on {ep['fault_applied_key']}"
            )
    lines.append(
        f"  clock: {'lockstep' if ep['lockstep'] else 'real time'}; FC profile "
        f"{ep['profile']}; scenario {ep['scenario']}; seed {ep['seed']}"
    )
    if ep["lockstep"] and ep.get("waits_for_follower"):
        lines.append("  lockstep: holding at t = 0 until a clock follower acks")
    for part, why in ep["missing"].items():
        lines.append(f"  left out: {part} ({why})")
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    a = _parse(argv)
    try:
        faults = [parse_scripted(spec) for spec in a.fault]
    except FaultError as e:
        print(f"aerograsp world: {e}", file=sys.stderr)
        return 2
    try:
        world = World(config_from_args(a), faults=faults)
        world.start()
    except Exception as e:
        print(f"aerograsp world: cannot start: {e}", file=sys.stderr)
        return 2
    stop = False

    def _on_signal(signum: int, frame: Any) -> None:
        nonlocal stop
        stop = True
        if world.clock is not None:
            world.clock.interrupt()  # a lockstep wait would otherwise sit out the ack timeout

    old = {s: signal.signal(s, _on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        ep = world.endpoints()
        print(describe(ep))
        print(json.dumps(ep, sort_keys=True), flush=True)
        w0 = time.monotonic()
        while not stop and world.t < a.duration:
            world.step()
        wall = time.monotonic() - w0
        print(f"world: at the end, {world._where()}", flush=True)
        print(f"world: counters {json.dumps(world.counters(), sort_keys=True)}", flush=True)
        print(
            f"world: stopped at t = {world.t:.3f} s (real-time factor "
            f"{world.t / wall if wall > 0 else math.inf:.2f})",
            flush=True,
        )
    finally:
        for s, h in old.items():
            signal.signal(s, h)
        world.stop()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
