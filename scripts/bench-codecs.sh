#!/usr/bin/env bash
# Our depth codecs (at this CPU's best x86-64 level, at x86-64-v2 as the rover's Apollo Lake
# board runs them, and at the plain x86-64 baseline) beside zstd-3,
# RVL + zstd-3, JPEG-LS and JPEG XL (efforts 1, 2, 7) on the same frames, one thread, in one
# run: the three real frames (the PCL clouds as 1 mm depth, 640×480) and the 848×480 synthetic
# D435-like frame. A benchmark, not a test: times depend on the machine; compare each row with
# the zstd-3 row measured beside it.
#
#   scripts/bench-codecs.sh [OUT_DIR] [RUNS]     (defaults target/bench-codecs, 21 runs)
#
# Writes OUT_DIR/codec-peers.md (table), .json and .png (size against encode time). The peers
# come from PyPI (imagecodecs, rvl, python-zstandard) into a virtual environment under target/.
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${1:-target/bench-codecs}
RUNS=${2:-21}
mkdir -p "$OUT"
VENV=target/codec-peers-venv
if [[ ! -x $VENV/bin/python ]] || ! "$VENV/bin/python" -c "import imagecodecs, rvl, zstandard, matplotlib" 2>/dev/null; then
  echo "setting up $VENV (imagecodecs, rvl, zstandard, matplotlib from PyPI)…" >&2
  python3 -m venv "$VENV"
  "$VENV/bin/pip" install -q numpy==2.4.6 zstandard==0.26.0 imagecodecs==2026.3.6 rvl==1.0.4 matplotlib==3.11.2
fi
cargo build --release -q -p rover-agent --bin rover-agent
AGENT=target/release/rover-agent
DATA=ground-station/tests/data/pcl
OURS="$OUT/ours.jsonl"
: >"$OURS"
i=0
for frame in "$DATA/frame_20121214T142255.814212.pcd" "$DATA/milk_cartoon_all_small_clorox.pcd" \
  "$DATA/table_scene_mug_stereo_textured.pcd" synthetic; do
  u16="$OUT/frame$i.u16"
  if [[ $frame == synthetic ]]; then src=(--synthetic 848x480); else src=("$frame"); fi
  # Ours at each x86-64 level: the code this CPU picks (the first), x86-64-v2 (what the rover's
  # Apollo Lake board runs) and the plain x86-64 baseline.
  for level in v3 v2 baseline; do
    taskset -c 0 "$AGENT" codec "${src[@]}" --codec all --runs "$RUNS" --json --write-u16 "$u16" --cpu-level "$level" |
      sed "s|^{|{\"u16\":\"$u16\",|" >>"$OURS"
  done
  i=$((i + 1))
done
taskset -c 0 "$VENV/bin/python" scripts/codec-peers.py "$OUT" "$OURS" 7
cat "$OUT/codec-peers.md"
echo "plot: $OUT/codec-peers.png" >&2
