"""The ROS 2 view over real Zenoh sessions on loopback, seen as an rmw_zenoh node would see it.

A router session stands in for ``rmw_zenohd``; the service's ROS 2 view connects to it as a
peer (the default, as rmw_zenoh's own sessions); a second session, a client, subscribes to the domain's topic keys and queries its
liveliness tokens. Everything received is checked field by field against the formats of rmw_zenoh
(docs/design.md, liveliness_utils.cpp, attachment_helpers.cpp): the topic key, the tokens, the
attachment; the payloads are decoded by ``rosbags`` and the type hashes in the keys are rosbags'.
"""

from __future__ import annotations

import math
import threading
import time
from typing import Any

import numpy as np
import pytest

from bridge.app import config as cfgmod
from bridge.app.service import live_view
from bridge.core.frames import rot_to_quat, rot_zyx
from bridge.errors import LinkError
from bridge.types import RigidBodyPose, Stamp
from drivers.zenoh_session import free_tcp_endpoint, open_session

rosbags_typesys = pytest.importorskip("rosbags.typesys")
pytest.importorskip("xxhash")
TS = rosbags_typesys.get_typestore(rosbags_typesys.Stores.ROS2_JAZZY)

ODOM = "nav_msgs/msg/Odometry"
POSE = "geometry_msgs/msg/PoseStamped"


class StepClock:
    """The bridge clock, stepped by the test."""

    def __init__(self, t: float) -> None:
        self.t = t

    def now(self) -> float:
        return self.t

    async def sleep_until(self, t: float) -> None:  # pragma: no cover - not used here
        raise NotImplementedError


class Mocap:
    """The mocap backend's ``latest(name)``: fixed NED poses, as the Zenoh backend gives them."""

    def __init__(self) -> None:
        q = rot_to_quat(rot_zyx(0.0, 0.0, math.pi / 2))  # facing east
        self.poses = {
            "hex": RigidBodyPose("hex", Stamp(5.0, 100.25), np.array([1.0, 2.0, -3.0]), q),
            "target": RigidBodyPose(
                "target", Stamp(5.0, 100.5), np.array([4.0, 0.0, -0.5]), np.array([1.0, 0, 0, 0])
            ),
        }

    def latest(self, name: str) -> RigidBodyPose | None:
        return self.poses.get(name)


def _wait(pred: Any, timeout: float = 20.0) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(0.05)
    return bool(pred())


def _tick(t: float, phase: str = "approach") -> dict[str, Any]:
    return {
        "kind": "tick",
        "t": t,
        "phase": phase,
        "p_b_I": [1.0, 2.0, -3.0],  # 1 m north, 2 m east, 3 m up
        "v_b_I": [0.0, 2.0, -1.0],  # east 2 m/s, climbing 1 m/s
        "euler": [0.0, 0.0, math.pi / 2],  # facing east
        "p_t_I": [4.0, 0.0, -0.5],
        "v_t_I": [0.7, 0.0, 0.0],
    }


@pytest.fixture
def router() -> Any:
    ep = free_tcp_endpoint()
    r = open_session("router", [ep], [])
    yield ep
    r.close()


