"""OptiTrack emulator: clock, noise, latency, dropouts, NatNet over real UDP, Zenoh over a real
session."""

from __future__ import annotations

import math
import socket
import threading
import time

import numpy as np
import pytest

from bridge.core.frames import quat_from_euler_zyx, quat_to_rot
from drivers.mocap import natnet as nn
from drivers.mocap import payload as pl
from drivers.mocap.frames import MotiveAlignment, RigidBodyMount, UpAxis, motive_to_ned
from drivers.zenoh_session import free_tcp_endpoint, open_session
from sim.mocap import EmulatedBody, OptiTrackEmulator

HEX = EmulatedBody("hex", 1, RigidBodyMount(r_po_B=np.array([0.0, 0.0, 0.08])))
TGT = EmulatedBody("target", 2)
Q_HEX = quat_from_euler_zyx(0.05, -0.02, 0.7)
TRUTH = {
    "hex": (np.array([1.0, 2.0, -1.5]), Q_HEX),
    "target": (np.array([0.5, 0.0, -0.5]), np.array([1.0, 0, 0, 0])),
}


def _run(
    emu: OptiTrackEmulator, t_end: float, dt: float = 1e-3, t0: float = 0.0
) -> list[nn.FrameOfData]:
    out = []
    for i in range(round((t_end - t0) / dt)):
        out += emu.step(t0 + i * dt, TRUTH)
    return out


def test_rate_latency_and_clock() -> None:
    emu = OptiTrackEmulator(
        [HEX, TGT], rate_hz=240, natnet_port=None, seed=1, clock_drift_ppm=200.0
    )
    frames = _run(emu, 1.0)
    # 240 frames per second of mocap time; the mocap clock runs 200 ppm fast
    assert abs(len(frames) - 240 * 1.0002) <= 2
    f = emu.clock_frequency
    lat = np.array([(fr.stamp_transmit - fr.stamp_mid_exposure) / f for fr in frames])
    assert (
        lat.min() >= 0.005 and np.median(lat) < 0.0065 and lat.max() < 0.008
    )  # ~5 ms + jitter + 1 ms step
    mids = np.array([fr.stamp_mid_exposure for fr in frames]) / f
    assert np.all(np.diff(mids) > 0)
    assert abs(np.median(np.diff(mids)) - 1 / 240) < 1.1e-3  # quantised by the 1 ms world step
    assert [fr.frame_number for fr in frames] == list(
        range(frames[0].frame_number, frames[0].frame_number + len(frames))
    )
    # stamps are on the mocap clock: offset + (1 + drift) t_sim
    assert abs(mids[0] - emu.mocap_time(0.0)) < 1e-6
    assert all(fr.stamp_mid_exposure < fr.stamp_data_received <= fr.stamp_transmit for fr in frames)


@pytest.mark.parametrize(("rate", "lat"), [(120, 0.008), (360, 0.004)])
def test_default_latency_by_rate(rate: int, lat: float) -> None:
    emu = OptiTrackEmulator([HEX], rate_hz=rate, natnet_port=None, latency_jitter_s=0.0)
    frames = _run(emu, 0.2, dt=1e-4)
    d = [(fr.stamp_transmit - fr.stamp_mid_exposure) / emu.clock_frequency for fr in frames]
    assert abs(np.median(d) - lat) < 2e-4


def test_pose_in_motive_frame_with_noise_stats() -> None:
    emu = OptiTrackEmulator([HEX, TGT], natnet_port=None, seed=3, pos_noise_std_m=1e-4)
    frames = _run(emu, 2.0)
    align = MotiveAlignment(UpAxis.Y)
    pos, errs = [], []
    for fr in frames:
        rb = fr.rigid_bodies[0]
        assert rb.id == 1 and rb.tracking_valid
        qx, qy, qz, qw = rb.quaternion
        p_I, q_IB = motive_to_ned(rb.position, [qw, qx, qy, qz], align, HEX.mount)
        pos.append(p_I)
        R_err = quat_to_rot(q_IB).T @ quat_to_rot(Q_HEX)
        errs.append(math.acos(max(-1.0, min(1.0, (np.trace(R_err) - 1) / 2))))
    pos_a = np.array(pos)
    assert np.allclose(pos_a.mean(axis=0), TRUTH["hex"][0], atol=2e-5)
    # the target has no pivot offset: its spread is the position noise alone (the hex's also
    # carries rotation noise × the 8 cm lever arm)
    tgt = np.array([fr.rigid_bodies[1].position for fr in frames])
    assert np.allclose(tgt.std(axis=0), 1e-4, rtol=0.25)
    assert np.all(pos_a.std(axis=0) >= 0.8e-4)
    assert np.mean(errs) < math.radians(0.3)
    # Y-up: the hex pivot is 1.5 + 0.08·cos(tilt) m up, i.e. Motive y ≈ 1.58
    assert abs(frames[0].rigid_bodies[0].position[1] - 1.58) < 0.01
    # markers of the marker set sit around the pivot
    assert (
        np.linalg.norm(
            np.array(frames[0].marker_sets[0].markers[0]) - frames[0].rigid_bodies[0].position
        )
        < 0.1
    )


