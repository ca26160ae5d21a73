#!/usr/bin/env bash
# The full selective-assistance chain for one task at small scale (docs/assist.md):
# expert demos -> VLA features -> estimator -> labelled VLA rollouts with features ->
# outcome-stratified calibration and tau -> unassisted vs assisted on the held-out seeds.
#
#   bash bench/assist_chain.sh VLA.safetensors DEMOS_DIR WORK_DIR [ROLLOUT_SEEDS] [HELP_RATE]
#
# ROLLOUT_SEEDS (default 100-129) must not overlap the demos' seeds; HELP_RATE (default 0.2)
# is the target fraction of episodes helped (use assist_tau --false-alarm A instead for a
# conformal bound). Set PY (default .venv/bin/python), TASK (default cup_on_table) and NOISE
# (the VLA flow's starting noise scale, default 0).
set -euo pipefail
VLA=$1 DEMOS=$2 W=$3 SEEDS=${4:-100-129} RATE=${5:-0.2}
PY=${PY:-.venv/bin/python} TASK=${TASK:-cup_on_table} NOISE=${NOISE:-0}
export MUJOCO_GL=${MUJOCO_GL:-egl}
mkdir -p "$W"
set -x
# 1. pooled features of the demos, on the VLA's online chunk schedule (decoded video frames)
$PY -m vlaconf.runtime.features --policy "$VLA" --dataset "$DEMOS" --out "$W/demos_feat"
# 2. the CFN head on the steps of the successful demos
$PY -m vlaconf.confidence.cli train --demos "$W/demos_feat" --out "$W/est.safetensors"
# 3. labelled VLA rollouts with the features the loop saw online
#    (vlaconf-deploy --policy builtin --record DIR once its recorder has the LatestTap hook)
$PY bench/assist.py --task "$TASK" --policy "$VLA" --noise-scale "$NOISE" --seeds "$SEEDS" \
    --record "$W/roll"
# 4. outcome-stratified split: Platt maps and tau on the calibration part, the rest held out
$PY -m vlaconf.runtime.assist_tau --rollouts "$W/roll/unassisted" --estimator "$W/est.safetensors" \
    --out-estimator "$W/est_cal.safetensors" --out-config "$W/supervisor.yaml" \
    --help-rate "$RATE" --split-json "$W/split.json"
# 5. the held-out seeds, unassisted and assisted (estimator + simulated teleoperator)
$PY bench/assist.py --task "$TASK" --policy "$VLA" --noise-scale "$NOISE" \
    --estimator "$W/est_cal.safetensors" \
    --supervisor-config "$W/supervisor.yaml" --split-json "$W/split.json" --plot "$W/help_rate.png"
# The same assisted loop from the deploy CLI:
#   vlaconf-deploy --task $TASK --policy builtin --checkpoint $VLA --assist \
#       --noise-scale $NOISE --estimator $W/est_cal.safetensors --supervisor-config $W/supervisor.yaml
