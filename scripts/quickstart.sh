#!/usr/bin/env bash
# Sets up the environment (scripts/setup.sh) and runs the main job on a small default:
# demonstrations of one Meta-World task (10 robot, 50 action-free, 10 failed) with point clouds.
# Extra arguments go to `torchrl-core generate` (see `torchrl-core generate --help`).
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
source "$ROOT/scripts/setup.sh"
cd "$ROOT"
torchrl-core generate --out data/demos --resume "$@"
torchrl-core info data/demos
