#!/usr/bin/env bash
# A local prefix with Debian 13's libcamera 0.4 (x86) for a compile-and-link
# check of the camera backend on a Debian 12 host, without upgrading it.
#   eval "$(scripts/libcamera-prefix.sh DIR)"   # exports PKG_CONFIG_PATH/SYSROOT_DIR
# The result links but cannot run here (it needs glibc 2.38); the real run is on the Pi.
set -euo pipefail
dir=$(realpath -m "${1:-target/libcamera-prefix}")
if [ ! -f "$dir/usr/lib/x86_64-linux-gnu/pkgconfig/libcamera.pc" ]; then
  work=$(mktemp -d)
  trap 'rm -rf "$work"' EXIT
  mkdir -p "$work/lists/partial" "$work/debs" "$dir"
  echo "deb http://deb.debian.org/debian trixie main" > "$work/sources.list"
  opts=(-o Dir::Etc::SourceList="$work/sources.list" -o Dir::Etc::SourceParts=/dev/null -o Dir::State::Lists="$work/lists")
  apt-get "${opts[@]}" update -qq >&2
  (cd "$work/debs" && apt-get "${opts[@]}" download libcamera-dev libcamera0.4 >&2)
  for d in "$work"/debs/*.deb; do dpkg -x "$d" "$dir"; done
fi
echo "export PKG_CONFIG_PATH=$dir/usr/lib/x86_64-linux-gnu/pkgconfig PKG_CONFIG_SYSROOT_DIR=$dir"
