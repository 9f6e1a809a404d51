"""Checks a rosbag2 bag written by `apf log export --ros2` with ROS 2's own message code
(the PyPI package `rosbags`: rosbag2 reader, CDR deserialiser, RIHS01 type hashes), against
the JSON MCAP recording it was exported from (read with the PyPI `mcap` package).

Usage: ros2_bag_check.py BAG_DIR RECORDING.mcap APF_MSGS_DIR JOINT_NAMES_JSON

- Every connection's type hash (metadata.yaml's type_description_hash, and the MCAP channel's
  topic_type_hash) equals rosbags' hash_rihs01 of the type, computed twice: from the ROS 2
  Jazzy definitions rosbags ships (sensor_msgs, std_msgs) plus the repo's apf_msgs .msg files,
  and from the ros2msg schema the bag itself carries.
- Every message deserialises with rosbags' CDR deserialiser; per topic, the bag holds as many
  messages as the recording, and each one's values equal the recorded sample's (floats as
  the f32 they were), its header stamp is the sample time moved to the UNIX clock by the
  recording's opening clocks, and its bag time is the recorded log time moved the same way.
- An apf_msgs message has a field for every key of the recorded sample (the names derived
  from codes aside): the .msg files leave nothing of the recording out.

Prints a JSON summary on stdout; any mismatch is an AssertionError (exit 1) naming the topic.
"""

import json
import math
import sys
from pathlib import Path

import numpy as np
from mcap.reader import make_reader
from rosbags.rosbag2 import Reader
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

bag_dir, recording, msg_dir, joint_names = sys.argv[1:5]
joint_names = json.loads(joint_names)

# The types: rosbags' own Jazzy definitions, and our package from the repo's files.
store = get_typestore(Stores.ROS2_JAZZY)
ours = {}
for f in sorted(Path(msg_dir).glob("*.msg")):
    ours.update(get_types_from_msg(f.read_text(), f"apf_msgs/msg/{f.stem}"))
store.register(ours)

# The recording: per topic its JSON samples in log-time order, and its opening clocks.
recorded = {}
offset_ns = None
with open(recording, "rb") as f:
    reader = make_reader(f)
    for schema, channel, message in reader.iter_messages(log_time_order=True):
        recorded.setdefault(channel.topic, []).append((message.log_time, json.loads(message.data)))
    for m in make_reader(open(recording, "rb")).iter_metadata():
        if m.name == "apf":
            offset_ns = int(m.metadata["unix_ns_at_open"]) - int(m.metadata["monotonic_ns_at_open"])
            break
assert offset_ns is not None, f"{recording}: no 'apf' metadata with the clocks at open"

# The bag's MCAP channels, read independently of rosbags.
bag_mcap = next(Path(bag_dir).glob("*.mcap"))
with open(bag_mcap, "rb") as f:
    summary = make_reader(f).get_summary()
mcap_channels = {c.topic: c for c in summary.channels.values()}
mcap_schemas = summary.schemas
with open(bag_mcap, "rb") as f:
    header_profile = make_reader(f).get_header().profile
assert header_profile == "ros2", f"MCAP profile {header_profile!r}"


def f32(x):
    return np.float32(float("nan") if x is None else x)


def same(topic, path, bag_value, json_value):
    """A bag field equals the recorded value (numbers as f32 or integers, strings)."""
    if isinstance(json_value, list):
        assert len(bag_value) == len(json_value), f"{topic} {path}: {len(bag_value)} vs {len(json_value)}"
        for i, (b, j) in enumerate(zip(bag_value, json_value)):
            same(topic, f"{path}[{i}]", b, j)
    elif isinstance(json_value, str):
        assert bag_value == json_value, f"{topic} {path}: {bag_value!r} vs {json_value!r}"
    elif isinstance(json_value, bool):
        assert bool(bag_value) == json_value, f"{topic} {path}"
    elif isinstance(json_value, int) and not isinstance(bag_value, float | np.floating):
        assert int(bag_value) == json_value, f"{topic} {path}: {bag_value} vs {json_value}"
    else:
        b, j = np.float32(bag_value), f32(json_value)
        assert (math.isnan(b) and math.isnan(j)) or b == j, f"{topic} {path}: {b} vs {j}"


# The recording's keys that are not fields of an apf_msgs message: the bus header (compared
# with BusHeader), per-joint objects (flattened for JointCommand), names derived from codes.
DERIVED = ("header", "joints", "mode_name", "valid")


def stamp_ns(stamp):
    return stamp.sec * 1_000_000_000 + stamp.nanosec


