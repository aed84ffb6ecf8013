#!/usr/bin/env bash
# Regenerates ground-station/tests/data/pcl/reference/ with PCL 1.13 (Debian
# libpcl-dev): builds scripts/pcl-harness/pcl_pipeline.cpp and runs it on each
# cloud with the arguments in reference/NAME.args.json, writing NAME.json (counts,
# plane, one run's times), NAME_voxel.pcd, NAME_obstacles.pcd and NAME_clusters.txt.
# RANSAC draws are random in PCL, so the plane, obstacles and clusters may change
# slightly from one regeneration to the next; the tests allow for that.
#
#   sudo scripts/rebuild-pcl-reference.sh       (installs libpcl-dev if missing)
set -euo pipefail
cd "$(dirname "$0")/.."
if ! dpkg -s libpcl-dev >/dev/null 2>&1; then
  apt-get update -q
  DEBIAN_FRONTEND=noninteractive apt-get install -y -q --no-install-recommends libpcl-dev pkg-config g++
fi
OUT=target/pcl-harness
mkdir -p "$OUT"
g++ -O2 -std=c++17 -o "$OUT/pcl_pipeline" scripts/pcl-harness/pcl_pipeline.cpp $(pkg-config --cflags eigen3) \
  -I/usr/include/pcl-1.13 -lpcl_common -lpcl_io -lpcl_filters -lpcl_segmentation -lpcl_search \
  -lpcl_kdtree -lpcl_sample_consensus
DATA=ground-station/tests/data/pcl
for args_file in "$DATA"/reference/*.args.json; do
  name=$(basename "$args_file" .args.json)
  args=$(python3 -c "import json,sys; print(json.load(open(sys.argv[1]))['args'])" "$args_file")
  # shellcheck disable=SC2086
  "$OUT/pcl_pipeline" "$DATA/$name.pcd" $args 1 "$DATA/reference/$name" >"$DATA/reference/$name.json"
  echo "$name: $(cat "$DATA/reference/$name.json")"
done
