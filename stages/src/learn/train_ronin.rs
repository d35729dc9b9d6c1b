//! `train-ronin`: the RoNIN LSTM baseline.

use super::*;

pub struct TrainRonin;

impl Stage for TrainRonin {
    fn kind(&self) -> &'static str {
        "train-ronin"
    }
    fn resources(&self, params: &xslider_pipeline::Params) -> Resources {
        model_resources(params, 240)
    }
    fn version(&self) -> u32 {
        // 2: on the CPU the LSTM runs as host kernels instead of tensor operations.
        // 3: AVX-512 products and cell loops (other bits).
        3
    }
    fn doc(&self) -> &'static str {
        "Trains the RoNIN LSTM baseline: gyroscope and accelerometer rotated into the world frame with the BNO055 heading, stacked LSTM, Linear-Linear to world-frame displacement, loss on integrated positions, random-yaw augmentation."
    }
    fn params(&self) -> Vec<ParamSpec> {
        let mut params = vec![
            ParamSpec::int("window", "samples averaged into one LSTM step")
                .default_int(14)
                .range(Some(1.0), None),
            ParamSpec::int("lstm_layers", "stacked LSTM layers (RoNIN: 3)")
                .default_int(3)
                .range(Some(1.0), Some(8.0)),
            ParamSpec::int("lstm_hidden", "LSTM hidden size (RoNIN: 100)")
                .default_int(100)
                .range(Some(1.0), None),
            ParamSpec::int("bottleneck", "width of the first linear layer (RoNIN: 10)")
                .default_int(10)
                .range(Some(1.0), None),
        ];
        params.extend(training_params(60));
        params
    }
    fn inputs(&self) -> Vec<InputSpec> {
        segments_inputs()
    }
    fn outputs(&self) -> Vec<OutputSpec> {
        model_outputs()
    }
    fn run(&self, ctx: &mut StageContext<'_>) -> Result<(), StageError> {
        let window = ctx.int("window")? as usize;
        let config = RoninConfig {
            channels: WORLD_CHANNELS.len(),
            lstm_layers: ctx.int("lstm_layers")? as usize,
            lstm_hidden: ctx.int("lstm_hidden")? as usize,
            bottleneck: ctx.int("bottleneck")? as usize,
            window,
        };
        run_training(
            ctx,
            Architecture::Ronin(config),
            Target::World,
            InputFrame::World,
            WORLD_CHANNELS.iter().map(|c| c.to_string()).collect(),
            window,
        )
    }
}
