#!/usr/bin/env bash
# Builds the documentation site into docs/_build/html with Sphinx, warnings treated as errors
# (-W --keep-going: all warnings are listed, then the build fails). Internal links between pages and
# to API objects are checked by Sphinx itself (MyST reports a missing target as a warning).
# The tutorial pages show outputs when executed notebooks are in docs/_build/executed (CI leaves
# them there: TORCHRL_CORE_EXECUTED_NOTEBOOKS=docs/_build/executed bash scripts/test.sh
# tests/test_tutorials.py), else the notebooks as committed, without outputs.
# Usage: bash scripts/build_docs.sh [extra sphinx-build arguments]
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
source "$ROOT/scripts/setup.sh"
cd "$ROOT"
python -m sphinx -b html -W --keep-going -q docs docs/_build/html "$@"
echo "[docs] built docs/_build/html/index.html"
