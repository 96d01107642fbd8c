#!/usr/bin/env bash
# Table 1 at the paper's budgets: per task, NAF and DDPG for the paper's episodes to within
# 5% of the best for the slower algorithm (its Table 1, last column), 5 seeds, noise 0.3,
# the lr per task and algorithm the better one at the CPU budget (table1_cpu); the two
# sweeps side by side, each on a core of its own (one CPU device, one XLA thread: on this
# 2-core CPU that runs faster than both sweeps sharing both cores), then the table.
#   bash experiments/table1_paper.sh                        # every task, in this order
#   TASKS="canada2d gripper" bash experiments/table1_paper.sh
#   LIMIT=5400 bash experiments/table1_paper.sh             # stop each sweep after 90 min
#   SEEDS=3 TASKS=gripper bash experiments/table1_paper.sh  # 3 seeds where time forbids 5
# A sweep whose run directory exists is resumed from its checkpoints (with LIMIT, for
# another LIMIT seconds) and one that is complete is left as it is, so the same command
# chains time-limited runs until every sweep is complete (to run one again from scratch,
# remove its run directory). Then, or with TABLE=1 alone:
#   python experiments/table1.py --out experiments/results/table1_paper
# DRY=1 prints the commands instead of running them.
set -u
cd "$(dirname "$0")/.."
OUT=${OUT:-experiments/results/table1_paper}
SWEEP=${SWEEP:-jaxnaf-sweep}
LOGS=${LOGS:-${TMPDIR:-/tmp}/table1_paper_logs}  # each sweep's printout, TASK-ALGO.log
# task: episodes, DDPG's lr, NAF's lr
declare -A EPISODES=([cartpole_swingup]=420 [reacher3]=1370 [peg]=690 [swimmer6]=220
                     [canada2d]=1040 [gripper_mobile]=1350 [gripper]=2420)
declare -A LR_DDPG=([cartpole_swingup]=1e-4 [reacher3]=1e-3 [peg]=1e-3 [swimmer6]=1e-3
                    [canada2d]=1e-3 [gripper_mobile]=1e-3 [gripper]=1e-3)
declare -A LR_NAF=([cartpole_swingup]=1e-4 [reacher3]=1e-3 [peg]=1e-3 [swimmer6]=1e-4
                   [canada2d]=1e-4 [gripper_mobile]=1e-3 [gripper]=1e-4)
# further settings, ALGO:LR, each into TASK-ALGO-lrLR after the task's two sweeps: swimmer6's
# NAF learnt nothing at 220 episodes with the lr chosen at 20 (1e-4), so 1e-3 too
declare -A EXTRA=([swimmer6]="naf:1e-3")
run() { if [ -n "${DRY:-}" ]; then echo "$*"; else "$@"; fi; }
pin() { if command -v taskset > /dev/null && [ "$(nproc)" -ge 2 ]; then echo taskset -c "$1"; fi; }

sweep() {  # sweep TASK ALGO LR CORE [DIR-SUFFIX]
  local dir=$OUT/$1-$2${5:-} limit=()
  [ -n "${LIMIT:-}" ] && limit=(--time-limit "$LIMIT")
  if [ -f "$dir/sweep.json" ]; then
    run $(pin "$4") "$SWEEP" --resume "$dir" "${limit[@]}" --quiet
  else
    run $(pin "$4") "$SWEEP" --env "$1" --algo "$2" --seeds "${SEEDS:-5}" --lr "$3" --noise 0.3 \
      --episodes "${EPISODES[$1]}" --eval-every 10 --buffer-capacity 100000 \
      --checkpoint-every 50 --devices 1 --threads 1 "${limit[@]}" --run-dir "$dir" --quiet
  fi
}

if [ -z "${TABLE:-}" ]; then
  for T in ${TASKS:-cartpole_swingup reacher3 peg swimmer6 canada2d gripper_mobile gripper}; do
    if [ -z "${EPISODES[$T]:-}" ]; then
      echo "table1_paper.sh: unknown task $T (known: ${!EPISODES[*]})" >&2; exit 2
    fi
    jobs=("naf ${LR_NAF[$T]} 0" "ddpg ${LR_DDPG[$T]} 1" wait)
    core=0
    for X in ${EXTRA[$T]:-}; do
      jobs+=("${X%%:*} ${X##*:} $core -lr${X##*:}"); core=$(( 1 - core ))
    done
    mkdir -p "$LOGS"
    for J in "${jobs[@]}" wait; do
      if [ "$J" = wait ]; then wait; continue; fi
      read -r A LR CORE SUFFIX <<< "$J"
      if [ -n "${DRY:-}" ]; then sweep "$T" "$A" "$LR" "$CORE" "$SUFFIX"; continue; fi
      sweep "$T" "$A" "$LR" "$CORE" "$SUFFIX" > "$LOGS/$T-$A$SUFFIX.log" 2>&1 &
    done
  done
fi
run "${PYTHON:-python}" experiments/table1.py --out "$OUT"
