#!/usr/bin/env bash
# Figure 2c as the paper ran it: the single-target gripper (gripper_single), NAF without a
# model against imagination rollouts of l = 5 steps under fitted time-varying linear models
# (the pooled prior and GPS's GMM prior) and under a global NN model, imagination switched
# off after 130 episodes; 5 seeds, 300 episodes of T = 150.
#   bash experiments/fig2c_gripper.sh                       # every variant
#   VARIANTS=fitted,nn bash experiments/fig2c_gripper.sh     # some of them (same --out)
#   SUMMARISE=1 bash experiments/fig2c_gripper.sh           # the table over the runs there
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${OUT:-experiments/results/fig2c_gripper_single}
ALL=none,fitted,fitted-gmm,nn
D=(--define 'fitted-gmm={"model":"fitted","prior":"gmm"}')
COMMON=(--env gripper_single --seeds 0,1,2,3,4 --episodes 300 --eval-every 10 --out "$OUT")
if [[ -n "${SUMMARISE:-}" ]]; then  # the table over the runs in $OUT
  exec "${PYTHON:-python}" experiments/imagination.py --summarise-only --variants "${VARIANTS:-$ALL}" \
      "${D[@]}" "${COMMON[@]}"
fi
# One process; each variant's runs and the table so far are written as it ends.
exec "${PYTHON:-python}" experiments/imagination.py --variants "${VARIANTS:-$ALL}" "${D[@]}" \
    "${COMMON[@]}" --config '{"rollout_length": 5, "imagination_episodes": 130}' "$@"
