"""OptiTrack emulator: what a Motive PC would put on the network, from the world's ground truth.

How the world uses it (``sim/world.py``)::

    emu = OptiTrackEmulator(
        bodies=[EmulatedBody("hex", 1, RigidBodyMount(r_po_B=...)), EmulatedBody("target", 2)],
        rate_hz=240, seed=7,
        zenoh_session=session,          # or zenoh_connect=["tcp/127.0.0.1:7447"]; or neither
        natnet_port=0,                  # 0 = ephemeral command port on 127.0.0.1; None = no NatNet
    )
    emu.start()                         # binds the NatNet command socket, declares publishers
    print(emu.natnet_address)           # ("127.0.0.1", port) for `aerograsp natnet-relay --server`
    ...
    # once per world step, from the world's loop (non-blocking; never sleeps):
    emu.step(t_sim, {"hex": (p_O_I, q_IB), "target": (p_T_I, q_IT)})
    ...
    emu.close()

``truth`` maps rigid-body names to the true pose of the body's reference point: ``p_I`` [m] NED of
O (vehicle) or T (target), and ``q`` (w, x, y, z) body → NED. A body missing from ``truth`` is
reported untracked. Call ``step`` at least at ``rate_hz`` (the world's 1 kHz loop is ideal): frames
are captured at the first step at or after each camera exposure instant, and a step that skips
whole exposure periods skips those frames (the frame number jumps, as in Motive).

What it emulates:

* **Cameras on their own clock**: the mocap clock reads ``t_m = clock_offset + (1 + drift) t_sim``;
  exposures happen every ``1/rate_hz`` of mocap time. Stamps are truthful: the mid-exposure stamp is
  the mocap time of the step whose truth was sampled, the transmit stamp the mocap time of the
  step that actually sent the frame (ticks of a ``clock_frequency`` high-resolution clock).
* **Motive's frame**: poses go out as the rigid-body pivot in Σ_M (Y-up by default) via
  :func:`drivers.mocap.frames.ned_to_motive`, with the configured pivot offsets.
* **Noise** (docs/parameters.md, OptiTrack accuracy): Gaussian pivot position noise (default 0.05 mm per
  axis) and a small random rotation (default 0.075° per axis). Mean marker error ~0.2 mm.
* **Latency** (docs/parameters.md): mid-exposure → transmit ≈ 8 / 5 / 4 ms at 120 / 240 / 360 Hz, plus a
  small non-negative jitter; the frame is emitted on the first step at or after its transmit time.
* **Dropouts**: each body of each frame loses tracking with ``dropout_prob`` (params bit 0 cleared,
  zero pose — as Motive streams an untracked rigid body). Separately, each NatNet frame datagram
  is lost with ``natnet_loss_prob`` (UDP on a busy network; Zenoh runs over TCP and loses nothing).
* **NatNet unicast** (``natnet_port``): a UDP command socket on loopback that answers NAT_CONNECT
  (NAT_SERVERINFO), NAT_REQUEST_MODELDEF (NAT_MODELDEF: a marker set and a rigid body per body),
  NAT_REQUEST_FRAMEOFDATA (the newest frame), NAT_KEEPALIVE, NAT_DISCONNECT and string requests
  (``Bitstream`` and friends → NAT_RESPONSE, others → NAT_UNRECOGNIZED_REQUEST). Frames of data go
  to every client that connected, unicast to the address it connected from; clients that stay
  silent for ``client_timeout_s`` of sim time are forgotten (NatNet clients send keep-alives).
* **Zenoh** (payload v1, :mod:`drivers.mocap.payload`): one sample per tracked/untracked body per
  frame on ``aerograsp/mocap/v1/rigid_body/<name>``, published at the transmit instant.
"""

from __future__ import annotations

import math
import socket
from collections import deque
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from bridge.core.checks import vec3_f
from bridge.core.frames import rot_to_quat
from bridge.errors import ProtocolError
from drivers.mocap import natnet as nn
from drivers.mocap import payload as pl
from drivers.mocap.frames import (
    Mat9,
    MotiveAlignment,
    RigidBodyMount,
    UpAxis,
    mat9,
    mat9_mul,
    unit_quat_mat9,
)

