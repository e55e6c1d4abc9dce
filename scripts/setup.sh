#!/usr/bin/env bash
# Idempotent set-up: a project-local virtualenv holding libtorch (from the
# PyPI torch wheel that tch 0.26 needs) and the Python side of the simulator.
# A second run does nothing when everything is already in place.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
venv="$root/.venv"
py="${PYTHON:-python3}"

TORCH_VERSION=2.13.0
PY_PACKAGES=("torch==$TORCH_VERSION" "metaworld" "packaging" "numpy")

stamp="$venv/.vpdd-setup-$(printf '%s\n' "${PY_PACKAGES[@]}" | sha1sum | cut -c1-12)"
if [[ -f "$stamp" ]]; then
  exit 0
fi

if [[ ! -x "$venv/bin/python" ]]; then
  echo "setup: creating virtualenv in .venv" >&2
  "$py" -m venv "$venv"
fi
echo "setup: installing ${PY_PACKAGES[*]} (first run only; ~3 GB)" >&2
"$venv/bin/python" -m pip install --quiet --upgrade pip >/dev/null
"$venv/bin/python" -m pip install --quiet "${PY_PACKAGES[@]}"
"$venv/bin/python" -c "import torch; assert torch.__version__.startswith('$TORCH_VERSION'), torch.__version__"
# A stable name for the torch folder, whatever the Python minor version.
torch_dir="$("$venv/bin/python" -c 'import os, sys, torch; print(os.path.relpath(os.path.dirname(torch.__file__), sys.prefix))')"
ln -sfn "$torch_dir" "$venv/torch"
rm -f "$venv"/.vpdd-setup-*
touch "$stamp"
echo "setup: done" >&2
