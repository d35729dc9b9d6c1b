//! The learners as stages: `train-tracker` (the paper's deep inertial tracker), `train-ronin`
//! (the RoNIN LSTM baseline) and `predict` (a trained model on a segmentation's test split, as
//! the `predictions` table `evaluate` reads).
//!
//! Frames. The tracker sees only the IMU, so its Cartesian targets are displacements in the
//! frame of the sequence's initial heading (every sequence starts facing +x); predictions are
//! rotated back with the known initial pose, as dead reckoning starts from one. The Polar head
//! predicts each window's signed distance along the IMU's course and the course's change
//! (`label::polar_from_displacements` of the window's displacement), integrated from the initial
//! heading by `label::displacements_from_polar`, so that its labels decode to the Cartesian
//! track. RoNIN's
//! inputs are rotated into the world frame with the BNO055 heading, aligned to the initial pose
//! at the first sample (RoNIN's own alignment of device orientation to ground truth), and it
//! regresses world-frame displacement.
//!
//! Per-state predictions become per-sample rows by spreading each window's displacement evenly
//! over its samples, so `evaluate` integrates them at the data rate.

use std::collections::HashMap;
use std::path::Path;
use std::sync::Arc;

use arrow::array::{ArrayRef, Float64Array, Int32Array};
use arrow::datatypes::{DataType, Field, Schema};
use arrow::record_batch::RecordBatch;
use serde::{Deserialize, Serialize};
use xslider_models::checkpoint::{self, HostTensor};
use xslider_models::data::SequenceSet;
use xslider_models::discriminator::{DomainDiscriminator, DomainDiscriminatorConfig};
use xslider_models::ronin::Ronin;
use xslider_models::tracker::Tracker;
use xslider_models::train::{self, EpochRecord, SequenceModel, TrainHooks, TrainOutcome};
use xslider_models::{Head, ModelError, Params, RoninConfig, TrackerConfig, TrainConfig};
use xslider_pipeline::{
    Arity, InputArtifacts, InputSpec, OutputSpec, ParamSpec, ParamType, ParamValue, Resources,
    Stage, StageContext, StageError,
};

use crate::domain::{domain_label, input_domain};
use crate::evaluate::{predictions_table, InitialConditions};
use crate::label::{displacements_from_polar, polar_from_displacements};
use crate::table::{
    int32_column, int64_column as int_column, numeric_column, read_table, write_table,
};
use crate::StagesError;

/// The sensor channels RoNIN rotates into the world frame.
const RONIN_SENSOR_CHANNELS: [&str; 6] = ["acc_x", "acc_y", "acc_z", "gyr_x", "gyr_y", "gyr_z"];

/// The input channels a segmentation gives, from its normalisation (the same for both splits).
fn segmentation_channels(input: &InputArtifacts) -> Result<Vec<String>, StageError> {
    let path = input.path("normalisation")?;
    let normalisation: serde_json::Value = serde_json::from_slice(&std::fs::read(path)?)?;
    normalisation["channels"]
        .as_array()
        .and_then(|a| a.iter().map(|c| c.as_str().map(str::to_owned)).collect())
        .ok_or_else(|| {
            StagesError::BadFile {
                path: path.to_path_buf(),
                message: "expected `channels`, a list of names".into(),
            }
            .into()
        })
}

/// The channels a model reads from the splits it is given.
fn split_columns(frame: InputFrame, channels: &[String]) -> Vec<&str> {
    match frame {
        InputFrame::Sensor => channels.iter().map(String::as_str).collect(),
        InputFrame::World => RONIN_SENSOR_CHANNELS.to_vec(),
    }
}

/// Inputs rotated with the fused heading need one at every sample.
fn check_fused_heading(split: &SplitTable, frame: InputFrame) -> Result<(), StageError> {
    if frame == InputFrame::World
        && split
            .column("fusion_heading_rad")
            .iter()
            .any(|h| !h.is_finite())
    {
        return Err(StageError::bad_input(
            "RoNIN rotates its inputs into the world frame with the device's fused heading, and this segmentation has none (its source has no fusion output): RoNIN cannot run on this source",
        ));
    }
    Ok(())
}

/// One split of a segmentation, sequence by sequence.
pub struct SplitTable {
    /// Sequence id per sequence, in row order.
    pub ids: Vec<i32>,
    /// Samples per sequence.
    pub length: usize,
    pub t_ns: Vec<i64>,
    pub k: Vec<i32>,
    pub sequence: Vec<i32>,
    /// Named per-row columns as f64.
    pub columns: HashMap<String, Vec<f64>>,
}

impl SplitTable {
    pub fn read(path: &Path, channels: &[&str]) -> Result<SplitTable, StagesError> {
        let table = read_table(path)?;
        let sequence = int32_column(&table, "sequence")?;
        let k = int32_column(&table, "k")?;
        let t_ns = int_column(&table, "t_ns")?;
        let mut columns = HashMap::new();
        let wanted =
            channels
                .iter()
                .copied()
                .chain(["dx_m", "dy_m", "heading_rad", "fusion_heading_rad"]);
        for name in wanted {
            columns.insert(name.to_owned(), numeric_column(&table, name)?);
        }
        let mut ids = Vec::new();
        let mut length = 0;
        let mut start = 0;
        while start < sequence.len() {
            let mut end = start;
            while end < sequence.len() && sequence[end] == sequence[start] {
                end += 1;
            }
            if length == 0 {
                length = end - start;
            } else if end - start != length {
                return Err(StagesError::BadFile {
                    path: path.to_owned(),
                    message: format!(
                        "sequence {} has {} rows, the others {length}",
                        sequence[start],
                        end - start
                    ),
                });
            }
            ids.push(sequence[start]);
            start = end;
        }
        Ok(SplitTable {
            ids,
            length,
            t_ns,
            k,
            sequence,
            columns,
        })
    }

    fn column(&self, name: &str) -> &[f64] {
        &self.columns[name]
    }
    fn rows(&self, q: usize) -> std::ops::Range<usize> {
        q * self.length..(q + 1) * self.length
    }
    fn initial_heading(&self, q: usize) -> f64 {
        self.column("heading_rad")[q * self.length]
    }
}

/// Per-channel input normalisation, computed on the training inputs and kept with the model.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct InputNormalisation {
    pub channels: Vec<String>,
    pub mean: Vec<f64>,
    pub std: Vec<f64>,
}

