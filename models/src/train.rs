//! The training loop every learner shares: mini-batches of sequences in a seeded order, Adam
//! with a learning-rate schedule, global-norm gradient clipping, early stopping on a validation
//! split of the training sequences, divergence checks, and a checkpoint after every epoch from
//! which a killed run resumes to the same result as an uninterrupted one.
//!
//! [`TrainHooks::extra_loss`] adds terms built from burn operations to each batch's loss;
//! [`fit_with`] pairs each batch with a target batch for an adaptation objective
//! ([`crate::adapt`]).

use std::collections::HashMap;
use std::path::Path;

use burn::tensor::{Device, Tensor};
use serde::{Deserialize, Serialize};

use crate::adam::Adam;
use crate::checkpoint::{self, HostTensor};
use crate::config::{Schedule, TrainConfig};
use crate::data::SequenceSet;
use crate::params::{tensor_to_vec, Params};
use crate::rng::SplitMix64;
use crate::ModelError;

/// What the loop needs of a model.
pub trait SequenceModel {
    /// Predictions [B, S, 2] in physical units for inputs [B, T, C].
    fn forward(&self, p: &Params, x: Tensor<3>) -> Tensor<3>;
    /// The batch loss in normalised units (a one-element tensor).
    fn loss(&self, prediction: Tensor<3>, target: Tensor<3>) -> Tensor<1>;
    fn target_scale(&self) -> [f32; 2];
    fn set_target_scale(&mut self, scale: [f32; 2]);
    /// Loss and gradients of one batch with the tracked parameters `p`; `extra` adds loss terms.
    fn train_step(
        &self,
        p: &Params,
        x: Tensor<3>,
        y: Tensor<3>,
        extra: &mut dyn FnMut(&Params) -> Option<Tensor<1>>,
    ) -> Step {
        default_step(self, p, x, y, extra)
    }
    /// A step on a labelled source batch and an unlabelled target batch with an adaptation
    /// objective: the loss (source loss plus the objective's), the gradients, and the
    /// objective's share of the loss. Models without one say so.
    fn adapted_step(
        &self,
        _p: &Params,
        _source: (Tensor<3>, Tensor<3>),
        _target_inputs: Tensor<3>,
        _objective: &mut dyn crate::adapt::AdaptationObjective,
    ) -> Result<(Step, f64), ModelError> {
        Err(ModelError::Config(
            "this model has no adapted training step".into(),
        ))
    }
    /// The latents the paper's analyses compare across domains, for inputs [B, T, C]: one
    /// Z-vector per state, time major (row `s * B + q` is state `s` of sequence `q`), with Z.
    /// None for a model without such a latent space.
    fn latents(&self, _p: &Params, _x: Tensor<3>) -> Option<(Vec<f32>, usize)> {
        None
    }
    /// Transforms a training batch's host values ([B, T, C] inputs, [B, S, 2] targets) before
    /// the step (RoNIN's random yaw), drawing from `rng`. Training only.
    fn augment(
        &self,
        _inputs: &mut [f32],
        _targets: &mut [f32],
        _batch: usize,
        _rng: &mut SplitMix64,
    ) {
    }
}

/// One training step's loss value and the gradient of every parameter (in order).
pub struct Step {
    pub loss: f64,
    pub grads: Vec<Option<Tensor<1>>>,
}

/// The plain step: forward, loss (plus `extra`), one backward pass through burn's autodiff.
pub fn default_step<M: SequenceModel + ?Sized>(
    model: &M,
    p: &Params,
    x: Tensor<3>,
    y: Tensor<3>,
    extra: &mut dyn FnMut(&Params) -> Option<Tensor<1>>,
) -> Step {
    let mut loss = model.loss(model.forward(p, x), y);
    if let Some(term) = extra(p) {
        loss = loss + term;
    }
    let value = loss.clone().into_scalar::<f32>() as f64;
    let grads = loss.backward();
    Step {
        loss: value,
        grads: p
            .entries
            .iter()
            .map(|param| param.value.grad(&grads).map(|g| g.without_autodiff()))
            .collect(),
    }
}

