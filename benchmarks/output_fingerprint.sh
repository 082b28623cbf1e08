#!/usr/bin/env bash
# Fingerprint of a fixed small `mapsam run` and `mapsam adapt`: one line per output file with
# its sha256 (JSON records and checkpoints' metadata without timings, ids, dates and cache
# keys, which depend on file times; checkpoints by their tensors). Run it before and
# after a change that must not alter outputs and diff the two listings:
#   bash benchmarks/output_fingerprint.sh /tmp/fp_before > before.txt
#   (change)  bash benchmarks/output_fingerprint.sh /tmp/fp_after > after.txt; diff before.txt after.txt
# Two frames of every step are refined at 160x120 so that it takes a few minutes on 2 cores.
set -euo pipefail
cd "$(dirname "$0")/.."
WORK=${1:?usage: output_fingerprint.sh WORK_DIR}
MAPSAM=${MAPSAM:-.venv/bin/mapsam}
PY=${PY:-.venv/bin/python}
CKPT=${CKPT:-models/source_efficientnet_lite0.pt}
export MAPSAM_PROGRESS=none
if [ -z "${HASH_ONLY:-}" ]; then  # HASH_ONLY=1: list an earlier run's outputs again
rm -rf "$WORK"
"$MAPSAM" generate "$WORK/data" --domain target-A --scenes 1 --frames 16 --seed 77 \
    --color-size 160x120 --depth-size 160x120 --no-preview >/dev/null
"$MAPSAM" run "$WORK/data/target-A_0000" --checkpoint "$CKPT" --size 160x120 --every 4 \
    --out "$WORK/run" >/dev/null
"$MAPSAM" adapt "$WORK/data/target-A_0000" --checkpoint "$CKPT" --labels-from "$WORK/run" \
    --size 160x120 --epochs 1 --batch-size 2 --source-val "$WORK/data/target-A_0000" \
    --out "$WORK/adapt" >/dev/null
fi
"$PY" - "$WORK" <<'PY'
import hashlib, json, pathlib, sys

import torch

VOLATILE = {"timings", "created", "id", "key", "keys", "params", "ms", "ms_per_frame", "stat",
            "embedding_cache",
            "totals"}

def scrub(value):
    if isinstance(value, dict):
        return {k: scrub(v) for k, v in value.items() if k not in VOLATILE and "second" not in k}
    if isinstance(value, list):
        return [scrub(v) for v in value]
    if isinstance(value, str):
        return value.replace(sys.argv[1], "WORK")
    if isinstance(value, torch.Tensor):
        return hashlib.sha256(value.contiguous().numpy().tobytes()).hexdigest()
    return value

root = pathlib.Path(sys.argv[1])
for path in sorted(p for p in root.rglob("*") if p.is_file()):
    data = path.read_bytes()
    if path.name == ".mapsam-hashes.json" or path.suffix in (".md", ".log", ".txt"):
        continue  # a cache of file times, or prose with timings
    if path.suffix == ".json":
        data = json.dumps(scrub(json.loads(data)), sort_keys=True).encode()
    elif path.suffix == ".pt":
        data = json.dumps(scrub(torch.load(path, map_location="cpu", weights_only=False)),
                          sort_keys=True, default=str).encode()
    print(hashlib.sha256(data).hexdigest()[:16], path.relative_to(root))
PY