/// How a model's inputs are made from a split.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum InputFrame {
    /// The IMU's own channels, as recorded.
    Sensor,
    /// Gyroscope and accelerometer rotated into the world frame with the fused heading.
    World,
}

/// Raw (unnormalised) model inputs of every sequence, [n, T, C] row major.
fn raw_inputs(split: &SplitTable, frame: InputFrame, channels: &[String]) -> Vec<f64> {
    let n = split.ids.len();
    match frame {
        InputFrame::Sensor => {
            let cols: Vec<&[f64]> = channels.iter().map(|c| split.column(c)).collect();
            let mut out = Vec::with_capacity(n * split.length * cols.len());
            for row in 0..n * split.length {
                out.extend(cols.iter().map(|c| c[row]));
            }
            out
        }
        InputFrame::World => {
            let get = |name: &str| split.column(name);
            let (gx, gy, gz) = (get("gyr_x"), get("gyr_y"), get("gyr_z"));
            let (ax, ay, az) = (get("acc_x"), get("acc_y"), get("acc_z"));
            let fused = get("fusion_heading_rad");
            let mut out = Vec::with_capacity(n * split.length * 6);
            for q in 0..n {
                let rows = split.rows(q);
                let align = split.initial_heading(q) - fused[rows.start];
                for r in rows {
                    let (s, c) = (fused[r] + align).sin_cos();
                    out.extend([
                        c * gx[r] - s * gy[r],
                        s * gx[r] + c * gy[r],
                        gz[r],
                        c * ax[r] - s * ay[r],
                        s * ax[r] + c * ay[r],
                        az[r],
                    ]);
                }
            }
            out
        }
    }
}

pub const WORLD_CHANNELS: [&str; 6] = ["gyr_e", "gyr_n", "gyr_z", "acc_e", "acc_n", "acc_z"];

/// Mean and standard deviation per channel of [rows, C] values; for world-frame inputs the
/// horizontal pairs share one scale around zero so that yaw rotations keep them consistent.
fn normalisation_of(values: &[f64], channels: &[String], frame: InputFrame) -> InputNormalisation {
    let c = channels.len();
    let rows = (values.len() / c).max(1) as f64;
    let (mut sum, mut sum2) = (vec![0.0; c], vec![0.0; c]);
    for row in values.chunks_exact(c) {
        for j in 0..c {
            sum[j] += row[j];
            sum2[j] += row[j] * row[j];
        }
    }
    let mut mean: Vec<f64> = sum.iter().map(|s| s / rows).collect();
    let mut std: Vec<f64> = (0..c)
        .map(|j| {
            (sum2[j] / rows - mean[j] * mean[j])
                .max(0.0)
                .sqrt()
                .max(1e-9)
        })
        .collect();
    if frame == InputFrame::World {
        for (i, j) in [(0, 1), (3, 4)] {
            let rms = ((sum2[i] + sum2[j]) / (2.0 * rows)).sqrt().max(1e-9);
            mean[i] = 0.0;
            mean[j] = 0.0;
            std[i] = rms;
            std[j] = rms;
        }
    }
    InputNormalisation {
        channels: channels.to_vec(),
        mean,
        std,
    }
}

fn normalise(values: &[f64], norm: &InputNormalisation) -> Vec<f32> {
    let c = norm.channels.len();
    values
        .iter()
        .enumerate()
        .map(|(i, v)| ((v - norm.mean[i % c]) / norm.std[i % c]) as f32)
        .collect()
}

/// What a model predicts per state.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Target {
    /// (dx, dy) in the initial-heading frame.
    Cartesian,
    /// (dd, dphi) of the IMU's course per window, from the initial heading.
    Polar,
    /// (dx, dy) in the world frame.
    World,
}

/// Per-state targets [n, S, 2] of a split: each window's displacement in the target's terms.
pub fn targets(split: &SplitTable, target: Target, window: usize) -> Vec<f32> {
    let (dx, dy) = (split.column("dx_m"), split.column("dy_m"));
    let mut out = Vec::with_capacity(split.ids.len() * split.length / window * 2);
    for q in 0..split.ids.len() {
        let (wx, wy): (Vec<f64>, Vec<f64>) = split
            .rows(q)
            .step_by(window)
            .map(|w| {
                let r = w..w + window;
                (dx[r.clone()].iter().sum::<f64>(), dy[r].iter().sum::<f64>())
            })
            .unzip();
        let heading0 = split.initial_heading(q);
        let (s, c) = (-heading0).sin_cos();
        let (a, b): (Vec<f64>, Vec<f64>) = match target {
            Target::Cartesian => wx
                .iter()
                .zip(&wy)
                .map(|(&x, &y)| (c * x - s * y, s * x + c * y))
                .unzip(),
            Target::World => (wx, wy),
            Target::Polar => polar_from_displacements(&wx, &wy, heading0),
        };
        for (a, b) in a.iter().zip(&b) {
            out.extend([*a as f32, *b as f32]);
        }
    }
    out
}

/// Everything a model file carries besides its tensors.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct ModelCard {
    pub architecture: Architecture,
    pub target: Target,
    pub input_frame: InputFrame,
    pub normalisation: InputNormalisation,
    pub target_scale: [f32; 2],
    pub window: usize,
    pub samples: usize,
    pub training: TrainingSummary,
    /// The domain index the model takes as its last input channel (CIDA, PCIDA).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub domain_index: Option<DomainIndex>,
}

/// The continuous domain index a model takes: the value of the `domain` axis (a slider index,
/// a position in cm) mapped linearly onto [0, 1] over the domains its training gathered
/// (`first` to 0, `last` to 1), so that it is normalised as in CIDA's reference (`angle / 360`,
/// `domain / 8`). Other domains extrapolate. Whole values are written as integers.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct DomainIndex {
    #[serde(serialize_with = "crate::domain::serialize_number")]
    pub first: f64,
    #[serde(serialize_with = "crate::domain::serialize_number")]
    pub last: f64,
}

impl DomainIndex {
    pub fn of(&self, domain: f64) -> f32 {
        if self.last == self.first {
            return 0.0;
        }
        ((domain - self.first) / (self.last - self.first)) as f32
    }
}

