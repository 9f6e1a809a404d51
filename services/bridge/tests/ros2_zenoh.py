#!/usr/bin/env python3
"""The bridge's ROS 2 output checked with ROS 2's own message code (rosbags), not ours.

    ros2_zenoh.py collect ENDPOINT DOMAIN SECONDS OUT.json   # a laptop on rmw_zenoh's keys
    ros2_zenoh.py check OUT.json MCAP DOMAIN ROBOT    # after the run

collect: a Zenoh client (eclipse-zenoh) subscribes to every data key of the domain and to the
liveliness graph (`@ros2_lv/<domain>/**`, as rmw_zenoh does, with the initial query), and stores key, payload, attachment.
check: every data key names a type rosbags knows (sensor_msgs from its Jazzy store, apf_msgs
registered from the repo's .msg files) with the RIHS01 hash rosbags computes for it (an
unknown type or another hash fails); the graph holds the node and one publisher token per
topic with the same type and hash; each attachment is 33 bytes with sequence numbers from 1
and the publisher's GID; every payload decodes with rosbags' CDR deserialiser; and each
decoded message equals the MCAP log's sample of the same bus sequence number (apf_msgs) or
the same sample time (standard types, matched through the one wall-clock offset). Prints a
JSON summary; exits 1 with the failures listed.
"""

import base64
import json
import math
import sys
import time
from pathlib import Path

MSG_DIR = Path(__file__).resolve().parents[1] / "msg" / "apf_msgs" / "msg"


def collect(endpoint, domain, seconds, out_path):
    import zenoh

    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    data, tokens = [], set()
    deadline = time.time() + 30
    while True:
        try:
            session = zenoh.open(conf)
            break
        except Exception:  # the bridge is not up yet
            if time.time() > deadline:
                raise
            time.sleep(0.3)

    def on_data(s):
        att = s.attachment.to_bytes() if s.attachment is not None else b""
        data.append((str(s.key_expr), base64.b64encode(s.payload.to_bytes()).decode(),
                     base64.b64encode(att).decode()))

    def on_token(s):
        if s.kind == zenoh.SampleKind.PUT:
            tokens.add(str(s.key_expr))

    sub = session.declare_subscriber(f"{domain}/**", on_data)
    lsub = session.liveliness().declare_subscriber(f"@ros2_lv/{domain}/**", on_token, history=True)
    end = time.time() + seconds
    while time.time() < end:
        time.sleep(0.2)
        if not tokens:
            for r in session.liveliness().get(f"@ros2_lv/{domain}/**", timeout=1.0):
                if r.ok is not None:
                    tokens.add(str(r.ok.key_expr))
    sub.undeclare()
    lsub.undeclare()
    session.close()
    Path(out_path).write_text(json.dumps({"data": data, "tokens": sorted(tokens)}))


def typestore():
    from rosbags.typesys import Stores, get_typestore, get_types_from_msg

    store = get_typestore(Stores.ROS2_JAZZY)
    types = {}
    for p in sorted(MSG_DIR.glob("*.msg")):
        types.update(get_types_from_msg(p.read_text(), f"apf_msgs/msg/{p.stem}"))
    store.register(types)
    return store


def ros_name(dds):
    """sensor_msgs::msg::dds_::JointState_ -> sensor_msgs/msg/JointState"""
    pkg, msg, dds_, ty = dds.split("::")
    assert msg == "msg" and dds_ == "dds_" and ty.endswith("_"), dds
    return f"{pkg}/msg/{ty[:-1]}"


def mcap_samples(path):
    from mcap.reader import make_reader

    out = {}
    with open(path, "rb") as f:
        for _schema, channel, message in make_reader(f).iter_messages():
            topic = channel.topic.rsplit("/", 1)[-1]
            out.setdefault(topic, []).append(json.loads(message.data))
    return out


# The log's keys that are not fields of the ROS 2 message: the bus header (compared with
# BusHeader), per-joint objects (flattened for JointCommand), names derived from codes.
DERIVED = ("header", "joints", "mode_name", "valid")


def close(a, b):
    a = math.nan if a is None else a
    b = math.nan if b is None else b
    if isinstance(a, float) or isinstance(b, float):
        fa, fb = float(a), float(b)
        return (math.isnan(fa) and math.isnan(fb)) or math.isclose(fa, fb, rel_tol=1e-6, abs_tol=1e-9)
    return a == b


