#!/usr/bin/env bash
# The CPU study's grid at paper scale on one GPU: pebble and ours at half, the paper's and twice
# its labels (quadruped-walk 500 / 1000 / 2000, sweep-into 5000 / 10 000 / 20 000), all six
# methods at the paper's budget, five seeds, one million env steps a run, B-Pref's networks,
# learner and reward service on the GPU in bf16. Resumable cell by cell: run it again after a cut.
#
#   ./deploy/gpu/paper_grid.sh [quadruped-walk|sweep-into|both] [extra reproduce-gpu options]
#
# Writes docs/results/gpu-TASK.md and gpu-TASK-study.json, rewritten after every finished run.
# Each run takes most of a day of one GPU shared by PARALLEL processes (default 4); see README.md.
# A cell's seeds run as one pack (`--pack`, default 8 seeds a process: `run --serial --seeds`),
# their SAC updates stacked, so the GPU runs them at once instead of one small run at a time.
set -euo pipefail
cd "$(dirname "$0")/../.."
export MUJOCO_GL=disabled PYTHONUNBUFFERED=1
# shellcheck source=deploy/gpu/setup.sh
source deploy/gpu/setup.sh
which="${1:-both}"
shift || true
tasks=(quadruped-walk sweep-into)
[ "$which" != both ] && tasks=("$which")
for task in "${tasks[@]}"; do
    $ZENPREF reproduce gpu --task "$task" --parallel "${PARALLEL:-4}" --pack "${PACK:-8}" --grid "runs/gpu-study" "$@"
done
