#!/usr/bin/env bash
# The adaptation experiment of docs/adaptation.md: 6 synthetic target scenes (target-A, B, C,
# twice each), FRAMES frames each, labelled once by the source model through the pipeline (every
# EVERY-th frame rendered and refined: >= 150 training frames per scene with the defaults), then
# adapted in the runs below. Every run scores the unadapted model too ("no adaptation").
#   independent (the thesis code's protocol: each scene from the source model, no replay):
#     refined labels with batch norm per domain, adapted in one set, or frozen; pseudo-labels
#   sequential (scene after scene with replay of earlier scenes and 10% of the source set):
#     refined labels with batch norm per domain, adapted in one set; pseudo-labels
# Needs the source training and validation scenes the checkpoint was trained on, for replay
# and for scoring the source (SOURCE_TRAIN, SOURCE_VAL). Re-running resumes every step.
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${OUT:-runs/adapt}
FRAMES=${FRAMES:-300}
EVERY=${EVERY:-2}
SOURCE_TRAIN=${SOURCE_TRAIN:-data/source_train}
SOURCE_VAL=${SOURCE_VAL:-data/source_val}
MAPSAM=.venv/bin/mapsam
CKPT=${CKPT:-models/source_efficientnet_lite0.pt}
for domain in target-A target-B target-C; do
    [ -f "$OUT/data/${domain}_0001/recipe.json" ] || "$MAPSAM" generate "$OUT/data" \
        --domain "$domain" --scenes 2 --frames "$FRAMES" --seed 2027 --overwrite
done
SCENES=()
for k in 0000 0001; do
    for domain in target-A target-B target-C; do SCENES+=("$OUT/data/${domain}_$k"); done
done
"$MAPSAM" run "${SCENES[@]}" --checkpoint "$CKPT" --every "$EVERY" --out "$OUT/labels"
common=(--checkpoint "$CKPT" --labels-from "$OUT/labels"
        --source-scenes "$SOURCE_TRAIN"/source_* --source-val "$SOURCE_VAL"/source_* "$@")
run() {  # NAME FLAGS...
    local name=$1
    shift
    "$MAPSAM" adapt "${SCENES[@]}" "${common[@]}" "$@" --out "$OUT/$name"
}
run independent_refined --mode independent --labels refined --bn domain
run independent_refined_bn_adapt --mode independent --labels refined --bn adapt
run independent_refined_bn_frozen --mode independent --labels refined --bn frozen
run independent_pseudo --mode independent --labels pseudo --bn domain
run sequential_refined --mode sequential --labels refined --bn domain
run sequential_refined_bn_adapt --mode sequential --labels refined --bn adapt
run sequential_pseudo --mode sequential --labels pseudo --bn domain
RUNS=(independent_refined independent_refined_bn_adapt independent_refined_bn_frozen
      independent_pseudo sequential_refined sequential_refined_bn_adapt sequential_pseudo)
"$MAPSAM" adapt-report "${RUNS[@]/#/$OUT/}" \
    --names "independent, refined, BN per domain" "independent, refined, BN adapted" \
    "independent, refined, BN frozen" "independent, pseudo, BN per domain" \
    "sequential + replay, refined, BN per domain" "sequential + replay, refined, BN adapted" \
    "sequential + replay, pseudo, BN per domain" --out "$OUT/report"
