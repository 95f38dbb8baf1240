#!/usr/bin/env python3
"""An independent seatrack client written from docs/protocol.md alone.

It uses eclipse-zenoh from PyPI (the same 1.10.2 as the Rust crate) and no seatrack
code, to show that the wire format is language-neutral and documented truthfully.

    seatrack_client.py --connect tcp/127.0.0.1:7447 --robot sphere-01 watch --count 20
    seatrack_client.py --connect tcp/127.0.0.1:7447 --robot sphere-01 command stop
    seatrack_client.py --connect tcp/127.0.0.1:7447 --robot sphere-01 selftest

`selftest` waits for the robot's liveliness token, one track update, one frame and one
status, checks every documented field, sends a `select_track` command for a track it
saw, waits for the ack, and backfills from the journal; it prints one JSON summary
line and exits 0 only if everything matched the documentation.
"""

import argparse
import json
import sys
import time
import uuid

import zenoh

SCHEMA = 1

# Documented fields and their JSON types, from docs/protocol.md.
NUMBER = (int, float)
BOX = {"x": NUMBER, "y": NUMBER, "width": NUMBER, "height": NUMBER}
TRACK = {
    "track_id": int, "class": str, "confidence": NUMBER, "bbox_in_image": BOX, "bbox_norm": BOX,
    "velocity": {"x_px_s": NUMBER, "y_px_s": NUMBER}, "state": str,
}
TRACK_UPDATE = {
    "schema": int, "robot_id": str, "seq": int, "frame_seq": int, "captured_at_us": int,
    "image": {"width_px": int, "height_px": int}, "tracks": [TRACK], "locked_track_id": (int, type(None)),
    "timings": {"capture_us": int, "detect_us": (int, type(None)), "track_us": int, "capture_to_publish_us": int},
}
FRAME_META = {
    "schema": int, "robot_id": str, "frame_seq": int, "captured_at_us": int,
    "image": {"width_px": int, "height_px": int}, "jpeg_quality": int,
}
ROBOT_STATUS = {
    "schema": int, "robot_id": str, "seq": int, "sent_at_us": int, "mode": str, "battery": (dict, type(None)),
    "rates": {"capture_fps": NUMBER, "detect_fps": NUMBER, "track_fps": NUMBER, "stream_fps": NUMBER},
    "camera": str, "mcu": {"link": str, "mode_in_force": (str, type(None)), "in_water": (bool, type(None)), "faults": list},
    "controller": {"yaw_rate": NUMBER, "forward_speed": NUMBER, "engaged": bool},
    "locked_track_id": (int, type(None)),
    "stream": {"max_fps": NUMBER, "jpeg_quality": int, "scale": NUMBER}, "operator_stop": bool,
}
COMMAND_ACK = {"schema": int, "robot_id": str, "seq": int, "command_id": str, "acked_at_us": int, "outcome": {"status": str}}
JOURNAL_PAGE = {"schema": int, "robot_id": str, "entries": list, "first_available_seq": int, "dropped": int,
                "next_since": (int, type(None))}
TRACK_STATES = {"tentative", "confirmed", "locked", "coasting", "lost"}


class ProtocolError(Exception):
    pass


def check(value, shape, path="$"):
    """Checks `value` against a documented shape: a dict of fields, a one-element list, or types."""
    if isinstance(shape, dict):
        if not isinstance(value, dict):
            raise ProtocolError(f"{path} should be an object, got {value!r}")
        for field, field_shape in shape.items():
            if field not in value:
                raise ProtocolError(f"{path}.{field} is documented but missing")
            check(value[field], field_shape, f"{path}.{field}")
    elif isinstance(shape, list):
        if not isinstance(value, list):
            raise ProtocolError(f"{path} should be an array")
        for index, item in enumerate(value):
            check(item, shape[0], f"{path}[{index}]")
    else:
        types = shape if isinstance(shape, tuple) else (shape,)
        # JSON booleans are not numbers here.
        if isinstance(value, bool) and bool not in types:
            raise ProtocolError(f"{path} should be {types}, got a bool")
        if not isinstance(value, types):
            raise ProtocolError(f"{path} should be {types}, got {type(value).__name__}")


def decode(payload: bytes, shape, name):
    message = json.loads(payload.decode("utf-8"))
    if message.get("schema") != SCHEMA:
        raise ProtocolError(f"{name} has schema {message.get('schema')!r}, this client reads {SCHEMA}")
    check(message, shape, name)
    return message


def open_session(endpoint: str):
    config = zenoh.Config()
    config.insert_json5("mode", json.dumps("client"))
    config.insert_json5("connect/endpoints", json.dumps([endpoint]))
    config.insert_json5("scouting/multicast/enabled", "false")
    return zenoh.open(config)


def recv(subscriber, what, timeout_s):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        sample = subscriber.try_recv()
        if sample is not None:
            return sample
        time.sleep(0.005)
    raise ProtocolError(f"no {what} within {timeout_s} s")


def key(robot, topic):
    return f"seatrack/{robot}/{topic}"


def command(robot, issued_by, action):
    return {
        "schema": SCHEMA, "robot_id": robot, "command_id": str(uuid.uuid4()), "issued_by": issued_by,
        "issued_at_us": time.time_ns() // 1000, "action": action,
    }


