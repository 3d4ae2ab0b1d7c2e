#!/usr/bin/env bash
# Makes the sysroot the camera backend links against.
#   scripts/sysroot.sh USER@HOST DIR     copy from a running Pi (rsync over ssh keys),
#                                        so the binary matches the Pi's own libcamera
#   scripts/sysroot.sh --debian DIR      the same from Debian 13's arm64 packages (CI)
# DIR gets usr/include/libcamera, the libcamera libraries, their pkg-config
# files and the C/C++ runtime the link needs.
set -euo pipefail
[ $# -eq 2 ] || { sed -n '2,7p' "$0"; exit 2; }
src=$1 dir=$2
mkdir -p "$dir"
if [ "$src" = --debian ]; then
  work=$(mktemp -d)
  trap 'rm -rf "$work"' EXIT
  mkdir -p "$work/lists/partial" "$work/debs"
  echo "deb [arch=arm64] http://deb.debian.org/debian trixie main" > "$work/sources.list"
  opts=(-o Dir::Etc::SourceList="$work/sources.list" -o Dir::Etc::SourceParts=/dev/null -o Dir::State::Lists="$work/lists" -o APT::Architecture=arm64 -o APT::Architectures=arm64)
  apt-get "${opts[@]}" update -qq
  (cd "$work/debs" && apt-get "${opts[@]}" download libcamera-dev:arm64 libcamera0.4:arm64 libc6:arm64 libc6-dev:arm64 libstdc++6:arm64 libgcc-s1:arm64 libstdc++-14-dev:arm64 linux-libc-dev:arm64 libyaml-0-2:arm64 libudev1:arm64 libdw1t64:arm64 libunwind8:arm64)
  for d in "$work"/debs/*.deb; do dpkg -x "$d" "$dir"; done
else
  command -v rsync >/dev/null || { echo "rsync is needed (apt-get install rsync)" >&2; exit 1; }
  ssh -o BatchMode=yes "$src" true || { echo "cannot ssh to $src with a key (ssh-copy-id $src first)" >&2; exit 1; }
  for p in /usr/include/libcamera /usr/lib/aarch64-linux-gnu /usr/include /lib/aarch64-linux-gnu; do
    rsync -a --relative --copy-unsafe-links "$src:$p" "$dir/" || echo "warning: could not copy $p" >&2
  done
fi
ls "$dir/usr/include/libcamera" >/dev/null && echo "sysroot ready: $dir"