DEFAULT_LATENCY_S = {120.0: 0.008, 240.0: 0.005, 360.0: 0.004}  # docs/parameters.md (estimates)
_DEFAULT_MARKERS = ((0.05, 0.0, 0.0), (-0.04, 0.0, 0.03), (0.0, 0.02, -0.06), (-0.03, 0.01, -0.02))


@dataclass(frozen=True)
class EmulatedBody:
    """A Motive rigid body: name, streaming id, mount (pivot offset), marker layout in Σ_R [m]."""

    name: str
    streaming_id: int
    mount: RigidBodyMount = field(default_factory=RigidBodyMount)
    markers_R: tuple[tuple[float, float, float], ...] = _DEFAULT_MARKERS

    def __post_init__(self) -> None:
        pl.key_for(self.name)  # must be a valid key chunk


@dataclass
class EmulatorCounters:
    frames_captured: int = 0
    frames_skipped: int = 0  # exposure periods that no step covered
    frames_emitted: int = 0
    natnet_datagrams_sent: int = 0
    natnet_send_errors: int = 0
    natnet_datagrams_lost: int = 0  # emulated UDP loss (natnet_loss_prob)
    natnet_bad_commands: int = 0
    natnet_connects: int = 0
    natnet_modeldef_requests: int = 0
    zenoh_samples_published: int = 0
    dropouts: int = 0


@dataclass
class _Pending:
    # (frame number, marker sets, rigid bodies, labeled markers, timestamp, mid-exposure and
    # data-received stamps): the frame's content; its transmit stamp is set when it is sent
    parts: tuple[Any, ...]
    t_tx_m: float  # planned transmit time, mocap clock [s]


Vec3 = tuple[float, float, float]
_Geometry = tuple[Mat9, Mat9, Vec3, Vec3, tuple[Vec3, ...]]


def _vec3(v: Any) -> Vec3:
    x, y, z = (float(c) for c in v)
    return x, y, z


def _exp_so3(x: float, y: float, z: float) -> Mat9:
    """Rodrigues (as :func:`bridge.core.frames.exp_so3`), row-major."""
    th2 = x * x + y * y + z * z
    if th2 < 1e-18:
        a, b = 1.0, 0.5
    else:
        th = math.sqrt(th2)
        a, b = math.sin(th) / th, (1.0 - math.cos(th)) / th2
    return (
        1.0 - b * (y * y + z * z), b * x * y - a * z, b * x * z + a * y,
        b * x * y + a * z, 1.0 - b * (x * x + z * z), b * y * z - a * x,
        b * x * z - a * y, b * y * z + a * x, 1.0 - b * (x * x + y * y),
    )  # fmt: skip