/// The gradient at each per-step leaf [B, H] as one [S, B, H] host array (zero where a leaf got
/// none).
pub fn leaf_gradients(leaves: &[Tensor<2>], grads: &burn::tensor::Gradients) -> Vec<f32> {
    let mut out = Vec::new();
    for leaf in leaves {
        let [b, h] = leaf.dims();
        match leaf.grad(grads) {
            Some(g) => out.extend(tensor_to_vec(g)),
            None => out.extend(std::iter::repeat_n(0.0, b * h)),
        }
    }
    out
}

/// Every parameter's gradient: burn's (`autodiff`) plus the host-computed ones, summed.
pub fn combine_gradients(
    p: &Params,
    autodiff: Option<&burn::tensor::Gradients>,
    host: Vec<(usize, Vec<f32>)>,
) -> Vec<Option<Tensor<1>>> {
    let mut grads: Vec<Option<Tensor<1>>> = p
        .entries
        .iter()
        .map(|param| {
            autodiff
                .and_then(|grads| param.value.grad(grads))
                .map(|g| g.without_autodiff())
        })
        .collect();
    let device = p.device.clone().without_autodiff();
    for (index, values) in host {
        let n = values.len();
        let g = Tensor::<1>::from_data(burn::tensor::TensorData::new(values, [n]), &device);
        grads[index] = Some(match grads[index].take() {
            Some(existing) => existing + g,
            None => g,
        });
    }
    grads
}

/// Per-step [B, H] tensors on `device` from a [S, B, H] host array.
pub fn step_tensors(
    values: &[f32],
    steps: usize,
    batch: usize,
    hidden: usize,
    device: &Device,
) -> Vec<Tensor<2>> {
    (0..steps)
        .map(|k| {
            Tensor::from_data(
                burn::tensor::TensorData::new(
                    values[k * batch * hidden..(k + 1) * batch * hidden].to_vec(),
                    [batch, hidden],
                ),
                device,
            )
        })
        .collect()
}

/// Mean squared error of `prediction` against `target`, both divided by `scale` per component.
pub fn scaled_mse(prediction: Tensor<3>, target: Tensor<3>, scale: [f32; 2]) -> Tensor<1> {
    let device = prediction.device();
    let inverse = Tensor::<3>::from_data(
        burn::tensor::TensorData::new(vec![1.0 / scale[0], 1.0 / scale[1]], [1, 1, 2]),
        &device,
    );
    ((prediction - target) * inverse).powi_scalar(2).mean()
}

/// One epoch's figures, as they go into the registry's series and the training history.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EpochRecord {
    pub epoch: usize,
    pub train_loss: f64,
    pub validation_loss: f64,
    pub learning_rate: f64,
    pub grad_norm_mean: f64,
    /// Batches whose gradient norm exceeded the clipping threshold.
    pub clipped_batches: usize,
    /// The adaptation objective's share of the training loss (0 without one).
    #[serde(default)]
    pub adaptation_loss: f64,
}

/// The loop's state between epochs: everything a resumed run needs besides the tensors.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct LoopState {
    /// Epochs completed.
    pub epoch: usize,
    pub rng_state: u64,
    pub learning_rate: f64,
    pub best_loss: f64,
    pub best_epoch: usize,
    pub epochs_without_improvement: usize,
    pub epochs_since_decay: usize,
    pub stopped_early: bool,
    pub history: Vec<EpochRecord>,
    /// Identifies the run a checkpoint belongs to (configuration and data).
    pub fingerprint: String,
}

#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct TrainOutcome {
    pub epochs_run: usize,
    pub best_epoch: usize,
    pub best_loss: f64,
    pub stopped_early: bool,
    pub resumed_from_epoch: Option<usize>,
    pub train_sequences: usize,
    pub validation_sequences: usize,
    pub history: Vec<EpochRecord>,
}

