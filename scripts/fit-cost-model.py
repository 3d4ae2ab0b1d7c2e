#!/usr/bin/env python3
"""Per-unit stage costs of the loop, for `CostModel` (crates/flowvel-runtime/src/timing.rs).

Reads the frames.csv that `flowvel hil --report DIR` writes (one line per
processed frame, each stage's time in µs) and prints each stage's cost per
unit of the work the loop counts for it (`Work`), as the median and the
10th percentile over the frames:

  pyramid  µs per Mpx of the levels built (levels 0..=L of W x H),
  track    µs per point-level (tracks x (L + 1) + fallback retracks x 4),
  detect   µs per Mpx scored by the top-up (frames with a top-up),
  solve    µs per tracked point.

Use a deterministic flight (no --cpu-scale: stage times are the wall clock
at this machine's own speed) of a quiet hour, e.g.

  flowvel hil --scenario dash200 --quiet --report target/cal-dash200
  python3 scripts/fit-cost-model.py target/cal-dash200/frames.csv --width 640 --height 480

Counts the loop does not log per frame are approximated from the CSV: the
tracks are the tracked points (lost ones are left out, so the per-track
cost comes out a little high), and every frame is taken to have built levels
0..=L (the predicted depth; frames on all levels are rare in flight).
"""
import argparse
import csv
import statistics
import sys


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("frames_csv")
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--height", type=int, default=480)
    ap.add_argument("--levels", type=int, default=1, help="pyramid levels above the base built per frame (pipeline.predicted_levels)")
    ap.add_argument("--full-levels", type=int, default=3, help="pipeline.levels (a retrack runs on levels 0..=this)")
    a = ap.parse_args()
    try:
        rows = list(csv.DictReader(open(a.frames_csv, newline="")))
    except OSError as e:
        print(f"cannot read {a.frames_csv}: {e}", file=sys.stderr)
        return 1
    need = {"tracked", "retracked", "detect_px", "pyramid_us", "track_us", "detect_us", "solve_us"}
    if not rows or not need <= rows[0].keys():
        print(f"{a.frames_csv}: not a flowvel hil frames.csv (needs columns {sorted(need)})", file=sys.stderr)
        return 1
    pyr_mpx = sum((a.width * a.height >> (2 * l)) for l in range(a.levels + 1)) * 1e-6
    per = {"pyramid_us_per_mpx": [], "track_us_per_point_level": [], "detect_us_per_mpx": [], "solve_us_per_point": []}
    for r in rows:
        f = {k: float(r[k]) for k in need}
        if f["pyramid_us"] > 0:
            per["pyramid_us_per_mpx"].append(f["pyramid_us"] / pyr_mpx)
        pl = f["tracked"] * (a.levels + 1) + f["retracked"] * (a.full_levels + 1)
        if pl > 0 and f["track_us"] > 0:
            per["track_us_per_point_level"].append(f["track_us"] / pl)
        if f["detect_px"] > 0 and f["detect_us"] > 0:
            per["detect_us_per_mpx"].append(f["detect_us"] / (f["detect_px"] * 1e-6))
        if f["tracked"] > 0 and f["solve_us"] > 0:
            per["solve_us_per_point"].append(f["solve_us"] / f["tracked"])
    print(f"{a.frames_csv}: {len(rows)} frames")
    for k, v in per.items():
        if not v:
            print(f"  {k:26s} no frames with this work")
            continue
        v.sort()
        print(f"  {k:26s} median {statistics.median(v):9.2f}  p10 {v[len(v) // 10]:9.2f}  ({len(v)} frames)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
