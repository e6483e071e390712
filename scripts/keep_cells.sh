#!/usr/bin/env bash
# Keeps a running study's finished cells in the repository and brings its results page up to date:
# copies the new cells of RUNS into docs/results/CONFIG/cells (scripts/cell_archive.py save), rebuilds
# docs/results/CONFIG/report.md from them (scripts/report_from_cells.sh), and rewrites the page's
# per-seed tables (scripts/cells_table.py --update), which the tests check against the cells.
# Usage: bash scripts/keep_cells.sh CONFIG RUNS   e.g. keep_cells.sh headline_state /work/headline/runs/headline
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
PY="${PYTHON:-.venv/bin/python}"
[ $# -eq 2 ] || { echo "usage: $0 CONFIG RUNS" >&2; exit 2; }
name="$1" runs="$2"
"$PY" scripts/cell_archive.py save --runs "$runs" --archive docs/results/"$name"/cells
bash scripts/report_from_cells.sh "$name"
page=docs/results/"$name"/README.md
if grep -q "<!-- cells_table: $name " "$page" 2>/dev/null; then "$PY" scripts/cells_table.py --update "$page"; fi
