"""The ROS 2 CDR codec, type hashes, rmw_zenoh names and the NED/FRD → ENU/FLU conversion, pure.

The CDR bytes are checked against ``rosbags`` (an independent, pure-Python ROS 2 message library
with the Jazzy type store): it decodes what we encode and we decode what it encodes, byte for
byte. Key expressions and tokens are checked against the examples of rmw_zenoh's
``docs/design.md``; the attachment against Zenoh's own serializer (``zenoh.ext``).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from bridge.core.frames import euler_zyx, quat_to_rot, rot_to_quat, rot_zyx
from bridge.errors import ConfigError, ProtocolError
from drivers.ros2 import cdr
from drivers.ros2.enu import R_enu_flu, p_enu, q_enu_flu, v_flu
from drivers.ros2.rmw_zenoh import (
    Attachment,
    Durability,
    NodeName,
    Qos,
    Reliability,
    gid_of,
    name_token,
    qualify,
    topic_keyexpr,
)
from drivers.ros2.typehash import hashable_json, referenced, rihs01

rosbags_typesys = pytest.importorskip("rosbags.typesys")
TS = rosbags_typesys.get_typestore(rosbags_typesys.Stores.ROS2_JAZZY)

# rmw_zenoh docs/design.md, "Topic and Service name mapping to Zenoh key expressions"
STRING_HASH = "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18"

ALL = [cdr.PoseStamped, cdr.Odometry, cdr.TFMessage, cdr.String, cdr.Clock]


# -- type hashes -------------------------------------------------------------------------------


def test_string_hash_is_the_one_rmw_zenoh_documents() -> None:
    assert rihs01("std_msgs/msg/String") == STRING_HASH


@pytest.mark.parametrize("store", ["ROS2_IRON", "ROS2_JAZZY", "ROS2_KILTED", "ROS2_LYRICAL"])
@pytest.mark.parametrize("cls", ALL)
def test_type_hashes_match_rosbags_in_every_distro_with_hashes(cls: type, store: str) -> None:
    ts = rosbags_typesys.get_typestore(getattr(rosbags_typesys.Stores, store))
    name = cdr.type_of(cls).name
    assert rihs01(name) == ts.hash_rihs01(name)


def test_hash_covers_referenced_types_sorted() -> None:
    refs = referenced("nav_msgs/msg/Odometry")
    assert refs == sorted(refs)
    assert "builtin_interfaces/msg/Time" in refs and "geometry_msgs/msg/Point" in refs
    assert "default_value" not in hashable_json("nav_msgs/msg/Odometry")


def test_dds_type_names() -> None:
    assert cdr.type_of(cdr.PoseStamped).dds_name == "geometry_msgs::msg::dds_::PoseStamped_"
    assert cdr.type_of(cdr.TFMessage).dds_name == "tf2_msgs::msg::dds_::TFMessage_"


# -- CDR against rosbags -----------------------------------------------------------------------


def _sample_odometry() -> cdr.Odometry:
    cov = tuple(float(i) for i in range(36))
    return cdr.Odometry(
        cdr.Header(cdr.Time(1700000000, 123456789), "map"),
        "base_link",
        cdr.Pose(cdr.Vector3(1.5, -2.25, 3.0), cdr.Quaternion(0.1, -0.2, 0.3, 0.9)),
        cov,
        cdr.Twist(cdr.Vector3(0.5, 0.0, -0.5), cdr.Vector3(0.01, 0.02, 0.03)),
        tuple(-x for x in cov),
    )


def test_odometry_decodes_with_rosbags_field_by_field() -> None:
    m = _sample_odometry()
    raw = cdr.encode(m)
    assert raw[:4] == b"\x00\x01\x00\x00"  # CDR_LE encapsulation
    o = TS.deserialize_cdr(raw, "nav_msgs/msg/Odometry")
    assert (o.header.stamp.sec, o.header.stamp.nanosec) == (1700000000, 123456789)
    assert o.header.frame_id == "map" and o.child_frame_id == "base_link"
    p, q = o.pose.pose.position, o.pose.pose.orientation
    assert (p.x, p.y, p.z) == (1.5, -2.25, 3.0)
    assert (q.x, q.y, q.z, q.w) == (0.1, -0.2, 0.3, 0.9)  # ROS order on the wire
    assert list(o.pose.covariance) == list(m.pose_covariance)
    assert (o.twist.twist.linear.x, o.twist.twist.linear.z) == (0.5, -0.5)
    assert o.twist.twist.angular.z == 0.03
    assert list(o.twist.covariance) == list(m.twist_covariance)
    # and rosbags' own encoding of the same message is byte for byte ours
    assert TS.serialize_cdr(o, "nav_msgs/msg/Odometry") == raw


def test_pose_stamped_tf_string_clock_bytes_equal_rosbags() -> None:
    msgs = [
        cdr.PoseStamped(
            cdr.Header(cdr.Time(3, 4), "map_with_a_longer_name"),
            cdr.Pose(cdr.Vector3(1, 2, 3), cdr.Quaternion(0, 0, 0, 1)),
        ),
        cdr.TFMessage(
            (
                cdr.TransformStamped(cdr.Header(cdr.Time(1, 2), "map"), "base_link"),
                cdr.TransformStamped(cdr.Header(cdr.Time(1, 2), "map"), "t", cdr.Vector3(9, 8, 7)),
            )
        ),
        cdr.TFMessage(()),
        cdr.String("grasp ✓"),
        cdr.String(""),
        cdr.Clock(cdr.Time(-2, 300000000)),
    ]
    for m in msgs:
        name = cdr.type_of(type(m)).name
        raw = cdr.encode(m)
        theirs = TS.serialize_cdr(TS.deserialize_cdr(raw, name), name)
        assert theirs == raw, name
        assert cdr.decode(type(m), theirs) == m


_f = st.floats(allow_nan=False, width=64)
_s = st.text(alphabet=st.characters(blacklist_characters="\x00", codec="utf-8"), max_size=40)
_time = st.builds(cdr.Time, st.integers(-(2**31), 2**31 - 1), st.integers(0, 999_999_999))
_header = st.builds(cdr.Header, _time, _s)
_vec = st.builds(cdr.Vector3, _f, _f, _f)
_quat = st.builds(cdr.Quaternion, _f, _f, _f, _f)
_pose = st.builds(cdr.Pose, _vec, _quat)
_cov = st.tuples(*[_f] * 36)
_tfs = st.builds(cdr.TransformStamped, _header, _s, _vec, _quat)
MESSAGES = st.one_of(
    st.builds(cdr.PoseStamped, _header, _pose),
    st.builds(cdr.Odometry, _header, _s, _pose, _cov, st.builds(cdr.Twist, _vec, _vec), _cov),
    st.builds(cdr.TFMessage, st.lists(_tfs, max_size=4).map(tuple)),
    st.builds(cdr.String, _s),
    st.builds(cdr.Clock, _time),
)


@settings(max_examples=150, deadline=None)
@given(MESSAGES)
def test_roundtrip_and_rosbags_agree(m: object) -> None:
    raw = cdr.encode(m)
    assert cdr.decode(type(m), raw) == m
    name = cdr.type_of(type(m)).name
    assert TS.serialize_cdr(TS.deserialize_cdr(raw, name), name) == raw


@settings(max_examples=150, deadline=None)
@given(MESSAGES, st.data())
def test_truncated_or_foreign_bytes_are_protocol_errors(m: object, data: st.DataObject) -> None:
    raw = cdr.encode(m)
    cut = data.draw(st.integers(0, len(raw) - 1))
    try:
        got = cdr.decode(type(m), raw[:cut])
    except ProtocolError:
        return
    # a cut inside trailing alignment padding may still be a whole message: then it is this one
    assert got == m


@settings(max_examples=300, deadline=None)
@given(st.sampled_from(ALL), st.binary(max_size=200))
def test_garbage_is_a_protocol_error_or_a_message(cls: type, raw: bytes) -> None:
    try:
        m = cdr.decode(cls, b"\x00\x01\x00\x00" + raw)
    except ProtocolError:
        return
    assert type(m) is cls


def test_out_of_range_integers_are_value_errors() -> None:
    with pytest.raises(ValueError, match="int32"):
        cdr.encode(cdr.Clock(cdr.Time(2**31, 0)))
    with pytest.raises(ValueError, match="uint32"):
        cdr.encode(cdr.Clock(cdr.Time(0, -1)))


def test_decode_rejects_big_endian_and_trailing_bytes() -> None:
    raw = cdr.encode(cdr.String("x"))
    with pytest.raises(ProtocolError, match="CDR_LE"):
        cdr.decode(cdr.String, b"\x00\x00\x00\x00" + raw[4:])
    with pytest.raises(ProtocolError, match="after the end"):
        cdr.decode(cdr.String, raw + b"\x00" * 8)
    with pytest.raises(ProtocolError):
        cdr.decode(cdr.Odometry, cdr.encode(cdr.PoseStamped()))


def test_time_from_seconds() -> None:
    assert cdr.Time.from_seconds(1.5) == cdr.Time(1, 500_000_000)
    assert cdr.Time.from_seconds(-1.7) == cdr.Time(-2, 300_000_000)  # builtin_interfaces' rule
    with pytest.raises(ValueError):
        cdr.Time.from_seconds(math.nan)


# -- frames: NED/FRD → ENU/FLU (REP 103) ------------------------------------------------------


def test_position_ned_to_enu() -> None:
    # 1 m north, 2 m east, 3 m up  →  x east 2, y north 1, z up 3
    assert p_enu(np.array([1.0, 2.0, -3.0])).tolist() == [2.0, 1.0, 3.0]


def test_yaw_east_is_enu_yaw_zero_and_north_is_ninety() -> None:
    def enu_yaw(psi_ned: float) -> float:
        R = R_enu_flu(rot_zyx(0.0, 0.0, psi_ned))
        return math.atan2(R[1, 0], R[0, 0])

    assert enu_yaw(math.pi / 2) == pytest.approx(0.0, abs=1e-12)  # facing east
    assert enu_yaw(0.0) == pytest.approx(math.pi / 2)  # facing north
    assert enu_yaw(math.radians(30)) == pytest.approx(math.radians(60))


def test_attitude_axes_map_to_the_right_world_directions() -> None:
    # facing east, nose 10° up, right wing 20° down (NED/FRD Euler)
    phi, theta, psi = math.radians(20), math.radians(10), math.radians(90)
    R_IB = rot_zyx(phi, theta, psi)
    R = quat_to_rot(q_enu_flu(rot_to_quat(R_IB)))
    assert np.linalg.det(R) == pytest.approx(1.0)
    fwd, left, up = R[:, 0], R[:, 1], R[:, 2]
    # nose: east and up
    assert fwd[0] == pytest.approx(math.cos(theta)) and fwd[2] == pytest.approx(math.sin(theta))
    # the right wing is down, so the left wing is up; facing east, left is north (+y ENU)
    assert left[2] > 0.3 and left[1] > 0.9
    assert up[2] > 0.9  # roughly level: body up is world up
    # the same rotation through the matrix path
    assert np.allclose(R, R_enu_flu(R_IB))


def test_level_hover_facing_north_is_a_quarter_turn_about_up() -> None:
    q = q_enu_flu(np.array([1.0, 0.0, 0.0, 0.0]))  # NED/FRD identity
    # ROS: base_link rotated +90° about z from map (x forward = north = ENU +y)
    assert q == pytest.approx([math.cos(math.pi / 4), 0.0, 0.0, math.sin(math.pi / 4)])


def test_body_velocity_in_flu() -> None:
    q = rot_to_quat(rot_zyx(0.0, 0.0, math.pi / 2))  # facing east
    # flying east and climbing: forward and up in the body
    v = v_flu(np.array([0.0, 2.0, -1.0]), q)
    assert v == pytest.approx([2.0, 0.0, 1.0])
    # sideslip to the south while facing east is to the body's right: −y in FLU
    assert v_flu(np.array([-1.0, 0.0, 0.0]), q) == pytest.approx([0.0, -1.0, 0.0])


def test_undoing_the_reflections_gives_the_ned_attitude_back() -> None:
    T, B = np.array([[0.0, 1, 0], [1, 0, 0], [0, 0, -1]]), np.diag([1.0, -1, -1])
    rng = np.random.default_rng(3)
    for _ in range(50):
        phi, theta, psi = rng.uniform(-1, 1), rng.uniform(-1, 1), rng.uniform(-3, 3)
        R = R_enu_flu(rot_zyx(phi, theta, psi))
        assert np.linalg.det(R) == pytest.approx(1.0)
        assert euler_zyx(T @ R @ B) == pytest.approx((phi, theta, psi))


# -- rmw_zenoh names ---------------------------------------------------------------------------

DDS_STRING = "std_msgs::msg::dds_::String_"


def test_topic_keyexprs_of_the_design_doc() -> None:
    assert (
        topic_keyexpr(0, "/chatter", DDS_STRING, STRING_HASH)
        == f"0/chatter/{DDS_STRING}/{STRING_HASH}"
    )
    assert (
        topic_keyexpr(0, qualify("/robot1", "chatter"), DDS_STRING, STRING_HASH)
        == f"0/robot1/chatter/{DDS_STRING}/{STRING_HASH}"
    )


def test_liveliness_tokens_of_the_design_doc() -> None:
    talker = NodeName(2, "8b20917502ee955ac4476e0266340d5c", 0, "/", "talker")
    assert talker.node_token() == "@ros2_lv/2/8b20917502ee955ac4476e0266340d5c/0/0/NN/%/%/talker"
    assert talker.publisher_token(10, "/chatter", DDS_STRING, STRING_HASH, Qos(depth=7)) == (
        f"@ros2_lv/2/8b20917502ee955ac4476e0266340d5c/0/10/MP/%/%/talker/%chatter/{DDS_STRING}/"
        f"{STRING_HASH}/::,7:,:,:,,"
    )


def test_namespace_is_mangled_and_qos_differences_spelled() -> None:
    n = NodeName(0, "abc", 0, "/lab/hex1", "aerograsp")
    tok = n.publisher_token(
        3, "/lab/hex1/vehicle/odom", "nav_msgs::msg::dds_::Odometry_", "RIHS01_x",
        Qos(Reliability.BEST_EFFORT, Durability.TRANSIENT_LOCAL, depth=42),
    )  # fmt: skip
    parts = tok.split("/")
    assert parts[6:10] == ["%", "%lab%hex1", "aerograsp", "%lab%hex1%vehicle%odom"]
    # rel:dur:hist,depth:deadline s,ns:lifespan s,ns:liveliness,lease s,ns (depth 42 = default)
    assert parts[-1] == "2:1:,:,:,:,,"
    assert Qos(depth=42).keyexpr() == "::,:,:,:,,"


def test_bad_names_are_config_errors() -> None:
    with pytest.raises(ConfigError):
        NodeName(0, "abc", 0, "lab", "x")
    with pytest.raises(ConfigError):
        NodeName(300, "abc", 0, "/", "x")
    with pytest.raises(ConfigError):
        qualify("/", "bad topic")
    assert name_token("hex-1.a") == "hex_1_a" and name_token("7x") == "_7x"


def test_attachment_is_zenoh_ext_serialisation() -> None:
    import zenoh
    from zenoh import ext

    gid = gid_of("@ros2_lv/0/abc/0/1/MP/%/%/n/%t/T/H/::,10:,:,:,,")
    att = Attachment(42, 1_700_000_000_123_456_789, gid)
    raw = att.encode()
    assert len(raw) == 33
    seq, ts, g = ext.z_deserialize(tuple[ext.Int64, ext.Int64, bytes], zenoh.ZBytes(raw))
    assert (seq, ts, g) == (42, 1_700_000_000_123_456_789, gid)
    assert Attachment.decode(raw) == att
    with pytest.raises(ProtocolError):
        Attachment.decode(raw[:-1])


def test_gid_is_xxh3_128_low_then_high_little_endian() -> None:
    import xxhash

    key = "@ros2_lv/0/abc/0/0/NN/%/%/n"
    h = xxhash.xxh3_128(key.encode()).intdigest()
    low, high = h & (2**64 - 1), h >> 64
    assert gid_of(key) == low.to_bytes(8, "little") + high.to_bytes(8, "little")


def test_live_fanout_feeds_every_sink_even_after_one_fails(tmp_path: object) -> None:
    from pathlib import Path

    from bridge.app.telemetry import LiveFanout, RunLog

    class Sink:
        def __init__(self, fail: bool) -> None:
            self.fail, self.recs, self.closed = fail, [], False

        def write(self, rec: dict, line: str) -> None:
            self.recs.append(rec["kind"])
            if self.fail:
                raise RuntimeError("view down")

        def close(self) -> None:
            self.closed = True

    bad, good = Sink(True), Sink(False)
    log = RunLog(Path(str(tmp_path)) / "r.jsonl", {}, live=LiveFanout(bad, None, good))
    log.tick(t=0.0)
    log.close()
    assert good.recs == ["header", "tick"] and bad.recs == ["header", "tick"]
    assert log.live_errors == 2 and good.closed and bad.closed
