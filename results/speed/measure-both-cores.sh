#!/usr/bin/env bash
# One training run on both cores: the measurements behind docs/cpu-speed.md's "Two cores" and
# the README's presets table. Needs an idle 2-core machine (pause background runs first).
# Run from the repository root:   bash results/speed/measure-both-cores.sh   (about 25 minutes)
# Writes results/speed/idle2-*.txt and the full quick run's record in results/speed/quick-idle2/.
# PART=bench runs items 1-3 only, PART=full item 4 only.
set -euo pipefail
cd "$(dirname "$0")/../.."
. .venv/bin/activate
out=results/speed
echo "load average before: $(cut -d' ' -f1-3 /proc/loadavg); cpus: $(nproc); commit $(git rev-parse --short HEAD)"

part=${PART:-all}
if [[ $part != full ]]; then
# 1. the quick update with its twin critics side by side, held to one CPU and free (5 rounds)
python results/speed/pair_update.py --json "$out/idle2-pair-update.json" > /dev/null
# 2. paco bench's train case at the quick size: the short run pinned to one CPU and free on
#    both, in turn and with overlap_collection, alternated over 3 rounds; with the envs in
#    this process (sync) and in one child process (worker)
for strategy in sync worker; do
    paco bench --case train --size quick --repeats 3 --no-tensorboard \
        --vector-strategy "$strategy" | tee "$out/idle2-bench-train-$strategy.txt"
done
# 2b. two short quick runs at once (no core spare): in turn with sync envs against overlapped
#     with the worker
python results/speed/two_runs_at_once.py --json "$out/idle2-two-runs-at-once.json" > /dev/null
# 3. the paper size, one round: its throughput and the projected 20M-step run
paco bench --case train --size paper --repeats 1 --no-tensorboard | tee "$out/idle2-bench-train-paper.txt"
fi
if [[ $part != bench ]]; then
# 4. the quick preset's full run as a user runs it (progress bar and TensorBoard on; the bar
#    goes to stderr, which is not kept)
run=checkpoints/quick-idle2-run
rm -rf "$run"
mkdir -p "$out/quick-idle2"
{ echo "\$ paco train --preset quick --run-dir $run"; echo; } > "$out/quick-idle2/output.txt"
/usr/bin/time -o "$out/quick-idle2/time.txt" -f "wall %e s, user %U s, system %S s, %P CPU, peak %M KiB" \
    paco train --preset quick --run-dir "$run" 2> /dev/null >> "$out/quick-idle2/output.txt"
cp "$run/config.json" "$run/metrics.csv" "$out/quick-idle2/"
fi
echo "load average after: $(cut -d' ' -f1-3 /proc/loadavg)"
