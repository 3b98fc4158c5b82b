"""The ROS 2 wire format against independent implementations: rosbags (CDR, RIHS01), zenoh-ext, xxhash."""

from __future__ import annotations

import math

import numpy as np
import pytest
import xxhash
import zenoh.ext as zext
from rosbags import typesys as rosbags_typesys

from robotd.errors import InputError
from robotd.ros2 import rmw, rosmsg

STAMP = 1_765_000_000.123456


@pytest.fixture(scope="module")
def store():
    return rosbags_typesys.get_typestore(rosbags_typesys.Stores.ROS2_JAZZY)


def _roundtrip(store, payload: bytes, typename: str):
    """rosbags decodes our bytes and re-encodes them identically; returns its message."""
    assert payload[:4] == b"\x00\x01\x00\x00"
    msg = store.deserialize_cdr(payload, typename)
    assert bytes(store.serialize_cdr(msg, typename)) == payload
    return msg


def _stamp_ok(header) -> None:
    assert header.stamp.sec == 1_765_000_000
    assert abs(header.stamp.nanosec - 123_456_000) < 1000


def test_odometry_decodes_and_reencodes_identically_with_rosbags(store):
    p = rosmsg.Planar(
        1.5, -2.25, 0.7, ((0.01, 0.002, 0.0), (0.002, 0.02, 0.0), (0.0, 0.0, 0.03)),
        0.21, -0.01, 0.4, ((1e-4, 0.0, 2e-5), (0.0, 2e-4, 0.0), (2e-5, 0.0, 3e-4)),
    )  # fmt: skip
    msg = _roundtrip(
        store, rosmsg.encode_odometry(STAMP, "odom", "base_link", p), "nav_msgs/msg/Odometry"
    )
    _stamp_ok(msg.header)
    assert (msg.header.frame_id, msg.child_frame_id) == ("odom", "base_link")
    pos, q = msg.pose.pose.position, msg.pose.pose.orientation
    assert (pos.x, pos.y, pos.z) == (1.5, -2.25, 0.0)
    assert math.isclose(2 * math.atan2(q.z, q.w), 0.7) and (q.x, q.y) == (0.0, 0.0)
    pc = np.asarray(msg.pose.covariance).reshape(6, 6)
    assert pc[0, 1] == 0.002 and pc[5, 5] == 0.03 and pc[0, 5] == 0.0
    assert pc[2, 2] == rosmsg.UNOBSERVED_VARIANCE
    tw = msg.twist.twist
    assert (tw.linear.x, tw.linear.y, tw.angular.z) == (0.21, -0.01, 0.4)
    tc = np.asarray(msg.twist.covariance).reshape(6, 6)
    assert tc[0, 5] == 2e-5 and tc[5, 0] == 2e-5 and tc[1, 1] == 2e-4


def test_twist_with_covariance_decodes_and_reencodes_identically(store):
    cov = [[1e-3, 0, 0], [0, 5.0, 0], [0, 0, 2e-3]]
    payload = rosmsg.encode_twist_with_covariance_stamped(STAMP, "base_link", [0.2, 0.0, -0.3], cov)
    msg = _roundtrip(store, payload, "geometry_msgs/msg/TwistWithCovarianceStamped")
    _stamp_ok(msg.header)
    assert msg.header.frame_id == "base_link"
    assert (msg.twist.twist.linear.x, msg.twist.twist.angular.z) == (0.2, -0.3)
    assert np.asarray(msg.twist.covariance).reshape(6, 6)[1, 1] == 5.0


def test_tf_message_decodes_and_reencodes_identically(store):
    ts = [
        rosmsg.PlanarTransform(STAMP, "odom", "base_link", 1.0, 2.0, -0.5),
        rosmsg.PlanarTransform(STAMP, "map", "odom", 0.0, 0.0, 0.0),
    ]
    msg = _roundtrip(store, rosmsg.encode_tf(ts), "tf2_msgs/msg/TFMessage")
    assert [(t.header.frame_id, t.child_frame_id) for t in msg.transforms] == [
        ("odom", "base_link"),
        ("map", "odom"),
    ]
    r = msg.transforms[0].transform
    assert (r.translation.x, r.translation.y) == (1.0, 2.0)
    assert math.isclose(2 * math.atan2(r.rotation.z, r.rotation.w), -0.5)


def test_joint_state_decodes_and_reencodes_identically(store):
    payload = rosmsg.encode_joint_state(STAMP, ["FL", "FR", "RR", "RL"], [0.1, 2, 3, -4], [6.5] * 4)
    msg = _roundtrip(store, payload, "sensor_msgs/msg/JointState")
    assert list(msg.name) == ["FL", "FR", "RR", "RL"]
    assert list(msg.position) == [0.1, 2.0, 3.0, -4.0] and list(msg.velocity) == [6.5] * 4
    assert len(msg.effort) == 0
    # an odd-length frame id shifts the alignment of everything after it
    odd = rosmsg.encode_joint_state(STAMP, ["a", "bcd", "e"], [1.0, 2.0, 3.0], [])
    assert list(_roundtrip(store, odd, "sensor_msgs/msg/JointState").name) == ["a", "bcd", "e"]


