#!/usr/bin/env bash
# Speed of `ground-station detect` against PCL 1.13 (scripts/pcl-harness/pcl_pipeline.cpp,
# the paper's pipeline) on the same clouds, same parameters, one thread each, pinned
# to one core, alternating runs over several rounds. Prints per cloud the median over
# rounds of each side's median total (ms), the ratio, and whether the outputs agree
# (points after each stage, cluster count). A benchmark, not a test: numbers depend on
# the machine. Needs libpcl-dev (see scripts/rebuild-pcl-reference.sh) and python3.
#
#   scripts/bench-pipeline.sh [ROUNDS] [REPEAT]      (defaults 7 rounds × 20 repeats)
#   THREADS=2 CORES=0,1 scripts/bench-pipeline.sh   (our two-thread figure; PCL stays single)
#   ONLY=848x480 scripts/bench-pipeline.sh          (only the clouds whose name has that in it)
set -euo pipefail
cd "$(dirname "$0")/.."
ROUNDS=${1:-7}
REPEAT=${2:-20}
THREADS=${THREADS:-1}
CORES=${CORES:-0}
WORK=${WORK:-target/bench-pipeline}
mkdir -p "$WORK"

HARNESS="$WORK/pcl_pipeline"
if [[ ! -x "$HARNESS" || scripts/pcl-harness/pcl_pipeline.cpp -nt "$HARNESS" ]]; then
  echo "building the PCL harness…" >&2
  g++ -O2 -std=c++17 -o "$HARNESS" scripts/pcl-harness/pcl_pipeline.cpp $(pkg-config --cflags eigen3) \
    -I/usr/include/pcl-1.13 -lpcl_common -lpcl_io -lpcl_filters -lpcl_segmentation -lpcl_search \
    -lpcl_kdtree -lpcl_sample_consensus
fi
cargo build --release -q -p ground-station --bin ground-station
OURS=target/release/ground-station
SYNTH="$WORK/synthetic_848x480.pcd"
[[ -f "$SYNTH" ]] || cargo bench -q -p ground-station --bench synth_frame -- "$PWD/$SYNTH" >&2

DATA=ground-station/tests/data/pcl
# name|file|axis min max leaf dist iters tol minc maxc
CASES=()
for n in table_scene_mug_stereo_textured milk_cartoon_all_small_clorox frame_20121214T142255.814212; do
  args=$(python3 -c "import json,sys; print(json.load(open(sys.argv[1]))['args'])" "$DATA/reference/$n.args.json")
  CASES+=("$n|$DATA/$n.pcd|$args")
done
CASES+=("synthetic 848x480, leaf 5 cm|$SYNTH|z 0.1 4 0.05 0.02 1000 0.1 10 1000000")
CASES+=("synthetic 848x480, leaf 2 cm|$SYNTH|z 0.1 4 0.02 0.02 1000 0.04 10 1000000")
# Ours with the zone-wise ground (in the rover frame, by the default mount; the station's
# default) against PCL's single plane on the same frame.
CASES+=("synthetic 848x480, leaf 5 cm, zones|$SYNTH|z 0.1 4 0.05 0.02 1000 0.1 10 1000000")

printf '%-40s %10s %10s %7s  %s\n' cloud "PCL ms" "ours ms" ratio "outputs (pass/voxel/clusters)"
for c in "${CASES[@]}"; do
  IFS='|' read -r name file args <<<"$c"
  [[ -n ${ONLY:-} && $name != *"$ONLY"* ]] && continue
  read -r axis lo hi leaf dist iters tol minc maxc <<<"$args"
  pcl_out="$WORK/pcl.jsonl"; our_out="$WORK/ours.jsonl"; : >"$pcl_out"; : >"$our_out"
  for ((r = 0; r < ROUNDS; r++)); do
    OMP_NUM_THREADS=1 taskset -c 0 "$HARNESS" "$file" $axis $lo $hi $leaf $dist $iters $tol $minc $maxc "$REPEAT" >>"$pcl_out"
    if [[ $name == *zones ]]; then
      ground=(--frame rover --ground zones --pass "x:$lo:$hi")
    else
      ground=(--pass "$axis:$lo:$hi" --plane-dist "$dist" --plane-iters "$iters" --up none)
    fi
    taskset -c "$CORES" "$OURS" detect "$file" "${ground[@]}" --leaf "$leaf" \
      --cluster-tol "$tol" --cluster-min "$minc" --cluster-max "$maxc" \
      --repeat "$REPEAT" --threads "$THREADS" --json >>"$our_out"
  done
  python3 - "$name" "$pcl_out" "$our_out" <<'PY'
import json, statistics, sys
name, pcl, ours = sys.argv[1], [json.loads(l) for l in open(sys.argv[2])], [json.loads(l) for l in open(sys.argv[3])]
tp = statistics.median(r["median_ms"]["total"] for r in pcl)
to = statistics.median(r["median_ms"]["total"] for r in ours)
p, o = pcl[-1], ours[-1]
same = all(p[k] == o[k] for k in ("points_in", "after_pass", "after_voxel")) and p["clusters"] == o["clusters"]
verdict = "zones, not PCL's plane" if name.endswith("zones") else ("same" if same else "DIFFERENT")
print(f"{name:40s} {tp:10.3f} {to:10.3f} {tp / to:6.1f}x  {verdict}"
      f" ({o['after_pass']}/{o['after_voxel']}/{o['clusters']} vs PCL {p['after_pass']}/{p['after_voxel']}/{p['clusters']};"
      f" sizes {o['cluster_sizes'][:6]} vs {p['cluster_sizes'][:6]})")
PY
done
