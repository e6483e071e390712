#!/usr/bin/env bash
# Keeps a running study's finished cells in the repository and brings its results page up to date:
# copies the new cells of RUNS into docs/results/CONFIG/cells (scripts/cell_archive.py save), rebuilds
# docs/results/CONFIG/report.md from them (scripts/report_from_cells.sh), and rewrites the page's
# per-seed tables (scripts/cells_table.py --update), which the tests check against the cells.
# With --encoders, the finished Stage-I encoders are kept too, in docs/results/CONFIG/encoders (for
# studies whose encoders take long to train: pixels, point clouds; see scripts/cell_archive.py).
# Usage: bash scripts/keep_cells.sh CONFIG RUNS [--encoders]
#        e.g. keep_cells.sh headline_state /work/headline/runs/headline
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
PY="${PYTHON:-.venv/bin/python}"
{ [ $# -eq 2 ] || { [ $# -eq 3 ] && [ "$3" = "--encoders" ]; }; } || {
  echo "usage: $0 CONFIG RUNS [--encoders]" >&2; exit 2; }
name="$1" runs="$2"
keep=()
[ $# -eq 3 ] && keep=(--encoders docs/results/"$name"/encoders)
"$PY" scripts/cell_archive.py save --runs "$runs" --archive docs/results/"$name"/cells "${keep[@]}"
bash scripts/report_from_cells.sh "$name"
page=docs/results/"$name"/README.md
if grep -q "<!-- cells_table: $name " "$page" 2>/dev/null; then "$PY" scripts/cells_table.py --update "$page"; fi
