#!/usr/bin/env bash
# Installs the cross toolchain for the Raspberry Pi on a Debian/Ubuntu x86
# host: Debian's rustc-web (it ships the aarch64/armv7 standard libraries as
# packages, which `rustup target add` cannot fetch here), the GNU linkers and
# qemu-user to run the results. Idempotent: installs only what is missing.
# Usage: scripts/setup-cross.sh [aarch64|armv7|all]   (default aarch64)
set -euo pipefail
want=${1:-aarch64}
[ "$(id -u)" -eq 0 ] && SUDO= || SUDO=sudo
pkgs=(rustc-web qemu-user-static)
arches=()
case "$want" in
  aarch64) arches=(arm64) ;;
  armv7) arches=(armhf) ;;
  all) arches=(arm64 armhf) ;;
  *) echo "usage: $0 [aarch64|armv7|all]" >&2; exit 2 ;;
esac
for a in "${arches[@]}"; do
  case "$a" in
    arm64) pkgs+=("libstd-rust-web-dev:arm64" gcc-aarch64-linux-gnu libc6-dev-arm64-cross) ;;
    armhf) pkgs+=("libstd-rust-web-dev:armhf" gcc-arm-linux-gnueabihf libc6-dev-armhf-cross) ;;
  esac
done
missing=()
for p in "${pkgs[@]}"; do dpkg -s "$p" >/dev/null 2>&1 || missing+=("$p"); done
if [ ${#missing[@]} -eq 0 ]; then
  echo "cross toolchain present: ${pkgs[*]}"
  exit 0
fi
for a in "${arches[@]}"; do
  dpkg --print-foreign-architectures | grep -qx "$a" || { echo "adding dpkg architecture $a"; $SUDO dpkg --add-architecture "$a"; }
done
echo "installing: ${missing[*]}"
$SUDO apt-get update -qq
DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq "${missing[@]}"
/usr/bin/rustc --version
echo "done: build with  RUSTC=/usr/bin/rustc cargo build --target aarch64-unknown-linux-gnu"
