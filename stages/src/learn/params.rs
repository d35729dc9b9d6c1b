//! What the model stages share of their declarations: training parameters, inputs, outputs
//! and resources.

use super::*;

pub(super) fn train_config(ctx: &StageContext<'_>) -> Result<TrainConfig, StageError> {
    Ok(TrainConfig {
        epochs: ctx.int("epochs")? as usize,
        batch_size: ctx.int("batch_size")? as usize,
        learning_rate: ctx.float("learning_rate")?,
        schedule: xslider_models::config::Schedule::parse(ctx.string("schedule")?)
            .map_err(StagesError::from)?,
        min_lr_factor: ctx.float("min_lr_factor")?,
        plateau_factor: 0.5,
        plateau_patience: ctx.int("plateau_patience")? as usize,
        early_stopping_patience: ctx.int("early_stopping_patience")? as usize,
        validation_fraction: ctx.float("validation_fraction")?,
        clip_grad_norm: ctx.float("clip_grad_norm")?,
        max_loss: ctx.float("max_loss")?,
        weight_decay: ctx.float("weight_decay")?,
        seed: ctx.seed(),
    })
}

pub(super) fn training_params(epochs: i64) -> Vec<ParamSpec> {
    vec![
        ParamSpec::int("epochs", "passes over the training sequences")
            .default_int(epochs)
            .range(Some(1.0), None),
        ParamSpec::int("batch_size", "sequences per mini-batch")
            .default_int(32)
            .range(Some(1.0), None),
        ParamSpec::float("learning_rate", "Adam's initial learning rate")
            .default_float(1e-3)
            .range(Some(1e-9), Some(1.0)),
        ParamSpec::choice(
            "schedule",
            &["cosine", "plateau", "constant"],
            "learning-rate schedule over epochs",
        )
        .default_str("cosine"),
        ParamSpec::float(
            "min_lr_factor",
            "cosine: final rate as a share of the first",
        )
        .default_float(0.05)
        .range(Some(0.0), Some(1.0)),
        ParamSpec::int(
            "plateau_patience",
            "plateau: epochs without improvement before halving",
        )
        .default_int(4)
        .range(Some(1.0), None),
        ParamSpec::int(
            "early_stopping_patience",
            "stop after this many epochs without a better validation loss (0: never)",
        )
        .default_int(10)
        .range(Some(0.0), None),
        ParamSpec::float(
            "validation_fraction",
            "share of training sequences held out for early stopping",
        )
        .default_float(0.1)
        .range(Some(0.0), Some(0.5)),
        ParamSpec::float("clip_grad_norm", "global gradient norm limit (0: none)")
            .default_float(1.0)
            .range(Some(0.0), None),
        ParamSpec::float(
            "max_loss",
            "a batch loss above this fails the node as exploded",
        )
        .default_float(1e6)
        .range(Some(0.0), None),
        ParamSpec::float("weight_decay", "L2 penalty added to the gradient")
            .default_float(0.0)
            .range(Some(0.0), None),
        ParamSpec::choice(
            "device",
            &["cpu", "cuda", "libtorch", "libtorch-cuda"],
            "cpu: burn's flex backend (deterministic); cuda needs a build with --features cuda, libtorch and libtorch-cuda one with --features tch (docs/gpu.md)",
        )
        .default_str("cpu"),
    ]
}

pub(super) fn segments_inputs() -> Vec<InputSpec> {
    vec![InputSpec {
        name: "segments",
        arity: Arity::Many,
        doc: "`segmentation` nodes whose training splits are pooled",
    }]
}

pub(super) fn model_outputs() -> Vec<OutputSpec> {
    vec![
        OutputSpec {
            name: "model",
            format: "safetensors",
            doc: "parameters under PyTorch names; metadata `xslider.model` holds architecture, normalisation and training summary",
        },
        OutputSpec {
            name: "history",
            format: "parquet",
            doc: "epoch, train_loss, validation_loss, learning_rate, grad_norm_mean, clipped_batches",
        },
    ]
}

/// A model stage asks for two cores, 8 GiB and, where its `device` is a GPU, one GPU.
pub(super) fn model_resources(params: &xslider_pipeline::Params, time_limit_min: u32) -> Resources {
    let on_gpu = matches!(
        params.get("device"),
        Some(ParamValue::Str(device)) if device.starts_with("cuda") || device.starts_with("libtorch-cuda")
    );
    Resources {
        cpus: 2,
        memory_mib: 8192,
        gpus: u32::from(on_gpu),
        time_limit_min,
    }
}