/// Callbacks of the loop. Returning an error stops training (a cancelled run keeps its last
/// checkpoint).
pub trait TrainHooks<M: ?Sized> {
    fn batch(&mut self, _epoch: usize, _done: usize, _total: usize) -> Result<(), ModelError> {
        Ok(())
    }
    fn epoch(&mut self, _record: &EpochRecord) -> Result<(), ModelError> {
        Ok(())
    }
    /// Extra loss terms for this batch, computed with the tracked parameters.
    fn extra_loss(&mut self, _model: &M, _params: &Params, _epoch: usize) -> Option<Tensor<1>> {
        None
    }
}

/// Hooks that do nothing.
pub struct NoHooks;
impl<M: ?Sized> TrainHooks<M> for NoHooks {}

/// Splits `n` sequences into (train, validation) indices, deterministically from `seed`.
pub fn validation_split(n: usize, fraction: f64, seed: u64) -> (Vec<usize>, Vec<usize>) {
    let mut order: Vec<usize> = (0..n).collect();
    SplitMix64::new(seed ^ 0x7661_6c69_6461_7465).shuffle(&mut order);
    let mut n_val = (fraction * n as f64).round() as usize;
    if fraction > 0.0 && n >= 2 {
        n_val = n_val.clamp(1, n - 1);
    }
    let mut validation = order[..n_val].to_vec();
    let mut train = order[n_val..].to_vec();
    validation.sort_unstable();
    train.sort_unstable();
    (train, validation)
}

fn learning_rate(cfg: &TrainConfig, epoch: usize, current: f64) -> f64 {
    match cfg.schedule {
        Schedule::Constant | Schedule::Plateau => current,
        Schedule::Cosine => {
            let progress = epoch as f64 / cfg.epochs.max(1) as f64;
            let floor = cfg.min_lr_factor;
            cfg.learning_rate
                * (floor + (1.0 - floor) * 0.5 * (1.0 + (std::f64::consts::PI * progress).cos()))
        }
    }
}

/// Mean loss of `params` over sequences `indices`, without gradients.
pub fn evaluate_loss<M: SequenceModel + ?Sized>(
    model: &M,
    params: &Params,
    data: &SequenceSet,
    indices: &[usize],
    batch: usize,
) -> f64 {
    let mut total = 0.0;
    for chunk in indices.chunks(batch.max(1)) {
        let x = data.input_batch(chunk, &params.device);
        let y = data.target_batch(chunk, &params.device);
        let loss = model.loss(model.forward(params, x), y);
        total += loss.into_scalar::<f32>() as f64 * chunk.len() as f64;
    }
    total / indices.len().max(1) as f64
}

/// Predictions [n, S, 2] (physical units) for every sequence of `data`.
pub fn predict<M: SequenceModel + ?Sized>(
    model: &M,
    params: &Params,
    data: &SequenceSet,
    batch: usize,
) -> Vec<f32> {
    let indices: Vec<usize> = (0..data.len()).collect();
    let mut out = Vec::with_capacity(data.len() * data.states * 2);
    for chunk in indices.chunks(batch.max(1)) {
        let x = data.input_batch(chunk, &params.device);
        out.extend(tensor_to_vec(model.forward(params, x)));
    }
    out
}

fn host_tensors(prefix: &str, params: &Params, values: &[Vec<f32>]) -> Vec<HostTensor> {
    params
        .entries
        .iter()
        .zip(values)
        .map(|(p, v)| HostTensor {
            name: format!("{prefix}{}", p.name),
            shape: p.shape.clone(),
            values: v.clone(),
        })
        .collect()
}

fn vectors_of(tensors: &[Tensor<1>]) -> Vec<Vec<f32>> {
    tensors.iter().map(|t| tensor_to_vec(t.clone())).collect()
}

struct Checkpointed {
    params: Vec<Vec<f32>>,
    best: Vec<Vec<f32>>,
    adam_m: Vec<Vec<f32>>,
    adam_v: Vec<Vec<f32>>,
    adam_step: u64,
    state: LoopState,
    /// An adaptation objective's state, where the training had one.
    objective: Option<serde_json::Value>,
}

