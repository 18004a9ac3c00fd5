#!/usr/bin/env python3
"""The autopilot side of the mavlink bridge tests: a real MAVLink 2 peer on pymavlink.

It listens on a pymavlink endpoint (udpin:HOST:PORT, tcpin:HOST:PORT or a serial device), decodes every message the
bridge sends and writes one JSON line per message (fields as pymavlink decodes them, plus the receive
time `_t`, the sender's system/component ids `_sys`/`_comp` and the wire protocol `_v2`). Once it has
heard from the bridge it streams HEARTBEAT (1 Hz, as an ArduPilot autopilot), ATTITUDE (20 Hz),
ALTITUDE (10 Hz) and SYSTEM_TIME (2 Hz) back, and with --hostile interleaves random bytes, truncated
frames and frames with a wrong CRC.

With --profile ardupilot|px4|generic it also judges every message as that autopilot's source would
(the rules and where they were read: services/src/autopilot.rs): each message it would
drop is counted under its reason in `drops`, each estimator rule broken (an interval too short or
too long) in `violations`, and the intervals between messages of each kind are measured here, from
the message's own time field and from the receive times. Printed on stdout at the end, one JSON line,
with `bad_data`: what pymavlink could not parse as a frame (a bad CRC, stray bytes).
"""
import argparse
import json
import math
import os
import random
import signal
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


# MAV_FRAME and MAV_ESTIMATOR_TYPE values (common.xml).
LOCAL_NED, LOCAL_ENU, LOCAL_FRD, LOCAL_FLU = 1, 4, 20, 21
BODY_NED, BODY_OFFSET_NED, BODY_FRD = 8, 9, 12
PX4_POSE_FRAMES = {LOCAL_NED, LOCAL_ENU, LOCAL_FRD, LOCAL_FLU}
PX4_VEL_FRAMES = PX4_POSE_FRAMES | {BODY_NED, BODY_OFFSET_NED, BODY_FRD}
PX4_ESTIMATORS = {0, 1, 2, 3, 6}  # UNKNOWN, NAIVE, VISION, VIO, MOCAP
EXT_NAV = ("VISION_POSITION_ESTIMATE", "GLOBAL_VISION_POSITION_ESTIMATE", "ODOMETRY")


def finite(*xs):
    return all(isinstance(x, (int, float)) and math.isfinite(x) for x in xs)


