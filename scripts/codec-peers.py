"""Our depth codecs beside the strongest lossless peers, on the same frames, one thread, in one run.

Reads the JSON lines of `rover-agent codec FRAME --codec all --json --write-u16 FRAME.u16
[--cpu-level LEVEL]` (ours and zstd-3 through the Rust zstd crate, in that process, at the x86-64
level the line names: v3, v2 (the rover's Apollo Lake) or baseline) and measures the peers on the
very same u16 pixels in this process: zstd-3 again (python-zstandard, the same libzstd: the
anchor that puts this process's times on the scale of the other's), RVL + zstd-3, JPEG-LS
(CharLS) and JPEG XL lossless at efforts 1, 2 and 7 (libjxl), all from imagecodecs. Every
peer's output is decoded and compared with the input before it is reported. Times are medians
of RUNS runs; sizes and times are also given as ratios to zstd-3 in the same process.

  python3 scripts/codec-peers.py OUT_DIR OURS.jsonl [RUNS]

Writes OUT_DIR/codec-peers.md (a Markdown table), OUT_DIR/codec-peers.json and
OUT_DIR/codec-peers.png (size against encode time, one panel per frame)."""
import json, os, statistics, sys, time

import numpy as np, zstandard, imagecodecs as ic, rvl


def timed(f, runs):
    ts, out = [], None
    for _ in range(runs):
        t = time.perf_counter()
        out = f()
        ts.append((time.perf_counter() - t) * 1e3)
    return out, statistics.median(ts)


def peers(d):
    raw = d.tobytes()
    h, w = d.shape
    zc, zd = zstandard.ZstdCompressor(level=3), zstandard.ZstdDecompressor()
    img = lambda b: np.frombuffer(b, np.uint16).reshape(h, w)
    jxl = lambda e: (lambda: ic.jpegxl_encode(d, lossless=True, effort=e, numthreads=1), lambda b: ic.jpegxl_decode(b, numthreads=1))
    return {
        "zstd-3": (lambda: zc.compress(raw), lambda b: img(zd.decompress(b))),
        "rvl+zstd-3": (lambda: zc.compress(rvl.compress(raw)), lambda b: img(rvl.decompress(zd.decompress(b)))),
        "jpeg-ls": (lambda: ic.jpegls_encode(d), ic.jpegls_decode),
        "jpeg-xl-e1": jxl(1),
        "jpeg-xl-e2": jxl(2),
        "jpeg-xl-e7": jxl(7),
    }


def main():
    out_dir, ours_path = sys.argv[1], sys.argv[2]
    runs = int(sys.argv[3]) if len(sys.argv) > 3 else 7
    ours = [json.loads(l) for l in open(ours_path) if l.strip()]
    frames = {}
    for r in ours:
        frames.setdefault(r["frame"], []).append(r)
    rows = []
    for frame, mine in frames.items():
        u16 = mine[0]["u16"]
        w, h = mine[0]["width"], mine[0]["height"]
        d = np.fromfile(u16, "<u2").reshape(h, w)
        for r in mine:
            # The CPU's best level is "ours"; the lower ones are named.
            level = r.get("cpu_level", "v3")
            lower = level != mine[0].get("cpu_level", "v3")
            if r["codec"] == "raw16" or (lower and r["codec"].startswith("zstd")):
                continue
            # Each run of ours against the zstd-3 measured in that same run.
            ref_rust = next(z for z in mine if z["codec"] == "zstd-3" and z.get("cpu_level", "v3") == level)
            name = r["codec"] + (f" ({level} code)" if lower else "")
            rows.append(dict(frame=frame, codec=name, who="ours (Rust)", bytes=r["bytes"], enc_ms=r["encode_ms"],
                             dec_ms=r["decode_ms"], max_err_mm=r["max_abs_error_mm"],
                             size_x=r["bytes"] / ref_rust["bytes"], enc_x=r["encode_ms"] / ref_rust["encode_ms"],
                             dec_x=r["decode_ms"] / ref_rust["decode_ms"]))
        measured = {}
        for name, (enc, dec) in peers(d).items():
            n = 3 if name == "jpeg-xl-e7" and runs > 3 else runs  # 0.4 s a frame
            b, te = timed(enc, n)
            back, td = timed(lambda: dec(b), n)
            if not np.array_equal(np.asarray(back).reshape(h, w), d):
                sys.exit(f"{name} did not round-trip {frame}")
            measured[name] = (len(b), te, td)
        zb, zte, ztd = measured["zstd-3"]
        for name, (nb, te, td) in measured.items():
            rows.append(dict(frame=frame, codec=name, who="peer (Python)", bytes=nb, enc_ms=te, dec_ms=td, max_err_mm=0.0,
                             size_x=nb / zb, enc_x=te / zte, dec_x=td / ztd))
        print(f"measured {frame}", file=sys.stderr)
    json.dump(rows, open(os.path.join(out_dir, "codec-peers.json"), "w"), indent=1)
    with open(os.path.join(out_dir, "codec-peers.md"), "w") as md:
        md.write("| frame | codec | measured in | bytes | bytes × zstd-3 | encode ms | encode × zstd-3 | decode ms | decode × zstd-3 | max error |\n")
        md.write("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |\n")
        for r in rows:
            md.write(f"| {os.path.basename(r['frame'])} | {r['codec']} | {r['who']} | {r['bytes']} | {r['size_x']:.3f} | {r['enc_ms']:.2f} | "
                     f"{r['enc_x']:.2f} | {r['dec_ms']:.2f} | {r['dec_x']:.2f} | {r['max_err_mm']:g} mm |\n")
    plot(rows, os.path.join(out_dir, "codec-peers.png"))


def plot(rows, path):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    frames = list(dict.fromkeys(r["frame"] for r in rows))
    fig, axes = plt.subplots(1, len(frames), figsize=(4.2 * len(frames), 4.0), squeeze=False)
    for ax, frame in zip(axes[0], frames):
        for r in (r for r in rows if r["frame"] == frame):
            ours = r["who"].startswith("ours")
            lower = r["codec"].endswith(" code)")  # ours at a lower x86-64 level: same bytes, unlabelled
            ax.scatter(r["enc_x"], r["size_x"], marker="o" if ours else "s", color="C3" if ours else "C0", zorder=3,
                       s=12 if lower else 36, alpha=0.5 if lower else 1.0)
            if not lower:
                ax.annotate(r["codec"], (r["enc_x"], r["size_x"]), textcoords="offset points", xytext=(4, 3), fontsize=7)
        ax.set_xscale("log")
        ax.axhline(0.36, color="grey", lw=0.8, ls="--")
        ax.axvline(1.0, color="grey", lw=0.8, ls=":")
        ax.set_title(os.path.basename(frame).replace(".pcd", "")[:32], fontsize=8)
        ax.set_xlabel("encode time × zstd-3 (same process, one thread)", fontsize=7)
        ax.set_ylabel("bytes × zstd-3", fontsize=7)
        ax.tick_params(labelsize=7)
        ax.grid(True, which="both", lw=0.3)
    fig.suptitle("Depth codecs, one thread: ours (red; small: the same codecs' x86-64-v2 and baseline code; sensor-precision within its stated bound, the rest lossless) and lossless peers (blue); dashed: 0.36 × zstd-3", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


if __name__ == "__main__":
    main()