/// Normalised inputs [n, T, C] with one more channel: each sequence's domain index.
fn with_domain_index(values: &[f32], channels: usize, samples: usize, index: &[f32]) -> Vec<f32> {
    let mut out = Vec::with_capacity(values.len() + index.len() * samples);
    for (sequence, &u) in values.chunks_exact(channels * samples).zip(index) {
        for sample in sequence.chunks_exact(channels) {
            out.extend_from_slice(sample);
            out.push(u);
        }
    }
    out
}

#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "lowercase")]
pub enum Architecture {
    Tracker(TrackerConfig),
    Ronin(RoninConfig),
}

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct TrainingSummary {
    pub config: TrainConfig,
    pub epochs_run: usize,
    pub best_epoch: usize,
    pub best_validation_loss: f64,
    pub stopped_early: bool,
    pub train_sequences: usize,
    pub validation_sequences: usize,
}

/// A loaded model of either kind.
pub enum AnyModel {
    Tracker(Tracker),
    Ronin(Ronin),
}

impl SequenceModel for AnyModel {
    fn forward(&self, p: &Params, x: xslider_models::Tensor<3>) -> xslider_models::Tensor<3> {
        match self {
            AnyModel::Tracker(m) => SequenceModel::forward(m, p, x),
            AnyModel::Ronin(m) => m.forward(p, x),
        }
    }
    fn loss(
        &self,
        prediction: xslider_models::Tensor<3>,
        target: xslider_models::Tensor<3>,
    ) -> xslider_models::Tensor<1> {
        match self {
            AnyModel::Tracker(m) => m.loss(prediction, target),
            AnyModel::Ronin(m) => m.loss(prediction, target),
        }
    }
    fn target_scale(&self) -> [f32; 2] {
        match self {
            AnyModel::Tracker(m) => m.target_scale,
            AnyModel::Ronin(m) => m.target_scale,
        }
    }
    fn set_target_scale(&mut self, scale: [f32; 2]) {
        match self {
            AnyModel::Tracker(m) => m.set_target_scale(scale),
            AnyModel::Ronin(m) => m.set_target_scale(scale),
        }
    }
    fn train_step(
        &self,
        p: &Params,
        x: xslider_models::Tensor<3>,
        y: xslider_models::Tensor<3>,
        extra: &mut dyn FnMut(&Params) -> Option<xslider_models::Tensor<1>>,
    ) -> train::Step {
        match self {
            AnyModel::Tracker(m) => m.train_step(p, x, y, extra),
            AnyModel::Ronin(m) => m.train_step(p, x, y, extra),
        }
    }
    fn adapted_step(
        &self,
        p: &Params,
        source: (xslider_models::Tensor<3>, xslider_models::Tensor<3>),
        target_inputs: xslider_models::Tensor<3>,
        objective: &mut dyn xslider_models::adapt::AdaptationObjective,
    ) -> Result<(train::Step, f64), ModelError> {
        match self {
            AnyModel::Tracker(m) => {
                SequenceModel::adapted_step(m, p, source, target_inputs, objective)
            }
            AnyModel::Ronin(m) => m.adapted_step(p, source, target_inputs, objective),
        }
    }
    fn augment(
        &self,
        inputs: &mut [f32],
        targets: &mut [f32],
        batch: usize,
        rng: &mut xslider_models::rng::SplitMix64,
    ) {
        if let AnyModel::Ronin(m) = self {
            m.augment(inputs, targets, batch, rng)
        }
    }
}

impl AnyModel {
    fn new(
        architecture: &Architecture,
        seed: u64,
        device: &xslider_models::Device,
    ) -> (AnyModel, Params) {
        match architecture {
            Architecture::Tracker(c) => {
                let (m, p) = Tracker::new(c.clone(), seed, device);
                (AnyModel::Tracker(m), p)
            }
            Architecture::Ronin(c) => {
                let (m, p) = Ronin::new(c.clone(), seed, device);
                (AnyModel::Ronin(m), p)
            }
        }
    }
}

const CARD_KEY: &str = "xslider.model";

pub fn save_model(path: &Path, card: &ModelCard, params: &Params) -> Result<(), StagesError> {
    let tensors: Vec<HostTensor> = params
        .entries
        .iter()
        .zip(params.to_host())
        .map(|(p, values)| HostTensor {
            name: p.name.clone(),
            shape: p.shape.clone(),
            values,
        })
        .collect();
    let mut metadata = HashMap::new();
    metadata.insert(
        CARD_KEY.to_owned(),
        serde_json::to_string(card).expect("serialises"),
    );
    checkpoint::write(path, &tensors, metadata)?;
    Ok(())
}

/// A segmentation split as a model sees it: its channels normalised with the model's
/// normalisation, its targets in the model's form.
pub(crate) fn model_inputs(
    card: &ModelCard,
    segments: &InputArtifacts,
    split_name: &str,
) -> Result<(SplitTable, SequenceSet), StageError> {
    let split_path = segments.path(split_name)?;
    let columns = split_columns(card.input_frame, &card.normalisation.channels);
    let split = SplitTable::read(split_path, &columns).map_err(|e| match e {
        StagesError::BadColumn { column, .. } => StageError::bad_input(format!(
            "the model reads channel `{column}`, which this segmentation does not give"
        )),
        other => other.into(),
    })?;
    if split.ids.is_empty() {
        return Err(StageError::bad_input("the test split holds no sequence"));
    }
    check_fused_heading(&split, card.input_frame)?;
    if split.length != card.samples {
        return Err(StageError::bad_input(format!(
            "the model was trained on sequences of {} samples, the test split has {}",
            card.samples, split.length
        )));
    }
    let raw = raw_inputs(&split, card.input_frame, &card.normalisation.channels);
    let mut channels = card.normalisation.channels.len();
    let mut values = normalise(&raw, &card.normalisation);
    if let Some(index) = &card.domain_index {
        let domain = input_domain(segments).map_err(|e| {
            StageError::bad_input(format!(
                "the model takes the domain index as an input (CIDA, PCIDA): {e}"
            ))
        })?;
        let u = vec![index.of(domain); split.ids.len()];
        values = with_domain_index(&values, channels, split.length, &u);
        channels += 1;
    }
    let data = SequenceSet::new(
        channels,
        split.length,
        split.length / card.window,
        values,
        targets(&split, card.target, card.window),
    )
    .map_err(StagesError::from)?;
    Ok((split, data))
}

