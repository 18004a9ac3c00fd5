#!/usr/bin/env python3
"""The published render-then-match method as one sequential Python loop, the reference that
`geoloc`'s throughput is compared with (perf/bench_reference.sh runs both in one go).

Per frame, in order, nothing overlapped: read the image, undistort it onto the database camera,
XFeat (1024 keypoints), VLAD with the database's codebook, exact inner-product retrieval over every
view's global descriptor, top-3 candidates, LighterGlue on each, RANSAC PnP (EPnP, 1000
iterations, 1 px: the published settings) on the stored 3D points, the candidate with the most
inliers (>= 15, correction <= 2x the grid spacing) is the fix. Same ONNX models and database
files as `geoloc`; ONNX Runtime and OpenCV from pip.

usage: reference_loop.py DB QUERYSET MODELS_DIR [--threads 2] [--keypoints 1024] [--top-n 3]
       [--ransac-px 1.0] [--out summary.json]
"""
import argparse
import json
import math
import pathlib
import time
import tomllib

import cv2
import numpy as np
import onnxruntime as ort

A, F = 6378137.0, 1 / 298.257223563
E2 = F * (2 - F)


def ecef(lat, lon, h):
    la, lo = math.radians(lat), math.radians(lon)
    n = A / math.sqrt(1 - E2 * math.sin(la) ** 2)
    return np.array([(n + h) * math.cos(la) * math.cos(lo), (n + h) * math.cos(la) * math.sin(lo),
                     (n * (1 - E2) + h) * math.sin(la)])


def enu(origin, lat, lon, h):
    """WGS84 -> East-North-Up about `origin` (lat, lon, h), as geoloc's EnuFrame."""
    la, lo = math.radians(origin[0]), math.radians(origin[1])
    d = ecef(lat, lon, h) - ecef(*origin)
    r = np.array([[-math.sin(lo), math.cos(lo), 0],
                  [-math.sin(la) * math.cos(lo), -math.sin(la) * math.sin(lo), math.cos(la)],
                  [math.cos(la) * math.cos(lo), math.cos(la) * math.sin(lo), math.sin(la)]])
    return r @ d


class Database:
    """The memory-mapped geoloc database (see core/src/db.rs for the layout)."""

    def __init__(self, d):
        d = pathlib.Path(d)
        self.m = json.loads((d / "manifest.json").read_text())
        f = self.m["features"]
        n = self.m["views"]
        self.global_ = np.memmap(d / "global.bin", np.float32, "r").reshape(n, f["global_dim"])
        self.offsets = np.memmap(d / "kp_offsets.bin", np.uint64, "r")
        self.kps = np.memmap(d / "keypoints.bin", np.float32, "r").reshape(-1, 6)  # u v x y z score
        assert f["desc_encoding"] == "f16", "this reference reads f16 descriptors (XFeat)"
        self.desc = np.memmap(d / "descriptors.bin", np.float16, "r").reshape(-1, f["desc_dim"])
        k = f["config"]["vlad_clusters"]
        self.codebook = np.fromfile(d / "codebook.bin", np.float32).reshape(k, -1)
        c = self.m["camera"]
        self.k = np.array([[c["fx"], 0, c["cx"]], [0, c["fy"], c["cy"]], [0, 0, 1]], np.float64)
        self.size = (c["width"], c["height"])
        o = self.m["origin"]
        self.origin = (o["lat_deg"], o["lon_deg"], o["alt_m"])
        self.spacing = self.m["grid"]["spacing_m"]
        self.poses = np.memmap(d / "poses.bin", np.float64, "r").reshape(n, 6)

    def view(self, i):
        a, b = int(self.offsets[i]), int(self.offsets[i + 1])
        return self.kps[a:b], self.desc[a:b].astype(np.float32)


def session(path, threads):
    o = ort.SessionOptions()
    o.intra_op_num_threads = threads
    o.inter_op_num_threads = 1
    return ort.InferenceSession(str(path), o, providers=["CPUExecutionProvider"])


def xfeat(sess, rgb, keep):
    h, w = rgb.shape[:2]
    w32, h32 = max(1, round(w / 32)) * 32, max(1, round(h / 32)) * 32
    img = cv2.resize(rgb, (w32, h32), interpolation=cv2.INTER_LINEAR) if (w32, h32) != (w, h) else rgb
    x = (img.astype(np.float32) / 255.0).transpose(2, 0, 1)[None]
    k, s, d = sess.run(["keypoints", "scores", "descriptors"], {"image": x})
    ok = s > 0
    k, d = k[ok][:keep], d[ok][:keep]
    k = (k + 0.5) / np.array([w32 / w, h32 / h], np.float32) - 0.5
    return k.astype(np.float32), d.astype(np.float32)


def vlad(codebook, d):
    c = np.argmin(((d[:, None, :] - codebook[None]) ** 2).sum(-1), axis=1)
    v = np.zeros_like(codebook)
    np.add.at(v, c, d - codebook[c])
    v /= np.maximum(np.linalg.norm(v, axis=1, keepdims=True), 1e-12)
    v = v.reshape(-1)
    v = np.sign(v) * np.sqrt(np.abs(v))
    return v / max(np.linalg.norm(v), 1e-12)


