#!/usr/bin/env bash
# Creates (or reuses) the training venv (torch, rsl-rl-lib, onnxruntime, mujoco) outside the clone and prints its python:
#   ${EXBODY_CACHE_DIR:-$HOME/.cache/exbody}/venv-train-<first 12 hex of sha256(requirements.txt)>/bin/python
# A venv is reused only when its marker says the install completed; a half-made one is rebuilt.
# Needs python3 (PYTHON overrides) and the Python package registry the first time.
# Progress goes to stderr; stdout is the python path only, so: PY=$(policies/training/setup_venv.sh)
set -euo pipefail
here=$(cd "$(dirname "$0")" && pwd)
req=$here/requirements.txt
hash=$(sha256sum "$req" | cut -c1-12)
cache=${EXBODY_CACHE_DIR:-$HOME/.cache/exbody}
venv=$cache/venv-train-$hash
marker=$venv/.install-complete
log() { printf '[setup_venv] %s\n' "$*" >&2; }

if [ ! -f "$marker" ]; then
  python=${PYTHON:-$(command -v python3)}
  log "creating the training venv $venv (torch from the registry: about 6 GB, a few minutes)"
  rm -rf "$venv"
  mkdir -p "$cache"
  "$python" -m venv "$venv"
  log "installing $req (torch, rsl-rl-lib, onnxruntime, mujoco)"
  "$venv/bin/python" -m pip install -q --disable-pip-version-check -r "$req" >&2
  holosoma=$(sed -n 's/^# \(holosoma==[0-9.]*\)$/\1/p' "$req")
  "$venv/bin/python" -m pip install -q --disable-pip-version-check --no-deps "$holosoma" >&2
  "$venv/bin/python" -c 'import torch, rsl_rl, onnxruntime, onnx, mujoco, cbor2, matplotlib, holosoma' >&2
  cp "$req" "$marker"
fi
echo "$venv/bin/python"
