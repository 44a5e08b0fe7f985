"""The SITL FC's link guards: MAVLink 2 signing (SETUP_SIGNING, unsigned/forged/replayed frames
dropped and counted, signed output) and the controller pin (commands and setpoints from another
system or address ignored and counted). Pure checks against frames signed by pymavlink (a
third-party signer), then the FC over real UDP loopback in lockstep (:class:`FcRig`), and
``aerograsp keys provision`` against the FC on the wall clock."""

from __future__ import annotations

import asyncio
import contextlib
import os
import socket
import stat
import threading
import time
from pathlib import Path
from typing import Any

os.environ.setdefault("MAVLINK20", "1")

import pytest
from pymavlink.dialects.v20 import common as M
from test_sim_fc import Client, _cmd, _run, _stream_attitude, _takeoff

from bridge.core.frames import euler_zyx
from bridge.errors import ConfigError, DeviceTimeout
from bridge.types import FlightMode
from drivers.vehicle import signing
from drivers.vehicle.signing import SignatureVerifier, Verdict
from sim.fc import FlightController
from sim.fc.mavlink_io import PIN_RELEASE_S, ControllerPin
from sim.fc.rig import FcRig, free_udp_port
from sim.fc.sign_control import SignControl

KEY = bytes(range(32, 64))
OTHER_KEY = bytes(range(64, 96))


class _Capture:
    def __init__(self) -> None:
        self.frames: list[bytes] = []

    def write(self, buf: bytes) -> None:
        self.frames.append(bytes(buf))


def _signer(key: bytes, sysid: int = 255, compid: int = 190, link_id: int = 3) -> Any:
    """pymavlink's own encoder, signing with ``key`` from now on."""
    mav = M.MAVLink(_Capture(), srcSystem=sysid, srcComponent=compid)
    s = mav.signing
    s.secret_key, s.link_id, s.sign_outgoing = key, link_id, True
    s.timestamp = signing.signing_timestamp()
    return mav


def _frame(mav: Any, msg: Any) -> bytes:
    mav.send(msg)
    return bytes(mav.file.frames[-1])


def _heartbeat() -> Any:
    return M.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3)


# --------------------------------------------------------------------------- pure checks


def test_verifier_accepts_pymavlink_signatures_and_refuses_the_rest() -> None:
    tx = _signer(KEY)
    v = SignatureVerifier(KEY, signing.signing_timestamp())
    first = _frame(tx, _heartbeat())
    assert v.check(first) is Verdict.OK
    assert v.check(_frame(tx, _heartbeat())) is Verdict.OK
    assert v.check(first) is Verdict.REPLAYED  # the same frame again
    assert v.check(_frame(_signer(OTHER_KEY), _heartbeat())) is Verdict.BAD_SIGNATURE
    unsigned = M.MAVLink(_Capture(), srcSystem=255, srcComponent=190)
    assert v.check(_frame(unsigned, _heartbeat())) is Verdict.UNSIGNED
    # one bit changed in the payload (CRC fixed up or not, the signature no longer holds)
    f = bytearray(_frame(tx, _heartbeat()))
    f[12] ^= 0x01
    assert v.check(bytes(f)) is Verdict.BAD_SIGNATURE


def test_verifier_new_streams_and_forged_future_stamps() -> None:
    now = signing.signing_timestamp()
    v = SignatureVerifier(KEY, now)
    old = _signer(KEY, sysid=7)
    old.signing.timestamp = now - signing.NEW_STREAM_WINDOW - 1000  # a stream 1 min + 10 ms old
    assert v.check(_frame(old, _heartbeat())) is Verdict.STALE_STREAM
    # a frame stamped a day ahead but signed with another key must not make the real stream
    # look old (pymavlink records the stamp before it checks the signature)
    real = _signer(KEY, sysid=9, link_id=1)
    forged = _signer(OTHER_KEY, sysid=9, link_id=1)
    forged.signing.timestamp = now + 100_000 * 86400
    assert v.check(_frame(forged, _heartbeat())) is Verdict.BAD_SIGNATURE
    assert v.check(_frame(real, _heartbeat())) is Verdict.OK


