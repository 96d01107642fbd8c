#!/usr/bin/env bash
# The Table 1 analogue at GPU length: NAF and DDPG, lr {1e-4, 1e-3} x noise {0.1, 0.3} x 5
# seeds (20 members vmapped per program), on six tasks, all twelve sweeps side by side on
# one GPU, each stopped at --time-limit LIMIT s of training; then the table, which judges
# each task's two sweeps on the episodes both ran. Run from the repository root with the
# package importable (pip install -e . or PYTHONPATH=src).
#   LIMIT=1800 bash experiments/table1_gpu.sh
set -u
export XLA_PYTHON_CLIENT_MEM_FRACTION=${XLA_PYTHON_CLIENT_MEM_FRACTION:-0.06}
OUT=${OUT:-experiments/results/table1}
mkdir -p "$OUT/logs"
for T in ${TASKS:-cartpole_swingup reacher3 peg halfcheetah swimmer6 gripper_mobile}; do
  for A in naf ddpg; do
    python -m jaxnaf.cli.sweep --env $T --algo $A --seeds 5 --lr 1e-4,1e-3 --noise 0.1,0.3 \
      --episodes ${EPISODES:-2000} --eval-every 5 --buffer-capacity 200000 \
      --time-limit ${LIMIT:-1800} --run-dir $OUT/$T-$A --quiet > $OUT/logs/$T-$A.log 2>&1 &
  done
done
wait
python experiments/table1.py --out $OUT