def test_dropouts_seeded_and_missing_truth() -> None:
    a = OptiTrackEmulator([HEX, TGT], natnet_port=None, seed=5, dropout_prob=0.2)
    b = OptiTrackEmulator([HEX, TGT], natnet_port=None, seed=5, dropout_prob=0.2)
    fa, fb = _run(a, 2.0), _run(b, 2.0)
    assert fa == fb  # same seed, same world steps: identical streams
    lost = sum(not rb.tracking_valid for fr in fa for rb in fr.rigid_bodies)
    n = sum(len(fr.rigid_bodies) for fr in fa)
    assert abs(lost / n - 0.2) < 0.04
    emu = OptiTrackEmulator([HEX, TGT], natnet_port=None)
    out = []
    for i in range(50):
        out += emu.step(i * 1e-3, {"hex": TRUTH["hex"]})
    assert out and all(
        not fr.rigid_bodies[1].tracking_valid and fr.rigid_bodies[0].tracking_valid for fr in out
    )


def test_slow_world_steps_skip_frames() -> None:
    emu = OptiTrackEmulator([HEX], natnet_port=None, latency_s=0.0, latency_jitter_s=0.0)
    frames = _run(emu, 1.0, dt=0.01)  # 100 Hz world, 240 Hz cameras
    assert 95 <= len(frames) <= 101
    assert emu.counters.frames_skipped > 100


def _recv(
    sock: socket.socket, emu: OptiTrackEmulator, t: list[float], want: int, timeout: float = 3.0
) -> tuple[int, bytes]:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        t[0] += 1e-3
        emu.step(t[0], TRUTH)
        try:
            data = sock.recv(65536)
        except BlockingIOError:
            time.sleep(1e-4)
            continue
        mid, payload = nn.decode_packet(data)
        if mid == want:
            return mid, payload
    raise AssertionError(f"no message {want}")


@pytest.mark.timeout(20)
@pytest.mark.parametrize("version", [(4, 1), (3, 1)])
def test_natnet_unicast_over_loopback(version: tuple[int, int]) -> None:
    with OptiTrackEmulator([HEX, TGT], natnet_version=version, seed=2) as emu:
        server = emu.natnet_address
        c = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        c.bind(("127.0.0.1", 0))
        c.setblocking(False)
        t = [0.0]
        try:
            c.sendto(b"\x07\x00garbage", server)  # counted, ignored
            c.sendto(nn.encode_connect(), server)
            _, p = _recv(c, emu, t, nn.MessageId.SERVERINFO)
            si = nn.decode_server_info(p)
            assert si.version == version and si.high_res_clock_frequency == emu.clock_frequency
            c.sendto(nn.encode_empty(nn.MessageId.REQUEST_MODELDEF) + b"\0", server)
            _, p = _recv(c, emu, t, nn.MessageId.MODELDEF)
            assert nn.rigid_body_names(nn.decode_model_def(p, si.version)) == {
                1: "hex",
                2: "target",
            }
            _, p = _recv(c, emu, t, nn.MessageId.FRAMEOFDATA)
            fr = nn.decode_frame(p, si.version)
            assert [rb.id for rb in fr.rigid_bodies] == [1, 2]
            c.sendto(nn.encode_string_message(nn.MessageId.REQUEST, "Bitstream"), server)
            _, p = _recv(c, emu, t, nn.MessageId.RESPONSE)
            assert nn.decode_string(p) == f"Bitstream,{version[0]}.{version[1]}"
            c.sendto(nn.encode_string_message(nn.MessageId.REQUEST, "FlyToTheMoon"), server)
            _recv(c, emu, t, nn.MessageId.UNRECOGNIZED_REQUEST)
            assert emu.counters.natnet_bad_commands == 1
            # a silent client is forgotten after client_timeout_s of sim time
            assert len(emu.clients) == 1
            t[0] += emu.client_timeout_s + 0.1
            emu.step(t[0], TRUTH)
            assert emu.clients == []
        finally:
            c.close()


