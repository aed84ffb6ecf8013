"""Scores Patchwork++ ground segmentation on clouds exported by `ground-station eval --export DIR`.

Reads DIR/index.json ({"sensor_height_m": h, "worlds": {name: ["0000.pcd", ...]}}) and the binary
PCDs DIR/<world>/<frame>.pcd (float32 x y z, uint32 label; z up, sensor at the origin; label 1 =
ground, 2 = below the ground, 3 = obstacle). Runs pypatchworkpp 1.4.1 with its default Parameters
except sensor_height = h (and min_range with --min-range), verbose off and RNR off (RNR needs an intensity column, which depth
clouds lack; with x y z input it only prints a warning and returns, so this changes no result),
one estimator per world fed its frames in order (Patchwork++ adapts its thresholds between frames),
and reports point-level ground precision / recall / F1 against label == 1, summed over the frames
of each world and over all worlds, with the mean wall time of estimateGround per frame.

Usage: scripts/patchwork-eval.sh DIR [--json] [--min-range M]   (sets up the virtualenv, then runs this)
"""

import argparse
import contextlib
import json
import os
import sys
import time

import numpy as np
import pypatchworkpp

VERSION = "1.4.1"
HEADER = {
    "VERSION": "0.7",
    "FIELDS": "x y z label",
    "SIZE": "4 4 4 4",
    "TYPE": "F F F U",
    "COUNT": "1 1 1 1",
    "HEIGHT": "1",
    "VIEWPOINT": "0 0 0 1 0 0 0",
    "DATA": "binary",
}
RECORD = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("label", "<u4")])


class InputError(Exception):
    pass


def read_pcd(path):
    """Returns (xyz float32 (n, 3), label uint32 (n,)) of one exported PCD."""
    try:
        with open(path, "rb") as f:
            blob = f.read()
    except OSError as e:
        raise InputError(f"{path}: cannot read: {e.strerror}")
    fields, pos = {}, 0
    while "DATA" not in fields:
        end = blob.find(b"\n", pos)
        if end < 0:
            raise InputError(f"{path}: header ends before a DATA line")
        line = blob[pos:end].decode("ascii", "replace").strip()
        pos = end + 1
        if line and not line.startswith("#"):
            key, _, value = line.partition(" ")
            fields[key] = " ".join(value.split())
    for key, want in HEADER.items():
        if fields.get(key) != want:
            raise InputError(f"{path}: header {key} is {fields.get(key)!r}, expected {want!r}")
    try:
        n, width = int(fields.get("POINTS", "")), int(fields.get("WIDTH", ""))
    except ValueError:
        raise InputError(f"{path}: header WIDTH/POINTS missing or not integers")
    if n < 0 or width != n:
        raise InputError(f"{path}: header WIDTH {width} and POINTS {n} disagree")
    if len(blob) - pos != n * RECORD.itemsize:
        raise InputError(
            f"{path}: {len(blob) - pos} data bytes, expected {n * RECORD.itemsize} for {n} points"
        )
    rec = np.frombuffer(blob, RECORD, count=n, offset=pos)
    xyz = np.stack([rec["x"], rec["y"], rec["z"]], axis=1)
    if not np.isfinite(xyz).all():
        raise InputError(f"{path}: non-finite coordinates")
    bad = ~np.isin(rec["label"], (1, 2, 3))
    if bad.any():
        raise InputError(f"{path}: label {rec['label'][bad][0]} is not 1, 2 or 3")
    return xyz, rec["label"].copy()


def read_index(root):
    if not os.path.isdir(root):
        raise InputError(f"{root}: no such directory")
    path = os.path.join(root, "index.json")
    try:
        with open(path) as f:
            index = json.load(f)
    except FileNotFoundError:
        raise InputError(f"{path}: missing (write it with `ground-station eval --export {root}`)")
    except (OSError, ValueError) as e:
        raise InputError(f"{path}: cannot parse: {e}")
    height, worlds = index.get("sensor_height_m"), index.get("worlds")
    if not isinstance(height, (int, float)) or isinstance(height, bool) or not height > 0:
        raise InputError(f"{path}: sensor_height_m must be a positive number, got {height!r}")
    if not isinstance(worlds, dict) or not all(
        isinstance(frames, list) and all(isinstance(x, str) for x in frames)
        for frames in worlds.values()
    ):
        raise InputError(f"{path}: worlds must map each world name to a list of PCD file names")
    return float(height), worlds


