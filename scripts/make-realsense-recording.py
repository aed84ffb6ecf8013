#!/usr/bin/env python3
"""Writes a small librealsense recording (.db3 with librealsense 2.59, .bag before) of
deterministic synthetic depth frames, for testing the rover agent's realsense source.

pyrealsense2's software_device stands in for a D435: one Z16 depth stream with known
intrinsics, depth unit and timestamps, recorded by rs.recorder. Frame i (from 0) has
depth value  DEPTH0 + 10*i + (x + y) % 7  (units of DEPTH_UNIT) at pixel (x, y), except
pixel (0, 0), which is 0 (no data), and timestamp T0_MS + i * 1000 / FPS ms.

Usage: make-realsense-recording.py OUT.db3   (prints a JSON description of what it wrote)
"""
import json, struct, sys, time
import pyrealsense2 as rs

W, H, FPS, FRAMES = 64, 48, 30, 10
DEPTH_UNIT, DEPTH0, T0_MS = 0.001, 1000, 5000.0
FX, FY, PPX, PPY = 58.5, 57.25, 31.75, 23.5


def depth_bytes(i):
    vals = [0 if (x, y) == (0, 0) else DEPTH0 + 10 * i + (x + y) % 7 for y in range(H) for x in range(W)]
    return struct.pack(f"<{W * H}H", *vals)


def main(out):
    dev = rs.software_device()
    sensor = dev.add_sensor("Depth")
    intr = rs.intrinsics()
    intr.width, intr.height, intr.fx, intr.fy, intr.ppx, intr.ppy = W, H, FX, FY, PPX, PPY
    intr.model, intr.coeffs = rs.distortion.none, [0.0] * 5
    vs = rs.video_stream()
    vs.type, vs.index, vs.uid, vs.width, vs.height, vs.fps = rs.stream.depth, 0, 0, W, H, FPS
    vs.bpp, vs.fmt, vs.intrinsics = 2, rs.format.z16, intr
    profile = sensor.add_video_stream(vs)
    sensor.add_read_only_option(rs.option.depth_units, DEPTH_UNIT)
    rec = rs.recorder(out, dev)
    q = rs.frame_queue(FRAMES + 5)
    sensor.open(profile)
    sensor.start(q)
    for i in range(FRAMES):
        f = rs.software_video_frame()
        f.pixels = depth_bytes(i)
        f.bpp, f.stride = 2, 2 * W
        f.timestamp = T0_MS + i * 1000.0 / FPS
        f.domain = rs.timestamp_domain.hardware_clock
        f.frame_number = i
        f.depth_units = DEPTH_UNIT
        f.profile = profile.as_video_stream_profile()
        sensor.on_video_frame(f)
        time.sleep(0.01)
    time.sleep(0.2)
    sensor.stop()
    sensor.close()
    del rec  # the recorder writes the file when it is destroyed
    print(json.dumps({"file": out, "width": W, "height": H, "fps": FPS, "frames": FRAMES,
                      "depth_unit": DEPTH_UNIT, "depth0": DEPTH0, "t0_ms": T0_MS,
                      "fx": FX, "fy": FY, "ppx": PPX, "ppy": PPY}))


if __name__ == "__main__":
    if len(sys.argv) != 2:
        sys.exit(__doc__)
    main(sys.argv[1])