def test_controller_pin_rules() -> None:
    pin = ControllerPin()
    a, b = ("127.0.0.1", 40000), ("127.0.0.1", 40001)
    # a parameter tool before the flight does not pin
    assert pin.admit("PARAM_SET", 1, b, 0.0) and pin.system is None
    assert pin.admit("COMMAND_LONG", 1, a, 0.1) and (pin.system, pin.address) == (1, a)
    assert not pin.admit("COMMAND_LONG", 1, b, 0.2)  # same system id, another address
    assert not pin.admit("SET_ATTITUDE_TARGET", 200, a, 0.3)  # another system, same address
    assert not pin.admit("PARAM_SET", 200, b, 0.3)
    assert not pin.admit("SETUP_SIGNING", 200, b, 0.3)
    assert pin.admit("HEARTBEAT", 200, b, 0.3)  # not a command: the FC answers anyone
    assert pin.foreign == 4
    # heard from (any message) keeps the pin; silence past PIN_RELEASE_S lets it fall
    assert pin.admit("HEARTBEAT", 1, a, 9.0)
    assert not pin.admit("COMMAND_LONG", 1, b, 9.0 + PIN_RELEASE_S - 0.1)
    assert pin.admit("COMMAND_LONG", 1, b, 9.0 + PIN_RELEASE_S + 0.1) and pin.address == b


def test_key_storage_is_read_at_boot_and_refused_when_readable(tmp_path: Path) -> None:
    f = tmp_path / "fc.key"
    signing.write_key_file(f, KEY)
    assert SignControl(key_file=f).key == KEY
    os.chmod(f, 0o644)
    with pytest.raises(ConfigError, match="0644"):
        SignControl(key_file=f)
    assert not SignControl(key_file=tmp_path / "none.key").active  # no file: unsigned


# --------------------------------------------------------------------------- on the FC


class Sender:
    """Another MAVLink sender on its own UDP socket (a stranger, or a second tool), counted
    for the rig's data-causal stepping; it can also put raw bytes on the wire (replays)."""

    def __init__(self, rig: FcRig, sysid: int, compid: int = 190, key: bytes | None = None):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.setblocking(False)
        self.addr = self.sock.getsockname()
        self.fc = ("127.0.0.1", rig.fc.port)
        self.sent = 0
        self.frames: list[bytes] = []
        self.mav = M.MAVLink(self, srcSystem=sysid, srcComponent=compid)
        if key is not None:
            s = self.mav.signing
            s.secret_key, s.link_id, s.sign_outgoing = key, 5, True
            s.timestamp = signing.signing_timestamp()
        rig.expect_from(self.addr, lambda: self.sent)

    def write(self, buf: bytes) -> None:
        self.frames.append(bytes(buf))
        self.raw(bytes(buf))

    def raw(self, frame: bytes) -> None:
        self.sock.sendto(frame, self.fc)
        self.sent += 1

    def received(self) -> int:
        n = 0
        with contextlib.suppress(BlockingIOError):
            while True:
                self.sock.recv(65535)
                n += 1
        return n

    def close(self) -> None:
        self.sock.close()


def _tilt_deg(rig: FcRig) -> float:
    phi, th, _ = euler_zyx(rig.world.state().R_IB)
    return float(max(abs(phi), abs(th)) * 57.29577951308232)


@pytest.mark.timeout(300)
def test_unsigned_setpoints_and_commands_refused_in_flight() -> None:
    """A signing FC in the air: a stranger's unsigned SET_ATTITUDE_TARGET stream (30° roll) and
    OFFBOARD request change nothing and are counted; the same stream signed by the controller is
    flown, so the setpoints themselves were fine."""
    cl = Client(signing_key=KEY)
    rig = FcRig(client_port=cl.port, signing_key=KEY, signing_link_id=1)
    evil = Sender(rig, sysid=254)
    try:
        _takeoff(rig, cl)
        assert rig.fc.mode is FlightMode.AUTO_LOITER
        hb = cl.msgs["HEARTBEAT"][-1]
        assert hb.get_signed()  # what the FC sends is signed
        z0, sp0 = rig.world.state().p_I[2], rig.fc.sp
        c0 = rig.fc.link.sign.counters.rx_unsigned
        n = 0
        q = [0.9659258, 0.258819, 0.0, 0.0]  # 30° roll
        for k in range(60):
            evil.mav.set_attitude_target_send(0, 1, 1, 0b111, q, 0, 0, 0, 0.8)
            n += 1
            if k == 10:
                evil.mav.command_long_send(1, 1, M.MAV_CMD_DO_SET_MODE, 0, 1, 6, 0, 0, 0, 0, 0)
                n += 1
            _run(rig, cl, 0.02)
        assert rig.fc.link.datagrams_from(evil.addr) == n  # the FC read every one
        assert rig.fc.link.sign.counters.rx_unsigned - c0 == n
        assert rig.fc.mode is FlightMode.AUTO_LOITER and rig.fc.sp is sp0
        assert _tilt_deg(rig) < 3.0 and abs(rig.world.state().p_I[2] - z0) < 0.3
        assert evil.received() == 0  # a stranger earns no telemetry either
        # the controller's signed stream of the same setpoints is taken
        for _ in range(10):
            _stream_attitude(cl, 0.8, (0.5236, 0.0, 0.0))
            _run(rig, cl, 0.02)
        assert rig.fc.sp is not sp0
    finally:
        evil.close()
        rig.close()
        cl.close()


