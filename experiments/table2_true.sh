#!/usr/bin/env bash
# Table 2 / Figure 2a as the paper ran it: iLQG-guided exploration and imagination rollouts
# on the true dynamics (the MJX simulator: iLQG plans on its Jacobians at B's samples,
# imagination rolls out on it), on reacher3_single; 5 seeds, 100 episodes, imagination off
# after 50, as the fitted-model table in experiments/results/ilqg_reacher3_single.
#   bash experiments/table2_true.sh                       # all six variants
#   VARIANTS=imr,imr+ilqg-1 bash experiments/table2_true.sh   # some of them (same --out)
# then the table over whatever runs are there:
#   SUMMARISE=1 bash experiments/table2_true.sh
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${OUT:-experiments/results/table2_true_reacher3_single}
ALL=none,ilqg-0.5,ilqg-1,imr,imr+ilqg-0.5,imr+ilqg-1
D=(--define 'ilqg-0.5={"model":"true","ilqg_mix":0.5,"imagine":false}'
   --define 'ilqg-1={"model":"true","ilqg_mix":1.0,"imagine":false}'
   --define 'imr={"model":"true"}'
   --define 'imr+ilqg-0.5={"model":"true","ilqg_mix":0.5}'
   --define 'imr+ilqg-1={"model":"true","ilqg_mix":1.0}')
COMMON=(--env reacher3_single --seeds 0,1,2,3,4 --episodes 100 --out "$OUT")
if [[ -n "${SUMMARISE:-}" ]]; then  # the table over the runs in $OUT
  exec "${PYTHON:-python}" experiments/imagination.py --summarise-only --variants "${VARIANTS:-$ALL}" \
      "${D[@]}" "${COMMON[@]}"
fi
# One process; each variant's runs and the table so far are written as it ends.
exec "${PYTHON:-python}" experiments/imagination.py --variants "${VARIANTS:-$ALL}" "${D[@]}" \
    "${COMMON[@]}" --config '{"imagination_episodes": 50}' "$@"
