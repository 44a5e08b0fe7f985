"""A small world for exercising the FC alone: stand-in dynamics + a mocap forwarder.

The forwarder plays the bridge's part that the FC needs to fly indoors: it sends
``VISION_POSITION_ESTIMATE`` (from the stand-in's truth, as a mocap would see it) over its own
UDP socket at ``vision_hz``. Everything crosses real loopback sockets; nothing reads the FC's
memory except tests asserting on it. ``run(T)`` advances lockstep (as fast as the CPU allows);
``run_realtime(T)`` paces the loop to the wall clock (for clients like MAVSDK).

Data-causal stepping: a loopback datagram is not always in the receiving socket when ``sendto``
returns (on a busy machine the kernel hands it over later, from ``ksoftirqd``), so "sent before
the FC's poll" does not mean "read by it". The rig counts instead: each sender in
:attr:`FcRig.senders` says how many datagrams it has sent, and the FC's poll at time t reads until
it has all of them before it steps past t (the world's lockstep does the same with the bridge).
The forwarder is always one; a test registers its own client with :meth:`FcRig.expect_from`.
"""

from __future__ import annotations

import contextlib
import select
import socket
import threading
import time
from collections.abc import Callable
from typing import Any, Protocol

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from bridge.core.frames import euler_zyx
from bridge.core.params import HexParams
from bridge.errors import DeviceTimeout
from bridge.types import F64
from sim.fc.clock import FcClock
from sim.fc.fc import FlightController
from sim.fc.link import Addr
from sim.fc.standin import RigidHex

# [s] of wall time a sent datagram may take to reach the FC's socket before the rig gives up: a
# liveness bound (a lost datagram or a dead sender), never a measure of speed.
TAKE_IN_LIVENESS_S = 20.0


def free_udp_port() -> int:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = int(s.getsockname()[1])
    s.close()
    return port


class _Sink:
    def __init__(self, sock: socket.socket, addr: tuple[str, int]) -> None:
        self.sock, self.addr = sock, addr
        self.sent = 0  # datagrams that left

    def write(self, buf: bytes) -> None:
        with contextlib.suppress(OSError):
            self.sock.sendto(bytes(buf), self.addr)
            self.sent += 1


class VisionForwarder:
    """Sends VISION_POSITION_ESTIMATE (sysid 1, compid 197 = MAV_COMP_ID_VISUAL_INERTIAL_ODOMETRY)
    to the FC; drains (and ignores) whatever the FC sends back."""

    def __init__(
        self, fc_port: int, noise_m: float = 0.0005, seed: int = 1, signing_key: bytes | None = None
    ) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.setblocking(False)
        self.addr: Addr = self.sock.getsockname()
        self._sink = _Sink(self.sock, ("127.0.0.1", fc_port))
        self.mav = mavlink2.MAVLink(self._sink, 1, 197)
        if signing_key is not None:
            sg = self.mav.signing
            sg.secret_key, sg.link_id, sg.sign_outgoing = signing_key, 2, True
            sg.timestamp = int((time.time() - 1420070400.0) * 1e5)
        self.rng = np.random.default_rng(seed)
        self.noise = noise_m
        self.enabled = True

    def send(self, t_local: float, p_I: F64, yaw: float) -> None:
        if not self.enabled:
            return
        p = p_I + self.rng.normal(0.0, self.noise, 3)
        self.mav.vision_position_estimate_send(int(t_local * 1e6), p[0], p[1], p[2], 0.0, 0.0, yaw)
        try:
            while True:
                self.sock.recv(65535)
        except BlockingIOError:
            pass

    @property
    def sent(self) -> int:
        """Datagrams sent to the FC so far."""
        return self._sink.sent

    def close(self) -> None:
        self.sock.close()


class World(Protocol):
    """What the rig needs of a physics model (RigidHex, or the JSBSim HexFDM)."""

    dt: float

    def step(self, u_motors: F64) -> None: ...

    def state(self) -> Any: ...


