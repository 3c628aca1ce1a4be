#!/usr/bin/env bash
# Rebuild evpr/pretrained/lite-synthetic.pt as shipped since 2026-12-22 (issue #34): lite
# pretrained on the plain route of seed 100, then continued on a `city` route of the same seed
# (the streets, facades' colours, heights and trees drawn per district, the sun, weather and
# city lights per traverse; docs/simulator.md), so that the weights have seen many looks.
#
#   scripts/pretrain_lite_city.sh [WORK_DIR]        (default WORK_DIR: runs/pretrain-city)
#
# 1. scripts/pretrain_lite.sh on the plain route: SEED=100 STEPS=2101 (the base; the file
#    shipped before, whose provenance this one carries under `init`, was built so);
# 2. scripts/pretrain_lite.sh on the city route: RANDOMISE=city STEPS=700 INIT=<the base>, at
#    `--init`'s fine-tuning rate, then its re-ranker stage -> OUT.
# Environment: OUT (evpr/pretrained/lite-synthetic.pt), BASE (unset: build the base in step 1;
# an init file: continue from it instead, e.g. BASE=pretrained for the file shipped now),
# CITY_STEPS (700), DEVICE, EVPR as in pretrain_lite.sh. About 25 minutes of simulation, 25 of
# training and 15 of the two re-ranker stages on 2 CPU cores.
set -euo pipefail
cd "$(dirname "$0")/.."

WORK=${1:-runs/pretrain-city}
OUT=${OUT:-evpr/pretrained/lite-synthetic.pt}
CITY_STEPS=${CITY_STEPS:-700}
BASE=${BASE:-}
if [ -z "$BASE" ]; then
    BASE="$WORK/base.pt"
    test -f "$BASE" || SEED=100 STEPS=2101 RANDOMISE=none OUT="$BASE" \
        bash scripts/pretrain_lite.sh "$WORK/base"
fi
SEED=100 STEPS="$CITY_STEPS" RANDOMISE=city INIT="$BASE" OUT="$OUT" \
    bash scripts/pretrain_lite.sh "$WORK/city"
