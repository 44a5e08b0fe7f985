"""``aerograsp run --sim-clock`` with ``[ros2]`` on, against a lockstep world: what the service
publishes for ROS 2 is what its run log holds, in ROS's frames and on the sim clock.

A Zenoh router (standing in for ``rmw_zenohd``) runs in the test; the bridge's ROS 2 view connects
to it; a client subscribes to domain 0 and decodes every sample with ``rosbags``.
"""

from __future__ import annotations

import socket
import subprocess
import sys
import threading
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from sitl_helpers import bridge_config, free_port

from drivers.zenoh_session import free_tcp_endpoint, open_session

rosbags_typesys = pytest.importorskip("rosbags.typesys")
pytest.importorskip("xxhash")
TS = rosbags_typesys.get_typestore(rosbags_typesys.Stores.ROS2_JAZZY)


def _secs(stamp: Any) -> float:
    return float(stamp.sec + stamp.nanosec * 1e-9)


@pytest.mark.slow
@pytest.mark.timeout(900)  # liveness bound
def test_run_publishes_its_log_for_ros2_on_the_sim_clock(tmp_path: Path) -> None:
    from bridge.app.sim_demo import WorldProcess, world_args
    from bridge.app.telemetry import read_log

    router_ep = free_tcp_endpoint()
    router = open_session("router", [router_ep], [])
    sub = open_session("client", [], [router_ep])
    got: list[tuple[str, bytes]] = []
    lock = threading.Lock()

    def on_sample(s: Any) -> None:
        with lock:
            got.append((str(s.key_expr), bytes(s.payload.to_bytes())))

    subscriber = sub.declare_subscriber("0/**", on_sample)
    try:
        peer = free_port(socket.SOCK_DGRAM)
        zep = f"tcp/127.0.0.1:{free_port(socket.SOCK_STREAM)}"
        args = world_args("px4-com", "line", 0, 0.3, peer, zep, ["--lockstep"])
        with WorldProcess(args) as world:
            cfg = tmp_path / "sitl.toml"
            ros2 = f'[ros2]\nenable = true\nconnect = ["{router_ep}"]\nclock = true\n'
            cfg.write_text(bridge_config(world.endpoints, tmp_path / "runs", ros2))
            out = subprocess.run(
                [sys.executable, "-m", "bridge.cli", "run", "--config", str(cfg), "--sim-clock",
                 "--duration", "4"],
                capture_output=True, text=True, timeout=600,  # liveness bound
            )  # fmt: skip
        assert out.returncode == 4, out.stdout + out.stderr  # stopped at --duration, idle
    finally:
        subscriber.undeclare()
        sub.close()
        router.close()
    with lock:
        samples = list(got)

    def of(topic: str, ros_type: str) -> list[Any]:
        return [TS.deserialize_cdr(p, ros_type) for k, p in samples if k.startswith(f"0/{topic}/")]

    ticks = [
        r for r in read_log(next((tmp_path / "runs").glob("run-*.jsonl"))) if r["kind"] == "tick"
    ]
    odom = of("vehicle/odom", "nav_msgs/msg/Odometry")
    assert len(odom) >= 0.8 * len(ticks) > 40, (len(odom), len(ticks))  # 20 Hz for 4 s
    # every odometry message is a tick's estimate, in ENU: x = east, y = north, z = up
    enu = {(p[1], p[0], -p[2]) for p in (r["p_b_I"] for r in ticks if r.get("p_b_I"))}
    for o in odom:
        p = o.pose.pose.position
        assert (p.x, p.y, p.z) in enu
    # on the ground: the body up axis is the world's up, near zero height
    q = odom[-1].pose.pose.orientation
    assert 1 - 2 * (q.x**2 + q.y**2) > 0.99  # R[2, 2] of the quaternion
    assert abs(odom[-1].pose.pose.position.z) < 0.5
    # stamps on the sim clock: within the 4 s the run covered, increasing, and /clock agrees
    t_odom = [_secs(o.header.stamp) for o in odom]
    assert np.all(np.diff(t_odom) > 0) and t_odom[0] >= 0.0 and t_odom[-1] <= 4.5, t_odom[-3:]
    clocks = [_secs(c.clock) for c in of("clock", "rosgraph_msgs/msg/Clock")]
    assert clocks[-len(t_odom) :] == pytest.approx(t_odom[-len(clocks) :], abs=0.06)
    # mocap poses, each sample once, at their capture time on the same clock
    hexes = of("mocap/hex/pose", "geometry_msgs/msg/PoseStamped")
    t_hex = [_secs(m.header.stamp) for m in hexes]
    assert len(hexes) > 40 and np.all(np.diff(t_hex) > 0) and t_hex[-1] <= 4.5
    assert hexes[-1].header.frame_id == "map"
    assert [m.data for m in of("mission/phase", "std_msgs/msg/String")][:1] == ["idle"]
    tf = of("tf", "tf2_msgs/msg/TFMessage")
    assert tf and [t.child_frame_id for t in tf[-1].transforms] == ["base_link", "target"]
