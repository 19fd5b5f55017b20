"""A ground station, as QGroundControl or Mission Planner would be, working the
daemon's parameters over the MAVLink parameter protocol (pymavlink 2.4.50).

Usage: param_gcs.py SYSTEM COMPONENT   (the daemon's ids, e.g. 1 191)

It binds a UDP socket on 127.0.0.1 (a free port), prints {"gs_port": N} on
one line, then reads the daemon's UDP port from a line of standard input and
speaks to it as 255/190: it lists the parameters (PARAM_REQUEST_LIST to every
component, as QGroundControl does), reads CAS_ENABLE, sets it to 0, reads it
back by name and by index, sets it to 1, reads it back, and tries to set the
read-only CAS_RHO_M. Every request is sent again after a second without an
answer, five times at most, as ground stations do. The last line printed is
one JSON object of what it saw (null where nothing came).
"""

import json
import os
import signal
import sys
import time

# QGroundControl and Mission Planner speak MAVLink 2.
os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402

TRIES = 5
TRY_S = 1.0
# Every wait is bounded; this bounds them all, so a stuck run cannot hang CI.
signal.alarm(90)

system, component = int(sys.argv[1]), int(sys.argv[2])
# The destination is set once the daemon's port is known; a placeholder until then.
m = mavutil.mavlink_connection(
    "udpout:127.0.0.1:9",
    source_system=255,
    source_component=190,
    dialect="ardupilotmega",
)
m.port.bind(("127.0.0.1", 0))
print(json.dumps({"gs_port": m.port.getsockname()[1]}), flush=True)
m.destination_addr = ("127.0.0.1", int(sys.stdin.readline()))
REAL32 = mavutil.mavlink.MAV_PARAM_TYPE_REAL32


def drain():
    while m.recv_match(blocking=False) is not None:
        pass


def ours(msg):
    return msg.get_srcSystem() == system and msg.get_srcComponent() == component


def ask(send, want):
    """Sends `send()` until a PARAM_VALUE of ours for which `want` holds comes."""
    drain()
    for _ in range(TRIES):
        send()
        deadline = time.monotonic() + TRY_S
        while (left := deadline - time.monotonic()) > 0:
            msg = m.recv_match(type="PARAM_VALUE", blocking=True, timeout=left)
            if msg is not None and ours(msg) and want(msg):
                return msg
    return None


def value(msg):
    return None if msg is None else msg.param_value


def read_name(name):
    return value(
        ask(
            lambda: m.mav.param_request_read_send(system, component, name.encode(), -1),
            lambda msg: msg.param_id == name,
        )
    )


def read_index(index, name):
    return value(
        ask(
            lambda: m.mav.param_request_read_send(system, component, b"", index),
            lambda msg: msg.param_index == index and msg.param_id == name,
        )
    )


def set_param(name, v):
    return value(
        ask(
            lambda: m.mav.param_set_send(system, component, name.encode(), v, REAL32),
            lambda msg: msg.param_id == name,
        )
    )


def list_all():
    params = {}
    drain()
    for _ in range(TRIES):
        m.mav.param_request_list_send(system, 0)
        deadline = time.monotonic() + TRY_S
        while (left := deadline - time.monotonic()) > 0:
            msg = m.recv_match(type="PARAM_VALUE", blocking=True, timeout=left)
            if msg is None or not ours(msg):
                continue
            params[msg.param_id] = {
                "value": msg.param_value,
                "index": msg.param_index,
                "count": msg.param_count,
                "type": msg.param_type,
            }
            if len(params) == msg.param_count:
                return params
    return params


out = {}
out["list"] = list_all()
out["enable"] = read_name("CAS_ENABLE")
out["set_enable_0"] = set_param("CAS_ENABLE", 0.0)
out["read_enable_0"] = read_name("CAS_ENABLE")
index = out["list"].get("CAS_ENABLE", {}).get("index", 0)
out["read_index_enable_0"] = read_index(index, "CAS_ENABLE")
out["set_enable_1"] = set_param("CAS_ENABLE", 1.0)
out["read_enable_1"] = read_name("CAS_ENABLE")
rho = out["list"].get("CAS_RHO_M", {}).get("value", 0.0)
out["set_rho"] = set_param("CAS_RHO_M", rho + 100.0)
out["read_rho"] = read_name("CAS_RHO_M")
print(json.dumps(out), flush=True)
