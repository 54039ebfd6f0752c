#!/usr/bin/env bash
# Install cds_service and its pinned dependencies into a virtual environment.
# The Dockerfile's build stage runs this; tests/test_deployment.py runs it in a fresh venv too.
#
#   docker/install.sh VENV_DIR [SOURCE_DIR]
# With CDS_SWEEP=1, also the sweep extras (docker/requirements-sweep.txt: Ray, pyarrow).
set -euo pipefail
venv="${1:?usage: install.sh VENV_DIR [SOURCE_DIR]}"
src="${2:-$(cd "$(dirname "$0")/.." && pwd)}"
python3 -m venv "$venv"
"$venv/bin/python" -m pip install --quiet --upgrade pip
"$venv/bin/python" -m pip install --quiet -r "$src/docker/requirements.txt"
if [ "${CDS_SWEEP:-0}" = 1 ]; then
  "$venv/bin/python" -m pip install --quiet -r "$src/docker/requirements-sweep.txt"
fi
# The package itself, as a wheel (not editable: the venv stands on its own); its
# dependencies are already pinned above.
"$venv/bin/python" -m pip install --quiet --no-deps "$src"
"$venv/bin/python" -c "import cds_service, placo, pybullet, zenoh; print('cds_service installed in $venv')"