@contextlib.contextmanager
def quiet_stdout():
    """Silences C++ writes to fd 1 (the constructor prints a banner even with verbose off)."""
    sys.stdout.flush()
    saved = os.dup(1)
    with open(os.devnull, "w") as null:
        os.dup2(null.fileno(), 1)
    try:
        yield
    finally:
        os.dup2(saved, 1)
        os.close(saved)


def evaluate_world(root, world, frames, height, min_range):
    params = pypatchworkpp.Parameters()
    params.sensor_height = height
    if min_range is not None:
        params.min_range = min_range
    params.verbose = False
    params.enable_RNR = False
    with quiet_stdout():
        estimator = pypatchworkpp.patchworkpp(params)
    points = tp = fp = fn = 0
    seconds = 0.0
    for name in frames:
        xyz, label = read_pcd(os.path.join(root, world, name))
        start = time.perf_counter()
        estimator.estimateGround(xyz)
        seconds += time.perf_counter() - start
        predicted = np.zeros(len(xyz), bool)
        predicted[estimator.getGroundIndices()] = True
        truth = label == 1
        points += len(xyz)
        tp += int(np.count_nonzero(predicted & truth))
        fp += int(np.count_nonzero(predicted & ~truth))
        fn += int(np.count_nonzero(~predicted & truth))
    return {"frames": len(frames), "points": points, "tp": tp, "fp": fp, "fn": fn, "s": seconds}


def scores(c):
    precision = c["tp"] / (c["tp"] + c["fp"]) if c["tp"] + c["fp"] else None
    recall = c["tp"] / (c["tp"] + c["fn"]) if c["tp"] + c["fn"] else None
    f1 = 2 * c["tp"] / (2 * c["tp"] + c["fp"] + c["fn"]) if c["tp"] + c["fp"] + c["fn"] else None
    return {
        "frames": c["frames"],
        "points": c["points"],
        "ground_precision": precision,
        "ground_recall": recall,
        "ground_f1": f1,
        "ms_per_frame": 1000 * c["s"] / c["frames"] if c["frames"] else None,
    }


def print_table(worlds, total):
    def pct(v):
        return "n/a" if v is None else f"{100 * v:.1f}"

    rows = [("world", "frames", "points", "precision %", "recall %", "F1 %", "ms/frame")]
    for name, s in list(worlds.items()) + [("all", total)]:
        ms = "n/a" if s["ms_per_frame"] is None else f"{s['ms_per_frame']:.2f}"
        rows.append((name, str(s["frames"]), str(s["points"]), pct(s["ground_precision"]),
                     pct(s["ground_recall"]), pct(s["ground_f1"]), ms))
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    for r in rows:
        print("  ".join([r[0].ljust(widths[0])] + [c.rjust(w) for c, w in zip(r[1:], widths[1:])]))


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("dir", help="directory written by `ground-station eval --export`")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument("--min-range", type=float, default=None,
                        help="Patchwork++'s min_range (m; its default, 2.7, suits a LiDAR: a depth "
                             "camera sees most of its ground nearer than that)")
    args = parser.parse_args()
    if args.min_range is not None and not args.min_range >= 0:
        print(f"patchwork-eval: error: --min-range must be >= 0, got {args.min_range}", file=sys.stderr)
        return 2
    try:
        height, worlds = read_index(args.dir)
        counts = {w: evaluate_world(args.dir, w, frames, height, args.min_range) for w, frames in worlds.items()}
    except InputError as e:
        print(f"patchwork-eval: error: {e}", file=sys.stderr)
        return 2
    total = {k: sum(c[k] for c in counts.values()) for k in ("frames", "points", "tp", "fp", "fn", "s")}
    results = {w: scores(c) for w, c in counts.items()}
    if args.json:
        print(json.dumps({"method": "patchwork++", "version": VERSION, "min_range": args.min_range,
                          "worlds": results, "all": scores(total)}))
    else:
        rng = "default min_range" if args.min_range is None else f"min_range {args.min_range} m"
        print(f"Patchwork++ {VERSION}, sensor_height {height} m, {rng}")
        print_table(results, scores(total))
    return 0


if __name__ == "__main__":
    sys.exit(main())
