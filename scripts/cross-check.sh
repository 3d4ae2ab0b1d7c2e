#!/usr/bin/env bash
# Proves the workspace builds and runs on the Pi's CPU: cross-builds for
# aarch64 with Debian's rustc (scripts/setup-cross.sh), runs the core,
# vision and sonar test suites and the solve end-to-end test under
# qemu-aarch64, then runs the same `flowvel solve` and `flowvel study` on
# x86 and under qemu and compares the numbers (same seeds: equal within
# 1e-9 relative; the two libms may differ in the last bits).
set -euo pipefail
cd "$(dirname "$0")/.."
T=aarch64-unknown-linux-gnu
export RUSTC=/usr/bin/rustc
# A target dir of its own: a different rustc must not invalidate the host build.
export CARGO_TARGET_DIR=${CARGO_TARGET_DIR:-target/cross}
[ -x /usr/bin/rustc ] || { echo "no /usr/bin/rustc: run scripts/setup-cross.sh" >&2; exit 1; }
echo "== aarch64 tests under qemu ($(/usr/bin/rustc --version))"
# Known here: Debian 12's qemu-user 7.2 hangs when a Rust aarch64 binary
# starts a thread (the test harness, rayon); probe before the long run.
probe=$(mktemp -d)
mkdir -p "$probe/src"
printf '[package]\nname = "probe"\nversion = "0.1.0"\nedition = "2021"\n[workspace]\n' > "$probe/Cargo.toml"
printf 'fn main() { println!("{}", std::thread::spawn(|| 42).join().unwrap_or(0)); }\n' > "$probe/src/main.rs"
cargo build -q --manifest-path "$probe/Cargo.toml" --target "$T" --target-dir "$probe/t" --config "target.$T.linker=\"aarch64-linux-gnu-gcc\""
if ! timeout 20 qemu-aarch64-static -L /usr/aarch64-linux-gnu "$probe/t/$T/debug/probe" >/dev/null; then
  echo "qemu-aarch64 hangs on thread creation ($(qemu-aarch64-static --version | head -1)): cannot run threaded aarch64 binaries here" >&2
  exit 3
fi
cargo test --target "$T" -p flowvel-core -p flowvel-vision -p flowvel-sonar
cargo test --target "$T" -p flowvel --test solve_cli
echo "== aarch64 release binary"
cargo build --release --target "$T" -p flowvel
bin_arm="$CARGO_TARGET_DIR/$T/release/flowvel"
file "$bin_arm" | tee -a /dev/stderr | grep -q "ARM aarch64" || { echo "not an aarch64 ELF" >&2; exit 1; }
echo "== x86 and aarch64 give the same numbers"
unset RUSTC
bin_x86=$(CARGO_TARGET_DIR=target cargo build --release -p flowvel --message-format=json 2>/dev/null | sed -n 's/.*"executable":"\([^"]*\)".*/\1/p' | tail -1)
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
printf 'x,y,dx,dy\n0,0,-0.5,-0.25\n0.5,0,-0.45,-0.25\n0,0.5,-0.5,-0.2\n-0.5,-0.5,-0.55,-0.3\n0.3,-0.2,-0.4,-0.3\n' > "$tmp/pts.csv"
"$bin_x86" solve --distance 2 --omega 0.1,-0.2,0.3 --lever 0,0,0.2 < "$tmp/pts.csv" > "$tmp/x86.json"
qemu-aarch64-static -L /usr/aarch64-linux-gnu "$bin_arm" solve --distance 2 --omega 0.1,-0.2,0.3 --lever 0,0,0.2 < "$tmp/pts.csv" > "$tmp/arm.json"
"$bin_x86" study 5.3 --runs 60 --out "$tmp/x86" > /dev/null 2>&1
qemu-aarch64-static -L /usr/aarch64-linux-gnu "$bin_arm" study 5.3 --runs 60 --out "$tmp/arm" > /dev/null 2>&1
python3 - "$tmp" <<'PY'
import csv, json, math, sys
d = sys.argv[1]
a, b = json.load(open(f"{d}/x86.json")), json.load(open(f"{d}/arm.json"))
def close(x, y, tol=1e-9):
    return abs(x - y) <= tol * max(1.0, abs(x), abs(y))
bad = [k for k in ("v_cam", "v_imu") for i in range(3) if not close(a[k][i], b[k][i])]
ra = list(csv.DictReader(open(f"{d}/x86/5.3_height.csv")))
rb = list(csv.DictReader(open(f"{d}/arm/5.3_height.csv")))
assert len(ra) == len(rb) > 0
for x, y in zip(ra, rb):
    for k in x:
        if x[k] and not close(float(x[k]), float(y[k]), 1e-6):
            bad.append(f"5.3 {k} {x[k]} vs {y[k]}")
print(f"solve v_cam x86 {a['v_cam']} aarch64 {b['v_cam']}")
print(f"study 5.3: {len(ra)} rows compared")
if bad:
    sys.exit("x86 and aarch64 differ: " + "; ".join(bad[:5]))
print("x86 and aarch64 agree")
PY
