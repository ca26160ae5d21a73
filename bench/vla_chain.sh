#!/usr/bin/env bash
# The built-in VLA's multi-task run from nothing (docs/policy_runs.md, "After the cooker fix"):
# plain and noise-injected (DART) demos of the three tasks, rendered layouts for the keypoint
# path, one training run inside the 60 minutes, the localisation on held-out demos and
# the closed-loop success over seeded standard-suite episodes.
#
#   bash bench/vla_chain.sh WORK_DIR [MINUTES] [EPISODES]
#
# MINUTES (default 50) is the training budget; EPISODES (default 20) the benchmark's seeds
# (0..EPISODES-1) per task. The demo counts are CUP_PLAIN, CUP_DART, DUCK_PLAIN, DUCK_DART,
# TOWEL_PLAIN, TOWEL_DART (defaults below, the 2026-12-21 and 12-23 runs'), the layouts per
# task LAYOUTS (default 600), the keypoint stem's options STEM (default the coarse branch,
# docs/policy_runs.md "The coarse branch"; the 2026-12-23 runs': "--keypoint-dilations 1 2 4 8"),
# and the schedule's SCHEDULE (default two-stage training with 16 px patches,
# docs/policy_runs.md "Two-stage training"; "" trains end to end as before 2026-12-24 evening).
# A finished stage leaves OUT.done and is skipped when the chain runs again; a
# stopped collection goes on from the seeds it has recorded, a stopped training resumes (`vlaconf-policy train --resume`,
# a fresh cosine schedule over the budget given).
# Set PY (default .venv/bin/python) and BIN (.venv/bin).
set -euo pipefail
W=$1 MIN=${2:-50} EPS=${3:-20}
PY=${PY:-.venv/bin/python} BIN=${BIN:-.venv/bin}
export MUJOCO_GL=${MUJOCO_GL:-egl}
TASKS=(duck_into_cooker fold_towel cup_on_table)  # the order demos are collected in
declare -A SHORT=([cup_on_table]=cup [duck_into_cooker]=duck [fold_towel]=towel)
declare -A PLAIN=([cup]=${CUP_PLAIN:-150} [duck]=${DUCK_PLAIN:-40} [towel]=${TOWEL_PLAIN:-40})
declare -A DART=([cup]=${CUP_DART:-210} [duck]=${DUCK_DART:-130} [towel]=${TOWEL_DART:-160})
# Joint-offset std [rad] of the DART demos: each task's largest that keeps nearly every
# episode successful (docs/policy_runs.md, "Noise-injected demos").
declare -A NOISE=([cup]=0.010 [duck]=0.008 [towel]=0.003)
mkdir -p "$W"

collect() {  # TASK OUT EPISODES SEED [NOISE]
    [ "$3" -gt 0 ] || return 0
    # info.json is written when a recording starts: a stage marks its end with a file of its own.
    # A stopped one is run again into the same directory: collect skips the seeds it holds.
    [ -f "$2.done" ] && { echo "have $2"; return 0; }
    $BIN/vlaconf-sim collect --task "$1" --episodes "$3" --seed "$4" --out "$2" --workers 2 \
        ${5:+--noise "$5"}
    touch "$2.done"
}

set -x
DEMOS=()
for t in "${TASKS[@]}"; do
    s=${SHORT[$t]}
    collect "$t" "$W/dart/$s" "${DART[$s]}" 7000 "${NOISE[$s]}"
    collect "$t" "$W/demos/$s" "${PLAIN[$s]}" 1000
    collect "$t" "$W/holdout/$s" 10 2000
    [ "${DART[$s]}" -gt 0 ] && DEMOS+=("$W/dart/$s")
    [ "${PLAIN[$s]}" -gt 0 ] && DEMOS+=("$W/demos/$s")
done
if [ ! -f "$W/layouts.npz.done" ]; then
    $BIN/vlaconf-policy layouts --tasks "${TASKS[@]}" --count "${LAYOUTS:-600}" \
        --out "$W/layouts.npz"
    touch "$W/layouts.npz.done"
fi
if [ ! -f "$W/mt.safetensors.done" ]; then
    RESUME=()
    [ -f "$W/mt.safetensors.train.safetensors" ] && RESUME=(--resume)
    $BIN/vlaconf-policy train --demos "${DEMOS[@]}" --layouts "$W/layouts.npz" \
        ${STEM:---keypoint-dilations 1 --keypoint-coarse-dilations 1 2 4} \
        ${SCHEDULE---keypoint-share 0.3 --patch 16} --out "$W/mt.safetensors" --minutes "$MIN" --seed 0 \
        --threads 2 "${RESUME[@]}"
    touch "$W/mt.safetensors.done"
fi
$PY bench/vla_localise.py --checkpoint "$W/mt.safetensors" \
    --demos "$W/holdout/duck" "$W/holdout/towel" "$W/holdout/cup"
$PY bench/policy.py --checkpoint "$W/mt.safetensors" --episodes "$EPS" --workers 2 \
    --tasks "${TASKS[@]}"
