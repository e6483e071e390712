#!/usr/bin/env bash
# Sets up the environment (scripts/setup.sh) and runs the main job, `torchrl-core quickstart`:
# demos of three Meta-World tasks, Stage I, Stage II, three DP3-style policies (alone, +TEXT,
# +CORE), their evaluation, a success table on stdout and a report in runs/quickstart/report.
# Rerunning resumes (finished stages are kept). Extra arguments go to `torchrl-core quickstart`.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
source "$ROOT/scripts/setup.sh"
cd "$ROOT"
torchrl-core quickstart --out runs/quickstart "$@"