def test_topics_tokens_and_attachments_as_rmw_zenoh_has_them(router: str) -> None:
    cfg = cfgmod.parse(
        f'[ros2]\nenable = true\nconnect = ["{router}"]\nnamespace = "/lab"\nclock = true\n'
        "[telemetry]\nrate_hz = 20\n"
    )
    sub = open_session("client", [], [router])
    got: list[tuple[str, bytes, bytes | None]] = []
    lock = threading.Lock()

    def on_sample(s: Any) -> None:
        att = s.attachment.to_bytes() if s.attachment is not None else None
        with lock:
            got.append((str(s.key_expr), bytes(s.payload.to_bytes()), att))

    subscriber = sub.declare_subscriber("0/**", on_sample)
    clock = StepClock(100.0)
    live = live_view(cfg, clock, Mocap())
    try:
        zid = str(live.node.session.info.zid())
        # the graph: one node token and one publisher token per topic
        tokens: list[str] = []
        assert _wait(lambda: len(_tokens(sub, tokens)) >= 8), tokens
        node_tok = [k for k in tokens if "/NN/" in k]
        assert node_tok == [f"@ros2_lv/0/{zid}/0/0/NN/%/%lab/aerograsp"]
        pubs = {}
        for k in tokens:
            p = k.split("/")
            if p[5] != "MP":
                continue
            assert len(p) == 13, k
            assert p[:4] == ["@ros2_lv", "0", zid, "0"] and p[4].isdigit() and p[4] != "0"
            assert p[6:9] == ["%", "%lab", "aerograsp"]
            pkg, sub_, name = _ros_type(p[10])
            assert p[11] == TS.hash_rihs01(f"{pkg}/{sub_}/{name}")  # rosbags' hash, not ours
            assert p[12] == "::,10:,:,:,,"  # reliable, volatile, keep last 10
            pubs[p[9].replace("%", "/")] = k
        assert sorted(pubs) == [
            "/clock", "/lab/mission/phase", "/lab/mocap/hex/pose", "/lab/mocap/target/pose",
            "/lab/target/odom", "/lab/vehicle/odom", "/tf",
        ]  # fmt: skip
        time.sleep(0.5)  # the subscriber's interest reaches the publisher through the router
        t_wall0 = time.time_ns()
        for i in range(3):
            clock.t = 100.0 + 0.05 * i
            live.write(_tick(0.05 * i), "")
        t_wall1 = time.time_ns()
        odom_key = _data_key(pubs["/lab/vehicle/odom"])
        assert _wait(lambda: sum(k == odom_key for k, _, _ in _snapshot(got, lock)) >= 3)
        assert _wait(lambda: len({k for k, _, _ in _snapshot(got, lock)}) >= 7)
    finally:
        live.close()
        subscriber.undeclare()
    samples = _snapshot(got, lock)
    by_key: dict[str, list[tuple[bytes, bytes | None]]] = {}
    for k, payload, att in samples:
        by_key.setdefault(k, []).append((payload, att))
    assert set(by_key) == {_data_key(t) for t in pubs.values()}

    # attachments: sequence from 1, publication time on the system clock, the publisher's GID
    import xxhash
    from zenoh import ZBytes, ext

    for topic, tok in pubs.items():
        h = xxhash.xxh3_128(tok.encode()).intdigest()
        gid = (h & (2**64 - 1)).to_bytes(8, "little") + (h >> 64).to_bytes(8, "little")
        seqs = []
        for _, att in by_key[_data_key(tok)]:
            assert att is not None and len(att) == 33, topic
            seq, ts, g = ext.z_deserialize(tuple[ext.Int64, ext.Int64, bytes], ZBytes(att))
            assert g == gid, topic
            assert t_wall0 - 10**9 <= ts <= t_wall1 + 10**9
            seqs.append(seq)
        assert seqs == list(range(1, len(seqs) + 1)), topic

    # payloads, decoded by rosbags: ROS frames (ENU world, FLU body), bridge-clock stamps
    odoms = [TS.deserialize_cdr(p, ODOM) for p, _ in by_key[_data_key(pubs["/lab/vehicle/odom"])]]
    assert [o.header.stamp.sec + o.header.stamp.nanosec * 1e-9 for o in odoms] == pytest.approx(
        [100.0, 100.05, 100.1]
    )
    o = odoms[0]
    assert (o.header.frame_id, o.child_frame_id) == ("map", "base_link")
    pos = o.pose.pose.position
    assert (pos.x, pos.y, pos.z) == pytest.approx((2.0, 1.0, 3.0))  # east, north, up
    q = o.pose.pose.orientation
    assert (q.x, q.y, q.z, q.w) == pytest.approx((0.0, 0.0, 0.0, 1.0), abs=1e-12)  # facing east
    v = o.twist.twist.linear
    assert (v.x, v.y, v.z) == pytest.approx((2.0, 0.0, 1.0), abs=1e-12)  # forward and up

    t_odom = TS.deserialize_cdr(by_key[_data_key(pubs["/lab/target/odom"])][0][0], ODOM)
    assert t_odom.child_frame_id == "target"
    tp = t_odom.pose.pose.position
    assert (tp.x, tp.y, tp.z) == pytest.approx((0.0, 4.0, 0.5))

    hex_pose = [
        TS.deserialize_cdr(p, POSE) for p, _ in by_key[_data_key(pubs["/lab/mocap/hex/pose"])]
    ]
    assert len(hex_pose) == 1  # one mocap sample, published once
    assert hex_pose[0].header.stamp.sec == 100 and hex_pose[0].header.stamp.nanosec == 250_000_000
    hp = hex_pose[0].pose.position
    assert (hp.x, hp.y, hp.z) == pytest.approx((2.0, 1.0, 3.0))

    tf = TS.deserialize_cdr(by_key[_data_key(pubs["/tf"])][0][0], "tf2_msgs/msg/TFMessage")
    assert [(x.header.frame_id, x.child_frame_id) for x in tf.transforms] == [
        ("map", "base_link"), ("map", "target"),
    ]  # fmt: skip
    phase = by_key[_data_key(pubs["/lab/mission/phase"])]
    assert [TS.deserialize_cdr(p, "std_msgs/msg/String").data for p, _ in phase] == ["approach"]
    clk = TS.deserialize_cdr(by_key[_data_key(pubs["/clock"])][-1][0], "rosgraph_msgs/msg/Clock")
    assert clk.clock.sec == 100 and clk.clock.nanosec == pytest.approx(100_000_000, abs=1)

    # closing the view takes its tokens off the graph
    left: list[str] = []
    assert _wait(lambda: not _tokens(sub, left), 10.0), left
    sub.close()


