"""Reads hilare's Foxglove-format MCAP files with independent readers.

Usage: python3 tests/mcap_check.py LOG_DIR ROBOT_ID

For every Foxglove-format file in LOG_DIR (`*.mcap`, not `*-ros2.mcap`), with the Python `mcap`
package, `mcap-protobuf-support`, `jsonschema` and Foxglove's own published schemas (`foxglove-schemas-protobuf`):
- a summary, ROBOT_ID's topics with their schemas, odometry at about the telemetry rate;
- every protobuf message decodes, every JSON message is valid against its JSON Schema;
- each Foxglove schema in the file is the official one: the message it names has the fields
  (names, numbers, types, labels) of Foxglove's published `.proto`, and so do the types it uses.
"""
import importlib
import json
import os
import sys

import jsonschema
from google.protobuf import descriptor_pb2
from mcap.decoder import DecoderFactory as McapDecoderFactory
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

EXPECTED = {
    "odom": "foxglove.PoseInFrame",
    "plan": "foxglove.PosesInFrame",
    "plan_mm": "hilare.Plan",
    "events": "foxglove.Log",
    "telemetry": "hilare.Telemetry",
}


class JsonDecoderFactory(McapDecoderFactory):
    """JSON messages, each validated against its channel's JSON Schema."""

    def decoder_for(self, message_encoding, schema):
        if message_encoding != "json" or schema is None or schema.encoding != "jsonschema":
            return None
        validator = jsonschema.Draft202012Validator(json.loads(schema.data))

        def decode(data):
            body = json.loads(data)
            validator.validate(body)
            return body

        return decode


def fields(msg):
    return [(f.name, f.number, f.type, f.type_name, f.label) for f in msg.field]


def official_messages(name):
    """Every message of Foxglove's published .proto for `name` and of the files it imports."""
    short = name.split(".", 1)[1]
    module = importlib.import_module(f"foxglove_schemas_protobuf.{short}_pb2")
    out, todo, seen = {}, [module.DESCRIPTOR], set()
    while todo:
        fd = todo.pop()
        if fd.name in seen:
            continue
        seen.add(fd.name)
        proto = descriptor_pb2.FileDescriptorProto()
        fd.CopyToProto(proto)
        for m in proto.message_type:
            out[f"{proto.package}.{m.name}"] = fields(m)
        todo.extend(fd.dependencies)
    return out


def file_messages(data):
    fds = descriptor_pb2.FileDescriptorSet()
    fds.ParseFromString(data)
    return {f"{f.package}.{m.name}": fields(m) for f in fds.file for m in f.message_type}


def check_official(schema):
    mine = file_messages(schema.data)
    theirs = official_messages(schema.name)
    assert schema.name in mine, f"{schema.name} is not in its own descriptor set"
    for name, fs in mine.items():
        if name in theirs:
            assert fs == theirs[name], f"{name} differs from Foxglove's published schema:\n{fs}\n{theirs[name]}"
    assert mine[schema.name] == theirs[schema.name]
    return len(mine)


def main() -> int:
    log_dir, robot = sys.argv[1], sys.argv[2]
    files = sorted(f for f in os.listdir(log_dir) if f.endswith(".mcap") and not f.endswith("-ros2.mcap"))
    assert files, f"no MCAP file in {log_dir}"
    for name in files:
        with open(os.path.join(log_dir, name), "rb") as f:
            reader = make_reader(f, decoder_factories=[DecoderFactory(), JsonDecoderFactory()])
            summary = reader.get_summary()
            assert summary is not None, f"{name} has no summary"
            topics = {c.topic: summary.schemas[c.schema_id].name for c in summary.channels.values()}
            for kind, schema in EXPECTED.items():
                if kind.startswith("plan") and f"/{robot}/plan" not in topics:
                    continue  # no plan uploaded in this file
                assert topics.get(f"/{robot}/{kind}") == schema, (name, topics)
            assert topics.get("/tf") == "foxglove.FrameTransform", topics
            official = []
            for s in summary.schemas.values():
                if s.encoding == "protobuf":
                    check_official(s)
                    official.append(s.name)
            odom = []
            for schema, channel, message, decoded in reader.iter_decoded_messages():
                if channel.topic == f"/{robot}/odom":
                    assert decoded.frame_id == "arena"
                    odom.append(message.log_time)
                if channel.topic == "/tf":
                    assert decoded.parent_frame_id == "arena" and decoded.child_frame_id.endswith("/base_link")
            span = (odom[-1] - odom[0]) / 1e9
            rate = len(odom) / span
            assert 45 < rate < 55, f"odometry at {rate:.1f} Hz"
            print(f"mcap_check: {name}: {len(topics)} topics, {len(odom)} odometry messages over {span:.1f} s ({rate:.1f} Hz), schemas equal to Foxglove's published ones: {', '.join(sorted(official))}: ok")
    return 0


if __name__ == "__main__":
    sys.exit(main())
