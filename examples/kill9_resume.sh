#!/usr/bin/env bash
# Kill -9 a full training half-way, rerun it, and compare the model with an uninterrupted one.
# Usage: examples/kill9_resume.sh R [SECONDS]   (R: the output folder of a `tubempc reproduce`)
# The reproduction's own training stage is the uninterrupted run; the same data and settings
# (`--patience 100`, as `reproduce`) must give the same file byte for byte.
set -euo pipefail
run=${1:?usage: $0 REPRODUCTION_FOLDER [SECONDS_BEFORE_KILL]}
wait_s=${2:-150}
data=$(ls "$run"/stages/collect-*.npz)
reference=$(ls "$run"/stages/train-*.safetensors)
work=$(mktemp -d)
tubempc train --data "$data" --out "$work/model.safetensors" --patience 100 \
    > "$work/first.log" 2>&1 &
pid=$!
sleep "$wait_s"
kill -9 "$pid"
wait "$pid" || true
ls "$work"/model.safetensors.checkpoint  # what survives: the checkpoint only
tubempc train --data "$data" --out "$work/model.safetensors" --patience 100 2>&1 \
    | grep -a -o "resuming training from [^|]*epoch [0-9]*"
sha256sum "$work/model.safetensors" "$reference"
cmp "$work/model.safetensors" "$reference" && echo "identical to the uninterrupted model"