@pytest.mark.timeout(300)
def test_foreign_system_or_address_is_ignored() -> None:
    """No signing: the pin alone. The controller arms; a datagram from system 200, and one
    claiming the controller's system id from another address, cannot disarm it, switch its mode
    or set a setpoint; each is counted. The controller's own disarm works."""
    cl = Client()
    rig = FcRig(client_port=cl.port)
    foreign = Sender(rig, sysid=200)
    spoof = Sender(rig, sysid=255)
    try:
        _run(rig, cl, 0.3)
        _cmd(cl, M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        _run(rig, cl, 0.2)
        assert rig.fc.armed and rig.fc.io.pin.system == 255
        sp0 = rig.fc.sp
        for s in (foreign, spoof):
            s.mav.command_long_send(
                1, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 21196, 0, 0, 0, 0, 0
            )
            s.mav.set_attitude_target_send(0, 1, 1, 0b111, [1.0, 0, 0, 0], 0, 0, 0, 0.9)
            s.mav.command_long_send(1, 1, M.MAV_CMD_DO_SET_MODE, 0, 1, 4, 6, 0, 0, 0, 0)
        _run(rig, cl, 0.2)
        assert rig.fc.link.datagrams_from(foreign.addr) == 3
        assert rig.fc.link.datagrams_from(spoof.addr) == 3
        assert rig.fc.armed and rig.fc.sp is sp0 and rig.fc.mode is FlightMode.AUTO_LOITER
        assert rig.fc.io.pin.foreign == 6
        assert cl.acks(400) == [M.MAV_RESULT_ACCEPTED]  # no ACK for the refused ones either
        _cmd(cl, M.MAV_CMD_COMPONENT_ARM_DISARM, 0)
        _run(rig, cl, 0.2)
        assert not rig.fc.armed
    finally:
        foreign.close()
        spoof.close()
        rig.close()
        cl.close()


@pytest.mark.timeout(300)
def test_replayed_and_wrongly_signed_commands_are_dropped() -> None:
    """The controller signs an ARM and a DISARM; the recorded ARM frame played back, and an ARM
    signed with another key, leave the vehicle disarmed and are counted."""
    rig = FcRig(signing_key=KEY)
    gcs = Sender(rig, sysid=255, key=KEY)
    wrong = Sender(rig, sysid=255, key=OTHER_KEY)
    try:
        rig.run(0.2)
        gcs.mav.command_long_send(1, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
        arm_frame = gcs.frames[-1]
        rig.run(0.2)
        assert rig.fc.armed
        gcs.mav.command_long_send(1, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 0, 0, 0, 0, 0, 0)
        rig.run(0.2)
        assert not rig.fc.armed
        c = rig.fc.link.sign.counters
        gcs.raw(arm_frame)
        rig.run(0.2)
        assert not rig.fc.armed and c.rx_replayed == 1
        wrong.mav.command_long_send(1, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
        rig.run(0.2)
        assert not rig.fc.armed and c.rx_bad_signature == 1
        assert gcs.received() > 0 and wrong.received() == 0
    finally:
        gcs.close()
        wrong.close()
        rig.close()


class _FcOnWallClock:
    """The FC alone, its I/O polled on the wall clock in a thread (``keys provision`` is a
    wall-clock tool, as on the bench)."""

    def __init__(self, peer_port: int, key_file: Path) -> None:
        self.fc = FlightController(
            mav_port=0, peer=("127.0.0.1", peer_port), signing_key_file=str(key_file)
        )
        self.stop = threading.Event()
        self.th = threading.Thread(target=self._run, daemon=True)
        self.th.start()

    def _run(self) -> None:
        t0 = time.monotonic()
        while not self.stop.is_set():
            self.fc.poll_io(time.monotonic() - t0)
            time.sleep(0.002)

    def close(self) -> None:
        self.stop.set()
        self.th.join(timeout=5)
        self.fc.close()


@pytest.mark.timeout(60)
def test_keys_provision_sets_the_fc_key_and_only_the_key_holder_can_change_it(
    tmp_path: Path,
) -> None:
    from bridge.app.keys import provision

    storage = tmp_path / "sd" / "mavlink.key"
    storage.parent.mkdir()
    port = free_udp_port()
    fc = _FcOnWallClock(port, storage)
    url = f"udpin:127.0.0.1:{port}"
    try:
        assert not fc.fc.link.sign.active
        assert asyncio.run(provision(url, KEY, timeout_s=5.0)) == (1, 1)
        assert fc.fc.link.sign.key == KEY
        # written to its storage, 0600, in the bridge's key-file format
        assert stat.S_IMODE(storage.stat().st_mode) == 0o600
        assert signing.read_key_file(storage) == KEY
        # an unsigned SETUP_SIGNING is dropped now: a new key needs the old one
        with pytest.raises(DeviceTimeout):
            asyncio.run(provision(url, OTHER_KEY, timeout_s=2.0))
        assert fc.fc.link.sign.key == KEY and fc.fc.link.sign.counters.rx_unsigned > 0
        assert asyncio.run(provision(url, OTHER_KEY, old_key=KEY, timeout_s=5.0)) == (1, 1)
        assert fc.fc.link.sign.key == OTHER_KEY and signing.read_key_file(storage) == OTHER_KEY
    finally:
        fc.close()
    # the FC boots signing with the stored key
    again = FlightController(mav_port=0, peer=None, signing_key_file=str(storage))
    try:
        assert again.link.sign.key == OTHER_KEY
    finally:
        again.close()


# --- the SITL world and aerograsp sim ------------------------------------------------------


@pytest.mark.timeout(60)
def test_world_fc_boots_signing_from_its_key_storage(tmp_path: Path) -> None:
    from sim.scenario import ClockConfig, WorldConfig
    from sim.world import World, describe

    f = tmp_path / "fc.key"
    signing.write_key_file(f, KEY)
    cfg = WorldConfig(
        clock=ClockConfig(lockstep=True, wait_for_follower=False), mav_port=0,
        mav_peer=("127.0.0.1", 9), with_servos=False, with_mocap=False, with_zenoh=False,
        with_target=False, fc_signing_key_file=str(f),
    )  # fmt: skip
    with World(cfg) as w:
        ep = w.endpoints()
        assert ep["mavlink"]["signing"] and w.fc is not None and w.fc.link.sign.key == KEY
        assert "signed" in describe(ep)
        w.run_for(0.1)
        assert w.counters()["mavlink"]["signing"] == 1
    os.chmod(f, 0o640)
    with pytest.raises(ConfigError, match="group or others"), World(cfg):
        pass


def test_run_signing_makes_private_key_files_and_removes_them() -> None:
    from bridge.app.sim_demo import run_signing, sitl_config

    with run_signing() as sg:
        assert sg.bridge_key_file is not None
        bridge_key = Path(sg.bridge_key_file)
        fc_key = Path(sg.world_args[sg.world_args.index("--signing-key-file") + 1])
        assert signing.read_key_file(bridge_key) == signing.read_key_file(fc_key)
        assert stat.S_IMODE(bridge_key.parent.stat().st_mode) == 0o700
        ep = {
            "mavlink": {"bridge_url": "udpin:127.0.0.1:14540", "signing": True},
            "arm_pty": "/dev/null", "zenoh_listen": ["tcp/127.0.0.1:7447"],
        }  # fmt: skip
        cfg = sitl_config(ep, bridge_key.parent, signing_key_file=sg.bridge_key_file)
        assert cfg.vehicle.signing and cfg.vehicle.signing_key_file == sg.bridge_key_file
        with pytest.raises(ConfigError, match="needs its key"):
            sitl_config(ep, bridge_key.parent)  # a signing FC and an unsigned bridge
    assert not bridge_key.parent.exists()
    with run_signing(False) as sg:
        assert sg.world_args == [] and sg.bridge_key_file is None
