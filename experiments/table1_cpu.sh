#!/usr/bin/env bash
# The Table 1 analogue at a CPU budget: NAF and DDPG, 2 learning rates x 3 seeds each, about
# 10,000 env steps per member (E episodes of T steps), one jaxnaf-sweep per task and
# algorithm (2 CPU devices, members looped), then the table. ~90 min on 2 cores.
#   bash experiments/table1_cpu.sh            # all ten tasks; TASKS="peg:100" for one
# Then longer runs of one task at one learning rate, TASK:EPISODES:LR:SECONDS[:SEEDS] (SECONDS
# the --time-limit, SEEDS 3 unless given), each into ${OUT}_TASKEPISODES:
#   LONG="peg:400:1e-3:540 halfcheetah:40:1e-4:1800:4" bash experiments/table1_cpu.sh
# (PEG400=1 is LONG="peg:400:1e-3:540".)
set -eu
OUT=${OUT:-experiments/results/table1_cpu}
# E blocks of T steps, as the runs in results/ were made: --env-steps E*T where the task's
# episodes end early (walker2d, ant), since --episodes counts real episodes there.
length() { jaxnaf-train --list-envs | awk -v t="$1" -v e="$2" \
  '$1 == t { print ($6 == "yes") ? "--env-steps " e * $5 : "--episodes " e }'; }
if [ -n "${PEG400:-}" ]; then LONG="peg:400:1e-3:540"; fi
if [ -n "${LONG:-}" ]; then
  for L in $LONG; do
    IFS=: read -r T E LR S N <<< "$L"
    for A in naf ddpg; do
      jaxnaf-sweep --env $T --algo $A --seeds ${N:-3} --lr $LR --noise 0.3 $(length $T $E) \
        --eval-every $(( E / 40 > 1 ? E / 40 : 1 )) --buffer-capacity 100000 --time-limit $S \
        --run-dir ${OUT}_$T$E/$T-$A --quiet
    done
    python experiments/table1.py --out ${OUT}_$T$E
  done
  exit
fi
for TE in ${TASKS:-cartpole_swingup:40 reacher3:100 peg:100 swimmer6:20 halfcheetah:10 gripper_mobile:50 walker2d:10 ant:10 canada2d:60 gripper:60}; do
  T=${TE%%:*}; E=${TE##*:}
  for A in naf ddpg; do
    jaxnaf-sweep --env $T --algo $A --seeds 3 --lr 1e-4,1e-3 --noise 0.3 $(length $T $E) \
      --eval-every $(( E / 20 > 1 ? E / 20 : 1 )) --buffer-capacity 100000 --time-limit 600 \
      --run-dir $OUT/$T-$A --quiet
  done
done
python experiments/table1.py --out $OUT
