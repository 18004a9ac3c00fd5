#!/usr/bin/env python3
"""The autopilot side of the mavlink bridge tests: a real MAVLink 2 peer on pymavlink.

It listens on a pymavlink endpoint (udpin:HOST:PORT, tcpin:HOST:PORT or a serial device), decodes every message the
bridge sends and writes one JSON line per message (fields as pymavlink decodes them, plus the receive
time `_t`, the sender's system/component ids `_sys`/`_comp` and the wire protocol `_v2`). Once it has
heard from the bridge it streams HEARTBEAT (1 Hz, as an ArduPilot autopilot), ATTITUDE (20 Hz),
ALTITUDE (10 Hz) and SYSTEM_TIME (2 Hz) back, and with --hostile interleaves random bytes, truncated
frames and frames with a wrong CRC.
"""
import argparse
import json
import math
import os
import random
import sys
import time

os.environ["MAVLINK20"] = "1"
from pymavlink import mavutil  # noqa: E402


def clean(v):
    if isinstance(v, float) and not math.isfinite(v):
        return None
    if isinstance(v, (list, tuple)):
        return [clean(x) for x in v]
    if isinstance(v, (bytes, bytearray)):
        return list(v)
    return v


def main():
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--endpoint", required=True)
    ap.add_argument("--out", required=True)
    ap.add_argument("--baud", type=int, default=115200, help="for a serial device endpoint")
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--attitude", default="0,0,0", help="roll,pitch,yaw in rad")
    ap.add_argument("--baro-amsl", type=float, default=None, help="ALTITUDE.altitude_amsl (m)")
    ap.add_argument("--unix-us", type=int, default=0, help="SYSTEM_TIME.time_unix_usec at start (0: now)")
    ap.add_argument("--hostile", action="store_true")
    ap.add_argument("--quiet", action="store_true", help="send nothing (a silent autopilot)")
    a = ap.parse_args()
    roll, pitch, yaw = (float(x) for x in a.attitude.split(","))
    m = mavutil.mavlink_connection(a.endpoint, baud=a.baud, source_system=1, source_component=1,
                                   dialect="common")
    m.mav.robust_parsing = True
    rng = random.Random(7)
    t0 = time.time()
    unix0 = a.unix_us or int(t0 * 1e6)
    heard = False
    nxt = {"hb": 0.0, "att": 0.0, "alt": 0.0, "time": 0.0, "junk": 0.0}
    sent = {"hb": 0, "att": 0, "alt": 0, "time": 0, "junk": 0}
    with open(a.out, "w") as out:
        while time.time() - t0 < a.seconds:
            msg = m.recv_match(blocking=True, timeout=0.01)
            if msg is not None and msg.get_type() != "BAD_DATA":
                heard = True
                d = {k: clean(v) for k, v in msg.to_dict().items()}
                d["_t"] = time.time()
                d["_sys"] = msg.get_srcSystem()
                d["_comp"] = msg.get_srcComponent()
                d["_v2"] = msg.get_msgbuf()[0] == 0xFD
                out.write(json.dumps(d) + "\n")
                out.flush()
            if not heard or a.quiet:
                continue
            now = time.time()
            el = now - t0
            boot_ms = int(el * 1000)
            try:
                if now >= nxt["hb"]:
                    m.mav.heartbeat_send(mavutil.mavlink.MAV_TYPE_QUADROTOR,
                                         mavutil.mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0,
                                         mavutil.mavlink.MAV_STATE_ACTIVE)
                    nxt["hb"] = now + 1.0
                    sent["hb"] += 1
                if now >= nxt["att"]:
                    m.mav.attitude_send(boot_ms, roll, pitch, yaw, 0.0, 0.0, 0.0)
                    nxt["att"] = now + 0.05
                    sent["att"] += 1
                if a.baro_amsl is not None and now >= nxt["alt"]:
                    m.mav.altitude_send(int(el * 1e6), a.baro_amsl, a.baro_amsl, 0.0, 0.0, 0.0, 0.0)
                    nxt["alt"] = now + 0.1
                    sent["alt"] += 1
                if now >= nxt["time"]:
                    m.mav.system_time_send(unix0 + int(el * 1e6), boot_ms)
                    nxt["time"] = now + 0.5
                    sent["time"] += 1
                if a.hostile and now >= nxt["junk"]:
                    good = m.mav.attitude_encode(boot_ms, roll, pitch, yaw, 0, 0, 0).pack(m.mav)
                    kind = rng.randrange(3)
                    if kind == 0:
                        junk = bytes(rng.randrange(256) for _ in range(rng.randrange(1, 300)))
                    elif kind == 1:
                        junk = good[: rng.randrange(1, len(good) - 1)]
                    else:
                        b = bytearray(good)
                        b[-1] ^= 0x5A
                        junk = bytes(b)
                    m.write(junk)
                    nxt["junk"] = now + 0.01
                    sent["junk"] += 1
            except OSError:
                pass  # the bridge went away; keep listening
    sys.stdout.write(json.dumps(sent) + "\n")


if __name__ == "__main__":
    main()
