#!/usr/bin/env bash
# The paper's adaptation, generalisation, latent-shift and sweep experiments at a scale two CPU
# cores finish in about half an hour: the quickstart's data (eight 10-minute sessions, 20 s
# sequences) and its small tracker (32/64/32/32 wide, 10 epochs; 25 for the per-domain trackers),
# 3 seeds instead of 8. Every change is a `--set` override of the shipped files, recorded in the
# registry and printed by `xslider report`, so these runs are never mistaken for the full ones.
#
#     scripts/reduced-scale.sh [STORE]        # default store: .xslider-reduced
#     xslider --store STORE report adaptation  # and generalisation, latent-shift, adaptation-sweep
set -euo pipefail
store=${1:-.xslider-reduced}
xslider=${XSLIDER:-"cargo run -q --bin xslider --"}

data=(--set stages.simulate.params.scale=smoke --set stages.simulate.params.duration_s=600
      --set stages.segments.params.block_sequences=2)
small() { # STAGE EPOCHS
    echo --set "stages.$1.seeds=3" --set "stages.$1.params.conv_channels=32" \
        --set "stages.$1.params.lstm_hidden=64" --set "stages.$1.params.latent=32" \
        --set "stages.$1.params.regressor_hidden=32" --set "stages.$1.params.epochs=$2" \
        --set "stages.$1.params.batch_size=16" --set "stages.$1.params.learning_rate=0.003"
}

# shellcheck disable=SC2046
$xslider --store "$store" run experiments/adaptation.yaml "${data[@]}" \
    $(small augment 10) $(small ot 10) $(small cida 10) $(small pcida 10)
# shellcheck disable=SC2046
$xslider --store "$store" run experiments/generalisation.yaml "${data[@]}" \
    --set stages.segments-imu1.params.block_sequences=2 $(small model 10)
# shellcheck disable=SC2046
$xslider --store "$store" run experiments/latent-shift.yaml "${data[@]}" $(small tracker 25)
# shellcheck disable=SC2046
$xslider --store "$store" run experiments/adaptation-sweep.yaml "${data[@]}" \
    $(small ot 10) $(small cida 10) $(small pcida 10)
