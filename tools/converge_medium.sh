#!/usr/bin/env bash
# Train the medium networks to convergence (docs/training.md), JOBS runs at once, one torch
# thread each. Every run resumes where it stopped (--resume-if-present: last.pt is written every
# CHECKPOINT_EVERY steps and at each epoch's end), and a finished run (ended by a plateau or its
# passes budget) returns at once, so after an interruption rerun the same command. Rerun it with
# the same JOBS on the same CPU model for bit-identical weights: each run always uses one thread.
#
#   tools/converge_medium.sh [STAGE|RUN ...]  stages: open-loop (default), prior, lstm, linskip,
#                                             seeds, closed-loop; or single runs by name
#                                             (dense_l1, lstm_l1, ...), to put them first
#   tools/converge_medium.sh ship             ship every finished run (aoc ship) under the
#                                             name the figures know it by, then the model cards
#   tools/converge_medium.sh list [STAGE|RUN ...]  the runs those would start, "name|arguments"
#                                             a line, in order, without running anything
#
# Runs are taken in the order given, a run named twice (by itself and in its stage) only once.
# Environment: STORE (the medium campaign, default data/medium/campaign.zarr; make it with
# `aoc dataset --preset medium --out data/medium/campaign.zarr`), RUNS (default
# training/medium, tracked: commit its checkpoints at the end of a sitting, docs/training.md),
# JOBS (default 2), AOC (the command, default `aoc`), LINEAR (the linear predictor the
# *_linskip networks start from, default the shipped weights/medium/linear.pt),
# PRESET (default medium) and EXTRA (more aoc open-loop train arguments), e.g. to try the script
# in seconds: PRESET=smoke EXTRA="--paper-skip --epochs 2" on a smoke campaign.
# PRECISION (default fp32) is the open-loop runs' arithmetic, pinned rather than aoc train's
# "auto": the sittings draw CPUs with and without bf16 units, a run resumes only in the
# precision it started in, and every medium run so far is fp32.
# The seeds stage trains the run named in SEED_ARM (default dense_noprior_mse; name the arm
# that won in open loop) again with training seeds 1 and 2, as NAME_seed1 and NAME_seed2, for
# the spread that training itself adds.
# The closed-loop stage fine-tunes, in the loop, the open-loop runs named in CLOSED_LOOP_FROM
# (default: the runs of the networks the preset fine-tunes, its closed_loop "models", e.g. dense
# is the run dense_l1; name others to fine-tune other arms) into
# RUNS/NAME_closed_loop, each only once its open-loop run has ended by a plateau or its passes
# budget (PY, default python, reads that from the run's last.pt), with the preset's fine-tune
# settings (aocompanion.paper.presets: medium's 50 epochs of 20 updates, validated on 32
# held-out closed loops after each, at 1e-5); CLOSED_LOOP_LR sets another learning rate (a
# fine-tune already started resumes at the rate it started with) (docs/training.md).
set -euo pipefail
STORE=${STORE:-data/medium/campaign.zarr}
RUNS=${RUNS:-training/medium}
JOBS=${JOBS:-2}
AOC=${AOC:-aoc}
LINEAR=${LINEAR:-weights/medium/linear.pt}
CHECKPOINT_EVERY=${CHECKPOINT_EVERY:-100}
CLOSED_LOOP_FROM=${CLOSED_LOOP_FROM:-}
CLOSED_LOOP_LR=${CLOSED_LOOP_LR:-}
SEED_ARM=${SEED_ARM:-dense_noprior_mse}
PY=${PY:-python}
PRECISION=${PRECISION:-fp32}
PRESET=${PRESET:-medium}
EXTRA=${EXTRA:-}

# the preset's fine-tune settings, read once (the one registry: aocompanion.paper.presets)
FINE_TUNE=$("$PY" -c 'import sys; from aocompanion.paper.presets import preset
print(" ".join(preset(sys.argv[1]).fine_tune_options))' "$PRESET") \
  || { echo "converge_medium: cannot read the fine-tune settings of PRESET=$PRESET with PY=$PY" >&2; exit 2; }
[ -z "$CLOSED_LOOP_LR" ] || FINE_TUNE=$(sed "s/--lr [^ ]*/--lr $CLOSED_LOOP_LR/" <<< "$FINE_TUNE")

run_name() {  # the run that trains the figures' network $1: the inverse of shipped_name below
  [[ $1 == *_mse* ]] && echo "$1" || sed 's/\(_seed[0-9]*\)\?$/_l1\1/' <<< "$1"
}
if [ -z "$CLOSED_LOOP_FROM" ]; then  # the preset's fine-tune list, the one declaration of it
  CLOSED_LOOP_FROM=$("$PY" -c 'import sys; from aocompanion.paper.presets import preset
print(" ".join(preset(sys.argv[1]).closed_loop["models"]))' "$PRESET")
  CLOSED_LOOP_FROM=$(for m in $CLOSED_LOOP_FROM; do run_name "$m"; done | paste -sd' ' -)
fi

[ -d "$STORE" ] || { echo "converge_medium: no campaign at STORE=$STORE (aoc dataset --preset medium --out $STORE)" >&2; exit 2; }
mkdir -p "$RUNS"

# name | arguments, one run a line, in the order of the training plan. The ConvLSTM runs train
# compiled (--compile: its step is many small operations), the dense CNN's eagerly (its step
# with the prior was no faster compiled); docs/training.md gives the measurements. A run keeps
# the setting it started with: its checkpoint refuses the other.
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
lstm_l1|--model lstm --loss l1 --compile
lstm_noprior_l1|--model lstm --no-prior --loss l1 --compile
EOF
    ;;
    linskip) cat <<EOF
dense_linskip_l1|--model dense --loss l1 --skip-from $LINEAR
lstm_linskip_l1|--model lstm --loss l1 --skip-from $LINEAR --compile
EOF
    ;;
    seeds)
      local line
      line=$(for s in open-loop prior lstm linskip; do stage "$s"; done | grep "^$SEED_ARM|") \
        || { echo "converge_medium: SEED_ARM=$SEED_ARM is no run of the other stages" >&2; exit 2; }
      for k in 1 2; do echo "${SEED_ARM}_seed$k|${line#*|} --seed $k"; done
    ;;
    closed-loop)
      for init in $CLOSED_LOOP_FROM; do
        echo "${init}_closed_loop|--closed-loop --init $RUNS/$init $FINE_TUNE"
      done
    ;;
    *) local all
      all=$(for s in open-loop prior lstm linskip seeds closed-loop; do stage "$s"; done)
      grep "^$1|" <<< "$all" \
        || { echo "converge_medium: '$1' is no stage (open-loop, prior, lstm, linskip, seeds, closed-loop) and no run ($(cut -d'|' -f1 <<< "$all" | paste -sd, - | sed 's/,/, /g'))" >&2; exit 2; }
    ;;
  esac
}

