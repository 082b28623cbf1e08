#!/usr/bin/env bash
# The adaptation experiment of docs/adaptation.md: synthetic target scenes (target-A, B, C,
# SETS times each; seed SEED), FRAMES frames each, labelled once by the source model through the
# pipeline (every EVERY-th frame rendered and refined: 150 labelled frames per scene with the
# defaults, 120 of them before the validation part), then adapted in the runs below, each a
# named recipe of `mapsam adapt` (and flags over it). Every run scores the unadapted model too
# ("no adaptation").
#   bn-domain (the default recipe): each scene from the source model, only batch norm trained
#     and kept per domain; refined or pseudo-labels; with a relabelling round (--rounds 2, the
#     second round labelled here by the adapted network)
#   head-domain: the same with the decoder head per domain too; refined or pseudo-labels
#   thesis (the thesis code's protocol: every weight trained, kept half-way): refined labels
#     with batch norm per domain (and, from the same training, adapted in one set) or frozen;
#     pseudo-labels; refined with source frames replayed 1:1
#   sequential-replay (scene after scene with replay of earlier scenes and 10% of the source
#     set): refined labels with batch norm per domain or adapted in one set; pseudo-labels
# RUNS="name ..." runs only those (see ALL below); the report takes every finished run.
# Replay and the source score need the source training and validation scenes the checkpoint
# was trained on (SOURCE_TRAIN, SOURCE_VAL; runs without replay go on without them, and their
# source network is the checkpoint's, bit for bit). Re-running resumes every step.
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${OUT:-runs/adapt}
FRAMES=${FRAMES:-300}
EVERY=${EVERY:-2}
SEED=${SEED:-2027}
SETS=${SETS:-2}
SOURCE_TRAIN=${SOURCE_TRAIN:-data/source_train}
SOURCE_VAL=${SOURCE_VAL:-data/source_val}
MAPSAM=.venv/bin/mapsam
CKPT=${CKPT:-models/source_efficientnet_lite0.pt}
last=$(printf '%04d' $((SETS - 1)))
for domain in target-A target-B target-C; do
    [ -f "$OUT/data/${domain}_$last/recipe.json" ] || "$MAPSAM" generate "$OUT/data" \
        --domain "$domain" --scenes "$SETS" --frames "$FRAMES" --seed "$SEED" --overwrite
done
SCENES=()
for ((k = 0; k < SETS; k++)); do
    for domain in target-A target-B target-C; do SCENES+=("$OUT/data/${domain}_$(printf '%04d' $k)"); done
done
"$MAPSAM" run "${SCENES[@]}" --checkpoint "$CKPT" --every "$EVERY" --out "$OUT/labels"
sources=()
[ -d "$SOURCE_TRAIN" ] && sources+=(--source-scenes "$SOURCE_TRAIN"/source_*)
[ -d "$SOURCE_VAL" ] && sources+=(--source-val "$SOURCE_VAL"/source_*)
common=(--checkpoint "$CKPT" --labels-from "$OUT/labels" "${sources[@]}" "$@")
run() {  # NAME FLAGS...
    local name=$1
    shift
    "$MAPSAM" adapt "${SCENES[@]}" "${common[@]}" "$@" --out "$OUT/$name"
}
# name|flags|label in the table. The thesis run with BN per domain also scores the source with
# the adapted statistics: the same training as --bn adapt, so that run is not repeated.
ALL=(
    "independent_refined_bn_only|--recipe bn-domain --labels refined|bn-domain: only BN trained, per domain, refined"
    "independent_pseudo_bn_only|--recipe bn-domain --labels pseudo|bn-domain, pseudo"
    "independent_refined_bn_only_rounds2|--recipe bn-domain --labels refined --rounds 2|bn-domain, refined, 2 rounds"
    "independent_refined_head|--recipe head-domain --labels refined|head-domain: BN and decoder head per domain, refined"
    "independent_pseudo_head|--recipe head-domain --labels pseudo|head-domain, pseudo"
    "independent_refined|--recipe thesis --labels refined|thesis: all weights, BN per domain, merged 0.5, refined"
    "independent_pseudo|--recipe thesis --labels pseudo|thesis, pseudo"
    "independent_refined_source_replay|--recipe thesis --labels refined --mix 1 --source-fraction 0.25|thesis + source replay 1:1 (a quarter of the source frames), refined"
    "independent_refined_bn_frozen|--recipe thesis --labels refined --bn frozen|thesis, BN frozen, refined"
    "sequential_refined|--recipe sequential-replay --labels refined|sequential + replay, refined, BN per domain"
    "sequential_refined_bn_adapt|--recipe sequential-replay --labels refined --bn adapt|sequential + replay, refined, BN adapted"
    "sequential_pseudo|--recipe sequential-replay --labels pseudo|sequential + replay, pseudo, BN per domain"
)
RUNS=${RUNS:-all}  # e.g. RUNS="independent_refined_bn_only independent_refined_head"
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
