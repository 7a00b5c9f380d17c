#!/usr/bin/env bash
# make verify-lerobot: export a small tactile dataset to LeRobot's format and load it back with lerobot.
#
# lerobot pins versions that cannot share contactkit's environment (torch<2.8 for 0.3.x), so it
# gets its own venv, outside the repo by default. The export's default format, v3.0, is what
# lerobot 0.4.x reads (0.4.4 is the newest for Python 3.11 and refuses v2.1); lerobot 0.3.3 is
# the last release that reads v2.1 (what openpi fine-tunes from): FORMAT=v2.1 installs it.
# Use a separate LEROBOT_VENV per lerobot version: an existing venv is reused as it is.
#   LEROBOT_VENV   where the lerobot venv lives   (default /tmp/contactkit-lerobot-venv)
#   FORMAT         export format v3.0 | v2.1      (default v3.0, the CLI's default)
#   LEROBOT_SPEC   pip requirement for lerobot    (default lerobot==0.4.4 for v3.0, lerobot==0.3.3 for v2.1)
#   WORK           scratch directory              (default a fresh mktemp -d)
# The first run downloads lerobot and its torch from PyPI (a few GB).
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
PYTHON=${PYTHON:-python3.11}
LEROBOT_VENV=${LEROBOT_VENV:-/tmp/contactkit-lerobot-venv}
FORMAT=${FORMAT:-v3.0}
case "$FORMAT" in
  v3.0) LEROBOT_SPEC=${LEROBOT_SPEC:-lerobot==0.4.4} ;;
  v2.1) LEROBOT_SPEC=${LEROBOT_SPEC:-lerobot==0.3.3} ;;
  *) echo "FORMAT=$FORMAT: use v3.0 or v2.1" >&2; exit 2 ;;
esac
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
