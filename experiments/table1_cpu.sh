#!/usr/bin/env bash
# The Table 1 analogue at a CPU budget: NAF and DDPG, 2 learning rates x 3 seeds each, about
# 10,000 env steps per member (E episodes of T steps), one jaxnaf-sweep per task and
# algorithm (2 CPU devices, members looped), then the table. ~40 min on 2 cores.
#   bash experiments/table1_cpu.sh            # all six tasks; TASKS="peg:100" for one
# Then peg alone for 400 episodes at the better learning rate:
#   PEG400=1 bash experiments/table1_cpu.sh
set -eu
OUT=${OUT:-experiments/results/table1_cpu}
if [ -n "${PEG400:-}" ]; then
  for A in naf ddpg; do
    jaxnaf-sweep --env peg --algo $A --seeds 3 --lr 1e-3 --noise 0.3 --episodes 400 \
      --eval-every 10 --buffer-capacity 100000 --time-limit 540 \
      --run-dir ${OUT}_peg400/peg-$A --quiet
  done
  python experiments/table1.py --out ${OUT}_peg400
  exit
fi
for TE in ${TASKS:-cartpole_swingup:40 reacher3:100 peg:100 swimmer6:20 halfcheetah:10 gripper_mobile:50}; do
  T=${TE%%:*}; E=${TE##*:}
  for A in naf ddpg; do
    jaxnaf-sweep --env $T --algo $A --seeds 3 --lr 1e-4,1e-3 --noise 0.3 --episodes $E \
      --eval-every $(( E / 20 > 1 ? E / 20 : 1 )) --buffer-capacity 100000 --time-limit 600 \
      --run-dir $OUT/$T-$A --quiet
  done
done
python experiments/table1.py --out $OUT
