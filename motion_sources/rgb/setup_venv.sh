#!/usr/bin/env bash
# Creates (or reuses) the pose estimator's venv outside the clone and prints its python:
#   ${EXBODY_CACHE_DIR:-$HOME/.cache/exbody}/venv-pose-<first 12 hex of sha256(requirements.txt)>/bin/python
# A venv is reused only when its marker says the install completed; a half-made one is rebuilt.
# Needs python3.11 (PYTHON overrides) and the Python package registry the first time.
# Progress goes to stderr; stdout is the python path only, so: PY=$(motion_sources/rgb/setup_venv.sh)
set -euo pipefail
here=$(cd "$(dirname "$0")" && pwd)
req=$here/requirements.txt
hash=$(sha256sum "$req" | cut -c1-12)
cache=${EXBODY_CACHE_DIR:-$HOME/.cache/exbody}
venv=$cache/venv-pose-$hash
marker=$venv/.install-complete
log() { printf '[setup_venv] %s\n' "$*" >&2; }

if [ ! -f "$marker" ]; then
  python=${PYTHON:-$(command -v python3.11 || command -v python3)}
  if ! "$python" -c 'import sys; sys.exit(sys.version_info[:2] != (3, 11))'; then
    log "$python is not Python 3.11 (mediapipe 0.10.21 wheels are cp311): set PYTHON=/path/to/python3.11"
    exit 1
  fi
  log "creating the pose venv $venv"
  rm -rf "$venv"
  mkdir -p "$cache"
  "$python" -m venv "$venv"
  log "installing $req (mediapipe, numpy<2, opencv, zenoh)"
  "$venv/bin/python" -m pip install -q --disable-pip-version-check -r "$req" >&2
  "$venv/bin/python" -c 'import mediapipe, cv2, numpy, zenoh, cbor2' >&2
  cp "$req" "$marker"
fi
echo "$venv/bin/python"
