#!/usr/bin/env bash
# Creates (or reuses) the retargeting peer's venv (holosoma-retargeting and its pins) outside the clone and prints its python:
#   ${EXBODY_CACHE_DIR:-$HOME/.cache/exbody}/venv-retarget-peer-<first 12 hex of sha256(requirements.txt)>/bin/python
# A venv is reused only when its marker says the install completed; a half-made one is rebuilt.
# Needs python3 (PYTHON overrides) and the Python package registry the first time (about 7 GB, 2 minutes).
# Progress goes to stderr; stdout is the python path only, so: PY=$(tests/bench/retarget_peer/setup_venv.sh)
set -euo pipefail
here=$(cd "$(dirname "$0")" && pwd)
req=$here/requirements.txt
hash=$(sha256sum "$req" | cut -c1-12)
cache=${EXBODY_CACHE_DIR:-$HOME/.cache/exbody}
venv=$cache/venv-retarget-peer-$hash
marker=$venv/.install-complete
log() { printf '[setup_venv] %s\n' "$*" >&2; }

if [ ! -f "$marker" ]; then
  python=${PYTHON:-$(command -v python3)}
  log "creating the retargeting peer's venv $venv (torch from the registry: about 7 GB, a few minutes)"
  rm -rf "$venv"
  mkdir -p "$cache"
  "$python" -m venv "$venv"
  log "installing $req (holosoma-retargeting, torch, cvxpy, mujoco, ...)"
  "$venv/bin/python" -m pip install -q --disable-pip-version-check -r "$req" >&2
  "$venv/bin/python" -c 'import holosoma_retargeting.src.interaction_mesh_retargeter, holosoma_retargeting.examples.robot_retarget' >&2
  cp "$req" "$marker"
fi
echo "$venv/bin/python"
