#!/usr/bin/env bash
# Scores Patchwork++ (pypatchworkpp 1.4.1) ground segmentation on clouds written by
# `ground-station eval --export DIR`:
#
#   bash scripts/patchwork-eval.sh DIR [--json]
#
# Creates target/patchwork-venv once (PyPI only), then runs scripts/patchwork-eval.py in it.
set -euo pipefail
ROOT=$(cd "$(dirname "$0")/.." && pwd)
VENV=$ROOT/target/patchwork-venv
PY=${PYTHON:-python3}
STAMP=$VENV/.installed-pypatchworkpp-1.4.1

if [ ! -f "$STAMP" ]; then
    if ! "$PY" -c 'import venv, ensurepip' 2>/dev/null; then
        echo "error: $PY has no working venv module; install it with: apt-get install python3-venv" >&2
        exit 2
    fi
    echo "setting up $VENV ..." >&2
    rm -rf "$VENV"
    "$PY" -m venv "$VENV"
    "$VENV/bin/python" -m pip install -q --disable-pip-version-check pypatchworkpp==1.4.1 numpy >&2
    touch "$STAMP"
fi

exec "$VENV/bin/python" "$ROOT/scripts/patchwork-eval.py" "$@"
