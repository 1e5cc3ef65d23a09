#!/usr/bin/env bash
# The paper's robot experiment on the stand-in robot (franky-sim's FR3 over the libfranka
# protocol): a prior explored in simulation at the robot's 5 Hz over the paper's 50 000 steps
# (PRIOR_FLAGS: 200 robots x 250 steps), fine-tuned on STEPS robot steps (the paper: 10 000,
# 33 min of robot time), the transfer table (prior alone / fine-tuned / from
# scratch on the same robot steps, on held-out robot data), then tasks a, d, e on the robot with
# the fine-tuned model. A second prior explored with domain randomisation of the arm (DR below)
# is scored alone in the transfer table. Each step's output is appended to OUT/all.log. On 2 CPU
# cores (2026-12-24, alone): each prior 3-4 min, the fine-tuning 14 min for 10 000 steps (the
# stand-in in lockstep runs ~2.4x real time), the transfer with its curve 1-2 min, the tasks 2 min.
#   bash experiments/robot_transfer.sh [OUT] [STEPS]
set -euo pipefail
OUT=${1:-runs/robot_transfer}
STEPS=${2:-10000}
PRIOR_FLAGS=${PRIOR_FLAGS:---num-envs 200 --initial-steps 50 --round-steps 50 --rounds 4}
mkdir -p "$OUT"
log() { echo "== $* ($(date -u))" | tee -a "$OUT/all.log"; }
log "prior: python -m mpvic_jax.explore --env-dt 0.2 $PRIOR_FLAGS"
[ -d "$OUT/prior/model" ] || python -m mpvic_jax.explore --env-dt 0.2 $PRIOR_FLAGS --out "$OUT/prior" 2>&1 | tee -a "$OUT/all.log"
DR="--dr-link-mass 0.3 --dr-damping 0 0.5 --dr-friction 0 1.5 --dr-delay 0.004 --dr-force-noise 1"
log "prior with domain randomisation: python -m mpvic_jax.explore --env-dt 0.2 $PRIOR_FLAGS $DR"
[ -d "$OUT/prior_dr/model" ] || python -m mpvic_jax.explore --env-dt 0.2 $PRIOR_FLAGS $DR --out "$OUT/prior_dr" 2>&1 | tee -a "$OUT/all.log"
log "fine-tuning: $STEPS stand-in steps"
resume=""
[ -f "$OUT/finetuned/config.json" ] && resume="--resume"
[ -d "$OUT/finetuned/model" ] || python -m mpvic_jax.deploy finetune --robot sim --prior "$OUT/prior" \
  --steps "$STEPS" --round-steps 500 --out "$OUT/finetuned" $resume 2>&1 | tee -a "$OUT/all.log"
log "transfer"
# the data-efficiency curve at 5%, 10%, 20%, 50% and all of the robot steps (at least 500 each)
CURVE=$(python3 -c "print(*sorted({max(500, int($STEPS * f)) for f in (0.05, 0.1, 0.2, 0.5, 1)}))")
python experiments/transfer.py --prior "$OUT/prior" --finetuned "$OUT/finetuned" --steps 300 \
  --other-priors "$OUT/prior_dr" --curve $CURVE 2>&1 | tee -a "$OUT/all.log"
log "tasks a, d, e on the stand-in"
python -m mpvic_jax.deploy run --robot sim --model "$OUT/finetuned" --task a d e --out "$OUT/tasks" \
  2>&1 | tee -a "$OUT/all.log"
