#!/usr/bin/env bash
# Figure 2a's question where the answer is checkable: does imagination speed NAF up when
# the model is right? On `lqr` (a linear point mass, envs/lqr.py) the true dynamics are
# linear, so the fitted time-varying linear models can be exact too, and the optimum is
# known (-6.98 expected over starts, lqr.riccati). Variants: no model; imagination on the
# true dynamics; imagination on the fitted models; iLQG-guided exploration on the true
# dynamics without imagination (iLQG on an exact linear model is LQR). 5 seeds, 100
# episodes (the task's default), imagination on throughout. Two processes side by side,
# one pinned core each, then one table:
#   bash experiments/table2_lqr.sh          # ~70 min on 2 idle cores
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${OUT:-experiments/results/table2_lqr}
PY=${PYTHON:-python}
D=(--define 'ilqg-1={"model":"true","ilqg_mix":1.0,"imagine":false}')
COMMON=(--env lqr --seeds 0,1,2,3,4 --episodes 100 --out "$OUT")
mkdir -p "$OUT"
"$PY" experiments/imagination.py --variants true,none "${D[@]}" "${COMMON[@]}" --threads 1 \
    > "$OUT/log-a.txt" 2>&1 &
"$PY" experiments/imagination.py --variants fitted,ilqg-1 "${D[@]}" "${COMMON[@]}" --threads 1 \
    > "$OUT/log-b.txt" 2>&1 &
wait
exec "$PY" experiments/imagination.py --summarise-only --variants none,true,fitted,ilqg-1 \
    "${D[@]}" "${COMMON[@]}"
