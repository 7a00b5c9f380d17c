#!/usr/bin/env bash
# make verify-lerobot: export a small tactile dataset to LeRobot's format and load it back with lerobot.
#
# lerobot pins versions that cannot share contactkit's environment (torch<2.8 for 0.3.x), so it
# gets its own venv, outside the repo by default. lerobot 0.3.3 is the last release that reads
# format v2.1 (what openpi fine-tunes from); 0.4.x reads v3.0 (set LEROBOT_SPEC and FORMAT).
#   LEROBOT_VENV   where the lerobot venv lives   (default /tmp/contactkit-lerobot-venv)
#   LEROBOT_SPEC   pip requirement for lerobot    (default lerobot==0.3.3)
#   FORMAT         export format v2.1 | v3.0      (default v2.1)
#   WORK           scratch directory              (default a fresh mktemp -d)
# The first run downloads lerobot and its torch from PyPI (a few GB).
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
PYTHON=${PYTHON:-python3.11}
LEROBOT_VENV=${LEROBOT_VENV:-/tmp/contactkit-lerobot-venv}
LEROBOT_SPEC=${LEROBOT_SPEC:-lerobot==0.3.3}
FORMAT=${FORMAT:-v2.1}
WORK=${WORK:-$(mktemp -d)}

if ! "$LEROBOT_VENV/bin/python" -c 'import lerobot' 2>/dev/null; then
  echo "== building $LEROBOT_VENV with $LEROBOT_SPEC"
  "$PYTHON" -m venv "$LEROBOT_VENV"
  "$LEROBOT_VENV/bin/pip" install -q --upgrade pip
  "$LEROBOT_VENV/bin/pip" install -q "$LEROBOT_SPEC"
fi

echo "== tactile episodes, pipeline, export ($FORMAT) in $WORK"
"$PY" -m contactkit.cli sim gelsight --out "$WORK/raw" --episodes 3 --seed 0 --duration 2.0
"$PY" -m contactkit.cli pipeline run shear raw="$WORK/raw" out="$WORK/out" >/dev/null
"$PY" -m contactkit.cli datasets export-lerobot "$WORK/out/datasets/shear" "$WORK/lerobot" --format "$FORMAT"

echo "== loading with $("$LEROBOT_VENV/bin/python" -c 'import lerobot; print("lerobot", lerobot.__version__)')"
"$LEROBOT_VENV/bin/python" scripts/verify_lerobot_load.py "$WORK/lerobot"
