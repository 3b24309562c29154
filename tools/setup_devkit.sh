#!/usr/bin/env bash
# Build (once) the official nuscenes-devkit in its own virtual environment.
# The devkit pins numpy<2, so it never enters the package's environment; tests run it as a
# subprocess through $MSF3D_DEVKIT_VENV/bin/python. The venv is cached and reused.
set -euo pipefail
VENV="${MSF3D_DEVKIT_VENV:-$HOME/.cache/msf3d_minimal/devkit-venv}"
STAMP="$VENV/.msf3d-devkit-1.2.0"
if [ -f "$STAMP" ] && "$VENV/bin/python" -c "import nuscenes" 2>/dev/null; then
    echo "nuscenes-devkit venv ready: $VENV"
    exit 0
fi
rm -rf "$VENV"
python3 -m venv "$VENV"
"$VENV/bin/pip" install -q --upgrade pip
"$VENV/bin/pip" install -q "nuscenes-devkit==1.2.0" "numpy<2"
"$VENV/bin/python" -c "import nuscenes.eval.detection.evaluate, nuscenes.nuscenes"
touch "$STAMP"
echo "nuscenes-devkit venv built: $VENV"