class OptiTrackEmulator:
    """See the module docstring."""

    def __init__(
        self,
        bodies: Sequence[EmulatedBody],
        rate_hz: float = 240.0,
        *,
        pos_noise_std_m: float = 5e-5,
        rot_noise_std_rad: float = math.radians(0.075),
        marker_error_m: float = 2e-4,
        latency_s: float | None = None,
        latency_jitter_s: float = 3e-4,
        dropout_prob: float = 0.0,
        natnet_loss_prob: float = 0.0,
        seed: int = 0,
        clock_offset_s: float = 1234.5,
        clock_drift_ppm: float = 30.0,
        clock_frequency: int = 10_000_000,
        alignment: MotiveAlignment | None = None,
        natnet_version: tuple[int, int] = (4, 1),
        natnet_host: str = "127.0.0.1",
        natnet_port: int | None = 0,
        client_timeout_s: float = 10.0,
        zenoh_session: Any = None,
        zenoh_mode: str = "peer",
        zenoh_listen: Sequence[str] = (),
        zenoh_connect: Sequence[str] = (),
        app_name: str = "Motive",
        zenoh_block: bool = False,
    ) -> None:
        if rate_hz <= 0 or not math.isfinite(rate_hz):
            raise ValueError("rate_hz must be positive")
        if not (0.0 <= dropout_prob <= 1.0 and 0.0 <= natnet_loss_prob <= 1.0):
            raise ValueError("dropout_prob and natnet_loss_prob must be in [0, 1]")
        names = [b.name for b in bodies]
        ids = [b.streaming_id for b in bodies]
        if len(set(names)) != len(names) or len(set(ids)) != len(ids):
            raise ValueError("rigid-body names and streaming ids must be unique")
        self.bodies = list(bodies)
        self.rate_hz = float(rate_hz)
        self.pos_noise_std_m = pos_noise_std_m
        self.rot_noise_std_rad = rot_noise_std_rad
        self.marker_error_m = marker_error_m
        self.latency_s = (
            latency_s if latency_s is not None else DEFAULT_LATENCY_S.get(self.rate_hz, 0.005)
        )
        self.latency_jitter_s = latency_jitter_s
        self.dropout_prob = dropout_prob
        self.natnet_loss_prob = natnet_loss_prob
        self.clock_offset_s = clock_offset_s
        self.clock_drift = clock_drift_ppm * 1e-6
        self.clock_frequency = int(clock_frequency)
        self.alignment = alignment or MotiveAlignment()
        self.natnet_version = natnet_version
        self.natnet_host = natnet_host
        self.natnet_port = natnet_port
        self.client_timeout_s = client_timeout_s
        self.app_name = app_name
        self.counters = EmulatorCounters()
        self._rng = np.random.default_rng(seed)
        self._loss_rng = np.random.default_rng([seed, 1])  # separate: loss leaves the noise alone
        self._zenoh = zenoh_session
        self._zenoh_owned = False
        self._zenoh_args = (zenoh_mode, tuple(zenoh_listen), tuple(zenoh_connect))
        self._publishers: dict[str, Any] = {}
        # Lockstep: a sample must never be dropped on the way (the bridge waits for each one),
        # so the publishers block on congestion instead.
        self._zenoh_block = zenoh_block
        self.published: dict[str, int] = {}  # Zenoh samples per key expression
        self._sock: socket.socket | None = None
        self._clients: dict[tuple[str, int], float] = {}  # address -> t_sim last heard
        self._pending: deque[_Pending] = deque()
        self._next_frame: int | None = None
        self._last_packet: bytes | None = None
        self._last_frame: nn.FrameOfData | None = None
        self._geo: list[_Geometry] | None = None
        self._t_sim = 0.0
        self.emitted: deque[nn.FrameOfData] = deque(maxlen=64)  # newest frames sent (tests/logs)

    # --- lifecycle --------------------------------------------------------------------------

    def start(self) -> None:
        """Bind the NatNet command socket and declare the Zenoh publishers (idempotent)."""
        if self.natnet_port is not None and self._sock is None:
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            s.bind((self.natnet_host, self.natnet_port))
            s.setblocking(False)
            self._sock = s
        if self._zenoh is None and (self._zenoh_args[1] or self._zenoh_args[2]):
            from drivers.zenoh_session import open_session

            mode, listen, connect = self._zenoh_args
            self._zenoh = open_session(mode, listen, connect)
            self._zenoh_owned = True
        if self._zenoh is not None and not self._publishers:
            import zenoh

            cc = (
                zenoh.CongestionControl.BLOCK if self._zenoh_block else zenoh.CongestionControl.DROP
            )
            for b in self.bodies:
                key = pl.key_for(b.name)
                self._publishers[b.name] = self._zenoh.declare_publisher(key, congestion_control=cc)
                self.published[key] = 0

    def has_subscriber(self, key: str) -> bool:
        """Whether a subscriber matches the publisher of ``key`` (False: unknown key)."""
        for b in self.bodies:
            if pl.key_for(b.name) == key and b.name in self._publishers:
                return bool(self._publishers[b.name].matching_status.matching)
        return False

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None
        for p in self._publishers.values():
            p.undeclare()
        self._publishers.clear()
        if self._zenoh_owned and self._zenoh is not None:
            self._zenoh.close()
            self._zenoh = None
            self._zenoh_owned = False

    def __enter__(self) -> OptiTrackEmulator:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def natnet_address(self) -> tuple[str, int]:
        if self._sock is None:
            raise RuntimeError("NatNet output is not started (start() with natnet_port set)")
        host, port = self._sock.getsockname()[:2]
        return str(host), int(port)

    @property
    def clients(self) -> list[tuple[str, int]]:
        return list(self._clients)

    # --- clock ------------------------------------------------------------------------------

    def mocap_time(self, t_sim: float) -> float:
        """The mocap PC's clock [s] at sim time ``t_sim``."""
        return self.clock_offset_s + (1.0 + self.clock_drift) * t_sim

    def _ticks(self, t_m: float) -> int:
        return round(t_m * self.clock_frequency)

    # --- the world's entry point ------------------------------------------------------------

    def step(self, t_sim: float, truth: Mapping[str, tuple[Any, Any]]) -> list[nn.FrameOfData]:
        """Advance to ``t_sim`` [s]: answer NatNet requests, capture a frame if an exposure is
        due, emit every frame whose transmit time has come. Returns the frames emitted now."""
        self._t_sim = t_sim
        self._poll_commands(t_sim)
        t_m = self.mocap_time(t_sim)
        k = math.floor(t_m * self.rate_hz)
        if self._next_frame is None:
            self._next_frame = k
        if k >= self._next_frame:
            self.counters.frames_skipped += k - self._next_frame
            self._capture(k, t_m, truth)
            self._next_frame = k + 1
        out: list[nn.FrameOfData] = []
        while self._pending and self._pending[0].t_tx_m <= t_m:
            out.append(self._emit(self._pending.popleft().parts, t_m))
        return out

    # --- capture ----------------------------------------------------------------------------

    def _capture(self, k: int, t_m: float, truth: Mapping[str, tuple[Any, Any]]) -> None:
        rbs: list[nn.RigidBodyData] = []
        msets: list[nn.MarkerSetData] = []
        lms: list[nn.LabeledMarker] = []
        rng = self._rng
        for b, geo in zip(self.bodies, self._geometry(), strict=True):
            pose = truth.get(b.name)
            lost = pose is None or (self.dropout_prob > 0 and rng.random() < self.dropout_prob)
            if lost or pose is None:
                self.counters.dropouts += 1
                rbs.append(
                    nn.RigidBodyData(b.streaming_id, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0), 0.0, 0)
                )
                msets.append(nn.MarkerSetData(b.name, tuple((0.0, 0.0, 0.0) for _ in b.markers_R)))
                continue
            M, N, off_M, r_po_B, markers_R = geo
            # ned_to_motive with the constant matrices folded (A = R_MI R_IB), on plain floats
            # (numpy's per-call overhead on 3-vectors was most of the capture).
            A = mat9_mul(M, unit_quat_mat9(pose[1], "q_IB"))
            x, y, z = vec3_f("p_I", pose[0])
            # One draw of 7 standard normals = the three normal() calls it replaces, in order.
            n0, n1, n2, w0, w1, w2, n6 = rng.standard_normal(7).tolist()
            sp, sr = self.pos_noise_std_m, self.rot_noise_std_rad
            a0, a1, a2, a3, a4, a5, a6, a7, a8 = A
            rx, ry, rz = r_po_B
            px = M[0] * x + M[1] * y + M[2] * z - off_M[0] - (a0 * rx + a1 * ry + a2 * rz) + sp * n0
            py = M[3] * x + M[4] * y + M[5] * z - off_M[1] - (a3 * rx + a4 * ry + a5 * rz) + sp * n1
            pz = M[6] * x + M[7] * y + M[8] * z - off_M[2] - (a6 * rx + a7 * ry + a8 * rz) + sp * n2
            R = mat9_mul(mat9_mul(A, N), _exp_so3(sr * w0, sr * w1, sr * w2))
            qw, qx, qy, qz = rot_to_quat(np.array(R).reshape(3, 3)).tolist()
            err = abs(self.marker_error_m + 0.25 * self.marker_error_m * n6)
            # NatNet order: x, y, z, w
            rbs.append(nn.RigidBodyData(b.streaming_id, (px, py, pz), (qx, qy, qz, qw), err, 1))
            r0, r1, r2, r3, r4, r5, r6, r7, r8 = R
            marks = tuple(
                (
                    px + r0 * mx + r1 * my + r2 * mz,
                    py + r3 * mx + r4 * my + r5 * mz,
                    pz + r6 * mx + r7 * my + r8 * mz,
                )
                for mx, my, mz in markers_R
            )
            msets.append(nn.MarkerSetData(b.name, marks))
            sid = b.streaming_id << 16
            for i, m in enumerate(marks):
                lms.append(nn.LabeledMarker(sid | (i + 1), m, 0.014, 0x04, err))
        lat = self.latency_s + abs(float(rng.normal(0.0, self.latency_jitter_s)))
        self.counters.frames_captured += 1
        # The frame is built when it is sent (its transmit stamp is known then).
        self._pending.append(
            _Pending(
                (
                    k & 0x7FFFFFFF,
                    tuple(msets),
                    tuple(rbs),
                    tuple(lms),
                    t_m - self.clock_offset_s,
                    self._ticks(t_m),
                    self._ticks(t_m + 0.5 * lat),
                ),
                t_m + lat,
            )
        )

    def _geometry(self) -> list[_Geometry]:
        """Per body, the constants of :func:`drivers.mocap.frames.ned_to_motive`: R_MI and
        R_RB^T (row-major, 9 floats), R_MI origin_I, r_po_B, the markers in Σ_R."""
        if self._geo is None:
            al = self.alignment
            M = al.R_IM.T
            self._geo = [
                (
                    mat9(M),
                    mat9(b.mount.R_RB(al.up).T),
                    _vec3(M @ al.origin_I),
                    _vec3(b.mount.r_po_B),
                    tuple(_vec3(m) for m in b.markers_R),
                )
                for b in self.bodies
            ]
        return self._geo

    # --- emission ---------------------------------------------------------------------------

    def _emit(self, parts: tuple[Any, ...], t_m: float) -> nn.FrameOfData:
        fn, msets, rbs, lms, ts, t_mid, t_rx = parts
        tx = max(self._ticks(t_m), t_rx)
        frame = nn.FrameOfData(
            frame_number=fn,
            marker_sets=msets,
            rigid_bodies=rbs,
            labeled_markers=lms,
            timestamp=ts,
            stamp_mid_exposure=t_mid,
            stamp_data_received=t_rx,
            stamp_transmit=tx,
        )
        self.counters.frames_emitted += 1
        self.emitted.append(frame)
        self._last_frame = frame
        self._last_packet = None  # encoded when someone needs it
        if self._sock is not None and self._clients:
            packet = nn.encode_frame(frame, self.natnet_version)
            self._last_packet = packet
            for addr in list(self._clients):
                if self.natnet_loss_prob > 0 and self._loss_rng.random() < self.natnet_loss_prob:
                    self.counters.natnet_datagrams_lost += 1
                    continue
                self._send(packet, addr)
        if self._publishers:
            freq = float(self.clock_frequency)
            t_tx = tx / freq
            latency = (tx - t_mid) / freq
            latency_rx = (tx - t_rx) / freq
            z_up = self.alignment.up is UpAxis.Z
            for b, rb in zip(self.bodies, rbs, strict=True):
                qx, qy, qz, qw = rb.quaternion
                sample = pl.MocapSample(
                    rigid_body_id=rb.id,
                    frame_number=fn,
                    t_transmit=t_tx,
                    latency=latency,
                    latency_received=latency_rx,
                    mean_marker_error=rb.mean_error,
                    position=rb.position,
                    quaternion_wxyz=(qw, qx, qy, qz) if rb.tracking_valid else (1.0, 0.0, 0.0, 0.0),
                    tracking_valid=rb.tracking_valid,
                    z_up=z_up,
                )
                self._publishers[b.name].put(pl.encode(sample))
                self.counters.zenoh_samples_published += 1
                key = pl.key_for(b.name)
                self.published[key] = self.published.get(key, 0) + 1
        return frame

    def _frame_packet(self) -> bytes | None:
        """The newest frame as a NatNet packet (encoded once, on first use)."""
        if self._last_packet is None and self._last_frame is not None:
            self._last_packet = nn.encode_frame(self._last_frame, self.natnet_version)
        return self._last_packet

    def _send(self, packet: bytes, addr: tuple[str, int]) -> None:
        assert self._sock is not None
        try:
            self._sock.sendto(packet, addr)
            self.counters.natnet_datagrams_sent += 1
        except OSError:  # full buffer or a client that went away: UDP drops, so do we
            self.counters.natnet_send_errors += 1

    # --- NatNet command channel -------------------------------------------------------------

    def server_info(self) -> nn.ServerInfo:
        port = self.natnet_address[1] if self._sock is not None else 0
        return nn.ServerInfo(
            self.app_name,
            (3, 1, 0, 0),
            (*self.natnet_version, 0, 0),
            self.clock_frequency,
            port,
            False,
        )

    def model_definitions(self) -> list[nn.Description]:
        out: list[nn.Description] = []
        for b in self.bodies:
            out.append(
                nn.MarkerSetDescription(
                    b.name, tuple(f"Marker{i + 1}" for i in range(len(b.markers_R)))
                )
            )
        for b in self.bodies:
            marks = tuple(
                nn.RigidBodyMarkerDescription(m, i + 1, f"Marker{i + 1}")
                for i, m in enumerate(b.markers_R)
            )
            out.append(nn.RigidBodyDescription(b.name, b.streaming_id, -1, (0.0, 0.0, 0.0), marks))
        return out

    def _poll_commands(self, t_sim: float) -> None:
        if self._sock is None:
            return
        for addr, seen in list(self._clients.items()):
            if t_sim - seen > self.client_timeout_s:
                del self._clients[addr]
        for _ in range(64):  # bounded: a flood cannot stall the world's loop
            try:
                data, addr = self._sock.recvfrom(65536)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:  # e.g. ICMP port unreachable from a vanished client
                self.counters.natnet_send_errors += 1
                continue
            self._handle(data, (str(addr[0]), int(addr[1])), t_sim)

    def _handle(self, data: bytes, addr: tuple[str, int], t_sim: float) -> None:
        try:
            mid, payload = nn.decode_packet(data)
        except ProtocolError:
            self.counters.natnet_bad_commands += 1
            return
        if mid == nn.MessageId.CONNECT:
            self.counters.natnet_connects += 1
            self._clients[addr] = t_sim
            self._send(nn.encode_server_info(self.server_info()), addr)
        elif mid == nn.MessageId.REQUEST_MODELDEF:
            self.counters.natnet_modeldef_requests += 1
            self._clients.setdefault(addr, t_sim)
            self._send(nn.encode_model_def(self.model_definitions(), self.natnet_version), addr)
        elif mid == nn.MessageId.REQUEST_FRAMEOFDATA:
            packet = self._frame_packet()
            if packet is not None:
                self._send(packet, addr)
        elif mid == nn.MessageId.KEEPALIVE:
            if addr in self._clients:
                self._clients[addr] = t_sim
        elif mid == nn.MessageId.DISCONNECT:
            self._clients.pop(addr, None)
        elif mid == nn.MessageId.REQUEST:
            try:
                cmd = nn.decode_string(payload)
            except ProtocolError:
                self.counters.natnet_bad_commands += 1
                return
            if cmd == "Bitstream":
                v = self.natnet_version
                self._send(
                    nn.encode_string_message(nn.MessageId.RESPONSE, f"Bitstream,{v[0]}.{v[1]}"),
                    addr,
                )
            elif cmd.split(",")[0] in ("TimelinePlay", "TimelineStop", "SetPlaybackCurrentFrame"):
                self._send(nn.encode_packet(nn.MessageId.RESPONSE, (0).to_bytes(4, "little")), addr)
            else:
                self._send(nn.encode_empty(nn.MessageId.UNRECOGNIZED_REQUEST), addr)
        else:
            self.counters.natnet_bad_commands += 1
