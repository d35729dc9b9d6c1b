#!/usr/bin/env bash
# The device check: on a machine with an NVIDIA GPU, the model benchmark and a short training of
# the canonical tracker on the device, whose loss curve must agree with the CPU's host kernels
# (`xslider bench training`), printed as one JSON line. It needs nothing but the binary (a
# prebuilt, stripped one travels: no network, no Python) and runs as well with `--device cpu`,
# where the device side is burn's tensor path on the CPU; CI runs it that way.
#
#     scripts/gpu-check.sh [--device cuda] [--binary PATH] [--epochs 3] [--tolerance 1e-3]
#
# Exit status: 0 when the curves agree, 1 when they do not, 2 on bad arguments; the JSON line
# says which (`ok`) either way.
set -uo pipefail
device=cuda
binary=${XSLIDER:-}
epochs=3
tolerance=1e-3
while [ $# -gt 0 ]; do
    case "$1" in
        --device) device=$2; shift 2 ;;
        --binary) binary=$2; shift 2 ;;
        --epochs) epochs=$2; shift 2 ;;
        --tolerance) tolerance=$2; shift 2 ;;
        *) echo "gpu-check: unknown argument $1 (expected --device, --binary, --epochs, --tolerance)" >&2; exit 2 ;;
    esac
done
if [ -z "$binary" ]; then
    binary=$(dirname "$0")/../target/debug/xslider
    [ -x "$binary" ] || binary=xslider
fi
scratch=$(mktemp -d)
trap 'rm -rf "$scratch"' EXIT

"$binary" bench model --device "$device" --warmup 1 --iters 5 >"$scratch/model.json" 2>"$scratch/model.err"
model_status=$?
"$binary" bench training --device "$device" --epochs "$epochs" --tolerance "$tolerance" \
    >"$scratch/training.json" 2>"$scratch/training.err"
training_status=$?

quoted() { # a file's text as a JSON string
    sed -e 's/\\/\\\\/g' -e 's/"/\\"/g' "$1" | tr '\n' ' '
}
ok=false
[ $model_status -eq 0 ] && [ $training_status -eq 0 ] && ok=true
model=$(tr -d '\n' <"$scratch/model.json")
training=$(tr -d '\n' <"$scratch/training.json")
printf '{"device":"%s","ok":%s,"model":%s,"training":%s,"errors":"%s"}\n' \
    "$device" "$ok" "${model:-null}" "${training:-null}" \
    "$(quoted "$scratch/model.err") $(quoted "$scratch/training.err")"
[ "$ok" = true ]
