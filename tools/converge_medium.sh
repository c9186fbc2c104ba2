#!/usr/bin/env bash
# Train the medium networks to convergence (docs/training.md), JOBS runs at once, one torch
# thread each. Every run resumes where it stopped (--resume-if-present: last.pt is written every
# CHECKPOINT_EVERY steps and at each epoch's end), and a finished run (ended by a plateau or its
# passes budget) returns at once, so after an interruption rerun the same command. Rerun it with
# the same JOBS on the same CPU model for bit-identical weights: each run always uses one thread.
#
#   tools/converge_medium.sh [STAGE ...]      stages: open-loop (default), prior, lstm, linskip
#
# Environment: STORE (the medium campaign, default data/medium/campaign.zarr; make it with
# `aoc dataset --preset medium --out data/medium/campaign.zarr`), RUNS (default
# training/medium, tracked: commit its checkpoints at the end of a sitting, docs/training.md),
# JOBS (default 2), AOC (the command, default `aoc`), LINEAR (the linear predictor the
# *_linskip networks start from, default the shipped weights/medium/linear.pt),
# PRESET (default medium) and EXTRA (more aoc train arguments), e.g. to try the script in
# seconds: PRESET=smoke EXTRA="--paper-skip --epochs 2" on a smoke campaign.
set -euo pipefail
STORE=${STORE:-data/medium/campaign.zarr}
RUNS=${RUNS:-training/medium}
JOBS=${JOBS:-2}
AOC=${AOC:-aoc}
LINEAR=${LINEAR:-weights/medium/linear.pt}
CHECKPOINT_EVERY=${CHECKPOINT_EVERY:-100}
PRESET=${PRESET:-medium}
EXTRA=${EXTRA:-}

[ -d "$STORE" ] || { echo "converge_medium: no campaign at STORE=$STORE (aoc dataset --preset medium --out $STORE)" >&2; exit 2; }
mkdir -p "$RUNS"

# name | arguments, one run a line, in the order of the training plan
stage() {
  case "$1" in
    open-loop) cat <<EOF
dense_noprior_l1|--model dense --no-prior --loss l1
dense_noprior_mse|--model dense --no-prior --loss modal-mse
EOF
    ;;
    prior) cat <<EOF
dense_l1|--model dense --loss l1
dense_mse|--model dense --loss modal-mse
EOF
    ;;
    lstm) cat <<EOF
lstm_l1|--model lstm --loss l1
lstm_noprior_l1|--model lstm --no-prior --loss l1
EOF
    ;;
    linskip) cat <<EOF
dense_linskip_l1|--model dense --loss l1 --skip-from $LINEAR
lstm_linskip_l1|--model lstm --loss l1 --skip-from $LINEAR
EOF
    ;;
    *) echo "converge_medium: unknown stage '$1' (open-loop, prior, lstm, linskip)" >&2; exit 2 ;;
  esac
}

one() {  # one run, its output appended to RUNS/NAME.log with a header naming the sitting's CPU
  local name=${1%%|*} args=${1#*|}
  {
    echo "=== $(date -u +%FT%TZ) $(lscpu | sed -n 's/^Model name: *//p' | head -1) ($(nproc) cores): $name $args"
    # shellcheck disable=SC2086
    OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 $AOC --verbose train --preset "$PRESET" --data "$STORE" --out "$RUNS/$name" \
      --resume-if-present --no-progress --checkpoint-every "$CHECKPOINT_EVERY" $args $EXTRA
  } >> "$RUNS/$name.log" 2>&1 && echo "$name: done ($(tail -1 "$RUNS/$name.log"))" \
    || echo "$name: stopped, rc $? (see $RUNS/$name.log)"
}
export -f one
export STORE RUNS AOC CHECKPOINT_EVERY PRESET EXTRA

stages=("$@")
[ ${#stages[@]} -gt 0 ] || stages=(open-loop)
for s in "${stages[@]}"; do stage "$s"; done | xargs -d '\n' -P "$JOBS" -I{} bash -c 'one "$@"' _ {}
