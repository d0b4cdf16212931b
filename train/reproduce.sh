#!/usr/bin/env bash
# Reproduces the shipped Meta-World checkpoints: demonstrations -> stock -> FlashVLA -> ablation,
# then exports each into weights/ with its parity fixtures. PY names the training venv's python.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-python3}
$PY train/record_demos.py --config train/configs/demos.json
$PY train/train.py --config train/configs/stock.json
$PY train/train.py --config train/configs/flashvla.json
$PY train/train.py --config train/configs/nocausal.json
for run in stock flashvla nocausal; do
    $PY train/export.py --run "train/out/$run" --name "metaworld-$run"
done
