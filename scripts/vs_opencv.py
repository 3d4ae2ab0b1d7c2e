#!/usr/bin/env python3
"""flowvel's front end side by side with OpenCV (opencv-python-headless).

accuracy: Middlebury pairs, corners from OpenCV's goodFeaturesToTrack (500,
          quality 0.01, min distance 7, block 3), tracked by OpenCV's
          calcOpticalFlowPyrLK (window 21, maxLevel 3, 30 iterations / eps 0.01)
          and by `flowvel track --points` at the same corners; EPE against
          the ground truth at the rounded corner position.
speed:    a 640x480 sequence of a textured ground plane rendered from a real
          nadir photo; OpenCV on one thread (pyramid once per frame with
          buildOpticalFlowPyramid, LK for the tracked features,
          goodFeaturesToTrack with a mask for top-ups to 100) against
          `flowvel track-seq` on the same frames; median time per frame and
          the ratio, measured in the same run on the same machine.

Usage: scripts/vs_opencv.py [accuracy|speed|all] [--flowvel BIN] [--data DIR]
Exit status 1 when a bar is missed (accuracy: median EPE and tracked share
no worse than OpenCV's; speed: ratio <= 0.5).
"""
import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

import cv2
import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)


def read_flo(path):
    with open(path, "rb") as f:
        magic = np.frombuffer(f.read(4), np.float32)[0]
        assert abs(magic - 202021.25) < 1e-3, "bad .flo"
        w, h = np.frombuffer(f.read(8), np.int32)
        return np.frombuffer(f.read(), np.float32).reshape(h, w, 2)


def epe_stats(p0, p1, ok, gt):
    idx = np.round(p0).astype(int)
    g = gt[idx[:, 1], idx[:, 0]]
    valid = (np.abs(g) < 1e9).all(axis=1)
    e = np.hypot(*(p1 - p0 - g).T)
    sel = valid & ok
    return {
        "tracked": float(ok[valid].mean()),
        "median_epe": float(np.median(e[sel])),
        "p90_epe": float(np.percentile(e[sel], 90)),
        "share_below_1px": float((e[sel] < 1).mean()),
    }


def run_flowvel(binary, args):
    r = subprocess.run([binary] + args, capture_output=True, text=True)
    if r.returncode != 0:
        sys.exit(f"flowvel failed: {r.stderr.strip()}")
    return r.stdout


def accuracy(binary, data):
    cv2.setNumThreads(1)
    ok_all = True
    rows = []
    for name in ["RubberWhale", "Venus"]:
        d = os.path.join(data, "flow", name)
        a = cv2.imread(os.path.join(d, "frame10.png"), cv2.IMREAD_GRAYSCALE)
        b = cv2.imread(os.path.join(d, "frame11.png"), cv2.IMREAD_GRAYSCALE)
        gt = read_flo(os.path.join(d, "flow10.flo"))
        c = cv2.goodFeaturesToTrack(a, 500, 0.01, 7, blockSize=3).reshape(-1, 2)
        p1, st, _ = cv2.calcOpticalFlowPyrLK(a, b, c, None, winSize=(21, 21), maxLevel=3,
                                             criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 0.01))
        ocv = epe_stats(c, p1.reshape(-1, 2), st.ravel() == 1, gt)
        with tempfile.NamedTemporaryFile("w", suffix=".csv", delete=False) as f:
            f.write("x,y\n" + "".join(f"{x:.6f},{y:.6f}\n" for x, y in c))
            pts = f.name
        res = {"pair": name, "opencv": ocv}
        for label, extra in [("flowvel", []), ("flowvel_prefilter", ["--prefilter"])]:
            out = run_flowvel(binary, ["track", os.path.join(d, "frame10.png"), os.path.join(d, "frame11.png"),
                                       "--points", pts, "--window", "21", "--levels", "3"] + extra)
            arr = np.loadtxt(out.splitlines()[1:], delimiter=",", ndmin=2)
            res[label] = epe_stats(arr[:, 0:2], arr[:, 2:4], arr[:, 4] == 1, gt)
        os.unlink(pts)
        ours = res["flowvel"]
        res["pass"] = ours["median_epe"] <= ocv["median_epe"] and ours["tracked"] >= ocv["tracked"]
        ok_all &= res["pass"]
        rows.append(res)
        print(f"{name:12s} OpenCV: tracked {ocv['tracked']:.3f} median {ocv['median_epe']:.6f} p90 {ocv['p90_epe']:.3f} <1px {ocv['share_below_1px']:.3f}")
        for label in ["flowvel", "flowvel_prefilter"]:
            o = res[label]
            print(f"{'':12s} {label}: tracked {o['tracked']:.3f} median {o['median_epe']:.6f} p90 {o['p90_epe']:.3f} <1px {o['share_below_1px']:.3f}")
    return ok_all, rows


