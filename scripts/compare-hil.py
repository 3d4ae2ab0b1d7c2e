#!/usr/bin/env python3
"""Compares two `flowvel hil --json` summaries of the same scenario and seed
(e.g. x86 and aarch64 under qemu): same frame and fix counts, error figures
within TOL m/s (default 1e-6; the two libms may differ in the last bits).
Timing figures are not compared (they measure the machines)."""
import json
import sys

a, b = (json.load(open(p)) for p in sys.argv[1:3])
tol = float(sys.argv[3]) if len(sys.argv) > 3 else 1e-6
bad = []
for k in ["scenario", "frames", "fixes", "dropped", "exposed"]:
    if a[k] != b[k]:
        bad.append(f"{k}: {a[k]} vs {b[k]}")
for group in ["rms_m_s", "max_err_m_s", "imu_only_rms_m_s"]:
    for axis, v in a[group].items():
        if abs(v - b[group][axis]) > tol:
            bad.append(f"{group}.{axis}: {v} vs {b[group][axis]}")
if bad:
    print("HIL summaries differ:\n  " + "\n  ".join(bad))
    sys.exit(1)
print(f"HIL summaries agree: {a['frames']} frames, {a['fixes']} fixes, horizontal RMS "
      f"{a['rms_m_s']['horizontal']:.6f} vs {b['rms_m_s']['horizontal']:.6f} m/s (tolerance {tol})")
