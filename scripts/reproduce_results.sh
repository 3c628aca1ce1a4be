#!/usr/bin/env bash
# Reproduce docs/results.md: the paper's Tables II and III on the synthetic demo route, lite preset.
#
#   scripts/reproduce_results.sh [WORK_DIR]        (default WORK_DIR: runs/results)
#
# 1. generate the demo route (evpr simulate --preset demo --seed 0);
# 2. train the four lite networks one after the other, each bounded by MINUTES of wall time
#    (set-up and validation included): the cross-modal network (event -> RGB; then its
#    re-ranker stage, about 2 more minutes) and the Table II baselines RGB(camera) -> RGB,
#    RGB(DAVIS APS) -> APS, events -> events (retrieval only: --stage retrieval), same code
#    and seed;
# 3. evaluate them with the paper's protocol (evpr evaluate; K of the re-ranking chosen on val),
#    with sequence matching over 1, 2, 5 and 10 queries; then the cross-modal network again with
#    the temporal-window ensemble of 10/25/50 ms windows (WORK_DIR/eval-windows).
#
# Every stage skips work already done (delete WORK_DIR, or a run directory in it, to redo it).
# Environment: MINUTES (default 10), DEVICE (default auto: CUDA when present), SEED (default 0),
# JOBS (trainings run at once, default 1; with JOBS=2 on a 2-core CPU each training gets one
# thread and the four take 2 x MINUTES of wall time), EVPR (default .venv/bin/evpr). Writes WORK_DIR/eval/{tables.md,results.json,recall_curves.png}
# and WORK_DIR/timings.txt (seconds per stage, machine).
set -euo pipefail
cd "$(dirname "$0")/.."

WORK=${1:-runs/results}
MINUTES=${MINUTES:-10}
DEVICE=${DEVICE:-auto}
SEED=${SEED:-0}
EVPR=${EVPR:-.venv/bin/evpr}
JOBS=${JOBS:-1}
DATA="$WORK/demo-route"
mkdir -p "$WORK"
TIMINGS="$WORK/timings.txt"

stage() {  # stage NAME COMMAND...: run, append "NAME seconds" to the timings file
    local name=$1
    shift
    local t0
    t0=$(date +%s)
    echo "== $name: $*"
    "$@"
    echo "$name $(($(date +%s) - t0)) s, load average at the end: $(cut -d' ' -f1-3 /proc/loadavg)" >>"$TIMINGS"
}

{
    echo "# $(date -u +%Y-%m-%dT%H:%M:%SZ) $(uname -srm)"
    echo "# cpu: $(nproc) x $(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2 | sed 's/^ *//')"
    echo "# torch threads: $(.venv/bin/python -c 'import torch; print(torch.get_num_threads())')"
    echo "# minutes per training: $MINUTES, device: $DEVICE, seed: $SEED, trainings at once: $JOBS"
} >>"$TIMINGS"

stage simulate "$EVPR" simulate --preset demo --seed "$SEED" --out "$DATA"

THREADS=()
if [ "$JOBS" -gt 1 ]; then THREADS=(--threads 1); fi
# run name, query modality, database modality
i=0
for spec in cross_modal:event:rgb rgb:rgb:rgb aps:aps:aps events:event:event; do
    IFS=: read -r name q d <<<"$spec"
    # the Table II baselines are scored by retrieval alone: no re-ranker stage for them
    if [ "$name" = cross_modal ]; then STAGE=all; else STAGE=retrieval; fi
    stage "train_$name" "$EVPR" train --dataset "$DATA" --preset lite --out "$WORK/$name" \
        --query-modality "$q" --database-modality "$d" --max-minutes "$MINUTES" --stage "$STAGE" \
        --seed "$SEED" --device "$DEVICE" --cache-dir "$WORK/cache/$name" "${THREADS[@]}" \
        >"$WORK/train_$name.out" 2>&1 &
    i=$((i + 1))
    if [ $((i % JOBS)) -eq 0 ]; then wait; fi
done
wait
for name in cross_modal rgb aps events; do
    test -f "$WORK/$name/best.pt" || { echo "training $name failed: see $WORK/train_$name.out"; exit 1; }
done

stage evaluate "$EVPR" evaluate --dataset "$DATA" --out "$WORK/eval" --device "$DEVICE" \
    --cross-modal "$WORK/cross_modal/best.pt" --rgb "$WORK/rgb/best.pt" \
    --aps "$WORK/aps/best.pt" --events "$WORK/events/best.pt" --sequence 1,2,5,10
# the temporal-window ensemble, alone and under sequence matching (docs/sequences.md)
stage evaluate_windows "$EVPR" evaluate --dataset "$DATA" --out "$WORK/eval-windows" \
    --device "$DEVICE" --cross-modal "$WORK/cross_modal/best.pt" --windows 10,25,50 \
    --sequence 1,2,5,10

echo "tables: $WORK/eval/tables.md, $WORK/eval-windows/tables.md; timings: $TIMINGS"