def norm_kp(k, w, h):
    return ((k - np.array([w / 2, h / 2], np.float32)) / (max(w, h) / 2)).astype(np.float32)[None]


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("db")
    ap.add_argument("queries")
    ap.add_argument("models")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--keypoints", type=int, default=1024)
    ap.add_argument("--top-n", type=int, default=3)
    ap.add_argument("--ransac-px", type=float, default=1.0)
    ap.add_argument("--min-inliers", type=int, default=15)
    ap.add_argument("--out")
    a = ap.parse_args()
    db = Database(a.db)
    models = pathlib.Path(a.models)
    ext = session(models / "xfeat_k2048.onnx", a.threads)
    glue = session(models / "xfeat_lighterglue.onnx", a.threads)
    q = pathlib.Path(a.queries)
    cam = tomllib.loads((q / "camera.toml").read_text())
    kq = np.array([[cam["fx"], 0, cam["cx"]], [0, cam["fy"], cam["cy"]], [0, 0, 1]], np.float64)
    dist = np.array([cam.get(k, 0.0) for k in ("k1", "k2", "p1", "p2", "k3")], np.float64)
    w, h = db.size
    mx, my = cv2.initUndistortRectifyMap(kq, dist, None, db.k, (w, h), cv2.CV_32FC1)
    truth = {}
    tp = q / "truth.csv"
    if tp.exists():
        lines = tp.read_text().splitlines()
        cols = lines[0].split(",")
        for line in lines[1:]:
            r = dict(zip(cols, line.split(",")))
            truth[r["image"]] = enu(db.origin, float(r["lat"]), float(r["lon"]), float(r["alt_m"]))
    # The database's hygiene rule, as geoloc applies it: enough map coverage and keypoints, a real
    # (non-degenerate) global vector.
    rule = db.m.get("retrieval") or {}
    counts = np.diff(np.asarray(db.offsets, np.int64))
    cov_path = pathlib.Path(a.db) / "coverage.bin"
    cov = np.fromfile(cov_path, np.float32) if cov_path.exists() else np.ones(db.m["views"], np.float32)
    norm2 = np.einsum("ij,ij->i", db.global_, db.global_)
    retrievable = np.nonzero((cov >= rule.get("min_valid_fraction", 0.3))
                             & (counts >= rule.get("min_keypoints", 50)) & (norm2 > 0.25))[0]
    images = sorted(p for p in (q / "images").iterdir() if p.suffix.lower() in (".jpg", ".jpeg", ".png"))
    times, errs, status = [], [], []
    for p in images:
        t0 = time.perf_counter()
        bgr = cv2.imread(str(p), cv2.IMREAD_COLOR)
        rgb = cv2.remap(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), mx, my, cv2.INTER_LINEAR)
        kp, de = xfeat(ext, rgb, a.keypoints)
        g = vlad(db.codebook, de)
        sim = db.global_[retrievable] @ g
        top = retrievable[np.argsort(-sim)[: a.top_n]]
        best = None
        for v in top:
            vk, vd = db.view(int(v))
            if len(kp) == 0 or len(vk) == 0:
                continue
            m0, s0 = glue.run(["matches0", "mscores0"], {
                "kpts0": norm_kp(kp, w, h), "kpts1": norm_kp(vk[:, :2].copy(), w, h),
                "desc0": de[None], "desc1": vd[None]})
            m0, s0 = m0.reshape(-1), s0.reshape(-1)
            sel = np.nonzero((m0 >= 0) & (s0 > 0.1))[0]
            if len(sel) < 6:
                continue
            obj = vk[m0[sel], 2:5].astype(np.float64)
            img = kp[sel].astype(np.float64)
            ok, rv, tv, inl = cv2.solvePnPRansac(obj, img, db.k, None, iterationsCount=1000,
                                                 reprojectionError=a.ransac_px, confidence=0.99,
                                                 flags=cv2.SOLVEPNP_EPNP)
            if not ok or inl is None:
                continue
            c = (-cv2.Rodrigues(rv)[0].T @ tv).reshape(3)
            corr = np.linalg.norm(c - db.poses[int(v), :3])
            n_in = len(inl)
            if n_in >= a.min_inliers and corr <= 2 * db.spacing and (best is None or n_in > best[0]):
                best = (n_in, c)
        times.append((time.perf_counter() - t0) * 1e3)
        t = truth.get(p.name)
        if best is None:
            status.append("rejected")
        elif t is not None:
            e = float(np.linalg.norm(best[1] - t))
            errs.append(e)
            status.append("correct" if e <= 5 else "marginal" if e <= 10 else "false")
        else:
            status.append("accepted")
    s = {
        "frames": len(images),
        "mean_ms": float(np.mean(times)) if times else None,
        "frames_per_s": 1000.0 / float(np.mean(times)) if times else None,
        "correct_accepts": status.count("correct"),
        "marginal_accepts": status.count("marginal"),
        "false_accepts": status.count("false"),
        "rejected": status.count("rejected"),
        "rmse_3d_m": float(np.sqrt(np.mean(np.square([e for e in errs if e <= 10])))) if errs else None,
        "settings": {"threads": a.threads, "keypoints": a.keypoints, "top_n": a.top_n, "ransac_px": a.ransac_px,
                     "onnxruntime": ort.__version__, "opencv": cv2.__version__},
    }
    print(json.dumps(s, indent=1))
    if a.out:
        pathlib.Path(a.out).write_text(json.dumps(s, indent=1))


if __name__ == "__main__":
    main()
