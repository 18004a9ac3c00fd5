#!/usr/bin/env python3
"""The flight-controller side of the GPS emulation tests: reads a serial device (a pty in the tests) as
a GPS port, decodes NMEA 0183 sentences with pynmea2 (checksums checked) and u-blox UBX frames with
pyubx2 (checksums checked), both independent of the bridge's code, and writes one JSON line per
sentence or frame with its decoded fields and the receive time `_t`. At the end it prints one JSON
line with the counts, including everything it could not decode (`errors`).
"""
import argparse
import decimal
import json
import time

import pynmea2
import serial
from pyubx2 import UBXReader, VALCKSUM


NMEA_FIELDS = {
    "GGA": ["timestamp", "latitude", "longitude", "gps_qual", "num_sats", "horizontal_dil", "altitude"],
    "RMC": ["timestamp", "status", "latitude", "longitude", "spd_over_grnd", "true_course", "datestamp",
            "mode_indicator"],
    "GSA": ["mode", "mode_fix_type", "pdop", "hdop", "vdop"],
    "GST": ["timestamp", "rms", "std_dev_latitude", "std_dev_longitude", "std_dev_altitude"],
    "VTG": ["true_track", "spd_over_grnd_kts", "spd_over_grnd_kmph", "faa_mode"],
}
PVT_FIELDS = ["iTOW", "year", "month", "day", "hour", "min", "second", "nano", "fixType", "gnssFixOk",
              "numSV", "lon", "lat", "height", "hMSL", "hAcc", "vAcc", "velN", "velE", "velD", "gSpeed",
              "headMot", "sAcc", "pDOP"]


def plain(v):
    if hasattr(v, "isoformat"):
        return v.isoformat()
    if isinstance(v, decimal.Decimal):
        return float(v)
    return v


def main():
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--device", required=True)
    ap.add_argument("--baud", type=int, default=115200)
    ap.add_argument("--out", required=True)
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--raw", default=None, help="also keep every byte received in this file")
    a = ap.parse_args()
    port = serial.Serial(a.device, a.baud, timeout=0.05)
    buf = bytearray()
    counts = {"nmea": 0, "ubx": 0, "errors": 0, "bytes": 0}
    errors = []
    t0 = time.time()
    raw_file = open(a.raw, "wb") if a.raw else None
    with open(a.out, "w") as out:
        def emit(d):
            d["_t"] = time.time()
            out.write(json.dumps(d) + "\n")
            out.flush()

        while time.time() - t0 < a.seconds:
            chunk = port.read(4096)
            counts["bytes"] += len(chunk)
            if raw_file:
                raw_file.write(chunk)
            buf += chunk
            while buf:
                if buf[0] == ord("$"):
                    end = buf.find(b"\r\n")
                    if end < 0:
                        break
                    line = bytes(buf[:end]).decode("ascii", "replace")
                    del buf[: end + 2]
                    try:
                        s = pynmea2.parse(line, check=True)
                        fields = NMEA_FIELDS.get(s.sentence_type, [])
                        d = {"kind": s.sentence_type, "talker": s.talker, "raw": line}
                        for f in fields:
                            d[f] = plain(getattr(s, f, None))
                        emit(d)
                        counts["nmea"] += 1
                    except Exception as e:  # noqa: BLE001 - every failure is counted and reported
                        counts["errors"] += 1
                        errors.append(f"{line!r}: {e}")
                elif buf[0] == 0xB5:
                    if len(buf) < 6:
                        break
                    n = 6 + int.from_bytes(buf[4:6], "little") + 2
                    if len(buf) < n:
                        break
                    raw = bytes(buf[:n])
                    del buf[:n]
                    try:
                        m = UBXReader.parse(raw, validate=VALCKSUM)
                        d = {"kind": "UBX-" + m.identity}
                        for f in PVT_FIELDS:
                            d[f] = getattr(m, f, None)
                        emit(d)
                        counts["ubx"] += 1
                    except Exception as e:  # noqa: BLE001
                        counts["errors"] += 1
                        errors.append(f"UBX {raw[:8].hex()}: {e}")
                else:
                    # Bytes outside any sentence or frame.
                    counts["errors"] += 1
                    errors.append(f"stray byte {buf[0]:#04x}")
                    del buf[:1]
    counts["first_errors"] = errors[:5]
    print(json.dumps(counts))


if __name__ == "__main__":
    main()