fn save_checkpoint(
    path: &Path,
    params: &Params,
    best: &[Vec<f32>],
    adam: &Adam,
    state: &LoopState,
    objective: Option<&serde_json::Value>,
) -> Result<(), ModelError> {
    let mut tensors = host_tensors("model.", params, &params.to_host());
    tensors.extend(host_tensors("best.", params, best));
    tensors.extend(host_tensors("adam.m.", params, &vectors_of(&adam.m)));
    tensors.extend(host_tensors("adam.v.", params, &vectors_of(&adam.v)));
    let mut metadata = HashMap::new();
    metadata.insert("format".into(), "xslider-checkpoint/1".into());
    metadata.insert("adam_step".into(), adam.step.to_string());
    metadata.insert(
        "loop".into(),
        serde_json::to_string(state).expect("serialises"),
    );
    if let Some(objective) = objective {
        metadata.insert("objective".into(), objective.to_string());
    }
    checkpoint::write(path, &tensors, metadata)
}

fn load_checkpoint(path: &Path, params: &Params) -> Result<Checkpointed, ModelError> {
    let (tensors, metadata) = checkpoint::read(path)?;
    let bad = |message: String| ModelError::Checkpoint {
        path: path.to_owned(),
        message,
    };
    let by_name: HashMap<&str, &HostTensor> =
        tensors.iter().map(|t| (t.name.as_str(), t)).collect();
    let group = |prefix: &str| -> Result<Vec<Vec<f32>>, ModelError> {
        params
            .entries
            .iter()
            .map(|p| {
                let name = format!("{prefix}{}", p.name);
                match by_name.get(name.as_str()) {
                    Some(t) if t.shape == p.shape => Ok(t.values.clone()),
                    Some(t) => Err(bad(format!(
                        "{name} has shape {:?}, the model expects {:?}",
                        t.shape, p.shape
                    ))),
                    None => Err(bad(format!("{name} is missing"))),
                }
            })
            .collect()
    };
    let state: LoopState = serde_json::from_str(
        metadata
            .get("loop")
            .ok_or_else(|| bad("no loop state".into()))?,
    )
    .map_err(|e| bad(format!("loop state: {e}")))?;
    Ok(Checkpointed {
        params: group("model.")?,
        best: group("best.")?,
        adam_m: group("adam.m.")?,
        adam_v: group("adam.v.")?,
        adam_step: metadata
            .get("adam_step")
            .and_then(|s| s.parse().ok())
            .ok_or_else(|| bad("no adam_step".into()))?,
        state,
        objective: metadata
            .get("objective")
            .map(|text| serde_json::from_str(text))
            .transpose()
            .map_err(|e| bad(format!("objective state: {e}")))?,
    })
}

fn to_device(values: Vec<Vec<f32>>, like: &Params) -> Result<Vec<Tensor<1>>, ModelError> {
    let mut copy = like.clone();
    copy.set_host(values)?;
    Ok(copy.entries.into_iter().map(|p| p.value).collect())
}

/// Trains `params` of `model` on `data`; on return `params` holds the best parameters (by
/// validation loss). With `checkpoint`, the state is saved after every epoch and a run finding a
/// checkpoint of the same `fingerprint` continues from it.
pub fn fit<M: SequenceModel + ?Sized>(
    model: &mut M,
    params: &mut Params,
    data: &SequenceSet,
    cfg: &TrainConfig,
    fingerprint: &str,
    checkpoint: Option<&Path>,
    hooks: &mut dyn TrainHooks<M>,
) -> Result<TrainOutcome, ModelError> {
    fit_with(
        model,
        params,
        data,
        None,
        cfg,
        fingerprint,
        checkpoint,
        hooks,
    )
}

/// What an adapted training adds: unlabelled target sequences and the objective.
pub struct Adaptation<'a> {
    pub target: &'a SequenceSet,
    pub objective: &'a mut dyn crate::adapt::AdaptationObjective,
    /// Target sequences per step as a share of the source batch (rounded up, at least one).
    pub target_batch_share: f64,
}

impl Adaptation<'_> {
    /// The target sequences that go with a source batch of `source_batch`.
    pub fn target_batch_size(&self, source_batch: usize) -> usize {
        ((self.target_batch_share * source_batch as f64).ceil() as usize).max(1)
    }
}

