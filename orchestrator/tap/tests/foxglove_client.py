#!/usr/bin/env python3
"""An independent foxglove.websocket.v1 client for the `tap serve` end-to-end tests.

Written from the published protocol with Python's `websocket-client` (pip install websocket-client),
so that the bridge is checked against a client that shares no code with it. It prints one JSON
object (what it saw) on stdout; the Rust test makes the assertions.

  foxglove_client.py URL --subscribe TOPIC... ('*': every channel) [--seconds S] [--goal x,y,th] [--bad] [--stall S]

--goal publishes a nav/goal (as Foxglove's 3D panel does: a pose with a quaternion) once the
first nav/status arrived; --bad also sends commands the bridge must refuse; --stall subscribes
and then stops reading for S seconds (a stuck viewer).
"""

import argparse
import json
import math
import socket
import struct
import sys
import time

import websocket

PROTOCOL = "foxglove.websocket.v1"


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("url")
    ap.add_argument("--subscribe", nargs="*", default=[])
    ap.add_argument("--seconds", type=float, default=3.0)
    ap.add_argument("--goal", default=None)
    ap.add_argument("--bad", action="store_true")
    ap.add_argument("--stall", type=float, default=0.0)
    ap.add_argument("--count-only", action="store_true", help="count messages, do not decode (benchmark)")
    a = ap.parse_args()

    # A stuck viewer also keeps a small receive buffer, so that the bridge's socket fills soon.
    opts = ((socket.SOL_SOCKET, socket.SO_RCVBUF, 4096),) if a.stall > 0 else ()
    ws = websocket.create_connection(a.url, subprotocols=[PROTOCOL], timeout=10, sockopt=opts)
    out = {
        "subprotocol": ws.getsubprotocol(),
        "server_info": None,
        "channels": {},
        "counts": {},
        "last": {},
        "first_ts": {},
        "status": [],
        "scene_map_cubes": 0,
        "scene_entities": [],
        "tf_children": [],
        "goal_sent": None,
        "statuses_after_goal": [],
    }
    channels = {}  # id -> channel
    subs = {}  # subscription id -> topic

    def handle_text(msg):
        m = json.loads(msg)
        op = m.get("op")
        if op == "serverInfo":
            out["server_info"] = m
        elif op == "advertise":
            for c in m["channels"]:
                channels[c["id"]] = c
                out["channels"][c["topic"]] = {
                    "id": c["id"],
                    "schemaName": c["schemaName"],
                    "encoding": c["encoding"],
                    "schemaEncoding": c.get("schemaEncoding"),
                    "schema_ok": isinstance(json.loads(c["schema"]), dict),
                }
        elif op == "status":
            out["status"].append({"level": m["level"], "message": m["message"]})

    def handle_binary(b):
        op, sub_id, ts = struct.unpack_from("<BIQ", b, 0)
        if op != 1:
            return
        topic = subs.get(sub_id)
        out["counts"][topic] = out["counts"].get(topic, 0) + 1
        if a.count_only:
            return
        payload = json.loads(b[13:].decode("utf-8"))
        out["first_ts"].setdefault(topic, ts)
        out["last"][topic] = payload
        if topic == "viz/scene":
            for e in payload["entities"]:
                if e["id"] == "map":
                    out["scene_map_cubes"] = len(e["cubes"])
                if e["id"] not in out["scene_entities"]:
                    out["scene_entities"].append(e["id"])
        elif topic == "viz/tf":
            for t in payload["transforms"]:
                if t["child_frame_id"] not in out["tf_children"]:
                    out["tf_children"].append(t["child_frame_id"])
        elif topic == "nav/status" and out["goal_sent"] is not None:
            out["statuses_after_goal"].append(payload["goal"])

    def pump(seconds):
        end = time.time() + seconds
        while time.time() < end:
            ws.settimeout(max(0.01, min(0.2, end - time.time())))
            try:
                op, data = ws.recv_data()
            except websocket.WebSocketTimeoutException:
                continue
            if op == websocket.ABNF.OPCODE_TEXT:
                handle_text(data.decode("utf-8"))
            elif op == websocket.ABNF.OPCODE_BINARY:
                handle_binary(data)
            elif op == websocket.ABNF.OPCODE_CLOSE:
                return False
        return True

    # serverInfo and the advertisements come first.
    pump(1.0)
    wanted = []
    next_sub = 0
    topics = [c["topic"] for c in channels.values()] if a.subscribe == ["*"] else a.subscribe
    for t in topics:
        ids = [cid for cid, c in channels.items() if c["topic"] == t]
        if not ids:
            continue
        subs[next_sub] = t
        wanted.append({"id": next_sub, "channelId": ids[0]})
        next_sub += 1
    ws.send(json.dumps({"op": "subscribe", "subscriptions": wanted}))

    if a.stall > 0:
        # A stuck viewer: subscribed, then no reads at all.
        time.sleep(a.stall)
        pump(0.5)
        print(json.dumps(out))
        return

    client_channels = [
        {"id": 1, "topic": "nav/goal", "encoding": "json", "schemaName": "geometry_msgs/PoseStamped"},
        {"id": 2, "topic": "cmd/velocity", "encoding": "json", "schemaName": "geometry_msgs/Twist"},
    ]
    if a.bad:
        client_channels.append(
            {"id": 3, "topic": "robot/ball_torque", "encoding": "json", "schemaName": "x"}
        )
    ws.send(json.dumps({"op": "advertise", "channels": client_channels}))

    def publish(cid, obj):
        ws.send_binary(struct.pack("<BI", 1, cid) + json.dumps(obj).encode("utf-8"))

    if a.bad:
        publish(2, {"linear": {"x": 5.0, "y": 0.0, "z": 0.0}, "angular": {"x": 0.0, "y": 0.0, "z": 0.0}})
        publish(2, {"speed": 1.0})
        publish(1, {"pose": {"position": {"y": 1.0}}})
        publish(3, {"torque_nm": [1.0, 1.0]})
        publish(9, {})

    t_end = time.time() + a.seconds
    while time.time() < t_end:
        if not pump(0.2):
            break
        if a.goal and out["goal_sent"] is None and "nav/status" in out["last"]:
            x, y, th = (float(v) for v in a.goal.split(","))
            publish(
                1,
                {
                    "header": {"frame_id": "map"},
                    "pose": {
                        "position": {"x": x, "y": y, "z": 0.0},
                        "orientation": {"x": 0.0, "y": 0.0, "z": math.sin(th / 2), "w": math.cos(th / 2)},
                    },
                },
            )
            out["goal_sent"] = [x, y, th]
    ws.close()
    print(json.dumps(out))


if __name__ == "__main__":
    try:
        main()
    except Exception as e:  # the test shows what went wrong
        print(json.dumps({"error": repr(e)}))
        sys.exit(1)