def _tokens(session: Any, out: list[str]) -> list[str]:
    out.clear()
    for reply in session.liveliness().get("@ros2_lv/0/**", timeout=2.0):
        if reply.ok is not None:
            out.append(str(reply.ok.key_expr))
    return out


def _snapshot(got: list[Any], lock: threading.Lock) -> list[Any]:
    with lock:
        return list(got)


def _ros_type(dds: str) -> tuple[str, str, str]:
    pkg, sub, dds_, name = dds.split("::")
    assert dds_ == "dds_" and name.endswith("_")
    return pkg, sub, name[:-1]


def _data_key(token: str) -> str:
    """rmw_zenoh's topic key from a publisher token: <domain>/<topic>/<type>/<hash>."""
    p = token.split("/")
    return f"{p[1]}/{p[9].replace('%', '/').strip('/')}/{p[10]}/{p[11]}"


def test_off_by_default() -> None:
    assert live_view(cfgmod.parse("")) is None


def test_starts_before_the_router_and_is_seen_once_it_is_up() -> None:
    ep = free_tcp_endpoint()  # nobody listens there yet
    cfg = cfgmod.parse(f'[ros2]\nenable = true\nconnect = ["{ep}"]\n')  # peer, the default
    clock = StepClock(7.0)
    live = live_view(cfg, clock, None)  # must not wait for, or fail without, the router
    router = open_session("router", [ep], [])
    sub = open_session("client", [], [ep])
    try:
        got: list[str] = []
        subscriber = sub.declare_subscriber("0/**", lambda s: got.append(str(s.key_expr)))
        tokens: list[str] = []
        assert _wait(lambda: len(_tokens(sub, tokens)) >= 5), tokens  # NN + 2 odom, tf, phase

        def tick_seen() -> bool:
            live.write(_tick(0.0), "")
            return any("/vehicle/odom/" in k for k in got)

        assert _wait(tick_seen)
        subscriber.undeclare()
    finally:
        live.close()
        sub.close()
        router.close()


def test_client_mode_without_router_is_one_clear_error() -> None:
    ep = free_tcp_endpoint()
    cfg = cfgmod.parse(f'[ros2]\nenable = true\nmode = "client"\nconnect = ["{ep}"]\n')
    with pytest.raises(LinkError, match="Zenoh client session"):
        live_view(cfg, StepClock(0.0), None)