/// The target sequences of batch `b` of an epoch: a shuffle of all of them drawn from the seed
/// and the epoch alone (so a resumed run draws the same), taken `size` at a time, cyclically.
fn target_batch(n: usize, size: usize, seed: u64, epoch: usize, b: usize) -> Vec<usize> {
    let mut order: Vec<usize> = (0..n).collect();
    SplitMix64::new(seed ^ 0x7461_7267_6574_0000 ^ (epoch as u64).wrapping_mul(0x9E37_79B9))
        .shuffle(&mut order);
    (0..size).map(|k| order[(b * size + k) % n]).collect()
}

/// [`fit`] with an adaptation: every training batch of `data` (the labelled sources) is paired
/// with a batch of the target's sequences and the step is the model's adapted step. The
/// objective's state is checkpointed with the rest. Validation (and so model selection) is on
/// the sources' validation split alone: no target label is read.
#[allow(clippy::too_many_arguments)]
pub fn fit_with<M: SequenceModel + ?Sized>(
    model: &mut M,
    params: &mut Params,
    data: &SequenceSet,
    adaptation: Option<Adaptation<'_>>,
    cfg: &TrainConfig,
    fingerprint: &str,
    checkpoint: Option<&Path>,
    hooks: &mut dyn TrainHooks<M>,
) -> Result<TrainOutcome, ModelError> {
    check_training_inputs(data, adaptation.as_ref(), cfg)?;
    let (train_idx, val_idx) = validation_split(data.len(), cfg.validation_fraction, cfg.seed);
    model.set_target_scale(data.target_scale(&train_idx));
    let adam = Adam::new(params);
    let best = params.to_host();
    let state = initial_state(cfg, fingerprint);
    let mut fit = Fit {
        model,
        params,
        data,
        adaptation,
        cfg,
        hooks,
        batches: train_idx.len().div_ceil(cfg.batch_size),
        train_idx,
        val_idx,
        adam,
        best,
        state,
    };
    let resumed_from_epoch = match checkpoint.filter(|p| p.exists()) {
        Some(path) => fit.resume(path, fingerprint)?,
        None => None,
    };
    while fit.state.epoch < cfg.epochs && !fit.state.stopped_early {
        let record = fit.epoch()?;
        if let Some(path) = checkpoint {
            fit.save(path)?;
        }
        fit.hooks.epoch(&record)?;
    }
    fit.finish(resumed_from_epoch)
}

/// Refuses a training with nothing to train on, or nothing to adapt to, before any work.
fn check_training_inputs(
    data: &SequenceSet,
    adaptation: Option<&Adaptation<'_>>,
    cfg: &TrainConfig,
) -> Result<(), ModelError> {
    if let Some(a) = adaptation {
        if a.target.is_empty() {
            return Err(ModelError::Data("no target sequence to adapt to".into()));
        }
    }
    cfg.validate()?;
    if data.is_empty() {
        return Err(ModelError::Data("no training sequence".into()));
    }
    Ok(())
}

/// The state of a run that has not trained yet.
fn initial_state(cfg: &TrainConfig, fingerprint: &str) -> LoopState {
    LoopState {
        epoch: 0,
        rng_state: SplitMix64::new(cfg.seed ^ 0x6261_7463_6865_7321).state(),
        learning_rate: cfg.learning_rate,
        best_loss: f64::INFINITY,
        best_epoch: 0,
        epochs_without_improvement: 0,
        epochs_since_decay: 0,
        stopped_early: false,
        history: Vec::new(),
        fingerprint: fingerprint.to_owned(),
    }
}

/// A training under way: what it reads, and the optimiser, best parameters and loop state a
/// checkpoint keeps.
struct Fit<'r, 'a, M: ?Sized> {
    model: &'r M,
    params: &'r mut Params,
    data: &'r SequenceSet,
    adaptation: Option<Adaptation<'a>>,
    cfg: &'r TrainConfig,
    hooks: &'r mut dyn TrainHooks<M>,
    train_idx: Vec<usize>,
    val_idx: Vec<usize>,
    /// Training batches per epoch.
    batches: usize,
    adam: Adam,
    best: Vec<Vec<f32>>,
    state: LoopState,
}

