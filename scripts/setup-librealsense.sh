#!/usr/bin/env bash
# Makes realsense-rust (and so `cargo test -p rover-agent --features realsense`) build and run
# without a librealsense package, from registries only (PyPI, Debian, crates.io):
#
#   - pyrealsense2 2.59.1.11053 (PyPI) ships pyrealsense2.cpython-311-x86_64-linux-gnu.so,
#     which exports librealsense's whole rs2_* C API;
#   - realsense-sys links `-lrealsense2` found through pkg-config, so we write a realsense2.pc
#     pointing at a librealsense2.so symlink to that module, plus a symlink named by its
#     SONAME for the dynamic loader;
#   - the module needs libpython at load time (it is a Python extension), so the test
#     binaries run with LD_PRELOAD of the interpreter's libpython3.11.so.1.0;
#   - librealsense needs Debian's libusb-1.0-0.
#
# It also writes a small librealsense recording for the playback test
# (scripts/make-realsense-recording.py) and target/realsense/env.sh to `source`:
#
#   bash scripts/setup-librealsense.sh && source target/realsense/env.sh
#   cargo test -p rover-agent --features realsense
#
# Run as root on a fresh Debian 12 (Python 3.11) machine, or as any user where python3.11,
# pip and libusb are already present. Idempotent. On the rover itself use Intel's packaged
# librealsense instead (see the project README).
set -euo pipefail
ROOT=$(cd "$(dirname "$0")/.." && pwd)
OUT=${REALSENSE_DIR:-$ROOT/target/realsense}
WHEEL_VERSION=2.59.1.11053
mkdir -p "$OUT/lib" "$OUT/pkgconfig"

if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
    need=()
    for p in libusb-1.0-0 pkg-config python3 python3-venv python3-pip; do
        dpkg -s "$p" >/dev/null 2>&1 || need+=("$p")
    done
    if [ ${#need[@]} -gt 0 ]; then
        apt-get update -qq
        DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${need[@]}"
    fi
fi

PY=${PYTHON:-python3}
if ! "$PY" -c "import pyrealsense2, importlib.metadata as m; assert m.version('pyrealsense2') == '$WHEEL_VERSION'" 2>/dev/null; then
    # Debian's system Python refuses global pip installs (PEP 668): use a venv there.
    if ! "$PY" -m pip install -q "pyrealsense2==$WHEEL_VERSION" 2>/dev/null; then
        "$PY" -m venv "$OUT/venv"
        PY="$OUT/venv/bin/python"
        "$PY" -m pip install -q "pyrealsense2==$WHEEL_VERSION"
    fi
fi
[ -x "$OUT/venv/bin/python" ] && "$OUT/venv/bin/python" -c "import pyrealsense2" 2>/dev/null && PY="$OUT/venv/bin/python"

PKG_DIR=$("$PY" -c "import os, pyrealsense2; print(os.path.dirname(pyrealsense2.__file__))")
SO=$(ls "$PKG_DIR"/pyrealsense2.cpython-*-linux-gnu.so | head -n1)
[ -f "$SO" ] || { echo "setup-librealsense: no pyrealsense2 extension module in $PKG_DIR" >&2; exit 1; }
SONAME=$(readelf -d "$SO" 2>/dev/null | sed -n 's/.*Library soname: \[\(.*\)\]/\1/p')
SONAME=${SONAME:-$(basename "$SO").2.59}
ln -sf "$SO" "$OUT/lib/librealsense2.so"
ln -sf "$SO" "$OUT/lib/$SONAME"

LIBDIR=$("$PY" -c 'import sysconfig; print(sysconfig.get_config_var("LIBDIR"))')
LDLIB=$("$PY" -c 'import sysconfig; print(sysconfig.get_config_var("LDLIBRARY"))')
LIBPY="$LIBDIR/${LDLIB%.so}.so.1.0"
[ -f "$LIBPY" ] || LIBPY=$(ls "$LIBDIR"/libpython3*.so.1.0 2>/dev/null | head -n1)
if [ ! -f "$LIBPY" ] && [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
    # Debian's interpreter is linked statically; the shared libpython is its own package.
    PYVER=$("$PY" -c 'import sys; print("%d.%d" % sys.version_info[:2])')
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "libpython$PYVER"
    LIBPY=$(ls "$LIBDIR"/libpython3*.so.1.0 2>/dev/null | head -n1)
fi
[ -f "$LIBPY" ] || { echo "setup-librealsense: no libpython3.x.so.1.0 in $LIBDIR (install libpython3.11)" >&2; exit 1; }

cat > "$OUT/pkgconfig/realsense2.pc" <<PC
prefix=$OUT
libdir=\${prefix}/lib

Name: realsense2
Description: librealsense 2.59 C API, from the pyrealsense2 $WHEEL_VERSION wheel
Version: 2.59.1
Libs: -L\${libdir} -lrealsense2
Cflags:
PC

# Write under a temporary name (librealsense wants the .db3 extension), then move into place.
"$PY" "$ROOT/scripts/make-realsense-recording.py" "$OUT/test.tmp.db3" > "$OUT/test.json.tmp"
mv -f "$OUT/test.tmp.db3" "$OUT/test.db3"
sed "s#$OUT/test.tmp.db3#$OUT/test.db3#" "$OUT/test.json.tmp" > "$OUT/test.json"
rm -f "$OUT/test.json.tmp"
# Flat floor from a camera 0.42 m up, pitched down 18° (calibrate-mount's realsense test).
"$PY" "$ROOT/scripts/make-realsense-recording.py" --floor 0.42 18 "$OUT/floor.tmp.db3" > "$OUT/floor.json.tmp"
mv -f "$OUT/floor.tmp.db3" "$OUT/floor.db3"
sed "s#$OUT/floor.tmp.db3#$OUT/floor.db3#" "$OUT/floor.json.tmp" > "$OUT/floor.json"
rm -f "$OUT/floor.json.tmp"

cat > "$OUT/env.sh" <<ENV
# Written by scripts/setup-librealsense.sh; source it before building with --features realsense.
export PKG_CONFIG_PATH="$OUT/pkgconfig\${PKG_CONFIG_PATH:+:\$PKG_CONFIG_PATH}"
export LD_LIBRARY_PATH="$OUT/lib\${LD_LIBRARY_PATH:+:\$LD_LIBRARY_PATH}"
export LD_PRELOAD="$LIBPY\${LD_PRELOAD:+ \$LD_PRELOAD}"
export ROVER_REALSENSE_RECORDING="$OUT/test.db3"
export ROVER_REALSENSE_RECORDING_JSON="$OUT/test.json"
export ROVER_REALSENSE_FLOOR_RECORDING="$OUT/floor.db3"
export ROVER_REALSENSE_FLOOR_RECORDING_JSON="$OUT/floor.json"
ENV
echo "setup-librealsense: librealsense from $SO"
echo "setup-librealsense: wrote $OUT/env.sh; run: source $OUT/env.sh"
cat "$OUT/env.sh"