def send_command(session, robot, message, timeout_s):
    """Publishes a command and waits for the ack carrying its command_id."""
    acks = session.declare_subscriber(key(robot, "ack"))
    try:
        # The ack subscriber must reach the edge before the command does.
        time.sleep(0.3)
        session.put(key(robot, "cmd"), json.dumps(message).encode())
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            sample = recv(acks, "ack", max(0.01, deadline - time.monotonic()))
            ack = decode(sample.payload.to_bytes(), COMMAND_ACK, "CommandAck")
            if ack["command_id"] == message["command_id"]:
                return ack
        raise ProtocolError("no ack for the command")
    finally:
        acks.undeclare()


def selftest(session, robot, timeout_s):
    alive = session.liveliness().declare_subscriber(key(robot, "alive"), history=True)
    tracks = session.declare_subscriber(key(robot, "tracks"))
    frames = session.declare_subscriber(key(robot, "frame"))
    status = session.declare_subscriber(key(robot, "status"))
    recv(alive, "liveliness token", timeout_s)

    update = decode(recv(tracks, "track update", timeout_s).payload.to_bytes(), TRACK_UPDATE, "TrackUpdate")
    for track in update["tracks"]:
        if track["state"] not in TRACK_STATES:
            raise ProtocolError(f"undocumented track state {track['state']!r}")
    frame = recv(frames, "frame", timeout_s)
    jpeg = frame.payload.to_bytes()
    if not (jpeg[:2] == b"\xff\xd8" and jpeg[-2:] == b"\xff\xd9"):
        raise ProtocolError("frame payload is not a whole JPEG")
    if frame.attachment is None:
        raise ProtocolError("frame has no FrameMeta attachment")
    meta = decode(frame.attachment.to_bytes(), FRAME_META, "FrameMeta")
    robot_status = decode(recv(status, "status", timeout_s).payload.to_bytes(), ROBOT_STATUS, "RobotStatus")

    if not update["tracks"]:
        raise ProtocolError("the track update has no tracks to select")
    track_id = update["tracks"][0]["track_id"]
    ack = send_command(session, robot, command(robot, "python-client", {"type": "select_track", "track_id": track_id}), timeout_s)

    pages = list(session.get(f"{key(robot, 'journal')}?since=1;limit=50"))
    if not pages or pages[0].ok is None:
        raise ProtocolError("the journal query got no reply")
    page = decode(pages[0].ok.payload.to_bytes(), JOURNAL_PAGE, "JournalPage")
    kinds = sorted({entry["record"]["kind"] for entry in page["entries"]})

    return {
        "robot_id": update["robot_id"], "track_seq": update["seq"], "tracks": len(update["tracks"]),
        "frame_bytes": len(jpeg), "frame_seq": meta["frame_seq"], "status_mode": robot_status["mode"],
        "selected_track": track_id, "ack": ack["outcome"]["status"], "journal_entries": len(page["entries"]),
        "journal_kinds": kinds,
    }


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--connect", required=True, help="zenoh endpoint, e.g. tcp/127.0.0.1:7447")
    parser.add_argument("--robot", required=True, help="robot id")
    parser.add_argument("--timeout", type=float, default=10.0, help="seconds to wait for each message")
    sub = parser.add_subparsers(dest="verb", required=True)
    watch = sub.add_parser("watch", help="print tracks, frame metadata and status as JSON lines")
    watch.add_argument("--count", type=int, default=10)
    cmd = sub.add_parser("command", help="send a command and print its ack")
    cmd.add_argument("action", choices=["stop", "resume", "release", "select_track"])
    cmd.add_argument("--track-id", type=int)
    sub.add_parser("selftest", help="check every message type against the documentation")
    args = parser.parse_args(argv)

    session = open_session(args.connect)
    try:
        if args.verb == "selftest":
            print(json.dumps(selftest(session, args.robot, args.timeout)))
        elif args.verb == "command":
            action = {"type": args.action}
            if args.action == "select_track":
                action["track_id"] = args.track_id
            print(json.dumps(send_command(session, args.robot, command(args.robot, "python-client", action), args.timeout)))
        else:
            subs = {name: session.declare_subscriber(key(args.robot, name)) for name in ("tracks", "frame", "status")}
            shapes = {"tracks": (TRACK_UPDATE, "TrackUpdate"), "status": (ROBOT_STATUS, "RobotStatus")}
            seen = 0
            deadline = time.monotonic() + args.timeout
            while seen < args.count and time.monotonic() < deadline:
                for name, subscriber in subs.items():
                    sample = subscriber.try_recv()
                    if sample is None:
                        continue
                    if name == "frame":
                        meta = decode(sample.attachment.to_bytes(), FRAME_META, "FrameMeta")
                        print(json.dumps({"frame": meta, "jpeg_bytes": len(sample.payload.to_bytes())}))
                    else:
                        shape, label = shapes[name]
                        print(json.dumps({name: decode(sample.payload.to_bytes(), shape, label)}))
                    seen += 1
                time.sleep(0.005)
    except ProtocolError as error:
        print(f"protocol error: {error}", file=sys.stderr)
        return 1
    finally:
        session.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