def render_sequence(data, out_dir, frames=120, w=640, h=480):
    """A camera flying over the Seneca photo: 1.5 px/frame forward, a slow yaw and a small scale change."""
    photo = cv2.imread(os.path.join(data, "aerial", "seneca_IMG_0544.jpg"), cv2.IMREAD_GRAYSCALE)
    photo = cv2.resize(photo, (photo.shape[1] // 2, photo.shape[0] // 2), interpolation=cv2.INTER_AREA)
    cx, cy = photo.shape[1] / 2 - 200, photo.shape[0] / 2 - 100
    for k in range(frames):
        ang = 0.004 * k
        s = 1.0 + 0.0008 * k
        tx, ty = cx + 1.5 * k, cy + 0.8 * k
        c, sn = np.cos(ang) / s, np.sin(ang) / s
        # Maps output pixels to photo pixels.
        m = np.array([[c, -sn, tx - c * w / 2 + sn * h / 2], [sn, c, ty - sn * w / 2 - c * h / 2]], np.float32)
        img = cv2.warpAffine(photo, m, (w, h), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP, borderMode=cv2.BORDER_REFLECT)
        cv2.imwrite(os.path.join(out_dir, f"frame_{k:04d}.png"), img)


def opencv_seq(files, n=100, win=21, levels=3, min_dist=10):
    """Per-frame times of OpenCV's loop on one thread.

    The Python binding cannot pass precomputed pyramids to
    calcOpticalFlowPyrLK (opencv issue 4777), so the LK call rebuilds the
    pyramids of both images and the derivatives of the previous one. The fair
    figure ("pyramid once per frame") therefore subtracts what the call
    rebuilds, measured separately in the same loop:
        fair = t_pyr_with_derivatives + (t_lk - 2 t_pyr_plain - (t_pyr_with_derivatives - t_pyr_plain)) + t_detect
             = t_lk - t_pyr_plain + t_detect
    Returns (fair, raw) arrays in ms, raw = what a Python user pays.
    """
    cv2.setNumThreads(1)
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 0.01)
    imgs = [cv2.imread(f, cv2.IMREAD_GRAYSCALE) for f in files]
    fair, raw = [], []
    prev = None
    pts = np.zeros((0, 1, 2), np.float32)
    clock = time.perf_counter
    for k, img in enumerate(imgs):
        t0 = clock()
        cv2.buildOpticalFlowPyramid(img, (win, win), levels, withDerivatives=True)
        t1 = clock()
        cv2.buildOpticalFlowPyramid(img, (win, win), levels, withDerivatives=False)
        t2 = clock()
        t_lk = 0.0
        if prev is not None and len(pts):
            a = clock()
            nxt, st, _ = cv2.calcOpticalFlowPyrLK(prev, img, pts, None, winSize=(win, win), maxLevel=levels, criteria=crit)
            t_lk = clock() - a
            h, w = img.shape
            good = (st.ravel() == 1) & (nxt[:, 0, 0] >= 0) & (nxt[:, 0, 1] >= 0) & (nxt[:, 0, 0] <= w - 1) & (nxt[:, 0, 1] <= h - 1)
            pts = nxt[good]
        a = clock()
        if len(pts) < n:
            mask = np.full(img.shape, 255, np.uint8)
            for p in pts.reshape(-1, 2):
                cv2.circle(mask, (int(p[0]), int(p[1])), min_dist, 0, -1)
            new = cv2.goodFeaturesToTrack(img, n - len(pts), 0.01, min_dist, mask=mask, blockSize=3)
            if new is not None:
                pts = np.concatenate([pts, new.astype(np.float32)])
        t_det = clock() - a
        if k > 0:
            t_wd, t_nd = t1 - t0, t2 - t1
            fair.append((t_lk - t_nd + t_det) * 1e3)
            raw.append((t_wd + t_lk + t_det) * 1e3)
        prev = img
    return np.array(fair), np.array(raw)


def speed(binary, data, frames):
    with tempfile.TemporaryDirectory() as d:
        render_sequence(data, d, frames)
        files = sorted(os.path.join(d, f) for f in os.listdir(d))
        ocv, ocv_raw = opencv_seq(files)
        js = os.path.join(d, "summary.json")
        r = subprocess.run([binary, "track-seq", d, "--max-corners", "100", "--json", js], capture_output=True, text=True)
        if r.returncode != 0:
            sys.exit(f"flowvel failed: {r.stderr.strip()}")
        ours = json.load(open(js))
    ratio = ours["time_ms"]["total"]["median"] / float(np.median(ocv))
    print(f"640x480, {frames} frames, 100 features, one core ({os.uname().machine}, {cpu_name()}):")
    print(f"  OpenCV {cv2.__version__}: median {np.median(ocv):.3f} ms/frame (pyramid once per frame), p90 {np.percentile(ocv, 90):.3f}, max {ocv.max():.3f};"
          f" as called from Python {np.median(ocv_raw):.3f}")
    t = ours["time_ms"]
    print(f"  flowvel: median {t['total']['median']:.3f} ms/frame (pyramid {t['pyramid']['median']:.3f}, track {t['track']['median']:.3f}, "
          f"detect {t['detect']['median']:.3f}), p90 {t['total']['p90']:.3f}, max {t['total']['max']:.3f}")
    print(f"  ratio flowvel / OpenCV (median): {ratio:.3f}")
    return ratio <= 0.5, {"opencv_median_ms": float(np.median(ocv)), "opencv_python_median_ms": float(np.median(ocv_raw)), "flowvel": t, "ratio": ratio}


def cpu_name():
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return "unknown CPU"


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("what", nargs="?", default="all", choices=["accuracy", "speed", "all"])
    ap.add_argument("--flowvel", default=os.path.join(ROOT, "target", "release", "flowvel"))
    ap.add_argument("--data", default=os.path.join(ROOT, "..", "shared", "data"))
    ap.add_argument("--frames", type=int, default=120)
    ap.add_argument("--json", help="write the figures here")
    a = ap.parse_args()
    if not os.path.exists(a.flowvel):
        sys.exit(f"{a.flowvel} not found: cargo build --release -p flowvel")
    ok, report = True, {}
    if a.what in ("accuracy", "all"):
        good, report["accuracy"] = accuracy(a.flowvel, a.data)
        ok &= good
    if a.what in ("speed", "all"):
        good, report["speed"] = speed(a.flowvel, a.data, a.frames)
        ok &= good
    if a.json:
        json.dump(report, open(a.json, "w"), indent=2)
    sys.exit(0 if ok else 1)


if __name__ == "__main__":
    main()