shipped_name() {  # the figures' name of run $1: the paper's L1 objective is the unnamed default
  sed 's/_l1\(_\|$\)/\1/' <<< "$1"
}

finished() {  # whether run directory $1 is done: open loop by a plateau or its passes budget, a
  # closed-loop fine-tune at its epoch budget
  [ -f "$1/last.pt" ] && "$PY" -c 'import sys, torch
ck = torch.load(sys.argv[1], map_location="cpu", weights_only=False)
cl = (ck.get("train_config") or {}).get("closed_loop")
done = ck.get("epoch", 0) >= cl["epochs"] if cl and "closed_loop" in ck else ck.get("ended_by") in ("plateau", "passes")
sys.exit(0 if done else 1)' "$1/last.pt"
}

ship() {  # every finished run of every stage into weights/ (aoc ship), then the model cards
  local name
  for name in $(for s in open-loop prior lstm linskip seeds closed-loop; do stage "$s"; done | cut -d'|' -f1); do
    if finished "$RUNS/$name"; then
      $AOC ship "$PRESET/$(shipped_name "$name")" "$RUNS/$name" --campaign "$STORE" && echo "$name: shipped as $PRESET/$(shipped_name "$name")"
    else
      echo "$name: not shipped: $([ -f "$RUNS/$name/last.pt" ] && echo "not finished" || echo "not started")"
    fi
  done
  $AOC models --cards --preset "$PRESET"
}

one() {  # one run, its output appended to RUNS/NAME.log with a header naming the sitting's CPU
  local name=${1%%|*} args=${1#*|} init lr
  if [[ $args == --closed-loop* ]]; then
    init=$(sed -n 's/.*--init \([^ ]*\).*/\1/p' <<< "$args")
    finished "$init" || { echo "$name: not started: $init has not converged yet (rerun this stage once it has)"; return; }
    if [ -f "$RUNS/$name/last.pt" ]; then  # a fine-tune resumes at the learning rate it started with
      lr=$("$PY" -c 'import sys, torch
print(torch.load(sys.argv[1], map_location="cpu", weights_only=False)["train_config"]["closed_loop"]["lr"])' "$RUNS/$name/last.pt")
      args=$(sed "s/--lr [^ ]*/--lr $lr/" <<< "$args")
    fi
  fi
  {
    echo "=== $(date -u +%FT%TZ) $(lscpu | sed -n 's/^Model name: *//p' | head -1) ($(nproc) cores): $name $args"
    # shellcheck disable=SC2086
    if [[ $args == --closed-loop* ]]; then
      OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 $AOC --verbose train --out "$RUNS/$name" --resume-if-present --no-progress $args
    else
      OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 $AOC --verbose train --preset "$PRESET" --data "$STORE" --out "$RUNS/$name" \
        --resume-if-present --no-progress --checkpoint-every "$CHECKPOINT_EVERY" --precision "$PRECISION" $args $EXTRA
    fi
  } >> "$RUNS/$name.log" 2>&1 && echo "$name: done ($(tail -1 "$RUNS/$name.log"))" \
    || echo "$name: stopped, rc $? (see $RUNS/$name.log)"
}
export -f one finished
export STORE RUNS AOC CHECKPOINT_EVERY PRECISION PRESET EXTRA PY

stages=("$@")
[ ${#stages[@]} -gt 0 ] || stages=(open-loop)
if [ "${stages[0]}" = ship ]; then
  [ ${#stages[@]} -eq 1 ] || { echo "converge_medium: ship takes no other stage" >&2; exit 2; }
  ship; exit
fi
list=0
if [ "${stages[0]}" = list ]; then
  list=1; stages=("${stages[@]:1}")
  [ ${#stages[@]} -gt 0 ] || stages=(open-loop)
fi
lines=$(for s in "${stages[@]}"; do stage "$s" || exit 2; done) || exit 2
if [ $list = 1 ]; then awk -F'|' '!seen[$1]++' <<< "$lines"; exit; fi
awk -F'|' '!seen[$1]++' <<< "$lines" | xargs -d '\n' -P "$JOBS" -I{} bash -c 'one "$@"' _ {}
