"""rmw_zenoh's wire format as platoon.io.ros2 writes it, against zenoh-ros2-sdk's (an independent client)."""

from __future__ import annotations

import numpy as np
import pytest
import xxhash
from mcap_ros2._dynamic import generate_dynamic, serialize_dynamic
from zenoh_ros2_sdk.attachment import Attachment
from zenoh_ros2_sdk.entity import EndpointEntity, EntityKind, NodeEntity
from zenoh_ros2_sdk.keyexpr import endpoint_liveliness_keyexpr, node_liveliness_keyexpr, topic_keyexpr
from zenoh_ros2_sdk.qos import QosDurability, QosProfile
from zenoh_ros2_sdk.utils import ros2_to_dds_type

from platoon.io import ros2
from platoon.io.ros2_view import TOPIC_TYPES

TYPES = sorted(set(TOPIC_TYPES.values()))


@pytest.mark.parametrize("msgtype", TYPES)
def test_keys_and_tokens_are_the_sdks_for_the_same_topic_and_type(msgtype):
    topic = "/f1/some/topic"
    h = ros2.type_hash(msgtype)
    assert h.startswith("RIHS01_") and len(h) == 7 + 64
    assert ros2.dds_type(msgtype) == ros2_to_dds_type(msgtype)
    assert ros2.topic_key(0, topic, msgtype) == topic_keyexpr(0, topic, ros2_to_dds_type(msgtype), h)
    node = NodeEntity(domain_id=7, session_id="abc123", node_id=0, node_name="platoon", namespace="/")
    assert ros2.node_token(7, "abc123", 0, "/", "platoon") == node_liveliness_keyexpr(node)
    transient = QosProfile(durability=QosDurability.TRANSIENT_LOCAL, history_depth=1)
    pairs = ((ros2.Qos(), QosProfile()), (ros2.Qos(depth=1, transient_local=True), transient))
    dds = ros2_to_dds_type(msgtype)
    for kind, sdk_kind in (("MP", EntityKind.PUBLISHER), ("MS", EntityKind.SUBSCRIPTION)):
        for qos, sdk_qos in pairs:
            ep = EndpointEntity(
                node=node,
                entity_id=3,
                kind=sdk_kind,
                name=topic,
                dds_type_name=dds,
                type_hash=h,
                qos=sdk_qos.encode(),
            )
            mine = ros2.endpoint_token(7, "abc123", 0, 3, kind, "/", "platoon", topic, msgtype, qos)
            assert mine == endpoint_liveliness_keyexpr(ep)


def test_the_attachment_and_the_gid():
    token = "@ros2_lv/0/abc/0/1/MP/%/%/platoon/%tf/tf2_msgs::msg::dds_::TFMessage_/RIHS01_x/::,10:,:,:,,"
    gid = ros2.gid(token)
    # rmw_zenoh copies XXH3-128's low 64 bits, then its high 64 bits, each as the machine has it
    h = xxhash.xxh3_128_intdigest(token.encode())
    assert gid == (h & (2**64 - 1)).to_bytes(8, "little") + (h >> 64).to_bytes(8, "little")
    att = ros2.attachment(5, 1_234_567_890, gid)
    assert len(att) == 33 and att[16] == 16
    assert att == Attachment(sequence_id=5, timestamp_ns=1_234_567_890, gid=gid).to_bytes()
    back = Attachment.from_bytes(att)
    assert (back.sequence_id, back.timestamp_ns, back.gid) == (5, 1_234_567_890, gid)


@pytest.mark.parametrize("msgtype", TYPES)
def test_cdr_reads_back_with_mcap_ros2_support(msgtype):
    """Every type the bridge sends, in rosbags' CDR, decoded by mcap-ros2-support from its definition."""
    text, _ = ros2.STORE.generate_msgdef(msgtype, ros_version=2)
    msg = ros2.make(msgtype)
    if msgtype == "sensor_msgs/msg/JointState":
        msg = ros2.make(msgtype, name=["left_wheel", "right_wheel"], velocity=np.array([1.5, -2.0]))
    if msgtype == "geometry_msgs/msg/PoseStamped":
        msg = ros2.make(
            msgtype, header=ros2.make("std_msgs/msg/Header", stamp=ros2.stamp(3.96), frame_id="world")
        )
    decoded = generate_dynamic(msgtype, text)[msgtype](ros2.cdr(msg, msgtype))
    again = serialize_dynamic(msgtype, text)[msgtype](decoded)
    assert bytes(again) == ros2.cdr(msg, msgtype)
    if msgtype == "sensor_msgs/msg/JointState":
        assert list(decoded.velocity) == [1.5, -2.0] and decoded.name == ["left_wheel", "right_wheel"]
    if msgtype == "geometry_msgs/msg/PoseStamped":
        assert (decoded.header.stamp.sec, decoded.header.stamp.nanosec) == (3, 960_000_000)


def test_a_yaw_is_a_unit_quaternion_about_z():
    q = ros2.yaw_quaternion(0.4)
    assert (
        (q.x, q.y) == (0.0, 0.0)
        and q.z == pytest.approx(np.sin(0.2))
        and q.w**2 + q.z**2 == pytest.approx(1.0)
    )
    with pytest.raises(TypeError, match="no field 'speed'"):
        ros2.make("geometry_msgs/msg/Twist", speed=1.0)
