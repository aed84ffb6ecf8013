#!/usr/bin/env bash
# Runs every test of the workspace, including the librealsense playback test
# (librealsense comes from the pyrealsense2 wheel; see setup-librealsense.sh).
set -euo pipefail
cd "$(dirname "$0")/.."

bash scripts/setup-librealsense.sh
# shellcheck disable=SC1091
source target/realsense/env.sh

cargo test --workspace --features rover-agent/realsense --no-fail-fast "$@"
