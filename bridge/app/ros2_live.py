"""The service's ROS 2 view (``[ros2] enable = true``; off by default): a live sink of the run log,
like the Foxglove view, that turns telemetry ticks into standard ROS 2 messages on rmw_zenoh's
key expressions (docs/ros2.md).

Topics, relative ones under ``ros2.namespace``:

| topic | type | from |
|---|---|---|
| ``mocap/<body>/pose`` | geometry_msgs/PoseStamped | the newest mocap pose of the vehicle and target bodies (at O and T) at each tick, each sample once |
| ``vehicle/odom``, ``target/odom`` | nav_msgs/Odometry | the estimates of the tick |
| ``/tf`` | tf2_msgs/TFMessage | world → vehicle, world → target |
| ``mission/phase`` | std_msgs/String | the mission phase, on each change and once a second |
| ``/clock`` | rosgraph_msgs/Clock | the bridge clock (``ros2.clock``) |

Frames are ROS's (REP 103/105): positions in the ENU world frame ``ros2.world_frame`` (whose
origin is mocap's NED origin), attitudes FLU → ENU, odometry twists in the body's FLU axes
(:mod:`drivers.ros2.enu`). Header stamps are on the bridge clock — the sim clock in SITL, the
NUC's monotonic clock on hardware: a mocap pose carries its mid-exposure time, an estimate the
time its tick was published; ``/clock`` gives ROS nodes (``use_sim_time``) the same clock.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from bridge.app.config import Config, Ros2Config
from bridge.clock import Clock
from bridge.core.frames import rot_to_quat, rot_zyx
from bridge.errors import ConfigError
from bridge.types import F64, RigidBodyPose
from drivers.ros2 import cdr
from drivers.ros2.enu import p_enu, q_enu_flu, v_flu

log = logging.getLogger(__name__)

PHASE_REPEAT_S = 1.0  # late subscribers see the phase within this (the topic is volatile)


def _vec(v: F64) -> cdr.Vector3:
    return cdr.Vector3(float(v[0]), float(v[1]), float(v[2]))


def _quat(q_wxyz: F64) -> cdr.Quaternion:
    return cdr.Quaternion(float(q_wxyz[1]), float(q_wxyz[2]), float(q_wxyz[3]), float(q_wxyz[0]))


def _finite(v: Any, n: int) -> F64 | None:
    """``v`` as a float array of ``n`` finite numbers, or None (a record's missing/NaN field)."""
    if not isinstance(v, list | tuple | np.ndarray) or len(v) != n:
        return None
    if any(x is None for x in v):
        return None
    a = np.asarray(v, dtype=float)
    return a if bool(np.all(np.isfinite(a))) else None


def pose_msg(stamp_s: float, frame: str, p_I: F64, q_IB: F64) -> cdr.PoseStamped:
    """A NED position and FRD → NED attitude as a PoseStamped in the ENU frame ``frame``."""
    header = cdr.Header(cdr.Time.from_seconds(stamp_s), frame)
    return cdr.PoseStamped(header, cdr.Pose(_vec(p_enu(p_I)), _quat(q_enu_flu(q_IB))))


def odometry_msg(
    stamp_s: float, frame: str, child: str, p_I: F64, v_I: F64, q_IB: F64
) -> cdr.Odometry:
    """Odometry of a body: pose in the ENU ``frame``, linear velocity in the body's FLU axes
    (``child``); angular velocity is not in the telemetry and stays zero, and the covariances
    are zero (not estimated here)."""
    header = cdr.Header(cdr.Time.from_seconds(stamp_s), frame)
    pose = cdr.Pose(_vec(p_enu(p_I)), _quat(q_enu_flu(q_IB)))
    return cdr.Odometry(header, child, pose, twist=cdr.Twist(_vec(v_flu(v_I, q_IB))))


def transform_msg(
    stamp_s: float, frame: str, child: str, p_I: F64, q_IB: F64
) -> cdr.TransformStamped:
    header = cdr.Header(cdr.Time.from_seconds(stamp_s), frame)
    return cdr.TransformStamped(header, child, _vec(p_enu(p_I)), _quat(q_enu_flu(q_IB)))


class Ros2Live:
    """Publishes on ``node`` (a :class:`drivers.ros2.node.RosNode`) what each tick record holds.

    ``clock``: the bridge clock (header stamps); ``latest``: the mocap backend's ``latest(name)``
    (None: no ``mocap/*`` topics); ``every``: publish odometry, TF and clock on every k-th tick.
    """

    def __init__(
        self,
        rc: Ros2Config,
        node: Any,
        clock: Clock,
        bodies: Sequence[str] = (),
        latest: Callable[[str], RigidBodyPose | None] | None = None,
        every: int = 1,
        owned: Any = None,
    ) -> None:
        from drivers.ros2.rmw_zenoh import name_token

        self.rc = rc
        self.node = node
        self._clock = clock
        self._latest = latest
        self._every = max(1, int(every))
        self._owned = owned  # a Zenoh session to close with the node
        self._ticks = 0
        self._phase: str | None = None
        self._phase_t = -math.inf
        self._last_pose: dict[str, float] = {}
        self.published = 0
        self._body_pubs: dict[str, Any] = {}
        if rc.mocap and latest is not None:
            for b in bodies:
                self._body_pubs[b] = node.advertise(f"mocap/{name_token(b)}/pose", cdr.PoseStamped)
        self._odom = (
            (
                node.advertise("vehicle/odom", cdr.Odometry),
                node.advertise("target/odom", cdr.Odometry),
            )
            if rc.odometry
            else None
        )
        self._tf = node.advertise("/tf", cdr.TFMessage) if rc.tf else None
        self._phase_pub = node.advertise("mission/phase", cdr.String) if rc.phase else None
        self._clock_pub = node.advertise("/clock", cdr.Clock) if rc.clock else None
        self._bodies = tuple(bodies)

    def _put(self, pub: Any, msg: Any) -> None:
        pub.publish(msg)
        self.published += 1

    def write(self, rec: dict[str, Any], line: str) -> None:
        if rec.get("kind") != "tick":
            return
        now = self._clock.now()
        self._mocap(now)
        phase = rec.get("phase")
        due = phase != self._phase or now - self._phase_t >= PHASE_REPEAT_S
        if self._phase_pub is not None and isinstance(phase, str) and due:
            self._put(self._phase_pub, cdr.String(phase))
            self._phase, self._phase_t = phase, now
        self._ticks += 1
        if (self._ticks - 1) % self._every:
            return
        if self._clock_pub is not None:
            self._put(self._clock_pub, cdr.Clock(cdr.Time.from_seconds(now)))
        rc = self.rc
        tfs: list[cdr.TransformStamped] = []
        p_b, v_b, eul = _finite(rec.get("p_b_I"), 3), _finite(rec.get("v_b_I"), 3), None
        e = _finite(rec.get("euler"), 3)
        if e is not None:
            eul = rot_to_quat(rot_zyx(float(e[0]), float(e[1]), float(e[2])))
        if p_b is not None and v_b is not None and eul is not None:
            if self._odom is not None:
                msg = odometry_msg(now, rc.world_frame, rc.vehicle_frame, p_b, v_b, eul)
                self._put(self._odom[0], msg)
            tfs.append(transform_msg(now, rc.world_frame, rc.vehicle_frame, p_b, eul))
        p_t, v_t = _finite(rec.get("p_t_I"), 3), _finite(rec.get("v_t_I"), 3)
        if p_t is not None and v_t is not None:
            # the target estimate has no attitude: the target's latest mocap attitude, if any
            q_t = self._attitude(self._bodies[1]) if len(self._bodies) > 1 else None
            q_t = q_t if q_t is not None else np.array([1.0, 0.0, 0.0, 0.0])
            if self._odom is not None:
                msg = odometry_msg(now, rc.world_frame, rc.target_frame, p_t, v_t, q_t)
                self._put(self._odom[1], msg)
            tfs.append(transform_msg(now, rc.world_frame, rc.target_frame, p_t, q_t))
        if self._tf is not None and tfs:
            self._put(self._tf, cdr.TFMessage(tuple(tfs)))

    def _attitude(self, body: str) -> F64 | None:
        pose = self._latest(body) if self._latest is not None else None
        return pose.q_IB if pose is not None and pose.tracking_valid else None

    def _mocap(self, now: float) -> None:
        if self._latest is None:
            return
        for body, pub in self._body_pubs.items():
            pose = self._latest(body)
            if pose is None or not pose.tracking_valid:
                continue
            t = pose.stamp.t_local
            if self._last_pose.get(body) == t:
                continue  # published already
            self._last_pose[body] = t
            self._put(pub, pose_msg(t, self.rc.world_frame, pose.p_I, pose.q_IB))

    def close(self) -> None:
        self.node.close()
        if self._owned is not None:
            self._owned.close()
            self._owned = None


def open_ros2_live(cfg: Config, clock: Clock, mocap: Any = None) -> Ros2Live | None:
    """The ROS 2 view ``[ros2]`` asks for, on its own Zenoh session, or None when it is off.
    :class:`ConfigError` names what is missing; :class:`LinkError` a router that is not there
    (in client mode)."""
    rc = cfg.ros2
    if not rc.enable:
        return None
    try:
        import xxhash  # noqa: F401  (rmw_zenoh's GIDs are XXH3-128 hashes)
    except ImportError:
        raise ConfigError("ros2.enable needs xxhash (pip install 'aerograsp[ros2]')") from None
    from drivers.ros2.node import RosNode
    from drivers.zenoh_session import open_session

    session = open_session(rc.mode, rc.listen, rc.connect, config_file=rc.zenoh_config or None)
    try:
        node = RosNode(session, rc.domain_id, rc.namespace, rc.node_name)
        every = max(1, round(cfg.telemetry.rate_hz / rc.rate_hz))
        latest = getattr(mocap, "latest", None)
        bodies = (cfg.mocap.vehicle_body, cfg.mocap.target_body)
        return Ros2Live(rc, node, clock, bodies, latest, every, owned=session)
    except BaseException:
        session.close()  # type: ignore[no-untyped-call]
        raise
