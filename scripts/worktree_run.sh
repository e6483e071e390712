#!/usr/bin/env bash
# Runs a long job (a study, a gate cell) from its own git worktree, so that edits to the main checkout
# never reach it or its spawned workers: one torch thread, the main checkout's virtual environment,
# output appended to LOG. Finished study cells are kept with scripts/cell_archive.py save.
# Usage: bash scripts/worktree_run.sh WORKTREE LOG ARGS...   (ARGS: what `python` runs, e.g.
#        -m torchrl_core.cli study --config headline_state --out runs/headline --no-progress)
# Make the worktree first: git worktree add --detach ../wt-headline <commit>
set -uo pipefail
WT="$(cd "$1" && pwd)"; LOG="$2"; shift 2
MAIN="$(cd "$(git -C "$WT" rev-parse --path-format=absolute --git-common-dir)/.." && pwd)"
PY="${TORCHRL_CORE_VENV:-$MAIN/.venv}/bin/python"
cd "$WT"
export PYTHONPATH="$WT" MUJOCO_GL="${MUJOCO_GL:-osmesa}" OMP_NUM_THREADS=1 MKL_NUM_THREADS=1
echo "[$(date -u +%FT%TZ)] start at $(git rev-parse --short HEAD): $*" >> "$LOG"
"$PY" "$@" >> "$LOG" 2>&1
echo "[$(date -u +%FT%TZ)] exit $?" >> "$LOG"
