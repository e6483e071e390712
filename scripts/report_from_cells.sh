#!/usr/bin/env bash
# Rebuilds a study's committed report (docs/results/<config>/report.md, results.json, plots) from its
# kept cells (docs/results/<config>/cells), while the study may still be running elsewhere: the cells
# are restored into a scratch folder and reported with --finished-only, so nothing runs and the
# running study's folder is never touched. A partial study's report says "cells: n of N".
# Usage: bash scripts/report_from_cells.sh CONFIG [ARCHIVE]   (ARCHIVE default docs/results/CONFIG/cells)
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
PY="${PYTHON:-.venv/bin/python}"
[ $# -ge 1 ] || { echo "usage: $0 CONFIG [ARCHIVE]" >&2; exit 2; }
name="$1"
archive="${2:-docs/results/$name/cells}"
[ -d "$archive" ] || { echo "error: $archive does not exist: no kept cells to report." >&2; exit 2; }
scratch="$(mktemp -d)"
trap 'rm -rf "$scratch"' EXIT
"$PY" scripts/cell_archive.py restore --runs "$scratch/study" --archive "$archive" > /dev/null
OMP_NUM_THREADS=1 "$PY" -m torchrl_core.cli study --config "$name" --out "$scratch/study" \
  --finished-only --no-progress > /dev/null
mkdir -p docs/results/"$name"
cp "$scratch"/study/report/report.md "$scratch"/study/report/results.json "$scratch"/study/report/*.png \
  docs/results/"$name"/
chmod 644 docs/results/"$name"/*.md docs/results/"$name"/*.json docs/results/"$name"/*.png
grep -m1 -o 'cells: [0-9]* of [0-9]*' docs/results/"$name"/report.md | sed "s|^|[results] docs/results/$name: |"