def check_values(topic, msgtype, msg, rec):
    """The decoded message against its recorded JSON sample."""
    h = rec["header"]
    assert stamp_ns(msg.header.stamp) == h["sample_time_ns"] + offset_ns, f"{topic}: header stamp"
    if msgtype == "sensor_msgs/msg/JointState":
        assert list(msg.name) == joint_names, f"{topic}: names {msg.name}"
        for field, key in (("position", "q_rad"), ("velocity", "dq_rad_s"), ("effort", "torque_nm")):
            same(topic, field, getattr(msg, field), [j[key] for j in rec["joints"]])
    elif msgtype == "sensor_msgs/msg/Imu":
        o = msg.orientation
        same(topic, "orientation", [o.w, o.x, o.y, o.z], rec["quat_wxyz"])
        v = msg.angular_velocity
        same(topic, "angular_velocity", [v.x, v.y, v.z], rec["gyro_rad_s"])
        a = msg.linear_acceleration
        same(topic, "linear_acceleration", [a.x, a.y, a.z], rec["accel_m_s2"])
    elif msgtype == "sensor_msgs/msg/Joy":
        same(topic, "axes", msg.axes, [rec["vx_m_s"], rec["vy_m_s"], rec["yaw_rate_rad_s"]])
        assert msg.buttons[-1] == (1 if rec["connected"] else 0), f"{topic}: connected"
    else:
        # apf_msgs: the bus header as recorded, and every field the JSON also has.
        for k in ("seq", "sample_time_ns", "publish_time_ns", "publisher"):
            same(topic, f"bus.{k}", getattr(msg.bus, k), h[k])
        # rosbags' classes also list their type name (`__msgtype__`) among the fields.
        fields = [
            f
            for f in msg.__dataclass_fields__
            if f not in ("header", "bus") and not f.startswith("__")
        ]
        assert fields, f"{topic}: no fields"
        for f in fields:
            if f in rec:
                same(topic, f, getattr(msg, f), rec[f])
            elif "joints" in rec and f in rec["joints"][0]:
                same(topic, f, getattr(msg, f), [j[f] for j in rec["joints"]])
            else:
                raise AssertionError(f"{topic}: field {f} is not in the recording")
        # And the other way: every recorded key is a field of the message (the bus header,
        # the per-joint objects and names derived from codes aside).
        joint_keys = set(rec["joints"][0]) if "joints" in rec else set()
        for k in rec:
            if k not in DERIVED:
                assert k in fields, f"{topic}: the recording's {k} is not a field of {msgtype}"
        for k in joint_keys:
            assert k in fields, f"{topic}: the recording's joints[].{k} is not a field of {msgtype}"


out = {"topics": {}, "profile": header_profile}
with Reader(bag_dir) as bag:
    assert bag.connections, "no connections"
    for conn in bag.connections:
        expected = store.hash_rihs01(conn.msgtype)
        assert conn.digest == expected, (
            f"{conn.topic}: metadata.yaml type hash {conn.digest} is not rosbags' {expected} "
            f"for {conn.msgtype}"
        )
        ch = mcap_channels[conn.topic]
        assert ch.metadata.get("topic_type_hash") == expected, (
            f"{conn.topic}: MCAP topic_type_hash {ch.metadata.get('topic_type_hash')} is not "
            f"rosbags' {expected}"
        )
        assert ch.message_encoding == "cdr", f"{conn.topic}: {ch.message_encoding}"
        schema = mcap_schemas[ch.schema_id]
        assert schema.encoding == "ros2msg" and schema.name == conn.msgtype, f"{conn.topic}: schema"
        alone = get_typestore(Stores.EMPTY)
        alone.register(get_types_from_msg(schema.data.decode(), conn.msgtype))
        assert alone.hash_rihs01(conn.msgtype) == expected, f"{conn.topic}: schema text hash"
        assert "offered_qos_profiles" in ch.metadata, f"{conn.topic}: no QoS"
    got = {}
    for conn, timestamp, raw in bag.messages():
        msg = store.deserialize_cdr(raw, conn.msgtype)
        got.setdefault(conn.topic, []).append((timestamp, conn.msgtype, msg))
    for topic, msgs in got.items():
        rec = recorded.get(topic, [])
        assert len(msgs) == len(rec), f"{topic}: {len(msgs)} in the bag, {len(rec)} recorded"
        for (t, msgtype, msg), (log_time, sample) in zip(msgs, rec):
            assert t == log_time + offset_ns, f"{topic}: bag time {t} vs {log_time} + {offset_ns}"
            check_values(topic, msgtype, msg, sample)
        out["topics"][topic] = {"type": msgs[0][1], "messages": len(msgs)}
    out["message_count"] = bag.message_count
    out["start_time"] = bag.start_time
    out["duration"] = bag.duration
out["offset_ns"] = offset_ns
out["recorded"] = {t: len(v) for t, v in recorded.items()}
print(json.dumps(out))
