#!/usr/bin/env bash
# Rebuild evpr/pretrained/lite-synthetic.pt: the initial weights of `evpr train --init pretrained`
# (and of `make demo`), lite's two branches trained on a long simulated route whose seed is none
# of the routes the project evaluates on (0: the demo route; 1, 2: the unseen-route checks).
#
#   scripts/pretrain_lite.sh [WORK_DIR]        (default WORK_DIR: runs/pretrain)
#
# 1. evpr simulate --preset demo --seed $SEED --places $PLACES: 6 traverses (daytime ... night);
#    640 places give 476 train places, 2.7 times the demo route's 174;
# 2. evpr train --preset lite --max-minutes $MINUTES: the retrieval stage, then the re-ranker
#    stage on its shortlists (30 epochs, about 6 minutes);
# 3. the retrieval stage's network (retrieval.pt; lite: the last validation) and the re-ranker
#    stage's heads and MLP (best.pt) -> the slim float16 init file, with its provenance
#    (seeds, places, steps, minutes, val Recall@1, the re-ranker's val gain, commit) inside it.
#
# Environment: SEED (default 100), PLACES (640), MINUTES (20), STEPS (unset: a step budget,
# `--max-steps`, instead of the time budget, so that a busy machine trains the same network;
# the shipped file's provenance gives its steps), DEVICE (auto), EVPR (.venv/bin/evpr),
# RANDOMISE (none: `evpr simulate --randomise`; sensors draws the DVS and the cameras once for
# the route: one other sensor, not a family; fleet a DVS per traverse; city the streets and
# materials per district and the light per traverse; docs/simulator.md), OUT (evpr/pretrained/
# lite-synthetic.pt: where the init file is written), INIT (unset: random weights; an init file
# or 'pretrained' to continue from: `evpr train --init`; the new file's provenance then holds
# the init's own, and the route seeds of both).
# About 10 minutes of simulation, MINUTES of retrieval training and 6 of the re-ranker on 2 CPU
# cores. Every stage skips work already done (delete WORK_DIR to redo it); the init file is
# written atomically.
set -euo pipefail
cd "$(dirname "$0")/.."

WORK=${1:-runs/pretrain}
SEED=${SEED:-100}
PLACES=${PLACES:-640}
MINUTES=${MINUTES:-20}
DEVICE=${DEVICE:-auto}
EVPR=${EVPR:-.venv/bin/evpr}
PY=$(dirname "$EVPR")/python
OUT=${OUT:-evpr/pretrained/lite-synthetic.pt}
RANDOMISE=${RANDOMISE:-none}
INIT=${INIT:-}
INIT_ARGS=()
if [ -n "$INIT" ]; then
    INIT_ARGS=(--init "$INIT")
    # its provenance goes into the new file: refuse one without it before any work is done
    "$PY" - "$INIT" <<'EOF'
import sys

from evpr.core.errors import EvprError
from evpr.learning.model.init_weights import init_source_of

try:
    init_source_of(sys.argv[1])
except EvprError as exc:
    sys.exit(f"INIT={sys.argv[1]}: {exc}")
EOF
fi
BUDGET=(--max-minutes "$MINUTES")
if [ -n "${STEPS:-}" ]; then BUDGET=(--max-steps "$STEPS"); fi
case " 0 1 2 " in *" $SEED "*)
    echo "SEED=$SEED is a route the project evaluates on: pick another" >&2
    exit 2
    ;;
esac

DATA="$WORK/route-$SEED-$RANDOMISE"
RUN="$WORK/run"
test -f "$DATA/dataset.json" ||
    "$EVPR" simulate --preset demo --seed "$SEED" --places "$PLACES" --randomise "$RANDOMISE" \
        --out "$DATA"
"$EVPR" train --dataset "$DATA" --preset lite "${BUDGET[@]}" "${INIT_ARGS[@]}" \
    --out "$RUN" --device "$DEVICE" --cache-dir "$WORK/cache"

COMMIT=$(git rev-parse --short HEAD 2>/dev/null || echo unknown)
"$PY" - "$RUN" "$OUT" "$SEED" "$PLACES" "$COMMIT" "$RANDOMISE" "$INIT" <<'EOF'
import json, sys
from pathlib import Path

from evpr.learning.model.init_weights import init_source_of, write_init

run, out, seed, places, commit = Path(sys.argv[1]), sys.argv[2], int(sys.argv[3]), int(sys.argv[4]), sys.argv[5]
randomise, init = sys.argv[6], sys.argv[7]
done = json.loads((run / "done.json").read_text())
last = json.loads((run / "metrics.jsonl").read_text().splitlines()[-1])
rerank = json.loads((run / "rerank" / "done.json").read_text())
source = {
    "route_seeds": [seed],
    "places": places,
    "steps": done["steps"],
    "minutes": round(done["minutes"], 1),
    "val_r1": round(float(last["mean_r1"]), 3),
    "reranker": {
        "epochs": rerank["epochs"],
        "minutes": round(rerank["minutes"], 1),
        "val_gain": round(float(rerank["rerank_gain"]), 3),
    },
    "commit": commit,
    "randomise": randomise,
    "built_by": "scripts/pretrain_lite.sh",
}
if init:  # continued from other weights: their provenance, and their routes, go with it
    init_source = init_source_of(init)
    source["init"] = init_source
    source["route_seeds"] = sorted({seed, *init_source["route_seeds"]})
path = write_init(run / "retrieval.pt", out, source, reranker=run / "best.pt")
print(path, json.dumps(source))
EOF
