#!/usr/bin/env bash
# Builds the two Debian packages with cargo-deb (`cargo install cargo-deb --locked`):
#   rover-agent     for the rover's board (x86_64), built with librealsense (--features realsense)
#   ground-station  for the operator's laptop
# into target/debian/ (or --out DIR). Each package's contents are in its
# Cargo.toml, [package.metadata.deb]; the man pages and shell completions are
# generated here by the built binaries.
#
# usage: scripts/build-debs.sh [--profile release|dev] [--no-build] [--fast] [--out DIR]
#   --profile   cargo profile to package (default release: what a rover runs)
#   --no-build  package binaries already built with that profile
#   --fast      faster, larger compression (tests)
set -euo pipefail
cd "$(dirname "$0")/.."

profile=release
build=1
out=target/debian
fast=()
while [ $# -gt 0 ]; do
  case "$1" in
    --profile) profile="$2"; shift 2 ;;
    --no-build) build=0; shift ;;
    --fast) fast=(--fast); shift ;;
    --out) out="$2"; shift 2 ;;
    -h|--help) sed -n '2,12p' "$0" | sed 's/^# \{0,1\}//'; exit 0 ;;
    *) echo "build-debs.sh: unknown argument $1 (see --help)" >&2; exit 2 ;;
  esac
done
case "$profile" in
  release|dev) ;;
  *) echo "build-debs.sh: --profile $profile: expected release or dev" >&2; exit 2 ;;
esac
command -v cargo-deb >/dev/null || { echo "build-debs.sh: cargo-deb is missing: cargo install cargo-deb --locked" >&2; exit 1; }

# librealsense: Intel's packages on a build host that has them (pkg-config finds
# realsense2), else the pyrealsense2 wheel as in the tests (setup-librealsense.sh).
if ! pkg-config --exists realsense2 2>/dev/null; then
  [ -f target/realsense/env.sh ] || bash scripts/setup-librealsense.sh
  # shellcheck disable=SC1091
  source target/realsense/env.sh
fi

if [ "$build" = 1 ]; then
  cargo build --locked --profile "$profile" -p ground-station -p rover-agent --features rover-agent/realsense
fi
dir=target/$([ "$profile" = dev ] && echo debug || echo "$profile")
assets="$dir/deb-assets"
mkdir -p "$assets" "$out"
for bin in rover-agent ground-station; do
  [ -x "$dir/$bin" ] || { echo "build-debs.sh: $dir/$bin is not built (drop --no-build)" >&2; exit 1; }
  "$dir/$bin" man | gzip -9n > "$assets/$bin.1.gz"
  "$dir/$bin" completions bash > "$assets/$bin.bash"
  "$dir/$bin" completions zsh > "$assets/_$bin"
  "$dir/$bin" completions fish > "$assets/$bin.fish"
done

for pkg in rover-agent ground-station; do
  cargo deb --locked -p "$pkg" --no-build --profile "$profile" ${fast[@]+"${fast[@]}"} --output "$out"
done
# A rover-agent that links librealsense2 without depending on its package would
# install and then fail to start: say so (a build against the wheel has no package to name).
deb=$(ls -t "$out"/rover-agent_*.deb | head -1)
if ! dpkg-deb -f "$deb" Depends | grep -q librealsense2; then
  echo "build-debs.sh: note: $deb does not depend on librealsense2 (built against a librealsense that no Debian package provides); install Intel's librealsense2 on the rover yourself" >&2
fi
ls -1 "$out"/*.deb
