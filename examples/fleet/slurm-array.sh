#!/usr/bin/env bash
# A Slurm job array over a depthfill plan: array task N runs unit N (Slurm sets
# SLURM_ARRAY_TASK_ID, which `depthfill run --manifest` reads). Submit with the plan's unit
# count, e.g. for 120 units, 16 at a time:
#
#   depthfill plan /shared/logs/ --outputs /shared/depthfill/ --out /shared/depthfill/units.jsonl
#   sbatch --array=0-119%16 slurm-array.sh /shared/depthfill/units.jsonl
#   depthfill report --manifest /shared/depthfill/units.jsonl --markdown fleet.md
#
# Resubmitting the same array redoes only the units without a complete summary.
#SBATCH --job-name=depthfill
#SBATCH --cpus-per-task=4
#SBATCH --mem=8G
#SBATCH --time=02:00:00
#SBATCH --requeue
#SBATCH --output=depthfill-%A_%a.log
set -euo pipefail
MANIFEST="${1:?usage: sbatch --array=0-N slurm-array.sh MANIFEST}"
exec depthfill --threads "${SLURM_CPUS_PER_TASK:-4}" run --manifest "$MANIFEST"
