#!/usr/bin/env bash
# The assist profile of one task with the noisy scripted expert (docs/assist.md, "The main
# job's default"): clean expert demos with the key-point tap -> estimator -> labelled noisy
# rollouts -> outcome-stratified calibration and tau -> unassisted vs assisted on the held-out
# seeds. What configs/assist/<task>.yaml ships was made by this script.
#
#   bash bench/noisy_chain.sh TASK WORK_DIR [NOISE_RAD] [DEMOS] [ROLLOUTS] [HELP_RATE]
#
# NOISE_RAD (default 0.004) is NoisyExpert's joint offset std; DEMOS (default 40) demos from seed
# 1000 at zero noise; ROLLOUTS (default 80) noisy rollouts from seed 100; HELP_RATE (default 0.3)
# the target fraction of episodes helped. Set PY (default .venv/bin/python) and BIN (.venv/bin).
set -euo pipefail
TASK=$1 W=$2 NOISE=${3:-0.004} DEMOS=${4:-40} ROLLS=${5:-80} RATE=${6:-0.3}
PY=${PY:-.venv/bin/python} BIN=${BIN:-.venv/bin}
export MUJOCO_GL=${MUJOCO_GL:-egl}
mkdir -p "$W"
set -x
# 1. successful demos with the expert's tap (zero noise: the expert itself)
$BIN/vlaconf-deploy --task "$TASK" --policy noisy --expert-noise 0 --no-view \
    --record "$W/demos" --episodes "$DEMOS" --seed 1000
# 2. the CFN head on the steps of the successful demos
$BIN/vlaconf-confidence train --demos "$W/demos" --out "$W/est.safetensors"
# 3. labelled noisy rollouts with the features the loop saw
$BIN/vlaconf-deploy --task "$TASK" --policy noisy --expert-noise "$NOISE" --no-view \
    --record "$W/roll" --episodes "$ROLLS" --seed 100
# 4. outcome-stratified split: Platt maps and tau on the calibration part, the rest held out
$PY -m vlaconf.runtime.assist_tau --rollouts "$W/roll" --estimator "$W/est.safetensors" \
    --out-estimator "$W/est_cal.safetensors" --out-config "$W/supervisor.yaml" \
    --help-rate "$RATE" --split-json "$W/split.json"
# 5. the held-out seeds, unassisted and assisted (estimator + simulated teleoperator), with the
#    shipped config's two handoffs per episode
$PY bench/assist.py --task "$TASK" --policy noisy --expert-noise "$NOISE" \
    --estimator "$W/est_cal.safetensors" --supervisor-config "$W/supervisor.yaml" \
    --split-json "$W/split.json" --handoffs 2 --plot "$W/help_rate.png"
