#!/usr/bin/env bash
# The speed measurements that need an idle 2-core machine (pause the benchmark runs first).
# Run from the repository root:   bash results/speed/measure.sh          (about 20 minutes)
#                                 FULL=1 bash results/speed/measure.sh   (+ two full quick runs, ~35 min more)
# Writes results/speed/idle-*.{json,txt}; the JSON files and bench tables record the 1-min load
# average, and a number taken at a load average above about 0.5 is not an idle measurement.
set -euo pipefail
cd "$(dirname "$0")/../.."
. .venv/bin/activate
out=results/speed
scratch=$(mktemp -d)   # run folders and py-spy files, not kept
echo "load average before: $(cut -d' ' -f1-3 /proc/loadavg); cpus: $(nproc)"

# 1. the update alone: profile (compute vs overhead), 1 vs 2 intra-op threads at quick and paper
#    size, env step in a worker thread beside the update; then the short quick run pinned to
#    one CPU and free, as shipped / overlap_collection / 2 update threads / both (3 rounds)
python results/speed/profile_update.py profile threads overlap short_runs --repeats 10 --rounds 3 \
    --json "$out/idle-profile.json"

# 1b. the same threads and short runs with OpenMP's workers spinning between parallel regions
#    instead of sleeping (paco's PASSIVE default exists for busy machines; on idle cores a
#    spinning second thread may start each small op sooner)
OMP_WAIT_POLICY=ACTIVE python results/speed/profile_update.py threads short_runs --repeats 10 \
    --rounds 2 --json "$out/idle-profile-active.json"

# 2. paco bench's train case: env steps/s and cores busy pinned to one core and on both, side by
#    side, without and with overlap_collection (the numbers the issue's 1.4x goal is about)
paco bench --case train --size quick --repeats 3 --no-tensorboard | tee "$out/idle-bench-train.txt"
# 2b. the same with async envs: overlap_collection then steps them in their own processes
#    (no GIL shared with the update) instead of a worker thread
paco bench --case train --size quick --repeats 3 --no-tensorboard --vector-strategy async \
    | tee "$out/idle-bench-train-async.txt"

# 2c. optional (where py-spy is installed: pip install py-spy): where a short quick run's loop
#    spends its samples, and in each phase the share with the GIL held (what a worker thread
#    stepping the envs has to share with the update)
if command -v py-spy > /dev/null; then
    for mode in all gil; do
        flag=(); [[ $mode == gil ]] && flag=(--gil)
        rm -rf "$scratch"/paco-spy-$mode
        py-spy record -r 250 "${flag[@]}" --format raw -o "$scratch/paco-spy-$mode.txt" -- \
            paco train --preset quick --steps 7500 --set exploration_steps=500 --eval-every 7500 \
            --set eval_episodes=1 --seed 0 --no-progress --no-tensorboard --run-dir "$scratch"/paco-spy-$mode
    done
    python results/speed/spy_shares.py "$scratch"/paco-spy-all.txt "$scratch"/paco-spy-gil.txt \
        | tee "$out/idle-pyspy-shares.json"
fi

# 3. optional: the quick preset's full run (issue: at most 10 minutes idle), as shipped and with
#    overlap_collection; the run's own wall time and its last interval's phase seconds
if [[ "${FULL:-0}" == 1 ]]; then
    for side in shipped overlap; do
        set_flag=()
        [[ $side == overlap ]] && set_flag=(--set overlap_collection=true)
        run="$scratch"/paco-idle-quick-$side
        rm -rf "$run"
        start=$(date +%s)
        paco train --preset quick --seed 0 --no-progress --no-tensorboard "${set_flag[@]}" \
            --run-dir "$run" > "$out/idle-full-$side.txt" 2>&1
        echo "$side: full quick run $(( $(date +%s) - start )) s wall" | tee -a "$out/idle-full-$side.txt"
        { head -n 1 "$run/metrics.csv"; tail -n 1 "$run/metrics.csv"; } >> "$out/idle-full-$side.txt"
    done
fi
echo "load average after: $(cut -d' ' -f1-3 /proc/loadavg)"
