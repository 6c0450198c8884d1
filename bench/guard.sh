#!/bin/bash
# Run a benchmark with every other process of the machine kept at nice 19, scheduling groups included.
#
#     bash bench/guard.sh COMMAND [ARG ...]
#
# Why: with sched_autogroup on (/proc/sys/kernel/sched_autogroup_enabled = 1, Debian's default) each
# terminal session is its own scheduling group, and `nice` ranks processes only inside their group: a
# nice-19 evaluation in another session still takes an equal share of the cores from the benchmark.
# This writes 19 into /proc/PID/autogroup of every other Python/Chromium/pytest/node process every 2 s
# while COMMAND runs (needs the right to renice them: root, or the same user). It leaves the
# benchmark's own group, and so COMMAND and its children, at nice 0.
#
# Guarded runs take turns (a lock in /tmp): two at once would each lower the other and both measure
# noise. On exit every process it lowered gets its own nice values back.
set -u
lock=${SCANMAP_GUARD_LOCK:-/tmp/scanmap-bench-guard.lock}
exec 9>"$lock"
if ! flock -n 9; then
  echo "guard.sh: another guarded benchmark runs; waiting for it" >&2
  flock 9
fi
saved=$(mktemp)
restore() {
  while read -r p nice gnice; do
    [ -d /proc/$p ] || continue
    renice -n "$nice" -p "$p" >/dev/null 2>&1
    echo "$gnice" > /proc/$p/autogroup 2>/dev/null
  done < "$saved"
  rm -f "$saved"
}
trap restore EXIT
"$@" 9>&- &
root=$!
mine=$(cut -d' ' -f1 /proc/$root/autogroup 2>/dev/null)
(
  while kill -0 $root 2>/dev/null; do
    for p in $(pgrep -f 'python|chromium|pytest|node'); do
      g=$(cut -d' ' -f1 /proc/$p/autogroup 2>/dev/null) || continue
      if [ -n "$g" ] && [ "$g" != "$mine" ]; then
        if ! grep -q "^$p " "$saved"; then
          echo "$p $(ps -o ni= -p $p | tr -d ' ') $(cut -d' ' -f3 /proc/$p/autogroup)" >> "$saved"
        fi
        renice -n 19 -p $p >/dev/null 2>&1
        echo 19 > /proc/$p/autogroup 2>/dev/null
      fi
    done
    sleep 2
  done
) 9>&- &
wait $root
rc=$?
wait
exit $rc
