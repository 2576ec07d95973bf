#!/bin/bash
# CPU ticks (utime, stime) of every process whose command line names sbev or python (the tracking
# workers are spawned as python -c ...), once a second, for docs/experiments.md's service section:
# ./cpu_sample.sh > samples.log during a benchmark
while true; do
  t=$(date +%s.%N)
  for p in $(pgrep -f 'python|sbev'); do
    [ -r /proc/$p/stat ] || continue
    cmd=$(tr '\0' ' ' < /proc/$p/cmdline | cut -c1-90)
    read -r u s <<< "$(awk '{print $14, $15}' /proc/$p/stat)"
    echo "$t $p $u $s $cmd"
  done
  sleep 1
done
