//! `train-tracker`: the paper's deep inertial tracker on pooled segmentations.

use super::*;

pub struct TrainTracker;

impl Stage for TrainTracker {
    fn kind(&self) -> &'static str {
        "train-tracker"
    }
    fn resources(&self, params: &xslider_pipeline::Params) -> Resources {
        model_resources(params, 240)
    }
    fn version(&self) -> u32 {
        // 2: the CPU kernels (host g_loc, LSTM and regressor) replace the tensor path.
        // 3: AVX-512 products and blocked convolutions sum in another order (other bits).
        // 4: Polar targets are each window's displacement along the IMU's course.
        // 5: the input channels are the segmentation's (or the `channels` parameter's).
        // 6: the Polar head's tanh reads its argument scaled by default (`polar_tanh`).
        // 7: the regressor's products on the own kernels instead of matrixmultiply (other bits).
        // 8: g_loc's windows share their zero rows; its weight gradients sum in other blocks.
        // 9: g_loc's wide layers run Winograd's F(4, 3) tiles (other bits).
        9
    }
    fn doc(&self) -> &'static str {
        "Trains the paper's deep inertial tracker (CNN g_loc, LSTM g_ar, FC latent, feedback regressor; Cartesian or Polar head) on pooled training splits: MSE, Adam, LR schedule, early stopping, gradient clipping, resumable checkpoints."
    }
    fn params(&self) -> Vec<ParamSpec> {
        let mut params = vec![
            ParamSpec::choice("head", &["cartesian", "polar"], "(dx, dy) or (dd, dphi)")
                .default_str("cartesian"),
            ParamSpec::choice(
                "polar_tanh",
                &["scaled", "raw"],
                "the Polar head's dphi = pi tanh(g u): scaled, g = sigma_phi / pi (slope 1 in the loss's units, as the Cartesian head); raw, g = 1 (the paper's formula read literally, pi / sigma_phi times steeper)",
            )
            .default_str("scaled"),
            ParamSpec::int("window", "samples per state (g_loc's window)")
                .default_int(14)
                .range(Some(1.0), None),
            ParamSpec::int("conv_layers", "convolution layers of g_loc")
                .default_int(2)
                .range(Some(1.0), Some(8.0)),
            ParamSpec::int("conv_channels", "channels of each convolution")
                .default_int(64)
                .range(Some(1.0), None),
            ParamSpec::int("kernel", "convolution kernel (odd)")
                .default_int(3)
                .range(Some(1.0), None),
            ParamSpec::int("lstm_layers", "stacked LSTM layers of g_ar")
                .default_int(2)
                .range(Some(1.0), Some(8.0)),
            ParamSpec::int("lstm_hidden", "LSTM hidden size")
                .default_int(128)
                .range(Some(1.0), None),
            ParamSpec::int("latent", "size of the latent z (layer L)")
                .default_int(64)
                .range(Some(1.0), None),
            ParamSpec::int("regressor_hidden", "hidden size of the regressor R")
                .default_int(64)
                .range(Some(1.0), None),
            ParamSpec::boolean("feedback", "feed R's previous estimate back into it")
                .default_value(ParamValue::Bool(true)),
            ParamSpec::list(
                "channels",
                ParamType::Str,
                "input channels, some of those the segmentation gives; empty takes them all",
            )
            .default_value(ParamValue::List(Vec::new())),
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
        let (config, channels, target) = tracker_setup(ctx)?;
        let window = config.window;
        run_training(
            ctx,
            Architecture::Tracker(config),
            target,
            InputFrame::Sensor,
            channels,
            window,
        )
    }
}

/// The tracker's architecture, input channels and targets from a stage's parameters.
pub(super) fn tracker_setup(
    ctx: &StageContext<'_>,
) -> Result<(TrackerConfig, Vec<String>, Target), StageError> {
    let head = Head::parse(ctx.string("head")?).map_err(StagesError::from)?;
    let channels = tracker_channels(ctx)?;
    let config = TrackerConfig {
        channels: channels.len(),
        window: ctx.int("window")? as usize,
        conv_layers: ctx.int("conv_layers")? as usize,
        conv_channels: ctx.int("conv_channels")? as usize,
        kernel: ctx.int("kernel")? as usize,
        lstm_layers: ctx.int("lstm_layers")? as usize,
        lstm_hidden: ctx.int("lstm_hidden")? as usize,
        latent: ctx.int("latent")? as usize,
        regressor_hidden: ctx.int("regressor_hidden")? as usize,
        head,
        polar_tanh: PolarTanh::parse(ctx.string("polar_tanh")?).map_err(StagesError::from)?,
        feedback: ctx.boolean("feedback")?,
        domain_index: false,
    };
    config.validate().map_err(StagesError::from)?;
    let target = match head {
        Head::Cartesian => Target::Cartesian,
        Head::Polar => Target::Polar,
    };
    Ok((config, channels, target))
}

/// The tracker's input channels: the `channels` parameter, or every channel of the pooled
/// segmentations, which must agree.
pub(super) fn tracker_channels(ctx: &StageContext<'_>) -> Result<Vec<String>, StageError> {
    let mut given: Option<Vec<String>> = None;
    for input in ctx.input("segments")? {
        let channels = segmentation_channels(input)?;
        match &given {
            Some(g) if *g != channels => {
                return Err(StageError::bad_input(format!(
                    "the pooled segmentations give different channels: [{}] and [{}]",
                    g.join(", "),
                    channels.join(", ")
                )))
            }
            _ => given = Some(channels),
        }
    }
    let given = given.unwrap_or_default();
    let wanted = ctx.strings("channels")?;
    if wanted.is_empty() {
        return Ok(given);
    }
    if let Some(missing) = wanted.iter().find(|c| !given.contains(c)) {
        return Err(StageError::bad_input(format!(
            "parameter `channels`: `{missing}` is not among the segmentation's channels [{}]",
            given.join(", ")
        )));
    }
    Ok(wanted)
}
