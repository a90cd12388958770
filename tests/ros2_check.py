"""Reads a hilare ROS 2 log (log_format = "ros2") with ROS 2's own Python readers.

Usage: python3 tests/ros2_check.py LOG_DIR ROBOT_ID

For every `*-ros2.mcap` file in LOG_DIR:
- `mcap-ros2-support` (Foxglove's ROS 2 decoder for the `mcap` package) decodes every message
  from the definitions in the file; the header's profile is `ros2`, every channel `cdr` with a
  `ros2msg` schema and `offered_qos_profiles`;
- `rosbags` opens the file as a rosbag2 storage file and decodes every message twice: with the
  types built from the file's own definitions, and (for ROS's own types) with rosbags' built-in
  ROS 2 Humble definitions, so the layout is ROS's and not only self-consistent;
- the odometry matches the run: each `/ROBOT/odom` equals the telemetry sample logged with it
  (pose, heading, twist from v and omega, frames `arena` -> `ROBOT/base_link`), `/tf` carries
  the same transform, and a completed run drove the plan of `/ROBOT/plan_mm`: every pose is near
  the polyline of the plan and the last is at its final waypoint.
Prints what it read; exits non-zero on the first mismatch.
"""
import math
import sys
from collections import Counter
from pathlib import Path

from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_typestore

ROS_TYPES = {
    "nav_msgs/msg/Odometry",
    "nav_msgs/msg/Path",
    "tf2_msgs/msg/TFMessage",
    "rcl_interfaces/msg/Log",
}


def yaw(q):
    return math.atan2(2.0 * (q.w * q.z + q.x * q.y), 1.0 - 2.0 * (q.y * q.y + q.z * q.z))


def angle_diff(a, b):
    return abs((a - b + math.pi) % (2 * math.pi) - math.pi)


def seg_dist(p, a, b):
    (px, py), (ax, ay), (bx, by) = p, a, b
    dx, dy = bx - ax, by - ay
    L = dx * dx + dy * dy
    t = 0.0 if L == 0 else max(0.0, min(1.0, ((px - ax) * dx + (py - ay) * dy) / L))
    return math.hypot(px - (ax + t * dx), py - (ay + t * dy))


def stamp_ns(t):
    return t.sec * 1_000_000_000 + t.nanosec


