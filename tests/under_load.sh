#!/usr/bin/env bash
# make test beside CPU burners: BURNERS busy loops at normal priority (default twice the cores) for the whole
# suite, RUNS times (default 3). Each run prints make test's exit code, its time and the load beside it;
# the script exits non-zero when any run failed. The burners die with the script (trap), whatever stops it.
#   make test-loaded [BURNERS=4] [RUNS=3]
set -u
cores=$(nproc 2>/dev/null || echo 1)
burners=${BURNERS:-$((2 * cores))}
runs=${RUNS:-3}
make=${MAKE:-make}
pids=() suite=
stop_burners() { [ ${#pids[@]} -gt 0 ] && kill "${pids[@]}" 2>/dev/null; wait "${pids[@]}" 2>/dev/null; pids=(); }
trap stop_burners EXIT
trap '[ -n "$suite" ] && kill -- "-$suite" 2>/dev/null; exit 130' INT TERM    # the whole suite too, at once
failed=0
for i in $(seq 1 "$runs"); do
  for _ in $(seq 1 "$burners"); do (while :; do :; done) & pids+=($!); done
  sleep 5
  echo "== run $i/$runs: make test beside $burners burners on $cores cores (load $(cut -d' ' -f1-3 /proc/loadavg))"
  t0=$(date +%s)
  setsid $make -s test & suite=$!   # its own process group, in the background: a signal stops it at once
  wait "$suite"; rc=$? suite=
  echo "== run $i/$runs: rc $rc in $(( $(date +%s) - t0 )) s (load $(cut -d' ' -f1-3 /proc/loadavg))"
  stop_burners
  [ "$rc" -eq 0 ] || failed=1
done
exit "$failed"
