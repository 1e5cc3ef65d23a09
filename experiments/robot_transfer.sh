#!/usr/bin/env bash
# The paper's robot experiment on the stand-in robot (franky-sim's FR3 over the libfranka
# protocol): a robot prior (`explore --robot-prior fr3`: the FR3 under franky's tracker law at
# 1 kHz, 5 Hz steps) explored over the paper's 50 000 steps (PRIOR_FLAGS: 200 robots x 250
# steps), the same with domain randomisation that covers the stand-in's gap (DR), and the
# Panda-VIC prior at 5 Hz; then, for each stand-in gap of GAPS
# (`none`: franky-sim's FR3 as the prior simulates it; `default`: standin.DEFAULT_GAP, a payload,
# stickier and more damped joints, a biased and noisy force sensor, torque noise), the prior
# fine-tuned on STEPS robot steps (the paper: 10 000), the transfer table (prior alone /
# fine-tuned / from scratch, on held-out robot data of the fine-tuning's kind and of another:
# task-like forces, stiffness held over several steps) with its data-efficiency curve, and tasks
# a, d, e on the stand-in with the fine-tuned model. TOOL: arm flags for the fine-tuning, its
# held-out data and the tasks, e.g. TOOL="--payload 0.3 --payload-com -0.0071 0.0071 0.03" tells
# the robot the default gap's tool (results in OUT/GAP-told). Each step's output is appended to
# OUT/all.log. On 2 CPU cores (2026-12-24): the robot priors 5 min each, the VIC prior 3 min,
# each fine-tuning ~15-25 min for 10 000 steps, each transfer with its curve ~3 min, the tasks
# ~3 min: ~1 h 15 min in all.
#   bash experiments/robot_transfer.sh [OUT] [STEPS]
set -euo pipefail
OUT=${1:-runs/robot_transfer}
STEPS=${2:-10000}
GAPS=${GAPS:-none default}
TOOL=${TOOL:-}
PRIOR_FLAGS=${PRIOR_FLAGS:---num-envs 200 --initial-steps 50 --round-steps 50 --rounds 4}
mkdir -p "$OUT"
log() { echo "== $* ($(date -u))" | tee -a "$OUT/all.log"; }
log "robot prior: python -m mpvic_jax.explore --robot-prior fr3 $PRIOR_FLAGS"
[ -d "$OUT/prior/model" ] || python -m mpvic_jax.explore --robot-prior fr3 $PRIOR_FLAGS \
  --out "$OUT/prior" 2>&1 | tee -a "$OUT/all.log"
# DR: the randomised prior's flags. With the tool told (TOOL) only the joints: a randomised
# payload is then a tool the prior expects and the robot does not carry (2x worse, measured).
DR_UNTOLD="--dr-joint-scale 0.7 1.8 --dr-payload 0.5 --dr-force-bias 1.5 --dr-force-noise 0.5"
DR=${DR:-$([ -n "$TOOL" ] && echo "--dr-joint-scale 0.7 1.8" || echo "$DR_UNTOLD")}
PRIOR_DR="$OUT/prior_dr${TOOL:+_joints}"
log "domain-randomised robot prior: python -m mpvic_jax.explore --robot-prior fr3 $PRIOR_FLAGS $DR"
[ -d "$PRIOR_DR/model" ] || python -m mpvic_jax.explore --robot-prior fr3 $PRIOR_FLAGS $DR \
  --out "$PRIOR_DR" 2>&1 | tee -a "$OUT/all.log"
log "the Panda-VIC prior: python -m mpvic_jax.explore --env-dt 0.2 $PRIOR_FLAGS"
[ -d "$OUT/prior_vic/model" ] || python -m mpvic_jax.explore --env-dt 0.2 $PRIOR_FLAGS \
  --out "$OUT/prior_vic" 2>&1 | tee -a "$OUT/all.log"
# the data-efficiency curve at 5%, 10%, 20%, 50% and all of the robot steps (at least 500 each)
CURVE=$(python3 -c "print(*sorted({max(500, int($STEPS * f)) for f in (0.05, 0.1, 0.2, 0.5, 1)}))")
for GAP in $GAPS; do
  RUN="$OUT/$GAP${TOOL:+-told}"
  log "gap $GAP: fine-tuning, $STEPS stand-in steps $TOOL"
  resume=""
  [ -f "$RUN/finetuned/config.json" ] && resume="--resume"
  [ -d "$RUN/finetuned/model" ] || python -m mpvic_jax.deploy finetune --robot sim \
    --standin-gap "$GAP" $TOOL --prior "$OUT/prior" --steps "$STEPS" --round-steps 500 \
    --out "$RUN/finetuned" $resume 2>&1 | tee -a "$OUT/all.log"
  log "gap $GAP: transfer"
  python experiments/transfer.py --prior "$OUT/prior" --finetuned "$RUN/finetuned" \
    --steps 300 --standin-gap "$GAP" --other-priors "$OUT/prior_vic" "$PRIOR_DR" \
    --curve $CURVE 2>&1 \
    | tee -a "$OUT/all.log"
  log "gap $GAP: tasks a, d, e on the stand-in"
  python -m mpvic_jax.deploy run --robot sim --standin-gap "$GAP" $TOOL --model "$RUN/finetuned" \
    --task a d e --trials 3 --out "$RUN/tasks" 2>&1 | tee -a "$OUT/all.log"
done