pub fn load_model(
    path: &Path,
    device: &xslider_models::Device,
) -> Result<(ModelCard, AnyModel, Params), StagesError> {
    let (tensors, metadata) = checkpoint::read(path)?;
    let bad = |message: String| StagesError::BadFile {
        path: path.to_owned(),
        message,
    };
    let card: ModelCard = serde_json::from_str(
        metadata
            .get(CARD_KEY)
            .ok_or_else(|| bad(format!("no `{CARD_KEY}` metadata: not an xslider model")))?,
    )
    .map_err(|e| bad(format!("{CARD_KEY}: {e}")))?;
    let (mut model, mut params) = AnyModel::new(&card.architecture, 0, device);
    let by_name: HashMap<&str, &HostTensor> =
        tensors.iter().map(|t| (t.name.as_str(), t)).collect();
    let mut values = Vec::new();
    for p in &params.entries {
        match by_name.get(p.name.as_str()) {
            Some(t) if t.shape == p.shape => values.push(t.values.clone()),
            Some(t) => {
                return Err(bad(format!(
                    "{} has shape {:?}, the architecture needs {:?}",
                    p.name, t.shape, p.shape
                )))
            }
            None => return Err(bad(format!("parameter {} is missing", p.name))),
        }
    }
    params.set_host(values)?;
    // RoNIN's setter averages x and y; a saved scale already has them equal.
    model.set_target_scale(card.target_scale);
    Ok((card, model, params))
}

