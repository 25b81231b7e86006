#!/usr/bin/env bash
# Rebuild the shipped WhONet model, models/whonet.onnx and models/whonet.json.
#
#   tools/train_shipped_model.sh [SCRATCH_DIR]
#
# Environment: WHONET_CORPUS_SEED (1), WHONET_TRAIN_SEED (0), WHONET_MODELS_DIR (where the
# pair goes; default whonetd/data/models).
#
# 1. whonet-sim writes its corpus (fixed seed) into SCRATCH_DIR/corpus (a fresh temporary
#    directory by default, removed afterwards);
# 2. whonet-train fits the RNN on the corpus's train split only (its own validation split
#    holds out whole drives of it, replayed end to end with 120 s outages: a model worse
#    than the filter alone is not written and the script stops; the test split is left to
#    whonet-eval) with the shipped config, seed 0, target calibrated, GNSS labels summed
#    over 5 s, and the trainer's default pair of models: the linear part on every named
#    feature with the network, and the network alone; the held-out drives keep the first
#    (docs/whonet.md, "Which model a car gets");
# 3. the pair is written to SCRATCH_DIR first and copied into whonetd/data/models/ (the
#    target of the models/ symlink) only when training succeeded.
# Needs the train extra: pip install -e '.[train]'. Takes about 14 minutes on 2 cores (13.5 min measured
# with the filter bank, corpus included).
set -euo pipefail

repo=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
corpus_seed=${WHONET_CORPUS_SEED:-1}
train_seed=${WHONET_TRAIN_SEED:-0}
config="$repo/whonetd/data/whonetd.toml"
models=${WHONET_MODELS_DIR:-$repo/whonetd/data/models}

if [[ $# -ge 1 ]]; then
    scratch=$1
    mkdir -p "$scratch"
else
    scratch=$(mktemp -d)
    trap 'rm -rf "$scratch"' EXIT
fi

rm -rf "$scratch/corpus"
whonet-sim --corpus "$scratch/corpus" --seed "$corpus_seed"

mapfile -t logs < <(python - "$scratch/corpus/manifest.json" <<'PY'
import json, sys
from pathlib import Path
manifest = Path(sys.argv[1])
for entry in json.loads(manifest.read_text())["files"]:
    if entry["split"] == "train":
        print(manifest.parent / entry["log"])
PY
)
if [[ ${#logs[@]} -eq 0 ]]; then
    echo "train_shipped_model: no train logs in $scratch/corpus/manifest.json" >&2
    exit 1
fi

whonet-train --config "$config" -o "$scratch/whonet.onnx" \
    --arch rnn --hidden 72 --seq-len 5 --target calibrated --labels gnss --label-seconds 5 \
    --epochs 80 --patience 10 --seed "$train_seed" --workers 2 \
    --manifest "$scratch/corpus/manifest.json" \
    --what "simulated drives of the reference car (whonet-sim --corpus, seed $corpus_seed, train split)" \
    "${logs[@]}"

mkdir -p "$models"
cp "$scratch/whonet.onnx" "$models/whonet.onnx"
cp "$scratch/whonet.json" "$models/whonet.json"
echo "train_shipped_model: wrote $models/whonet.onnx and $models/whonet.json" >&2