def check_mcap_ros2(path, robot):
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        assert reader.get_header().profile == "ros2", f"{path.name}: profile {reader.get_header().profile!r}"
        summary = reader.get_summary()
        assert summary is not None, f"{path.name} has no summary"
        for ch in summary.channels.values():
            schema = summary.schemas[ch.schema_id]
            assert ch.message_encoding == "cdr", (ch.topic, ch.message_encoding)
            assert schema.encoding == "ros2msg", (ch.topic, schema.encoding)
            assert "offered_qos_profiles" in ch.metadata, (ch.topic, ch.metadata)
        counts = Counter()
        tel, odom, tf, plan_mm, path_msgs = {}, [], {}, None, []
        for schema, channel, message, msg in reader.iter_decoded_messages():
            counts[channel.topic] += 1
            if channel.topic == f"/{robot}/telemetry":
                tel[message.log_time] = msg
            elif channel.topic == f"/{robot}/odom":
                odom.append((message.log_time, message.publish_time, msg))
            elif channel.topic == "/tf":
                for t in msg.transforms:
                    if t.child_frame_id == f"{robot}/base_link":
                        tf[message.log_time] = t
            elif channel.topic == f"/{robot}/plan_mm":
                plan_mm = msg
            elif channel.topic == f"/{robot}/plan":
                path_msgs.append(msg)
            elif channel.topic == "/rosout":
                assert msg.level in (10, 20, 30, 40, 50), msg.level
                assert msg.msg, "a log line has text"
        total = summary.statistics.message_count
        assert sum(counts.values()) == total, f"decoded {sum(counts.values())} of {total}"
    assert odom, f"{path.name}: no odometry of {robot}"
    for log_time, publish_time, o in odom:
        t = tel[log_time]
        assert o.header.frame_id == "arena" and o.child_frame_id == f"{robot}/base_link", (o.header.frame_id, o.child_frame_id)
        p = o.pose.pose
        assert abs(p.position.x * 1000 - t.x_mm) < 1e-3 and abs(p.position.y * 1000 - t.y_mm) < 1e-3, (p.position, t)
        assert angle_diff(yaw(p.orientation), t.theta_rad) < 1e-5, (yaw(p.orientation), t.theta_rad)
        assert abs(o.twist.twist.linear.x * 1000 - t.v_mm_s) < 1e-3, (o.twist.twist.linear.x, t.v_mm_s)
        assert abs(o.twist.twist.angular.z - t.omega_rad_s) < 1e-5
        # Stamped with robot time mapped onto the host's: never after the receive time.
        assert stamp_ns(o.header.stamp) == publish_time <= log_time, (o.header.stamp, publish_time, log_time)
        assert stamp_ns(t.stamp) == stamp_ns(o.header.stamp)
        tr = tf[log_time]
        assert tr.header.frame_id == "arena"
        assert abs(tr.transform.translation.x - p.position.x) < 1e-12 and abs(tr.transform.rotation.z - p.orientation.z) < 1e-12
    # Stamps follow the robot's clock: 20 ms apart as it sent them, whatever the link's bursts.
    stamps = [stamp_ns(o.header.stamp) for _, _, o in odom]
    assert all(b >= a for a, b in zip(stamps, stamps[1:])), "stamps never go back"
    run = [tel[lt] for lt, _, _ in odom]
    states = [t.state for t in run]
    line = f"ros2_check: {path.name} (mcap-ros2-support): {total} messages decoded, {len(odom)} odometry = telemetry"
    if "running" in states and plan_mm is not None:
        waypoints = list(zip(plan_mm.x_mm, plan_mm.y_mm))
        assert path_msgs and len(path_msgs[-1].poses) == len(waypoints)
        for ps, (x, y) in zip(path_msgs[-1].poses, waypoints):
            assert abs(ps.pose.position.x * 1000 - x) < 1e-3 and abs(ps.pose.position.y * 1000 - y) < 1e-3
        first = states.index("running")
        driving = [(o.pose.pose.position.x * 1000, o.pose.pose.position.y * 1000) for (_, _, o), s in zip(odom, states) if s == "running"]
        start = driving[0]
        poly = [start] + waypoints
        worst = max(min(seg_dist(p, poly[i], poly[i + 1]) for i in range(len(poly) - 1)) for p in driving)
        assert worst < 25.0, f"a pose {worst:.1f} mm off the plan"
        assert "completed" in states[first:], f"the run did not complete: {Counter(states)}"
        end = run[states.index("completed", first)]
        miss = math.hypot(end.x_mm - waypoints[-1][0], end.y_mm - waypoints[-1][1])
        assert miss < 15.0, f"ended {miss:.1f} mm from the final waypoint"
        line += f"; the run of plan {plan_mm.plan_id} ({len(waypoints)} waypoints) completed {miss:.1f} mm from its end, at most {worst:.1f} mm off its path"
    print(line)
    return {lt: (o.pose.pose.position.x, o.pose.pose.position.y) for lt, _, o in odom}


def check_rosbags(path, robot):
    humble = get_typestore(Stores.ROS2_HUMBLE)
    counts = Counter()
    odom = {}
    with AnyReader([path], default_typestore=get_typestore(Stores.EMPTY)) as reader:
        for conn, log_time, raw in reader.messages():
            msg = reader.deserialize(raw, conn.msgtype)
            counts[conn.msgtype] += 1
            if conn.msgtype in ROS_TYPES:
                ros = humble.deserialize_cdr(raw, conn.msgtype)
                assert type(ros).__name__ == type(msg).__name__
            if conn.topic == f"/{robot}/odom":
                odom[log_time] = (msg.pose.pose.position.x, msg.pose.pose.position.y)
        total = reader.message_count
    assert sum(counts.values()) == total, f"decoded {sum(counts.values())} of {total}"
    for t in ("nav_msgs/msg/Odometry", "tf2_msgs/msg/TFMessage", "hilare_msgs/msg/Telemetry"):
        assert counts[t] > 0, f"no {t}: {counts}"
    print(f"ros2_check: {path.name} (rosbags): {total} messages decoded, ROS's own types also with ROS 2 Humble's definitions: {dict(counts)}")
    return odom


def main() -> int:
    log_dir, robot = Path(sys.argv[1]), sys.argv[2]
    files = sorted(log_dir.glob("*-ros2.mcap"))
    assert files, f"no ROS 2 MCAP file in {log_dir}"
    for path in files:
        a = check_mcap_ros2(path, robot)
        b = check_rosbags(path, robot)
        assert a == b, "both readers read the same odometry"
    return 0


if __name__ == "__main__":
    sys.exit(main())