@pytest.mark.timeout(30)
def test_zenoh_output_real_session() -> None:
    ep = free_tcp_endpoint()
    emu_session = open_session("peer", listen=[ep])
    sub_session = open_session("peer", connect=[ep])
    got: list[tuple[str, bytes, float]] = []
    lock = threading.Lock()

    def cb(sample) -> None:  # type: ignore[no-untyped-def]
        with lock:
            got.append((str(sample.key_expr), sample.payload.to_bytes(), time.monotonic()))

    sub = sub_session.declare_subscriber("aerograsp/mocap/v1/rigid_body/*", cb)
    emu = OptiTrackEmulator([HEX, TGT], natnet_port=None, zenoh_session=emu_session, seed=9)
    try:
        emu.start()
        deadline = time.monotonic() + 5
        while not emu._publishers["hex"].matching_status.matching and time.monotonic() < deadline:
            time.sleep(0.01)
        t0 = time.monotonic()
        frames: list[nn.FrameOfData] = []
        i = 0
        while i < 500:  # 0.5 s of sim time, paced at real time so the stream is realistic
            t = i * 1e-3
            if time.monotonic() - t0 < t:
                time.sleep(2e-4)
                continue
            frames += emu.step(t, TRUTH)
            i += 1
        want = 2 * len(frames)
        deadline = time.monotonic() + 3
        while len(got) < want and time.monotonic() < deadline:
            time.sleep(0.01)
        with lock:
            samples = list(got)
        assert len(samples) == want == 2 * emu.counters.frames_emitted
        by_name: dict[str, list[pl.MocapSample]] = {"hex": [], "target": []}
        for key, raw, _ in samples:
            by_name[pl.name_from_key(key)].append(pl.decode(raw))
        hx = by_name["hex"]
        assert [s.frame_number for s in hx] == [f.frame_number for f in frames]
        s0 = hx[0]
        assert s0.rigid_body_id == 1 and s0.tracking_valid and not s0.z_up
        p_I, _ = motive_to_ned(s0.position, s0.quaternion_wxyz, MotiveAlignment(), HEX.mount)
        assert np.allclose(p_I, TRUTH["hex"][0], atol=5e-4)
        assert abs(s0.t_exposure - frames[0].stamp_mid_exposure / emu.clock_frequency) < 1e-6
        assert 0.005 <= s0.latency < 0.0075 and 0 < s0.latency_received < s0.latency
        print(f"zenoh emulator→subscriber: {len(samples)} samples, 0 lost")
    finally:
        emu.close()
        sub.undeclare()
        sub_session.close()
        emu_session.close()


@pytest.mark.timeout(30)
@pytest.mark.parametrize("version", [(4, 1), (3, 1)])
def test_third_party_natnet_sdk_client(version: tuple[int, int]) -> None:
    """OptiTrack's own Python sample client (PyPI ``natnetsdk``) decodes the emulator's stream,
    so a bug shared by our encoder and decoder cannot hide."""
    sdk = pytest.importorskip("natnetsdk.NatNetClient")
    errors: list[BaseException] = []
    old_hook = threading.excepthook
    threading.excepthook = lambda a: errors.append(a.exc_value)  # type: ignore[assignment,misc]
    got: list[tuple[int, tuple[float, ...], tuple[float, ...]]] = []
    frames_seen: list[int] = []
    with OptiTrackEmulator([HEX, TGT], natnet_version=version, seed=8) as emu:
        host, port = emu.natnet_address
        c = sdk.NatNetClient()
        c.set_client_address("127.0.0.1")
        c.set_server_address(host)
        c.command_port = port
        c.set_use_multicast(False)
        c.multicast_address = "255.255.255.255"  # the sample would otherwise join a group
        c.set_print_level(0)
        c.rigid_body_listener = lambda i, pos, rot: got.append((i, tuple(pos), tuple(rot)))
        c.new_frame_listener = lambda d: frames_seen.append(d["frame_number"])
        try:
            assert c.run()
            t0 = time.monotonic()
            asked = False
            while (t := time.monotonic() - t0) < 1.0:
                emu.step(t, TRUTH)
                if not asked and t > 0.2:
                    c.send_request(c.command_socket, c.NAT_REQUEST_MODELDEF, "", (host, port))
                    asked = True
                time.sleep(5e-4)
        finally:
            # the sample's data thread blocks in recvfrom without a timeout: wake it up to stop
            c.stop_threads = True
            with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as w:
                for s in (c.data_socket, c.command_socket):
                    if s is not None:
                        w.sendto(b"\x0a\x00\x00\x00", ("127.0.0.1", s.getsockname()[1]))
            n_before = len(errors)  # the sample's threads may trip over closed sockets below
            c.shutdown()
            threading.excepthook = old_hook
    assert not errors[:n_before], errors
    assert c.get_application_name() == "Motive"
    assert tuple(c.get_nat_net_version_server()[:2]) == version
    assert len(frames_seen) > 100 and emu.counters.natnet_modeldef_requests == 1
    sent = {f.frame_number: f for f in emu.emitted}
    n = 0
    for fn in frames_seen[-40:]:
        assert fn in sent  # the SDK read the same frame numbers …
    for i, pos, rot in got[-40:]:
        assert i in (1, 2)
        ref = [
            f
            for f in emu.emitted
            if any(rb.position == pytest.approx(pos) for rb in f.rigid_bodies)
        ]
        n += bool(ref)
        assert len(rot) == 4 and abs(sum(x * x for x in rot) - 1) < 1e-5  # … and unit (x, y, z, w)
    assert n >= 38  # … and the same poses (float32 on the wire)
