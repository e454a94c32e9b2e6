#!/usr/bin/env bash
# RISE-2 vs LeRobot's built-in Diffusion Policy on the converted sample, same step budget, CPU only.
# Trains both with lerobot-train on episodes 0,1, evaluates on held-out episode 2 (translation mm /
# rotation deg / gripper mm per horizon step), times training steps and select_action, records peak RSS,
# and prints both side by side next to two trivial predictors. Everything lands in OUT (default
# outputs/compare_diffusion): results.json, report.txt, commands.sh (the exact commands), per-policy logs,
# checkpoints and eval.png.
#
#   policies/rise2/scripts/compare_with_diffusion.sh                      # defaults: 300 steps x batch 8, preset light
#   policies/rise2/scripts/compare_with_diffusion.sh --steps 300          # any `run` option passes through
#   policies/rise2/scripts/compare_with_diffusion.sh --skip-train         # re-evaluate existing checkpoints
#   .venv/bin/python -m lerobot_policy_rise2.compare_baselines show       # re-print the last results
#
# Env: DATASET (default outputs/sample; made by `make adapt`), OUT, PY (default .venv/bin/python).
set -euo pipefail
cd "$(dirname "$0")/../../.."
PY=${PY:-.venv/bin/python}
DATASET=${DATASET:-outputs/sample}
OUT=${OUT:-outputs/compare_diffusion}
if [ ! -f "$DATASET/meta/info.json" ]; then
  echo "no converted dataset at $DATASET (run: make adapt)" >&2
  exit 2
fi
export OMP_NUM_THREADS=${OMP_NUM_THREADS:-1} MKL_NUM_THREADS=${MKL_NUM_THREADS:-1}
exec "$PY" -m lerobot_policy_rise2.compare_baselines run --dataset-root "$DATASET" --out "$OUT" "$@"
