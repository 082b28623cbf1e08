#!/usr/bin/env bash
# The adaptation experiment of docs/adaptation.md: 6 synthetic target scenes (target-A, B, C,
# twice each), FRAMES frames each, labelled once by the source model through the pipeline (every
# EVERY-th frame rendered and refined: 150 labelled frames per scene with the defaults, 120 of
# them before the validation part), then adapted in the runs below. Every run scores the
# unadapted model too ("no adaptation").
#   independent (the thesis code's protocol: each scene from the source model, no replay; the
#     network kept half-way between the source and the trained weights, --merge 0.5, and the
#     trained weights scored beside it): refined labels with batch norm per domain (and, from
#     the same training, adapted in one set) or frozen; pseudo-labels; refined with source
#     frames replayed 1:1 (--mix 1, from a pool of a quarter of the source training frames);
#     only batch norm trained, per domain (--train-params bn, trained weights kept), refined
#     or pseudo-labels
#   sequential (scene after scene with replay of earlier scenes and 10% of the source set):
#     refined labels with batch norm per domain or adapted in one set; pseudo-labels
# RUNS="name ..." runs only those (see ALL below); the report takes every finished run.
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
# name|flags|label in the table. The independent BN-per-domain run also scores the source with
# the adapted statistics: the same training as --bn adapt, so that run is not repeated.
ALL=(
    "independent_refined|--mode independent --labels refined --bn domain|independent, refined, BN per domain, merged 0.5"
    "independent_pseudo|--mode independent --labels pseudo --bn domain|independent, pseudo, BN per domain, merged 0.5"
    "independent_refined_source_replay|--mode independent --labels refined --bn domain --mix 1 --source-fraction 0.25|independent + source replay 1:1 (a quarter of the source frames), refined, BN per domain, merged 0.5"
    "sequential_refined|--mode sequential --labels refined --bn domain|sequential + replay, refined, BN per domain"
    "independent_refined_bn_frozen|--mode independent --labels refined --bn frozen|independent, refined, BN frozen, merged 0.5"
    "sequential_refined_bn_adapt|--mode sequential --labels refined --bn adapt|sequential + replay, refined, BN adapted"
    "sequential_pseudo|--mode sequential --labels pseudo --bn domain|sequential + replay, pseudo, BN per domain"
    "independent_refined_bn_only|--mode independent --labels refined --bn domain --train-params bn|independent, refined, only BN trained, per domain"
    "independent_pseudo_bn_only|--mode independent --labels pseudo --bn domain --train-params bn|independent, pseudo, only BN trained, per domain"
)
RUNS=${RUNS:-all}  # e.g. RUNS="independent_refined independent_pseudo"
DONE=()
NAMES=()
for entry in "${ALL[@]}"; do
    IFS='|' read -r name flags label <<<"$entry"
    if [ "$RUNS" = all ] || [[ " $RUNS " == *" $name "* ]]; then
        # shellcheck disable=SC2086
        run "$name" $flags
    fi
    if [ -f "$OUT/$name/adapt.json" ]; then
        DONE+=("$OUT/$name")
        NAMES+=("$label")
    fi
done
"$MAPSAM" adapt-report "${DONE[@]}" --names "${NAMES[@]}" --out "$OUT/report"
