#!/usr/bin/env bash
# The continual-adaptation experiment of docs/adaptation.md: 6 synthetic target scenes in
# sequence (target-A, B, C, A, B, C), labelled once by the source model through the pipeline
# (every 3rd frame rendered and refined), then adapted on refined labels with replay, on
# pseudo-labels with replay, on refined labels without replay, with replay holding 30% or 50%
# of the source set instead of 10%, and with batch-norm statistics frozen (lr 1e-5 and 1e-4).
# Needs the source training and validation scenes of models/README.md for replay and forgetting
# (SOURCE_TRAIN, SOURCE_VAL). Re-running resumes every step.
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${OUT:-runs/adapt}
SOURCE_TRAIN=${SOURCE_TRAIN:-data/source_train100}
SOURCE_VAL=${SOURCE_VAL:-data/source_val}
MAPSAM=.venv/bin/mapsam
CKPT=${CKPT:-models/source_efficientnet_lite0.pt}
for domain in target-A target-B target-C; do
    [ -f "$OUT/data/${domain}_0001/recipe.json" ] || "$MAPSAM" generate "$OUT/data" \
        --domain "$domain" --scenes 2 --frames 90 --seed 2026
done
SCENES=()
for k in 0000 0001; do
    for domain in target-A target-B target-C; do SCENES+=("$OUT/data/${domain}_$k"); done
done
"$MAPSAM" run "${SCENES[@]}" --checkpoint "$CKPT" --every 3 --out "$OUT/labels"
common=(--checkpoint "$CKPT" --labels-from "$OUT/labels"
        --source-scenes "$SOURCE_TRAIN"/source_* --source-val "$SOURCE_VAL"/source_* "$@")
"$MAPSAM" adapt "${SCENES[@]}" "${common[@]}" --labels refined --out "$OUT/refined"
"$MAPSAM" adapt "${SCENES[@]}" "${common[@]}" --labels pseudo --out "$OUT/pseudo"
"$MAPSAM" adapt "${SCENES[@]}" "${common[@]}" --labels refined --mix 0 --source-fraction 0 \
    --out "$OUT/refined_no_replay"
"$MAPSAM" adapt "${SCENES[@]}" "${common[@]}" --labels refined --source-fraction 0.3 \
    --out "$OUT/refined_source30"
"$MAPSAM" adapt "${SCENES[@]}" "${common[@]}" --labels refined --source-fraction 0.5 \
    --out "$OUT/refined_source50"
"$MAPSAM" adapt "${SCENES[@]}" "${common[@]}" --labels refined --freeze-bn --out "$OUT/refined_bn"
"$MAPSAM" adapt "${SCENES[@]}" "${common[@]}" --labels refined --freeze-bn --lr 1e-4 \
    --out "$OUT/refined_bn_lr4"
RUNS=(refined pseudo refined_no_replay refined_source30 refined_source50 refined_bn refined_bn_lr4)
"$MAPSAM" adapt-report "${RUNS[@]/#/$OUT/}" \
    --names "refined + replay" "pseudo + replay" "refined, no replay" \
    "refined + replay, 30% source" "refined + replay, 50% source" "refined + replay, frozen BN" \
    "refined + replay, frozen BN, lr 1e-4" --out "$OUT/report"