def wall_ns(stamp):
    return stamp.sec * 1_000_000_000 + stamp.nanosec


def expected_std(topic, rec):
    """The standard type's values from the logger's JSON of the same sample."""
    if topic == "joint_state":
        j = rec["joints"]
        return {"position": [x["q_rad"] for x in j], "velocity": [x["dq_rad_s"] for x in j],
                "effort": [x["torque_nm"] for x in j]}
    if topic == "imu":
        w, x, y, z = rec["quat_wxyz"]
        return {"orientation": [x, y, z, w], "angular_velocity": rec["gyro_rad_s"],
                "linear_acceleration": rec["accel_m_s2"]}
    if topic == "joystick":
        return {"axes": [rec["vx_m_s"], rec["vy_m_s"], rec["yaw_rate_rad_s"]]}
    raise KeyError(topic)


def actual_std(topic, msg):
    if topic == "joint_state":
        return {"position": list(msg.position), "velocity": list(msg.velocity),
                "effort": list(msg.effort)}
    if topic == "imu":
        o, g, a = msg.orientation, msg.angular_velocity, msg.linear_acceleration
        return {"orientation": [o.x, o.y, o.z, o.w], "angular_velocity": [g.x, g.y, g.z],
                "linear_acceleration": [a.x, a.y, a.z]}
    return {"axes": list(msg.axes)}


def compare(fails, what, expected, msg):
    for k, v in expected.items():
        got = getattr(msg, k) if not isinstance(msg, dict) else msg[k]
        if hasattr(got, "tolist"):
            got = got.tolist()
        if isinstance(v, list):
            ok = len(v) == len(got) and all(close(a, b) for a, b in zip(v, got))
        else:
            ok = close(v, got)
        if not ok:
            fails.append(f"{what}: {k} = {got!r}, the log has {v!r}")
            return


def check_graph(fails, tokens, domain, robot, topics):
    node = [t for t in tokens if t.split("/")[5:6] == ["NN"] and t.endswith("/apf_bridge")]
    if len(node) != 1 or f"/%{robot}/apf_bridge" not in node[0]:
        fails.append(f"graph: no single node token /{robot}/apf_bridge in {tokens}")
    pubs = {}
    for t in tokens:
        p = t.split("/")
        if len(p) == 13 and p[5] == "MP" and p[1] == str(domain):
            pubs[p[9].replace("%", "/")] = (p[10], p[11], p[12], t)
    for key_topic, (dds, h) in topics.items():
        want = f"/{key_topic}"
        if want not in pubs:
            fails.append(f"graph: no publisher token for {want} (tokens: {sorted(pubs)})")
        elif pubs[want][:2] != (dds, h):
            fails.append(f"graph: {want} token says {pubs[want][:2]}, its data key {(dds, h)}")
    return pubs


def decode_all(fails, store, data, domain):
    """Per topic: decoded messages with their attachments; checks keys, hashes, attachments."""
    topics, decoded, seqs = {}, {}, {}
    for key, payload, att in data:
        parts = key.split("/")
        if parts[0] != str(domain) or len(parts) < 4:
            continue
        dds, h = parts[-2], parts[-1]
        topic = "/".join(parts[1:-2])
        try:
            name = ros_name(dds)
            want = store.hash_rihs01(name)
        except Exception as e:
            fails.append(f"{key}: a type rosbags does not know ({e})")
            continue
        if h != want:
            fails.append(f"{key}: type hash {h}, rosbags computes {want} for {name}")
            continue
        topics[topic] = (dds, h)
        raw = base64.b64decode(payload)
        a = base64.b64decode(att)
        if len(a) != 33 or a[16] != 16:
            fails.append(f"{key}: attachment of {len(a)} bytes {a.hex()}")
            continue
        seq = int.from_bytes(a[:8], "little", signed=True)
        seqs.setdefault(topic, []).append((seq, a[17:]))
        try:
            msg = store.deserialize_cdr(raw, name)
        except Exception as e:
            fails.append(f"{key}: rosbags cannot decode the payload ({e})")
            continue
        decoded.setdefault(topic, []).append(msg)
    for topic, s in seqs.items():
        numbers = [n for n, _ in s]
        if numbers[0] < 1 or any(b <= a for a, b in zip(numbers, numbers[1:])):
            fails.append(f"{topic}: attachment sequence numbers not increasing from 1: {numbers[:10]}")
        if len({g for _, g in s}) != 1:
            fails.append(f"{topic}: more than one GID")
    return topics, decoded, seqs