class Judge:
    """What one autopilot would drop, and the estimator's interval rules."""

    def __init__(self, profile):
        self.profile = profile
        self.drops = {}
        self.violations = {}
        self.last_time = {}   # message type -> its own time field (us) of the previous one
        self.last_rx = {}     # message type -> receive time (s) of the previous one
        self.intervals = {}   # message type -> {"n", "min_ms", "max_ms", "max_rx_gap_ms"}

    def drop(self, why):
        self.drops[why] = self.drops.get(why, 0) + 1

    def violate(self, why):
        self.violations[why] = self.violations.get(why, 0) + 1

    def interval(self, t, own_us, rx):
        st = self.intervals.setdefault(t, {"n": 0, "min_ms": None, "max_ms": None, "max_rx_gap_ms": 0.0})
        st["n"] += 1
        d = None
        if t in self.last_time and own_us is not None:
            d = (own_us - self.last_time[t]) / 1000.0
            st["min_ms"] = d if st["min_ms"] is None else min(st["min_ms"], d)
            st["max_ms"] = d if st["max_ms"] is None else max(st["max_ms"], d)
        if t in self.last_rx:
            st["max_rx_gap_ms"] = max(st["max_rx_gap_ms"], (rx - self.last_rx[t]) * 1000.0)
        if own_us is not None:
            self.last_time[t] = own_us
        self.last_rx[t] = rx
        return d

    def judge(self, msg, rx):
        t = msg.get_type()
        if self.profile is None or t in ("HEARTBEAT", "STATUSTEXT", "BAD_DATA"):
            return
        if msg.get_msgbuf()[0] != 0xFD:
            self.drop(f"{t}: MAVLink 1 frame")
        if self.profile == "ardupilot":
            self.ardupilot(msg, t, rx)
        elif self.profile == "px4":
            self.px4(msg, t, rx)
        else:
            self.generic(msg, t, rx)

    def covariance_err(self, c):
        # GCS_Common.cpp: posErr/angErr from the diagonal unless c[0] is NaN.
        if not finite(c[0]):
            return 0.0, 0.0
        pe, ae = c[0] + c[6] + c[11], c[15] + c[18] + c[20]
        return (math.sqrt(pe) if finite(pe) and pe >= 0 else float("nan"),
                math.sqrt(ae) if finite(ae) and ae >= 0 else float("nan"))

    def ardupilot(self, m, t, rx):
        if t == "ODOMETRY":
            if m.frame_id != LOCAL_FRD or m.child_frame_id != BODY_FRD:
                return self.drop("ODOMETRY: frame_id/child_frame_id not LOCAL_FRD/BODY_FRD (handle_odometry)")
            if not finite(*m.q) or abs(sum(x * x for x in m.q) - 1.0) > 1e-3:
                self.drop("ODOMETRY: quaternion not a finite unit (velocity rotated by it)")
            if not finite(m.vx, m.vy, m.vz):
                self.drop("ODOMETRY: NaN velocity (handle_vision_speed_estimate)")
            self.ext_nav(t, (m.x, m.y, m.z), m.pose_covariance, m.time_usec, rx)
        elif t in ("VISION_POSITION_ESTIMATE", "GLOBAL_VISION_POSITION_ESTIMATE"):
            if not finite(m.roll, m.pitch, m.yaw):
                self.drop(f"{t}: NaN attitude (NaN quaternion into AP_VisualOdom)")
            self.ext_nav(t, (m.x, m.y, m.z), m.covariance, m.usec, rx)
        elif t == "GPS_INPUT":
            self.interval(t, m.time_usec, rx)
            if m.fix_type >= 3 and m.time_week == 0:
                self.drop("GPS_INPUT: 3D fix with time_week 0 (AP_GPS_MAV timestamp)")
            for k in ("hdop", "vdop"):
                v = getattr(m, k)
                if not finite(v) or v * 100 > 65535 or v < 0:
                    self.drop(f"GPS_INPUT: {k} {v} does not fit AP_GPS's x100 16-bit field")
            for k in ("horiz_accuracy", "vert_accuracy", "speed_accuracy", "vn", "ve", "vd", "alt"):
                if not finite(getattr(m, k)):
                    self.drop(f"GPS_INPUT: NaN {k} (read unless ignore_flags say otherwise)")
            if m.fix_type >= 3 and not (-900000000 <= m.lat <= 900000000 and -1800000000 <= m.lon <= 1800000000):
                self.drop("GPS_INPUT: latitude/longitude out of range")
            gap = self.intervals[t]["max_rx_gap_ms"]
            if gap > 245.0:
                self.violate("GPS_INPUT: gap over GPS_MAX_DELTA_MS (245 ms, AP_GPS.h)")
                self.intervals[t]["max_rx_gap_ms"] = 0.0  # count each gap once
        elif t == "SET_GPS_GLOBAL_ORIGIN":
            if not (-900000000 <= m.latitude <= 900000000 and -1800000000 <= m.longitude <= 1800000000):
                self.drop("SET_GPS_GLOBAL_ORIGIN: lat/lon out of range (silently dropped)")

    def ext_nav(self, t, pos, cov, own_us, rx):
        pos_err, ang_err = self.covariance_err(cov)
        if not finite(*pos) or not finite(pos_err):
            return self.drop(f"{t}: NaN position or posErr (writeExtNavData)")
        if not finite(ang_err):
            self.drop(f"{t}: NaN angErr, yaw not fused (writeExtNavData)")
        d = self.interval("ext_nav", own_us, rx)
        if d is not None and d < 20.0:
            self.drop(f"{t}: less than 20 ms after the previous sample (extNavIntervalMin_ms)")

    def px4(self, m, t, rx):
        if t in ("GPS_INPUT", "GLOBAL_VISION_POSITION_ESTIMATE"):
            return self.drop(f"{t}: no handler in PX4's mavlink_receiver.cpp")
        if t == "ODOMETRY":
            if m.estimator_type not in PX4_ESTIMATORS:
                return self.drop("ODOMETRY: estimator_type not accepted (handle_message_odometry)")
            if m.frame_id not in PX4_POSE_FRAMES or not finite(m.x, m.y, m.z):
                self.drop("ODOMETRY: pose unused (frame_id unknown or not finite)")
            if m.child_frame_id not in PX4_VEL_FRAMES or not finite(m.vx, m.vy, m.vz):
                self.drop("ODOMETRY: velocity unused (child_frame_id unknown or not finite)")
            if m.estimator_type == 1:
                self.drop("ODOMETRY: NAIVE estimator, covariances discarded")
            if not finite(m.pose_covariance[0], m.pose_covariance[6], m.pose_covariance[11]):
                self.drop("ODOMETRY: NaN position variance")
            self.ev_interval(t, m.time_usec, rx)
        elif t == "VISION_POSITION_ESTIMATE":
            if not finite(m.x, m.y, m.z):
                self.drop("VISION_POSITION_ESTIMATE: pose not finite")
            self.ev_interval(t, m.usec, rx)

    def ev_interval(self, t, own_us, rx):
        d = self.interval("ext_vision", own_us, rx)
        if d is not None and d >= 200.0:
            self.violate(f"{t}: samples {d:.0f} ms apart, EV_MAX_INTERVAL is 200 ms (ev_control.cpp)")

    def generic(self, m, t, rx):
        # The message definitions: a position is never NaN; ODOMETRY's frames are MAV_FRAMEs.
        if t == "ODOMETRY":
            if not finite(m.x, m.y, m.z):
                self.drop("ODOMETRY: NaN position")
            if m.frame_id not in PX4_POSE_FRAMES or m.child_frame_id not in PX4_VEL_FRAMES:
                self.drop("ODOMETRY: frame_id/child_frame_id not a local or body frame")
        elif t in ("VISION_POSITION_ESTIMATE", "GLOBAL_VISION_POSITION_ESTIMATE"):
            if not finite(m.x, m.y, m.z):
                self.drop(f"{t}: NaN position")
        elif t == "GPS_INPUT":
            if not finite(m.horiz_accuracy, m.hdop):
                self.drop("GPS_INPUT: NaN accuracy")
        for k in ("time_usec", "usec"):
            if hasattr(m, k):
                self.interval(t, getattr(m, k), rx)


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
    ap.add_argument("--gnss-csv", default=None,
                    help="replay a GNSS receiver as GPS_RAW_INT: rows unix_s,lat,lon,alt,fix_type,h_acc_m, "
                         "each sent when the wall clock reaches unix_s")
    ap.add_argument("--profile", choices=["ardupilot", "px4", "generic"], default=None,
                    help="judge every message as this autopilot's source would")
    a = ap.parse_args()
    roll, pitch, yaw = (float(x) for x in a.attitude.split(","))
    m = mavutil.mavlink_connection(a.endpoint, baud=a.baud, source_system=1, source_component=1,
                                   dialect="common")
    m.mav.robust_parsing = True
    rng = random.Random(7)
    t0 = time.time()
    unix0 = a.unix_us or int(t0 * 1e6)
    heard = False
    judge = Judge(a.profile)
    gnss = []
    if a.gnss_csv:
        with open(a.gnss_csv) as f:
            next(f)
            gnss = [[float(x) for x in line.split(",")] for line in f if line.strip()]
    gnss_next = 0
    bad_data = 0
    nxt = {"hb": 0.0, "att": 0.0, "alt": 0.0, "time": 0.0, "junk": 0.0}
    sent = {"hb": 0, "att": 0, "alt": 0, "time": 0, "junk": 0}
    with open(a.out, "w") as out:
        # SIGTERM ends the run early, with the report still written.
        stopping = []
        signal.signal(signal.SIGTERM, lambda *_: stopping.append(1))
        while time.time() - t0 < a.seconds and not stopping:
            msg = m.recv_match(blocking=True, timeout=0.01)
            if msg is not None and msg.get_type() == "BAD_DATA":
                bad_data += 1  # a frame with a bad CRC, or bytes that are no frame
            if msg is not None and msg.get_type() != "BAD_DATA":
                heard = True
                d = {k: clean(v) for k, v in msg.to_dict().items()}
                d["_t"] = time.time()
                judge.judge(msg, d["_t"])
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
                while gnss_next < len(gnss) and now >= gnss[gnss_next][0]:
                    t_s, lat, lon, alt, fix, h_acc = gnss[gnss_next]
                    gnss_next += 1
                    if t_s < now - 0.5:
                        continue  # never a burst of stale fixes
                    m.mav.gps_raw_int_send(int(t_s * 1e6), int(fix), int(round(lat * 1e7)),
                                           int(round(lon * 1e7)), int(round(alt * 1000)),
                                           100 if fix >= 3 else 65535, 65535, 65535, 65535,
                                           10 if fix >= 3 else 0, int(round(alt * 1000)),
                                           int(round(h_acc * 1000)))
                    sent["gnss"] = sent.get("gnss", 0) + 1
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
    sys.stdout.write(json.dumps({"sent": sent, "bad_data": bad_data, "profile": a.profile, "drops": judge.drops,
                                 "violations": judge.violations,
                                 "intervals": judge.intervals}) + "\n")


if __name__ == "__main__":
    main()