/// Sums over an epoch's batches.
#[derive(Default)]
struct BatchTotals {
    loss: f64,
    norm: f64,
    clipped: usize,
    adaptation: f64,
}

impl<M: SequenceModel + ?Sized> Fit<'_, '_, M> {
    /// Continues from the checkpoint at `path` if it is of this run (by `fingerprint`): the
    /// epoch it had reached, or None where it belongs to another run and is ignored.
    fn resume(&mut self, path: &Path, fingerprint: &str) -> Result<Option<usize>, ModelError> {
        let saved = load_checkpoint(path, self.params)?;
        if saved.state.fingerprint != fingerprint {
            return Ok(None);
        }
        if let (Some(a), Some(objective)) = (self.adaptation.as_mut(), &saved.objective) {
            a.objective.restore(objective)?;
        }
        self.params.set_host(saved.params)?;
        self.best = saved.best;
        self.adam.m = to_device(saved.adam_m, self.params)?;
        self.adam.v = to_device(saved.adam_v, self.params)?;
        self.adam.step = saved.adam_step;
        let epoch = saved.state.epoch;
        self.state = saved.state;
        Ok(Some(epoch))
    }

    /// One epoch: the batches in a fresh shuffle, then validation, model selection and the
    /// schedule, leaving the state at the next epoch.
    fn epoch(&mut self) -> Result<EpochRecord, ModelError> {
        let epoch = self.state.epoch;
        let lr = learning_rate(self.cfg, epoch, self.state.learning_rate);
        let mut rng = SplitMix64::new(self.state.rng_state);
        let totals = self.train_batches(epoch, lr, &mut rng)?;
        let train_loss = totals.loss / self.train_idx.len() as f64;
        let validation_loss = self.validation_loss(epoch, train_loss)?;
        self.select(epoch, validation_loss);
        let record = EpochRecord {
            epoch,
            train_loss,
            validation_loss,
            learning_rate: lr,
            grad_norm_mean: totals.norm / self.batches as f64,
            clipped_batches: totals.clipped,
            adaptation_loss: totals.adaptation / self.train_idx.len() as f64,
        };
        self.state.history.push(record.clone());
        self.state.rng_state = rng.state();
        self.state.epoch += 1;
        Ok(record)
    }

    /// Steps through the training sequences in an order shuffled by `rng`, which augmentation
    /// then draws from, batch after batch.
    fn train_batches(
        &mut self,
        epoch: usize,
        lr: f64,
        rng: &mut SplitMix64,
    ) -> Result<BatchTotals, ModelError> {
        let mut order = self.train_idx.clone();
        rng.shuffle(&mut order);
        let mut totals = BatchTotals::default();
        for (b, chunk) in order.chunks(self.cfg.batch_size).enumerate() {
            self.hooks.batch(epoch, b, self.batches)?;
            let tracked = self.params.tracked();
            let (step, share) = self.batch_step(&tracked, (epoch, b), chunk, rng)?;
            if let Some(share) = share {
                totals.adaptation += share * chunk.len() as f64;
            }
            let value = step.loss;
            check_batch_loss(value, self.cfg.max_loss, epoch, b)?;
            let (cfg, grads) = (self.cfg, step.grads);
            let norm =
                self.adam
                    .update(self.params, grads, lr, cfg.clip_grad_norm, cfg.weight_decay);
            if !norm.is_finite() {
                return Err(ModelError::Diverged {
                    epoch,
                    batch: b,
                    loss: value,
                    why: "the gradient is not finite",
                });
            }
            if cfg.clip_grad_norm > 0.0 && norm > cfg.clip_grad_norm {
                totals.clipped += 1;
            }
            totals.loss += value * chunk.len() as f64;
            totals.norm += norm;
        }
        Ok(totals)
    }

