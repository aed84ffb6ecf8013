#!/usr/bin/env python3
"""Writes a small librealsense recording (.db3 with librealsense 2.59, .bag before) of
deterministic synthetic depth frames, for testing the rover agent's realsense source.

pyrealsense2's software_device stands in for a D435: one Z16 depth stream with known
intrinsics, depth unit and timestamps, recorded by rs.recorder. Frame i (from 0) has
depth value  DEPTH0 + 10*i + (x + y) % 7  (units of DEPTH_UNIT) at pixel (x, y), except
pixel (0, 0), which is 0 (no data), and timestamp T0_MS + i * 1000 / FPS ms.

With --floor HEIGHT_M PITCH_DEG it records instead FLOOR_FRAMES frames of FLOOR_W x FLOOR_H
of flat floor seen by a camera HEIGHT_M above it, pitched down by PITCH_DEG (no roll): each
pixel's depth is where its ray meets the floor, plus a deterministic +-2 mm ripple; pixels
whose ray misses the floor (or beyond 8 m) have no data. For `rover-agent calibrate-mount`.

Usage: make-realsense-recording.py [--floor HEIGHT_M PITCH_DEG] OUT.db3
(prints a JSON description of what it wrote)
"""
import json, math, struct, sys, time
import pyrealsense2 as rs

W, H, FPS, FRAMES = 64, 48, 30, 10
DEPTH_UNIT, DEPTH0, T0_MS = 0.001, 1000, 5000.0
FX, FY, PPX, PPY = 58.5, 57.25, 31.75, 23.5


def depth_bytes(i):
    vals = [0 if (x, y) == (0, 0) else DEPTH0 + 10 * i + (x + y) % 7 for y in range(H) for x in range(W)]
    return struct.pack(f"<{W * H}H", *vals)


FLOOR_W, FLOOR_H, FLOOR_FRAMES = 160, 120, 15
FLOOR_FX = FLOOR_FY = 96.0


def floor_bytes(i, height_m, pitch_deg):
    # Camera axes: x right, y down, z forward; the world's "down" seen from a camera
    # pitched down by p is (0, cos p, sin p). A ray d meets the floor at z = h / (d . down).
    p = math.radians(pitch_deg)
    down_y, down_z = math.cos(p), math.sin(p)
    ppx, ppy = (FLOOR_W - 1) / 2, (FLOOR_H - 1) / 2
    vals = []
    for y in range(FLOOR_H):
        for x in range(FLOOR_W):
            dy = (y - ppy) / FLOOR_FY
            along = dy * down_y + down_z
            z = height_m / along if along > 1e-6 else 0.0
            ripple_mm = ((x * 7 + y * 13 + i * 5) % 5) - 2
            mm = round(z * 1000) + ripple_mm if 0 < z < 8.0 else 0
            vals.append(mm)
    return struct.pack(f"<{FLOOR_W * FLOOR_H}H", *vals)


def main(out, floor=None):
    global W, H, FPS, FRAMES, FX, FY, PPX, PPY
    if floor:
        W, H, FRAMES, FX, FY = FLOOR_W, FLOOR_H, FLOOR_FRAMES, FLOOR_FX, FLOOR_FY
        PPX, PPY = (W - 1) / 2, (H - 1) / 2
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
        f.pixels = floor_bytes(i, *floor) if floor else depth_bytes(i)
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
    info = {"file": out, "width": W, "height": H, "fps": FPS, "frames": FRAMES,
            "depth_unit": DEPTH_UNIT, "t0_ms": T0_MS, "fx": FX, "fy": FY, "ppx": PPX, "ppy": PPY}
    if floor:
        info.update(height_m=floor[0], pitch_deg=floor[1], roll_deg=0.0)
    else:
        info.update(depth0=DEPTH0)
    print(json.dumps(info))


if __name__ == "__main__":
    args = sys.argv[1:]
    if len(args) == 4 and args[0] == "--floor":
        main(args[3], (float(args[1]), float(args[2])))
    elif len(args) == 1 and not args[0].startswith("-"):
        main(args[0])
    else:
        sys.exit(__doc__)