class FcRig:
    """FC + physics (stand-in hex at 500 Hz unless ``world`` is given, e.g. the JSBSim
    ``HexFDM``) with the FC stepped at 250 Hz, + a vision forwarder at ``vision_hz``."""

    def __init__(
        self,
        client_port: int | None = None,
        profile: str = "px4",
        r_oc_B: F64 | None = None,
        mass_kg: float | None = None,
        vision_hz: float = 50.0,
        clock: FcClock | None = None,
        seed: int = 0,
        world: World | None = None,
        **fc_kwargs: object,
    ) -> None:
        self.hp = HexParams()
        self.world: Any = world or RigidHex(self.hp, mass_kg=mass_kg, r_oc_B=r_oc_B)
        self.fc = FlightController(
            profile=profile,
            params=self.hp,
            mav_port=0,
            peer=("127.0.0.1", client_port) if client_port else None,
            clock=clock or FcClock(),
            seed=seed,
            **fc_kwargs,  # type: ignore[arg-type]
        )
        key = fc_kwargs.get("signing_key")
        self.vision = VisionForwarder(
            self.fc.port, seed=seed + 1, signing_key=key if isinstance(key, bytes) else None
        )
        self.vision_period = 1.0 / vision_hz
        self.dt = float(self.world.dt)
        self.fc_every = max(1, round(0.004 / self.dt))  # FC at 250 Hz
        self.t = 0.0
        self._next_vision = 0.0
        self._i = 0
        self.u = np.zeros(self.hp.n_rotors)
        self.lock = threading.Lock()
        # Who sends to the FC, and how many datagrams each has sent so far (module doc).
        self.senders: dict[Addr, Callable[[], int]] = {self.vision.addr: lambda: self.vision.sent}

    def expect_from(self, addr: Addr, sent: Callable[[], int]) -> None:
        """Register a client at ``addr`` whose ``sent()`` datagrams the FC reads at its next poll
        before it steps on (data-causal stepping, see the module doc)."""
        self.senders[(str(addr[0]), int(addr[1]))] = sent

    def missing(self) -> dict[Addr, int]:
        """Datagrams each registered sender has sent that the FC has not read yet."""
        link = self.fc.link
        out = {a: n() - link.datagrams_from(a) for a, n in self.senders.items()}
        return {a: k for a, k in out.items() if k > 0}

    def _poll_causal(self) -> None:
        """The FC's poll at ``self.t``, repeated until it has read what every sender sent."""
        self.fc.poll_io(self.t)
        if not self.missing():
            return
        t_end = time.monotonic() + TAKE_IN_LIVENESS_S
        while missing := self.missing():
            if time.monotonic() > t_end:
                raise DeviceTimeout(
                    f"FC rig at t = {self.t:.3f} s: datagrams never arrived from {missing}"
                )
            select.select([self.fc.link.sock], [], [], 0.01)
            self.fc.poll_io(self.t)

    def tick(self) -> None:
        with self.lock:
            if self._i % self.fc_every == 0:
                self._poll_causal()
                self.u = self.fc.step(self.t, self.world.state())
            self.world.step(self.u)
            self.t += self.dt
            self._i += 1
            if self.t >= self._next_vision:
                self._next_vision += self.vision_period
                s = self.world.state()
                self.vision.send(self.t, s.p_I, euler_zyx(s.R_IB)[2])

    def run(
        self,
        T: float,
        until: Callable[[], bool] | None = None,
        on_tick: Callable[[], None] | None = None,
    ) -> bool:
        """Advance T seconds of world time as fast as possible; True if ``until`` fired."""
        n = round(T / self.dt)
        for _ in range(n):
            self.tick()
            if on_tick is not None:
                on_tick()
            if until is not None and until():
                return True
        return False

    def run_realtime(self, T: float, stop: threading.Event | None = None) -> None:
        t0 = time.monotonic() - self.t
        n = round(T / self.dt)
        for _ in range(n):
            if stop is not None and stop.is_set():
                return
            self.tick()
            lag = (t0 + self.t) - time.monotonic()
            if lag > 0:
                time.sleep(lag)

    def close(self) -> None:
        self.vision.close()
        self.fc.close()
