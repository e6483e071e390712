#!/usr/bin/env bash
# Rebuilds the committed study reports (docs/results/<study>/) from the finished cells of runs/cpu
# and keeps those cells (docs/results/cells/): run after cells finish, then commit docs/results.
# Runs nothing new (--finished-only). Usage: bash scripts/update_results.sh [study ...]
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
PY="${PYTHON:-.venv/bin/python}"
"$PY" scripts/cell_archive.py save
studies=("$@")
# ablation_source_point_cloud is not rebuilt: its 2 kept cells predate the point-cloud gate, whose
# view (crop, goal marker) and cloud normalisation its config now uses (another fingerprint)
[ ${#studies[@]} -eq 0 ] && studies=(cpu ablation_losses ablation_prototypes ablation_encoder ablation_num_demos ablation_source)
for name in "${studies[@]}"; do
  "$PY" -m torchrl_core.cli study --config "$name" --out runs/cpu --finished-only --no-progress > /dev/null
  # the folder's first study (cpu) keeps report/, the others report-<name>/ (study._study_files)
  report=runs/cpu/report-"$name"; [ "$name" = cpu ] && report=runs/cpu/report
  mkdir -p docs/results/"$name"
  cp "$report"/report.md "$report"/results.json "$report"/*.png docs/results/"$name"/
  chmod 644 docs/results/"$name"/*
  echo "[results] docs/results/$name <- $report"
done