    /// The loss and gradients of batch `b` of `epoch` at the `tracked` parameters, with the
    /// adaptation objective's share of the loss where there is one.
    fn batch_step(
        &mut self,
        tracked: &Params,
        (epoch, b): (usize, usize),
        chunk: &[usize],
        rng: &mut SplitMix64,
    ) -> Result<(Step, Option<f64>), ModelError> {
        let (model, data) = (self.model, self.data);
        let (mut inputs, mut targets) = (data.input_values(chunk), data.target_values(chunk));
        model.augment(&mut inputs, &mut targets, chunk.len(), rng);
        let x = data.to_input_tensor(inputs, chunk.len(), &tracked.device);
        let y = data.to_target_tensor(targets, chunk.len(), &tracked.device);
        match self.adaptation.as_mut() {
            None => {
                let hooks = &mut *self.hooks;
                let mut extra = |p: &Params| hooks.extra_loss(model, p, epoch);
                Ok((model.train_step(tracked, x, y, &mut extra), None))
            }
            Some(a) => {
                let size = a.target_batch_size(chunk.len());
                let chosen = target_batch(a.target.len(), size, self.cfg.seed, epoch, b);
                let xt = a.target.input_batch(&chosen, &tracked.device);
                let (step, share) = model.adapted_step(tracked, (x, y), xt, &mut *a.objective)?;
                Ok((step, Some(share)))
            }
        }
    }

    /// The epoch's loss on the validation split (the training loss where there is none).
    fn validation_loss(&self, epoch: usize, train_loss: f64) -> Result<f64, ModelError> {
        let validation_loss = if self.val_idx.is_empty() {
            train_loss
        } else {
            evaluate_loss(self.model, self.params, self.data, &self.val_idx, 256)
        };
        if !validation_loss.is_finite() {
            return Err(ModelError::Diverged {
                epoch,
                batch: self.batches,
                loss: validation_loss,
                why: "the validation loss is not finite",
            });
        }
        Ok(validation_loss)
    }

    /// Keeps the parameters of a new best validation loss, decays the learning rate on a
    /// plateau, and stops after `early_stopping_patience` epochs without improvement.
    fn select(&mut self, epoch: usize, validation_loss: f64) {
        let (cfg, state) = (self.cfg, &mut self.state);
        if validation_loss < state.best_loss {
            state.best_loss = validation_loss;
            state.best_epoch = epoch;
            state.epochs_without_improvement = 0;
            state.epochs_since_decay = 0;
            self.best = self.params.to_host();
        } else {
            state.epochs_without_improvement += 1;
            state.epochs_since_decay += 1;
        }
        if cfg.schedule == Schedule::Plateau && state.epochs_since_decay >= cfg.plateau_patience {
            state.learning_rate *= cfg.plateau_factor;
            state.epochs_since_decay = 0;
        }
        if cfg.early_stopping_patience > 0
            && state.epochs_without_improvement >= cfg.early_stopping_patience
        {
            state.stopped_early = true;
        }
    }

    fn save(&self, path: &Path) -> Result<(), ModelError> {
        let objective = self.adaptation.as_ref().map(|a| a.objective.state());
        save_checkpoint(
            path,
            self.params,
            &self.best,
            &self.adam,
            &self.state,
            objective.as_ref(),
        )
    }

    /// Leaves the best parameters in place and sums the run up.
    fn finish(self, resumed_from_epoch: Option<usize>) -> Result<TrainOutcome, ModelError> {
        self.params.set_host(self.best)?;
        Ok(TrainOutcome {
            epochs_run: self.state.epoch,
            best_epoch: self.state.best_epoch,
            best_loss: self.state.best_loss,
            stopped_early: self.state.stopped_early,
            resumed_from_epoch,
            train_sequences: self.train_idx.len(),
            validation_sequences: self.val_idx.len(),
            history: self.state.history,
        })
    }
}

/// Refuses a batch loss that is not finite or is past `max_loss`.
fn check_batch_loss(
    loss: f64,
    max_loss: f64,
    epoch: usize,
    batch: usize,
) -> Result<(), ModelError> {
    let why = if !loss.is_finite() {
        "the loss is not finite"
    } else if loss > max_loss {
        "the loss exploded past max_loss"
    } else {
        return Ok(());
    };
    Err(ModelError::Diverged {
        epoch,
        batch,
        loss,
        why,
    })
}
