#!/usr/bin/env bash
# A gam eval as a Slurm array job: task K of N runs `gam eval --shard K/N` into its own
# run directory on a shared filesystem; a second job, started when every task succeeded,
# merges them into the directory the unsharded eval writes.
#
#   sbatch --array=1-4 deploy/slurm-array.sbatch          # prints: Submitted batch job JOBID
#   sbatch --dependency=afterok:JOBID --wrap "gam report --merge runs/eval runs/shards/*-of-4"
#
# Pass the eval's options in GAM_EVAL_ARGS (the same for every task), e.g.
#   GAM_EVAL_ARGS="--trials-id 20 --trials-ood 10 --seed 0" sbatch --array=1-4 ...
# A task that was killed (preempted, out of time) is finished by running it again with
# `--resume` instead of `--out`, which keeps its finished episodes.
#SBATCH --job-name=gam-eval
#SBATCH --cpus-per-task=2
#SBATCH --time=04:00:00
#SBATCH --output=gam-eval-%A_%a.log
set -euo pipefail
k="${SLURM_ARRAY_TASK_ID:?run with sbatch --array=1-N}"
n="${SLURM_ARRAY_TASK_COUNT:?run with sbatch --array=1-N}"
out="runs/shards/${k}-of-${n}"
# shellcheck disable=SC2086 # GAM_EVAL_ARGS is a list of options
if [ -f "$out/run.json" ]; then
  exec gam eval ${GAM_EVAL_ARGS:-} --shard "$k/$n" --resume "$out"
else
  exec gam eval ${GAM_EVAL_ARGS:-} --shard "$k/$n" --out "$out"
fi
