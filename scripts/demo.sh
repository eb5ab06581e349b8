#!/usr/bin/env bash
# Installs needle_py into .venv and runs the main job on the default scene. README's first command.
set -euo pipefail
cd "$(dirname "$0")/.."
python3 -m venv .venv
.venv/bin/python -m pip install --quiet --upgrade pip
.venv/bin/python -m pip install --quiet .
.venv/bin/needle-plan demo --out out/demo