def check_values(fails, decoded, log):
    """Each decoded message against the log's sample (apf_msgs by bus seq, std by time)."""
    offsets = set()
    matched = {}
    for topic, msgs in decoded.items():
        short = topic.rsplit("/", 1)[-1]
        rows = log.get(short, [])
        if hasattr(msgs[0], "bus"):
            by_seq = {(r["header"]["publisher"], r["header"]["seq"]): r for r in rows}
            n = 0
            for m in msgs:
                r = by_seq.get((m.bus.publisher, m.bus.seq))
                if r is None:
                    continue
                n += 1
                offsets.add(wall_ns(m.header.stamp) - m.bus.sample_time_ns)
                exp = {k: v for k, v in r.items() if k not in DERIVED}
                for field in ("q_des_rad", "dq_des_rad_s", "kp_nm_rad", "kd_nm_s_rad", "tau_ff_nm"):
                    if "joints" in r:
                        exp[field] = [j[field] for j in r["joints"]]
                compare(fails, f"{topic} seq {m.bus.seq}", exp, m)
                compare(fails, f"{topic} seq {m.bus.seq} bus header",
                        {"sample_time_ns": r["header"]["sample_time_ns"],
                         "publish_time_ns": r["header"]["publish_time_ns"]}, m.bus)
            matched[topic] = n
    if len(offsets) != 1:
        fails.append(f"the stamps' wall-clock offset is not one constant: {sorted(offsets)[:5]}")
        return matched
    (offset,) = offsets
    if abs(offset - (time.time_ns() - time.monotonic_ns())) > 5_000_000_000:
        fails.append(f"the stamps' offset {offset} ns is not the wall clock's")
    for topic, msgs in decoded.items():
        short = topic.rsplit("/", 1)[-1]
        if hasattr(msgs[0], "bus"):
            continue
        by_time = {r["header"]["sample_time_ns"]: r for r in log.get(short, [])}
        n = 0
        for m in msgs:
            r = by_time.get(wall_ns(m.header.stamp) - offset)
            if r is None:
                continue
            n += 1
            compare(fails, f"{topic} at {wall_ns(m.header.stamp)}", expected_std(short, r),
                    actual_std(short, m))
        matched[topic] = n
    return matched


def main_check(dump_path, mcap_path, domain, robot):
    fails = []
    store = typestore()
    dump = json.loads(Path(dump_path).read_text())
    topics, decoded, seqs = decode_all(fails, store, dump["data"], domain)
    pubs = check_graph(fails, dump["tokens"], domain, robot, topics)
    for topic in topics:
        tok = pubs.get(f"/{topic}")
        if tok is None:
            continue
        gid = _xxh3_128(tok[3])
        if seqs[topic][0][1] != gid:
            fails.append(f"{topic}: attachment GID {seqs[topic][0][1].hex()} is not XXH3-128 of its token {gid.hex()}")
    log = mcap_samples(mcap_path)
    matched = check_values(fails, decoded, log)
    for topic, n in matched.items():
        if n == 0:
            fails.append(f"{topic}: no message matched a sample of the log")
    summary = {
        "topics": {t: {"type": ros_name(d), "hash": h, "received": len(decoded.get(t, [])),
                       "matched_in_log": matched.get(t, 0)} for t, (d, h) in topics.items()},
        "tokens": len(dump["tokens"]),
        "failures": fails[:40],
    }
    print(json.dumps(summary, indent=1))
    return 1 if fails else 0


def _xxh3_128(text):
    import xxhash

    h = xxhash.xxh3_128_intdigest(text.encode())
    return (h & (2**64 - 1)).to_bytes(8, "little") + (h >> 64).to_bytes(8, "little")


if __name__ == "__main__":
    if sys.argv[1] == "collect":
        collect(sys.argv[2], sys.argv[3], float(sys.argv[4]), sys.argv[5])
    else:
        sys.exit(main_check(sys.argv[2], sys.argv[3], int(sys.argv[4]), sys.argv[5]))