def test_cmd_vel_encoded_by_rosbags_decodes_with_ours(store):
    T = store.types
    twist = T["geometry_msgs/msg/Twist"](
        linear=T["geometry_msgs/msg/Vector3"](x=0.3, y=0.0, z=0.0),
        angular=T["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=-1.25),
    )
    hdr = T["std_msgs/msg/Header"](
        stamp=T["builtin_interfaces/msg/Time"](sec=12, nanosec=500_000_000), frame_id="base_link"
    )
    stamped = T["geometry_msgs/msg/TwistStamped"](header=hdr, twist=twist)
    stamp_s, frame, got = rosmsg.decode_twist_stamped(
        bytes(store.serialize_cdr(stamped, "geometry_msgs/msg/TwistStamped"))
    )
    assert (stamp_s, frame) == (12.5, "base_link")
    assert got == rosmsg.Twist((0.3, 0.0, 0.0), (0.0, 0.0, -1.25))
    plain = rosmsg.decode_twist(bytes(store.serialize_cdr(twist, "geometry_msgs/msg/Twist")))
    assert plain == got
    # and ours encodes what rosbags encodes
    ours = rosmsg.encode_twist_stamped(12.5, "base_link", got)
    assert ours == bytes(store.serialize_cdr(stamped, "geometry_msgs/msg/TwistStamped"))


@pytest.mark.parametrize(
    "payload, what",
    [
        (b"", "shorter than the 4-byte CDR header"),
        (b"\x00\x00\x00\x00" + bytes(48), "not little-endian CDR"),
        (b"\x00\x01\x00\x00" + bytes(8) + b"\x02\x00\x00\x00a\x00" + bytes(10), "truncated"),
        (b"\x00\x01\x00\x00" + bytes(12), "no NUL terminator"),
        (b"\x00\x01\x00\x00" + bytes(8) + b"\xff\xff\xff\x7f", "sequence of"),
    ],
)
def test_malformed_cmd_vel_is_one_clear_error(payload, what):
    with pytest.raises(InputError, match=what):
        rosmsg.decode_twist_stamped(payload)


def test_type_hash_constants_match_rosbags_rihs01_computation(store):
    for t in rosmsg.ALL_TYPES:
        assert store.hash_rihs01(t.name) == t.rihs01, t.name


def test_data_key_of_default_robot_odometry_on_jazzy_and_humble():
    topic = rmw.resolve("/rover", "odom")
    assert topic == "/rover/odom"
    assert rmw.data_key(0, topic, rosmsg.ODOMETRY, "jazzy") == (
        "0/rover/odom/nav_msgs::msg::dds_::Odometry_/RIHS01_"
        "3cc97dc7fb7502f8714462c526d369e35b603cfc34d946e3f2eda2766dfec6e0"
    )
    assert (
        rmw.data_key(7, "/tf", rosmsg.TF_MESSAGE, "humble")
        == "7/tf/tf2_msgs::msg::dds_::TFMessage_/TypeHashNotSupported"
    )
    with pytest.raises(InputError, match="distro"):
        rmw.data_key(0, topic, rosmsg.ODOMETRY, "iron")


def test_attachment_layout_is_what_zenoh_ext_serialises_for_int64_int64_bytes():
    gid = bytes(range(16))
    ours = rmw.attachment(7, 1_765_000_000_123_456_789, gid)
    assert len(ours) == rmw.ATTACHMENT_BYTES == 33
    ref = zext.z_serialize((zext.Int64(7), zext.Int64(1_765_000_000_123_456_789), gid))
    assert ours == bytes(ref.to_bytes())
    assert ours[16] == 0x10 and ours[17:] == gid
    # a plain Python int would go out as an int32: a different, wrong layout
    assert len(bytes(zext.z_serialize((7, 1, gid)).to_bytes())) != 33
    back = rmw.parse_attachment(ours)
    assert (back.seq, back.source_ns, back.gid) == (7, 1_765_000_000_123_456_789, gid)
    with pytest.raises(InputError, match="33"):
        rmw.parse_attachment(ours[:-1])


def test_qos_field_lists_only_what_differs_from_rmw_zenoh_defaults():
    assert rmw.QoS(depth=10).key_field() == "::,10:,:,:,,"
    assert rmw.QoS(depth=42).key_field() == "::,:,:,:,,"
    assert rmw.QoS(depth=5, reliability=rmw.BEST_EFFORT).key_field() == "2::,5:,:,:,,"
    assert rmw.QoS(depth=1, durability=rmw.TRANSIENT_LOCAL).key_field() == ":1:,1:,:,:,,"


def test_tokens_match_their_topic_and_gid_is_xxh3_128_of_the_token():
    node = rmw.Node(domain=0, zid="a1b2c3", nid=0, namespace="/rover", name="robotd")
    assert node.token() == "@ros2_lv/0/a1b2c3/0/0/NN/%/%rover/robotd"
    topic = rmw.resolve("/rover", "cmd_vel")
    tok = node.entity_token(
        3, rmw.SUBSCRIPTION, topic, rosmsg.TWIST_STAMPED, "jazzy", rmw.QoS(depth=10)
    )
    chunks = tok.split("/")
    assert chunks[:9] == ["@ros2_lv", "0", "a1b2c3", "0", "3", "MS", "%", "%rover", "robotd"]
    # the token's topic, type and hash are those of the data key
    key = rmw.data_key(0, topic, rosmsg.TWIST_STAMPED, "jazzy")
    assert chunks[9].replace("%", "/") == topic
    assert "/".join(["0", chunks[9].strip("%").replace("%", "/"), chunks[10], chunks[11]]) == key
    assert chunks[12] == "::,10:,:,:,,"
    assert len(chunks) == 13 and all(chunks)
    g = rmw.gid(tok)
    h = xxhash.xxh3_128_intdigest(tok.encode())
    assert g[:8] == (h & (2**64 - 1)).to_bytes(8, "little")
    assert g[8:] == (h >> 64).to_bytes(8, "little")
    assert g == xxhash.xxh3_128_digest(tok.encode())[::-1]  # canonical form is big-endian
    assert rmw.gid(tok + "x") != g
    root = rmw.Node(domain=1, zid="z", nid=4, namespace="/", name="n")
    assert root.token() == "@ros2_lv/1/z/4/4/NN/%/%/n"
    assert rmw.mangle("") == "%"


def test_cmd_vel_becomes_robotd_twist_on_jazzy_and_humble(store):
    from robotd.ros2.bridge import cmd_vel_type, twist_command

    assert cmd_vel_type("jazzy") is rosmsg.TWIST_STAMPED
    assert cmd_vel_type("humble") is rosmsg.TWIST
    t = rosmsg.Twist((0.3, 0.1, 0.0), (0.2, 0.0, -0.7))
    jazzy = twist_command(rosmsg.encode_twist_stamped(STAMP, "base_link", t), "jazzy")
    humble = twist_command(rosmsg.encode_twist(t), "humble")
    assert (jazzy.vx, jazzy.wz) == (humble.vx, humble.wz) == (0.3, -0.7)
    # a Humble Twist does not decode as a Jazzy TwistStamped (its header stamp is invalid)
    with pytest.raises(InputError):
        twist_command(rosmsg.encode_twist(t), "jazzy")
    nan = rosmsg.Twist((float("nan"), 0.0, 0.0), (0.0, 0.0, 0.0))
    with pytest.raises(InputError, match="finite"):
        twist_command(rosmsg.encode_twist(nan), "humble")


def test_ros2_config_section_reports_every_problem_with_its_key():
    from robotd import config
    from robotd.errors import ConfigError

    with pytest.raises(ConfigError) as e:
        config.load(overrides=["ros2.domain=500", "ros2.distro=iron", "ros2.namespace=bad//ns"])
    text = "\n".join(e.value.problems)
    assert len(e.value.problems) == 3
    for key in ("ros2.domain", "ros2.distro", "ros2.namespace"):
        assert f"{key}: " in text
    ok = config.load(overrides=["ros2.enabled=true", "ros2.namespace=/base", "ros2.distro=humble"])
    assert (ok.ros2.enabled, ok.ros2.namespace, ok.ros2.distro, ok.ros2.domain) == (
        True, "/base", "humble", 0,
    )  # fmt: skip


def test_bridge_counts_undecodable_robot_messages_and_ignores_commands():
    import time

    from robotd import config
    from robotd.bus import SAMPLE, Event
    from robotd.ros2.bridge import Ros2Bridge
    from robotd.transport import open_session

    with open_session(config.load().zenoh, listen=["tcp/127.0.0.1:0"]) as s:
        b = Ros2Bridge(s, fetch_config=False)
        try:
            cmd = Event(SAMPLE, "robotd/ghost/cmd/twist", "ghost", ("cmd", "twist"), b"{}", 0, None)
            b.handle(cmd)
            assert "ghost" not in b.links  # a command to a robot does not make it a ROS node
            for payload in (b"{", b'{"schema": "robotd.wheels/1", "seq": -1}'):
                b.handle(Event(SAMPLE, "robotd/r/wheels", "r", ("wheels",), payload,
                               time.time_ns(), None))  # fmt: skip
            link = b.links["r"]
            assert link.bad == 2 and link.pubs["joint_states"].seq == 1  # nothing put
        finally:
            b.close()
