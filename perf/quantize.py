"""Int8 ONNX models made with onnxruntime's own quantisation tools, timed side by side with the fp32 ones.

Usage: .venv/bin/python perf/quantize.py MODELS_DIR OUT_DIR [--threads 1] [--repeats 8]
(perf/quantize.sh installs the `onnx` package it needs into .venv first.)

For the XFeat extractor and the LighterGlue matcher it writes dynamically quantised int8 models
(weights int8, activations quantised at run time: no calibration set needed) to OUT_DIR and prints, per
keypoint budget, the median run time of fp32 and int8 in one process, alternating the two so that a
noisy machine treats them alike, and how far the int8 matcher's matches are from the fp32 ones on the
same inputs. Static (calibrated) quantisation is not tried: it needs a calibration set of real frames
per site, which a general tool cannot assume.
"""

import argparse
import json
import os
import time

import numpy as np
import onnxruntime as ort
from onnxruntime.quantization import QuantType, quantize_dynamic


def session(path, threads):
    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    return ort.InferenceSession(path, so, providers=["CPUExecutionProvider"])


def timed(sessions, feeds, repeats):
    for s in sessions.values():
        s.run(None, feeds)
    t = {k: [] for k in sessions}
    for _ in range(repeats):
        for k, s in sessions.items():
            a = time.perf_counter()
            s.run(None, feeds)
            t[k].append((time.perf_counter() - a) * 1e3)
    return {k: float(np.median(v)) for k, v in t.items()}


def matcher_inputs(rng, m, n):
    def desc(k):
        d = rng.normal(size=(1, k, 64)).astype(np.float32)
        return d / np.linalg.norm(d, axis=2, keepdims=True)

    # The second side is the first one moved a little, with noise: a pair that matches.
    k0 = rng.uniform(-1, 1, (1, m, 2)).astype(np.float32)
    d0 = desc(m)
    k1 = np.concatenate([k0[:, : min(m, n)] + 0.01, rng.uniform(-1, 1, (1, max(n - m, 0), 2))], axis=1).astype(np.float32)
    d1 = np.concatenate([d0[:, : min(m, n)] + 0.05 * desc(min(m, n)), desc(max(n - m, 0))], axis=1).astype(np.float32)
    d1 /= np.linalg.norm(d1, axis=2, keepdims=True)
    return {"kpts0": k0, "kpts1": k1, "desc0": d0, "desc1": d1}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("models")
    ap.add_argument("out")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--repeats", type=int, default=8)
    a = ap.parse_args()
    os.makedirs(a.out, exist_ok=True)
    rng = np.random.default_rng(0)
    result = {"threads": a.threads, "ort": ort.__version__, "matcher": [], "extractor": {}}

    glue = os.path.join(a.models, "xfeat_lighterglue.onnx")
    glue8 = os.path.join(a.out, "xfeat_lighterglue_int8.onnx")
    quantize_dynamic(glue, glue8, weight_type=QuantType.QInt8)
    s = {"fp32": session(glue, a.threads), "int8": session(glue8, a.threads)}
    print(f"LighterGlue, {a.threads} thread(s), median of {a.repeats} (ms); agreement of int8 with fp32 matches")
    for kp in (256, 384, 512, 768, 1024):
        feeds = matcher_inputs(rng, kp, kp)
        t = timed(s, feeds, a.repeats)
        m32 = s["fp32"].run(None, feeds)[0][0]
        m8 = s["int8"].run(None, feeds)[0][0]
        found = m32 >= 0
        agree = float(np.mean(m8[found] == m32[found])) if found.any() else 1.0
        row = {"keypoints": kp, "fp32_ms": t["fp32"], "int8_ms": t["int8"], "speedup": t["fp32"] / t["int8"],
               "fp32_matches": int(found.sum()), "int8_matches": int((m8 >= 0).sum()), "same_match": agree}
        result["matcher"].append(row)
        print(f"  {kp:5d} kp: fp32 {t['fp32']:7.1f}  int8 {t['int8']:7.1f}  ({row['speedup']:.2f}x)  "
              f"matches {row['fp32_matches']} / {row['int8_matches']}, same match {agree * 100:.1f} %")

    xfeat = os.path.join(a.models, "xfeat_k2048.onnx")
    xfeat8 = os.path.join(a.out, "xfeat_k2048_int8.onnx")
    quantize_dynamic(xfeat, xfeat8, weight_type=QuantType.QUInt8)
    s = {"fp32": session(xfeat, a.threads), "int8": session(xfeat8, a.threads)}
    img = rng.uniform(0, 1, (1, 3, 480, 640)).astype(np.float32)
    t = timed(s, {"image": img}, a.repeats)
    result["extractor"] = {"size": "640x480", "fp32_ms": t["fp32"], "int8_ms": t["int8"], "speedup": t["fp32"] / t["int8"]}
    print(f"XFeat 640x480: fp32 {t['fp32']:.1f}  int8 {t['int8']:.1f}  ({t['fp32'] / t['int8']:.2f}x)")
    with open(os.path.join(a.out, "quantize.json"), "w") as f:
        json.dump(result, f, indent=1)


if __name__ == "__main__":
    main()
