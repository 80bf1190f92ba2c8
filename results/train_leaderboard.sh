#!/usr/bin/env bash
# The leaderboard's trainings (docs/leaderboard.md): each agent's recipe on each task at a
# budget of the protocol, seeds 0-4, one after another. A run cut short is resumed from its
# latest checkpoint; a finished run is skipped, so the script can be re-run until the table
# is full.
#
#     [BUDGET=4096|32768|98304] [CASES="V II"] [RECIPES="ppo_sde sac rllib_ppo apg"] \
#         bash results/train_leaderboard.sh [SEEDS...]          (default: 0 1 2 3 4)
#
# CASES and RECIPES pick the entries (to fill one row's seeds before the next); RECIPES
# defaults to the SB3 and RLlib recipes (apg, the analytic policy gradient, on request).
#
# A run of a larger budget continues the finished run of the same recipe, task and seed at
# the budget below it, where there is one (a copy of the folder resumed with --steps BUDGET:
# the protocol's `--resume --steps`): every 98k run (lb98k_*) continues its 32k run, and an
# APG 32k run its 4k run; a run to continue from that is not finished yet is skipped. A continuation is never started again from step 0: one that
# cannot resume (no intact checkpoint) stops the script with the reason, its folder and its
# log kept (that would be 98,304 steps from scratch under the continuation's name). A 32k run
# cut before its first checkpoint has nothing to continue from and is started again.
#
# Each run's log (results/runs/NAME.log) is appended to, never truncated: it keeps why an
# earlier attempt ended.
#
# MICROPUMP_TREE=DIR runs the trainings with the package in DIR (a git worktree of a fixed
# commit), so that editing the checkout does not change a training under way.
#
# Several copies may run at once (one a core pair): each run is taken under a lock
# (results/runs/.locks/NAME, flock), which a copy that finds it held skips; the lock goes with
# the process that holds it, so a run cut short is free to resume.
set -uo pipefail
cd "$(dirname "$0")/.."
RUNS=$PWD/results/runs
TREE=${MICROPUMP_TREE:-$PWD}
micropump() { (cd "$TREE" && PYTHONPATH="$TREE" python -m micropump_env.cli "$@"); }
BUDGET=${BUDGET:-32768}
case $BUDGET in
  4096) TAG=lb4k ;;
  32768) TAG=lb32k ;;
  98304) TAG=lb98k ;;
  *) echo "BUDGET=$BUDGET: the protocol's budgets are 4096, 32768 and 98304" >&2; exit 2 ;;
esac
continues() {  # the tag of the runs a run of this budget and recipe continues (none: empty)
  case "$TAG:$1" in
    lb98k:*) echo lb32k ;;
    lb32k:apg) echo lb4k ;;
  esac
}
RANDOMIZE='{"positions": 0.5, "trap_k": [0.5, 2.0], "force_bound": [0.7, 1.3]}'
mkdir -p "$RUNS/.locks"
export OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 NUMBA_NUM_THREADS=1
stop() {  # a run the script must not touch on its own: say why, keep its folder and log
  echo "$(date -u +%FT%TZ) stop: $1" | tee -a "$2" >&2
  exit 2
}
finished() {  # meta.json says the run reached its steps
  python - "$1" <<'PY'
import json, sys
try:
    m = json.load(open(sys.argv[1] + "/meta.json"))
except (OSError, ValueError):
    sys.exit(1)
sys.exit(0 if m.get("steps_done", 0) >= m.get("steps", 1) else 1)
PY
}
for case in ${CASES:-V II}; do
  case $case in V|II) ;; *) echo "CASES: V or II, not $case" >&2; exit 2 ;; esac
done
for recipe in ${RECIPES:-ppo_sde sac rllib_ppo}; do
  case $recipe in ppo_sde|sac|rllib_ppo|apg) ;;
    *) echo "RECIPES: ppo_sde, sac, rllib_ppo or apg, not $recipe" >&2; exit 2 ;; esac
done
for seed in "${@:-0 1 2 3 4}"; do
  for seed1 in $seed; do
    for case in ${CASES:-V II}; do
      for recipe in ${RECIPES:-ppo_sde sac rllib_ppo}; do
        name="${TAG}_case${case}_${recipe}_s${seed1}"
        dir="$RUNS/$name"
        if finished "$dir"; then continue; fi
        exec {lock}>"$RUNS/.locks/$name"
        if ! flock -n "$lock"; then exec {lock}>&-; continue; fi  # another copy trains it
        if finished "$dir"; then exec {lock}>&-; continue; fi  # it finished meanwhile
        from=$(continues "$recipe")
        src="$RUNS/${from}_case${case}_${recipe}_s${seed1}"  # what a continuation continues
        if [ -n "$from" ] && [ ! -e "$dir" ]; then
          if ! finished "$src"; then exec {lock}>&-; continue; fi  # its 32k run comes first
          # the copy says its target before it is visible: never a finished 32k run twice
          rm -rf "$dir.copy" && cp -a "$src" "$dir.copy" &&
            python - "$dir.copy/meta.json" "$BUDGET" <<'PY' && mv "$dir.copy" "$dir"
import json, sys
m = json.load(open(sys.argv[1]))
m["steps"] = int(sys.argv[2])
json.dump(m, open(sys.argv[1], "w"), indent=1)
PY
        fi
        case $recipe in
          ppo_sde) args=(ppo --hyperparams agents/hyperparams/ppo_sde.yml) ;;
          sac) args=(sac --hyperparams default) ;;
          rllib_ppo) args=(ppo --library rllib --hyperparams default) ;;
          apg) args=(apg) ;;  # its defaults: 2 pumps, 16-interval windows, lr 3e-3
        esac
        log="$dir.log"
        echo "$(date -u +%FT%TZ) start $name" | tee -a "$log"
        if [ -f "$dir/meta.json" ]; then
          start=$(stat -c %s "$log")  # what this attempt writes: the log past this size
          resume=(--resume "$dir")
          [ "$recipe" = apg ] && resume=(--out "$dir" --resume)  # its --resume is a flag
          micropump train "${args[0]}" "${resume[@]}" --steps "$BUDGET" --json >> "$log" 2>&1
          rc=$?
          if [ $rc -ne 0 ] && tail -c +$((start + 1)) "$log" | grep -q "no intact checkpoint"; then
            if [ -n "$from" ]; then
              stop "$name cannot resume (no intact checkpoint: see $log); a continuation of \
its ${from} run is not started again from step 0. Look at $dir; to continue the ${from} run afresh, \
remove the copy (rm -rf $dir) and run the script again" "$log"
            fi
            # a run cut before its first checkpoint: nothing to continue, start it again
            echo "$(date -u +%FT%TZ) $name: no checkpoint to continue from; started again" \
              >> "$log"
            rm -rf "$dir"
          fi
        elif [ -n "$from" ]; then  # the copy of the run it continues failed: never from scratch
          stop "$name: no meta.json in $dir after the copy of its ${from} run $src; a \
continuation is not trained from step 0" "$log"
        fi
        if [ -z "$from" ] && [ ! -f "$dir/meta.json" ]; then
          micropump train "${args[@]}" --case "$case" --env-kwargs "{\"randomize\": $RANDOMIZE}" \
            --seed "$seed1" --steps "$BUDGET" --out "$dir" --json >> "$log" 2>&1
          rc=$?
        fi
        echo "$(date -u +%FT%TZ) end $name rc=$rc"
        exec {lock}>&-
      done
    done
  done
done
