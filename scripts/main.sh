#!/usr/bin/env bash
# The main job on a fresh machine: set up, generate a small synthetic target set, run the whole
# pipeline with the committed source model and the thesis' default preset, adapt the model to
# each scene on the labels it made (the default recipe), write the report with both.
# Re-running reuses everything already computed (the run and adapt folders are caches).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
OUT=${MAPSAM_DEMO_DIR:-runs/demo}
MAPSAM=.venv/bin/mapsam
CKPT=models/source_efficientnet_lite0.pt
[ -f "$CKPT" ] || { echo "main.sh: $CKPT missing (see models/README.md)" >&2; exit 1; }
for domain in target-A target-B; do
    scene="$OUT/data/${domain}_0000"
    [ -f "$scene/recipe.json" ] || "$MAPSAM" generate "$OUT/data" --domain "$domain" --scenes 1 \
        --frames 90 --seed 7 --preview
done
"$MAPSAM" info "$OUT/data/target-A_0000"
"$MAPSAM" run "$OUT"/data/target-A_0000 "$OUT"/data/target-B_0000 --checkpoint "$CKPT" \
    --strategy calc --preset erd+nWm+Ns --every 3 --out "$OUT/run"
"$MAPSAM" adapt "$OUT"/data/target-A_0000 "$OUT"/data/target-B_0000 --checkpoint "$CKPT" \
    --labels-from "$OUT/run" --out "$OUT/adapt"
"$MAPSAM" report "$OUT/run" --adapt "$OUT/adapt"
echo "Done. Open $OUT/run/report.html (summary: $OUT/run/report.md)."