fn train_config(ctx: &StageContext<'_>) -> Result<TrainConfig, StageError> {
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

fn training_params(epochs: i64) -> Vec<ParamSpec> {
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

fn segments_inputs() -> Vec<InputSpec> {
    vec![InputSpec {
        name: "segments",
        arity: Arity::Many,
        doc: "`segmentation` nodes whose training splits are pooled",
    }]
}

fn model_outputs() -> Vec<OutputSpec> {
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

/// Reports epochs to the registry, progress to the engine, and observes cancellation.
struct StageHooks<'c, 'a> {
    ctx: &'c mut StageContext<'a>,
    epochs: usize,
    /// When the epoch now running began.
    epoch_started: std::time::Instant,
    /// Wall time of each epoch this execution ran, by epoch.
    epoch_seconds: Vec<(usize, f64)>,
    /// An adapted training, whose objective's share of the loss is a series too.
    adapted: bool,
}

impl<M> TrainHooks<M> for StageHooks<'_, '_> {
    fn batch(&mut self, epoch: usize, done: usize, total: usize) -> Result<(), ModelError> {
        if self.ctx.is_cancelled() {
            return Err(ModelError::Cancelled);
        }
        self.ctx
            .progress((epoch * total + done) as u64, (self.epochs * total) as u64);
        Ok(())
    }
    fn epoch(&mut self, r: &EpochRecord) -> Result<(), ModelError> {
        let step = r.epoch as i64;
        self.ctx.series("train_loss", step, r.train_loss);
        self.ctx.series("validation_loss", step, r.validation_loss);
        self.ctx.series("learning_rate", step, r.learning_rate);
        self.ctx.series("grad_norm", step, r.grad_norm_mean);
        if self.adapted {
            self.ctx.series("adaptation_loss", step, r.adaptation_loss);
        }
        // One readable line per epoch in the node's log.
        tracing::info!(
            "epoch {}/{}: train_loss {:.5} validation_loss {:.5} learning_rate {:.2e} grad_norm {:.3} clipped_batches {} ({:.1} s)",
            r.epoch + 1,
            self.epochs,
            r.train_loss,
            r.validation_loss,
            r.learning_rate,
            r.grad_norm_mean,
            r.clipped_batches,
            self.epoch_started.elapsed().as_secs_f64()
        );
        self.epoch_seconds
            .push((r.epoch, self.epoch_started.elapsed().as_secs_f64()));
        self.epoch_started = std::time::Instant::now();
        Ok(())
    }
}

fn history_table(history: &[EpochRecord]) -> Result<RecordBatch, StagesError> {
    let f = |g: &dyn Fn(&EpochRecord) -> f64| -> ArrayRef {
        Arc::new(Float64Array::from(
            history.iter().map(g).collect::<Vec<_>>(),
        ))
    };
    Ok(RecordBatch::try_new(
        Arc::new(Schema::new(vec![
            Field::new("epoch", DataType::Int32, false),
            Field::new("train_loss", DataType::Float64, false),
            Field::new("validation_loss", DataType::Float64, false),
            Field::new("learning_rate", DataType::Float64, false),
            Field::new("grad_norm_mean", DataType::Float64, false),
            Field::new("clipped_batches", DataType::Int32, false),
        ])),
        vec![
            Arc::new(Int32Array::from(
                history.iter().map(|r| r.epoch as i32).collect::<Vec<_>>(),
            )),
            f(&|r| r.train_loss),
            f(&|r| r.validation_loss),
            f(&|r| r.learning_rate),
            f(&|r| r.grad_norm_mean),
            Arc::new(Int32Array::from(
                history
                    .iter()
                    .map(|r| r.clipped_batches as i32)
                    .collect::<Vec<_>>(),
            )),
        ],
    )?)
}

/// How an adapted training uses the gathered domains: which are labelled sources, and the
/// method that uses the rest.
#[derive(Clone, Debug, Serialize)]
struct AdaptationPlan {
    method: AdaptationMethod,
    /// The labelled domains (values of the inputs' `domain` axis).
    sources: Vec<f64>,
    ot: xslider_models::adapt::JointOtConfig,
    discriminator: DomainDiscriminatorConfig,
}

#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
#[serde(rename_all = "kebab-case")]
enum AdaptationMethod {
    /// The tracker on the pooled labelled domains alone.
    Augment,
    /// The paper's optimal-transport adaptation to the unlabelled domains.
    Ot,
    /// Continuously indexed domain adaptation: a discriminator regresses the domain index.
    Cida,
    /// Its probabilistic variant: the discriminator predicts the index's mean and variance.
    Pcida,
}

impl AdaptationMethod {
    /// Whether the method trains on the unlabelled domains' inputs.
    fn uses_targets(self) -> bool {
        self != AdaptationMethod::Augment
    }
    /// Whether the encoder takes the domain index.
    fn indexed(self) -> bool {
        matches!(self, AdaptationMethod::Cida | AdaptationMethod::Pcida)
    }
}

/// The shared body of the two training stages.
fn run_training(
    ctx: &mut StageContext<'_>,
    architecture: Architecture,
    target: Target,
    frame: InputFrame,
    channels: Vec<String>,
    window: usize,
) -> Result<(), StageError> {
    run_training_with(ctx, architecture, target, frame, channels, window, None)
}

/// The pooled training splits of some segmentation inputs.
struct Pooled {
    /// Raw inputs [n, T, C].
    raw: Vec<f64>,
    targets: Vec<f32>,
    /// Samples per sequence (0 where no input holds a sequence).
    samples: usize,
    /// Each sequence's input, by its position in the inputs.
    input_of: Vec<usize>,
}

fn pooled_splits(
    inputs: &[&InputArtifacts],
    frame: InputFrame,
    channels: &[String],
    target: Target,
    window: usize,
) -> Result<Pooled, StageError> {
    let channel_refs = split_columns(frame, channels);
    let (mut raw, mut raw_targets, mut samples) = (Vec::new(), Vec::new(), 0);
    let mut input_of = Vec::new();
    for (position, input) in inputs.iter().enumerate() {
        let split = SplitTable::read(input.path("train")?, &channel_refs)?;
        if split.ids.is_empty() {
            continue;
        }
        check_fused_heading(&split, frame)?;
        if samples != 0 && split.length != samples {
            return Err(StageError::bad_input(format!(
                "the pooled segmentations have sequences of {samples} and {} samples",
                split.length
            )));
        }
        samples = split.length;
        if samples % window != 0 {
            return Err(StageError::bad_input(format!(
                "sequences of {samples} samples are not a whole number of {window}-sample windows"
            )));
        }
        raw.extend(raw_inputs(&split, frame, channels));
        raw_targets.extend(targets(&split, target, window));
        input_of.extend(std::iter::repeat_n(position, split.ids.len()));
    }
    Ok(Pooled {
        raw,
        targets: raw_targets,
        samples,
        input_of,
    })
}

#[allow(clippy::too_many_arguments)]
fn run_training_with(
    ctx: &mut StageContext<'_>,
    mut architecture: Architecture,
    target: Target,
    frame: InputFrame,
    channels: Vec<String>,
    window: usize,
    adaptation: Option<AdaptationPlan>,
) -> Result<(), StageError> {
    let cfg = train_config(ctx)?;
    let device_name = ctx.string("device")?.to_owned();
    let device = xslider_models::device::pick(&device_name).map_err(StagesError::from)?;
    let inputs: Vec<&InputArtifacts> = ctx.input("segments")?.iter().collect();
    // Adapted: the labelled sources train as usual; the other domains' training splits are
    // read for their inputs alone (their labels are never read into the target set).
    let (labelled, unlabelled): (Vec<&InputArtifacts>, Vec<&InputArtifacts>) = match &adaptation {
        None => (inputs, Vec::new()),
        Some(plan) => {
            let mut labelled = Vec::new();
            let mut unlabelled = Vec::new();
            for input in inputs {
                if plan.sources.contains(&input_domain(input)?) {
                    labelled.push(input);
                } else {
                    unlabelled.push(input);
                }
            }
            if labelled.is_empty() {
                let sources: Vec<String> = plan.sources.iter().map(|d| domain_label(*d)).collect();
                return Err(StageError::bad_input(format!(
                    "none of the gathered domains is a source [{}]",
                    sources.join(", ")
                )));
            }
            (labelled, unlabelled)
        }
    };
    // Domains, not inputs: a domain gathered with several missions counts once.
    let unlabelled_domains = {
        let mut domains = unlabelled
            .iter()
            .map(|i| input_domain(i))
            .collect::<Result<Vec<_>, _>>()?;
        domains.sort_by(f64::total_cmp);
        domains.dedup();
        domains.len()
    };
    let pooled = pooled_splits(&labelled, frame, &channels, target, window)?;
    let samples = pooled.samples;
    if samples == 0 {
        return Err(StageError::bad_input(
            "the training splits hold no sequence",
        ));
    }
    let normalisation = normalisation_of(&pooled.raw, &channels, frame);
    // CIDA's encoder takes the domain index: one more input channel, mapped onto [0, 1] over
    // every gathered domain, labelled or not.
    let domain_index = match &adaptation {
        Some(plan) if plan.method.indexed() => {
            let domains = labelled
                .iter()
                .chain(&unlabelled)
                .map(|i| input_domain(i))
                .collect::<Result<Vec<_>, _>>()?;
            let index = DomainIndex {
                first: domains.iter().copied().fold(f64::INFINITY, f64::min),
                last: domains.iter().copied().fold(f64::NEG_INFINITY, f64::max),
            };
            if let Architecture::Tracker(config) = &mut architecture {
                config.channels += 1;
                config.domain_index = true;
            }
            Some(index)
        }
        _ => None,
    };
    // Normalised inputs, with the index channel where the model takes one.
    let model_values =
        |pooled: &Pooled, inputs: &[&InputArtifacts]| -> Result<Vec<f32>, StageError> {
            let values = normalise(&pooled.raw, &normalisation);
            match &domain_index {
                None => Ok(values),
                Some(index) => {
                    let u = pooled
                        .input_of
                        .iter()
                        .map(|&i| Ok(index.of(input_domain(inputs[i])?)))
                        .collect::<Result<Vec<f32>, StageError>>()?;
                    Ok(with_domain_index(
                        &values,
                        channels.len(),
                        pooled.samples,
                        &u,
                    ))
                }
            }
        };
    let model_channels = channels.len() + usize::from(domain_index.is_some());
    let values = model_values(&pooled, &labelled)?;
    let data = SequenceSet::new(
        model_channels,
        samples,
        samples / window,
        values,
        pooled.targets,
    )
    .map_err(StagesError::from)?;
    let target_data = match &adaptation {
        Some(plan) if plan.method.uses_targets() => {
            let pooled = pooled_splits(&unlabelled, frame, &channels, target, window)?;
            if pooled.samples == 0 {
                return Err(StageError::bad_input(
                    "the unlabelled domains' training splits hold no sequence to adapt to",
                ));
            }
            if pooled.samples != samples {
                return Err(StageError::bad_input(format!(
                    "source sequences have {samples} samples, target sequences {}",
                    pooled.samples
                )));
            }
            let n = pooled.input_of.len();
            let states = samples / window;
            Some(
                SequenceSet::new(
                    model_channels,
                    samples,
                    states,
                    model_values(&pooled, &unlabelled)?,
                    vec![0.0; n * states * 2],
                )
                .map_err(StagesError::from)?,
            )
        }
        _ => None,
    };
    if let Some(plan) = &adaptation {
        ctx.metric("source_domains", plan.sources.len() as f64);
        ctx.metric("target_domains", unlabelled_domains as f64);
        if let Some(t) = &target_data {
            ctx.metric("target_sequences", t.len() as f64);
        }
    }
    let (mut model, mut params) = AnyModel::new(&architecture, cfg.seed, &device);
    // The work directory is per cache key (inputs, parameters, seed, version), so this only
    // guards against a checkpoint left by other code under the same key.
    let fingerprint = match &adaptation {
        None => xslider_store::hash_bytes(
            &serde_json::to_vec(&(&architecture, &cfg, &normalisation, data.len()))
                .expect("serialises"),
        ),
        Some(plan) => xslider_store::hash_bytes(
            &serde_json::to_vec(&(
                &architecture,
                &cfg,
                &normalisation,
                data.len(),
                plan,
                target_data.as_ref().map(|t| t.len()),
            ))
            .expect("serialises"),
        ),
    }
    .to_string();
    std::fs::create_dir_all(ctx.work_dir())?;
    let checkpoint_path = ctx.work_dir().join("checkpoint.safetensors");
    let epochs = cfg.epochs;
    let (outcome, epoch_seconds): (TrainOutcome, Vec<(usize, f64)>) = {
        let mut hooks = StageHooks {
            ctx,
            epochs,
            epoch_started: std::time::Instant::now(),
            epoch_seconds: Vec::new(),
            adapted: target_data.is_some(),
        };
        // Augmentation trains on the sources alone: no target set, no objective.
        let mut objective: Option<Box<dyn xslider_models::adapt::AdaptationObjective>> =
            match &adaptation {
                Some(plan) if plan.method.indexed() => Some(Box::new(DomainDiscriminator::new(
                    DomainDiscriminatorConfig {
                        seed: cfg.seed,
                        ..plan.discriminator.clone()
                    },
                ))),
                Some(plan) if plan.method.uses_targets() => Some(Box::new(
                    xslider_models::adapt::JointOt::new(plan.ot.clone()),
                )),
                _ => None,
            };
        let with = target_data
            .as_ref()
            .zip(objective.as_deref_mut())
            .map(|(target, objective)| train::Adaptation { target, objective });
        train::fit_with(
            &mut model,
            &mut params,
            &data,
            with,
            &cfg,
            &fingerprint,
            Some(&checkpoint_path),
            &mut hooks,
        )
        .map(|outcome| (outcome, hooks.epoch_seconds))
        .map_err(StagesError::from)?
    };
    if let Some(epoch) = outcome.resumed_from_epoch {
        tracing::info!(epoch, "resumed from checkpoint");
    }
    // Training cost, of the epochs this execution ran (a resumed one did not see the others).
    if !epoch_seconds.is_empty() {
        let total: f64 = epoch_seconds.iter().map(|(_, s)| s).sum();
        ctx.metric("epoch_time_s", total / epoch_seconds.len() as f64);
        if outcome.resumed_from_epoch.is_none() {
            let to_best: f64 = epoch_seconds
                .iter()
                .filter(|(e, _)| *e <= outcome.best_epoch)
                .map(|(_, s)| s)
                .sum();
            ctx.metric("time_to_best_epoch_s", to_best);
        }
    }
    ctx.metric("epochs_run", outcome.epochs_run as f64);
    ctx.metric("best_epoch", outcome.best_epoch as f64);
    ctx.metric("best_validation_loss", outcome.best_loss);
    ctx.metric("train_sequences", outcome.train_sequences as f64);
    ctx.metric("validation_sequences", outcome.validation_sequences as f64);
    ctx.metric("parameters", params.count() as f64);
    let card = ModelCard {
        architecture,
        target,
        input_frame: frame,
        normalisation,
        target_scale: model.target_scale(),
        window,
        samples,
        domain_index,
        training: TrainingSummary {
            config: cfg,
            epochs_run: outcome.epochs_run,
            best_epoch: outcome.best_epoch,
            best_validation_loss: outcome.best_loss,
            stopped_early: outcome.stopped_early,
            train_sequences: outcome.train_sequences,
            validation_sequences: outcome.validation_sequences,
        },
    };
    let path = ctx.create_output("model");
    save_model(&path, &card, &params)?;
    let path = ctx.create_output("history");
    write_table(&path, &history_table(&outcome.history)?)?;
    Ok(())
}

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
        5
    }
    fn doc(&self) -> &'static str {
        "Trains the paper's deep inertial tracker (CNN g_loc, LSTM g_ar, FC latent, feedback regressor; Cartesian or Polar head) on pooled training splits: MSE, Adam, LR schedule, early stopping, gradient clipping, resumable checkpoints."
    }
    fn params(&self) -> Vec<ParamSpec> {
        let mut params = vec![
            ParamSpec::choice("head", &["cartesian", "polar"], "(dx, dy) or (dd, dphi)")
                .default_str("cartesian"),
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
fn tracker_setup(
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

/// `adapt-tracker`: the tracker trained on labelled source domains and adapted to the other
/// gathered domains, whose labels it never reads.
pub struct AdaptTracker;

impl Stage for AdaptTracker {
    fn reads_axes(&self) -> &'static [&'static str] {
        // The domains' values: which are labelled, CIDA's index.
        &["domain"]
    }
    fn kind(&self) -> &'static str {
        "adapt-tracker"
    }
    fn resources(&self, params: &xslider_pipeline::Params) -> Resources {
        model_resources(params, 240)
    }
    fn version(&self) -> u32 {
        // 2: CIDA and PCIDA; the objective's share of the loss per epoch.
        2
    }
    fn doc(&self) -> &'static str {
        "The deep inertial tracker trained on the labelled source domains (`sources`, values of the gathered segmentations' `domain` axis) and adapted to the other domains' unlabelled training sequences: `method: ot` by the paper's Algorithm 1 (the debiased Sinkhorn divergence on DeepJDOT's joint cost), `cida` and `pcida` by a discriminator regressing the domain index the encoder also takes; `method: augment` is the multi-domain augmentation baseline on the sources alone. Normalisation and model selection use the sources' data only."
    }
    fn params(&self) -> Vec<ParamSpec> {
        let mut params = TrainTracker.params();
        let defaults = xslider_models::adapt::JointOtConfig::default();
        let discriminator = DomainDiscriminatorConfig::default();
        params.extend([
            ParamSpec::choice(
                "method",
                &["augment", "ot", "cida", "pcida"],
                "augment: the pooled sources alone; ot: optimal-transport adaptation to the other domains; cida, pcida: a discriminator regresses the domain index the encoder also takes (PCIDA: its mean and variance)",
            )
            .default_str("ot"),
            ParamSpec::list(
                "sources",
                ParamType::Int {
                    min: None,
                    max: None,
                },
                "the labelled domains; every other gathered domain is an unlabelled target (or give `labelled`)",
            )
            .default_value(ParamValue::List(Vec::new())),
            ParamSpec::int(
                "labelled",
                "the paper's protocol: the k lowest gathered domains are labelled (0: use `sources`)",
            )
            .default_int(0)
            .range(Some(0.0), None),
            ParamSpec::float("alpha", "weight of the latent distance in the joint cost")
                .default_float(defaults.alpha)
                .range(Some(0.0), None),
            ParamSpec::float(
                "lambda_t",
                "weight of the transported target loss in the joint cost",
            )
            .default_float(defaults.lambda_t)
            .range(Some(0.0), None),
            ParamSpec::float(
                "epsilon_relative",
                "Sinkhorn's epsilon as a share of each batch's mean cross cost",
            )
            .default_float(defaults.epsilon_relative)
            .range(Some(1e-6), None),
            ParamSpec::int(
                "ot_points",
                "states of each batch that take part (every k-th, time major)",
            )
            .default_int(defaults.max_points as i64)
            .range(Some(2.0), None),
            ParamSpec::int("ot_iterations", "Sinkhorn iterations per problem at most")
                .default_int(defaults.max_iterations as i64)
                .range(Some(1.0), None),
            ParamSpec::float("ot_weight", "weight of the divergence in the loss")
                .default_float(defaults.weight)
                .range(Some(0.0), None),
            ParamSpec::choice(
                "debias",
                &["joint", "latents"],
                "the self problems on the joint points, or on the latents alone",
            )
            .default_str("joint"),
            ParamSpec::float(
                "cida_weight",
                "CIDA's lambda: the encoder minimises the source loss minus this times the discriminator's loss",
            )
            .default_float(discriminator.weight)
            .range(Some(0.0), None),
            ParamSpec::int("discriminator_hidden", "width of the discriminator's hidden layers")
                .default_int(discriminator.hidden as i64)
                .range(Some(1.0), None),
            ParamSpec::int("discriminator_layers", "hidden layers of the discriminator")
                .default_int(discriminator.hidden_layers as i64)
                .range(Some(0.0), None),
            ParamSpec::float(
                "discriminator_learning_rate",
                "the discriminator's Adam learning rate",
            )
            .default_float(discriminator.learning_rate)
            .range(Some(0.0), None),
            ParamSpec::int(
                "discriminator_steps",
                "discriminator updates per training step",
            )
            .default_int(discriminator.steps as i64)
            .range(Some(0.0), None),
            ParamSpec::int(
                "discriminator_points",
                "states of each batch the discriminator sees (every k-th, time major)",
            )
            .default_int(discriminator.max_points as i64)
            .range(Some(1.0), None),
            ParamSpec::float(
                "log_variance_min",
                "PCIDA: the lowest log-variance of the index the discriminator may predict",
            )
            .default_float(discriminator.log_variance[0]),
            ParamSpec::float(
                "log_variance_max",
                "PCIDA: the highest",
            )
            .default_float(discriminator.log_variance[1]),
        ]);
        params
    }
    fn inputs(&self) -> Vec<InputSpec> {
        vec![InputSpec {
            name: "segments",
            arity: Arity::Many,
            doc: "`segmentation` nodes gathered over `domain`: the sources' training splits are labelled, the others' are not",
        }]
    }
    fn outputs(&self) -> Vec<OutputSpec> {
        model_outputs()
    }
    fn run(&self, ctx: &mut StageContext<'_>) -> Result<(), StageError> {
        let (config, channels, target) = tracker_setup(ctx)?;
        let window = config.window;
        let method = match ctx.string("method")? {
            "augment" => AdaptationMethod::Augment,
            "cida" => AdaptationMethod::Cida,
            "pcida" => AdaptationMethod::Pcida,
            _ => AdaptationMethod::Ot,
        };
        let mut sources: Vec<f64> = ctx.floats("sources")?.to_vec();
        let labelled = ctx.int("labelled")? as usize;
        match (sources.is_empty(), labelled) {
            (true, 0) => {
                return Err(StageError::bad_input(
                    "no labelled domain: give `sources` (domains) or `labelled` (how many of the lowest)",
                ))
            }
            (false, k) if k > 0 => {
                return Err(StageError::bad_input(
                    "`sources` and `labelled` each choose the labelled domains; give one",
                ))
            }
            (true, k) => {
                let mut domains = ctx
                    .input("segments")?
                    .iter()
                    .map(input_domain)
                    .collect::<Result<Vec<_>, _>>()?;
                domains.sort_by(f64::total_cmp);
                domains.dedup();
                if k > domains.len() {
                    return Err(StageError::bad_input(format!(
                        "`labelled: {k}` but only {} domains are gathered",
                        domains.len()
                    )));
                }
                sources = domains[..k].to_vec();
            }
            _ => {}
        }
        let plan = AdaptationPlan {
            method,
            sources,
            ot: xslider_models::adapt::JointOtConfig {
                alpha: ctx.float("alpha")?,
                lambda_t: ctx.float("lambda_t")?,
                epsilon_relative: ctx.float("epsilon_relative")?,
                epsilon: None,
                max_points: ctx.int("ot_points")? as usize,
                max_iterations: ctx.int("ot_iterations")? as usize,
                debias_latents_only: ctx.string("debias")? == "latents",
                weight: ctx.float("ot_weight")?,
            },
            discriminator: DomainDiscriminatorConfig {
                probabilistic: method == AdaptationMethod::Pcida,
                weight: ctx.float("cida_weight")?,
                hidden: ctx.int("discriminator_hidden")? as usize,
                hidden_layers: ctx.int("discriminator_layers")? as usize,
                learning_rate: ctx.float("discriminator_learning_rate")?,
                steps: ctx.int("discriminator_steps")? as usize,
                max_points: ctx.int("discriminator_points")? as usize,
                log_variance: [
                    ctx.float("log_variance_min")?,
                    ctx.float("log_variance_max")?,
                ],
                seed: 0,
            },
        };
        let [lo, hi] = plan.discriminator.log_variance;
        if lo.partial_cmp(&hi) != Some(std::cmp::Ordering::Less) {
            return Err(StageError::bad_input(format!(
                "log_variance_min {} must be below log_variance_max {}",
                plan.discriminator.log_variance[0], plan.discriminator.log_variance[1]
            )));
        }
        ctx.metric("adapted", f64::from(u8::from(method.uses_targets())));
        run_training_with(
            ctx,
            Architecture::Tracker(config),
            target,
            InputFrame::Sensor,
            channels,
            window,
            Some(plan),
        )
    }
}

/// The tracker's input channels: the `channels` parameter, or every channel of the pooled
/// segmentations, which must agree.
fn tracker_channels(ctx: &StageContext<'_>) -> Result<Vec<String>, StageError> {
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

/// Per-state predictions [n, S, 2] of `split` to per-sample world-frame (dx, dy) rows. The
/// Polar head's dphi is the change of the IMU's course, not of the robot's heading, so no
/// method here predicts a heading change for `evaluate`.
pub fn predictions_to_rows(
    split: &SplitTable,
    target: Target,
    window: usize,
    predicted: &[f32],
) -> (Vec<f64>, Vec<f64>) {
    let rows = split.ids.len() * split.length;
    let (mut dx, mut dy) = (Vec::with_capacity(rows), Vec::with_capacity(rows));
    let states = split.length / window;
    for q in 0..split.ids.len() {
        let heading0 = split.initial_heading(q);
        let state = |s: usize, j: usize| predicted[(q * states + s) * 2 + j] as f64;
        let (a, b): (Vec<f64>, Vec<f64>) = (
            (0..states).map(|s| state(s, 0)).collect(),
            (0..states).map(|s| state(s, 1)).collect(),
        );
        let (sin, cos) = heading0.sin_cos();
        let (wx, wy): (Vec<f64>, Vec<f64>) = match target {
            Target::World => (a, b),
            Target::Cartesian => a
                .iter()
                .zip(&b)
                .map(|(&a, &b)| (cos * a - sin * b, sin * a + cos * b))
                .unzip(),
            Target::Polar => displacements_from_polar(&a, &b, heading0),
        };
        for (wx, wy) in wx.iter().zip(&wy) {
            for _ in 0..window {
                dx.push(wx / window as f64);
                dy.push(wy / window as f64);
            }
        }
    }
    (dx, dy)
}

pub struct Predict;

impl Stage for Predict {
    fn reads_axes(&self) -> &'static [&'static str] {
        // A CIDA or PCIDA model takes the test domain's index.
        &["domain"]
    }
    fn kind(&self) -> &'static str {
        "predict"
    }
    fn resources(&self, params: &xslider_pipeline::Params) -> Resources {
        model_resources(params, 30)
    }
    fn version(&self) -> u32 {
        // 2: on the CPU inference runs through the host kernels (other bits).
        // 3: host g_loc instead of burn's conv1d, AVX-512 products (other bits).
        // 4: the Polar head is integrated along the IMU's course; initial conditions recorded.
        4
    }
    fn doc(&self) -> &'static str {
        "Runs a trained model (train-tracker or train-ronin) on a segmentation's test split and writes per-sample world-frame displacements for `evaluate`."
    }
    fn params(&self) -> Vec<ParamSpec> {
        vec![
            ParamSpec::int("batch_size", "sequences per inference batch")
                .default_int(256)
                .range(Some(1.0), None),
            ParamSpec::choice(
                "device",
                &["cpu", "cuda", "libtorch", "libtorch-cuda"],
                "where inference runs",
            )
            .default_str("cpu"),
        ]
    }
    fn inputs(&self) -> Vec<InputSpec> {
        vec![
            InputSpec {
                name: "model",
                arity: Arity::One,
                doc: "a `train-tracker` or `train-ronin` node",
            },
            InputSpec {
                name: "segments",
                arity: Arity::One,
                doc: "the `segmentation` node whose test split is predicted",
            },
        ]
    }
    fn outputs(&self) -> Vec<OutputSpec> {
        vec![OutputSpec {
            name: "predictions",
            format: "parquet",
            doc: "sequence, k, t_ns, dx_m, dy_m (world frame, per sample); the initial conditions given in the schema metadata",
        }]
    }
    fn run(&self, ctx: &mut StageContext<'_>) -> Result<(), StageError> {
        let device =
            xslider_models::device::pick(ctx.string("device")?).map_err(StagesError::from)?;
        let (card, model, params) = load_model(ctx.single_input("model")?.path("model")?, &device)?;
        let (split, data) = model_inputs(&card, ctx.single_input("segments")?, "test")?;
        let predicted = train::predict(&model, &params, &data, ctx.int("batch_size")? as usize);
        let (dx, dy) = predictions_to_rows(&split, card.target, card.window, &predicted);
        let table = predictions_table(
            split.sequence.clone(),
            split.k.clone(),
            split.t_ns.clone(),
            dx,
            dy,
            None,
            &InitialConditions::dead_reckoning(),
        )?;
        let path = ctx.create_output("predictions");
        write_table(&path, &table)?;
        ctx.metric("sequences", split.ids.len() as f64);
        Ok(())
    }
}

/// A model stage asks for two cores, 8 GiB and, where its `device` is a GPU, one GPU.
fn model_resources(params: &xslider_pipeline::Params, time_limit_min: u32) -> Resources {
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
