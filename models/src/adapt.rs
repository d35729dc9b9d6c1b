//! Domain adaptation objectives on the host training path. An adapted step runs a labelled
//! source batch and an unlabelled target batch through the tracker on the host
//! ([`crate::tracker::Tracker::adapted_step`]); the objective sees both batches' latents and
//! predictions, returns its loss and its gradients with respect to them, and the host backward
//! takes those gradients on: no second encoding on burn's autodiff path.
//!
//! [`JointOt`] is the paper's alignment (Algorithm 1 with DeepJDOT's joint cost): the debiased
//! Sinkhorn divergence between joint points `[sqrt(alpha) z, sqrt(lambda_t / 2) y / sigma]`,
//! labels `y` on the source side and predictions on the target side, so that the cross cost is
//! exactly `alpha |z_s - z_t|^2 + lambda_t loss(y_s, R(z_t))` with the scaled MSE `loss` (the
//! mean over the two components of `((y - y') / sigma)^2`). The plans are solved with the
//! network fixed and the gradient goes through them (the envelope theorem), which is the
//! alternating procedure's "solve for gamma, then update E and R" in one step.

//!
//! On the tensor path of devices ([`crate::tracker::Tracker::tensor_adapted_step`]) an objective
//! may instead give its loss as a burn term on the batch's tensors
//! ([`AdaptationObjective::evaluate_tensors`]); [`JointOt`] does, with the tensor Sinkhorn solve
//! ([`crate::sinkhorn::tensor`]), so that the latents stay on the device.

use burn::tensor::{Int, Tensor, TensorData};
use serde::{Deserialize, Serialize};

use crate::sinkhorn::{sinkhorn_divergence_debiased_on, Cloud, Gradient, SinkhornConfig};

/// Both batches of an adapted step, time major ([S, B, ...]), predictions and labels in
/// physical units.
pub struct AdaptationBatch<'a> {
    pub latent: usize,
    pub target_scale: [f32; 2],
    pub source_steps: usize,
    pub source_batch: usize,
    pub target_steps: usize,
    pub target_batch: usize,
    pub source_latents: &'a [f32],
    pub source_predictions: &'a [f32],
    pub source_labels: &'a [f32],
    pub target_latents: &'a [f32],
    pub target_predictions: &'a [f32],
    /// The continuous domain index of each sequence ([B]), where the model takes one; empty
    /// otherwise.
    pub source_index: &'a [f32],
    pub target_index: &'a [f32],
}

impl AdaptationBatch<'_> {
    /// The time-major states of each batch that take part: every k-th, at most `max` a side.
    pub fn chosen_rows(&self, max: usize) -> (Vec<usize>, Vec<usize>) {
        (
            chosen_rows(self.source_steps * self.source_batch, max),
            chosen_rows(self.target_steps * self.target_batch, max),
        )
    }
}

/// Both batches of an adapted step as the device's tensors: latents one `[B, Z]` tensor per
/// state, predictions and labels `[B, S, 2]` in physical units.
pub struct TensorAdaptationBatch<'a> {
    pub latent: usize,
    pub target_scale: [f32; 2],
    pub source_latents: &'a [Tensor<2>],
    pub source_predictions: &'a Tensor<3>,
    pub source_labels: &'a Tensor<3>,
    pub target_latents: &'a [Tensor<2>],
    pub target_predictions: &'a Tensor<3>,
}

/// An objective's loss as a term of the device's autodiff graph, and its value on the host.
pub struct TensorTerm {
    pub loss: Tensor<1>,
    pub value: f64,
}

/// An objective's loss and its gradients (None: zero) in the batch's layouts.
#[derive(Default)]
pub struct AdaptationTerms {
    pub loss: f64,
    pub d_source_latents: Option<Vec<f32>>,
    pub d_source_predictions: Option<Vec<f32>>,
    pub d_target_latents: Option<Vec<f32>>,
    pub d_target_predictions: Option<Vec<f32>>,
}

/// Target sequences per adapted step as a share of the source batch, by default: equal
/// batches, as DeepJDOT's reference draws them. The transport and the discriminator see at
/// most 256 states a side (`JointOtConfig::max_points`, `DomainDiscriminatorConfig::max_points`)
/// whatever the share, but the states of fewer target sequences are fewer trajectories: in the
/// adaptation experiment at the fair test's scale, half as many target sequences raised OT's
/// error on the unlabelled domains from 1.97 to 3.40 m and PCIDA's from 0.56 to 0.97 m (p90,
/// 3 seeds; docs/models.md), for a step a quarter cheaper. A smaller share is the
/// parameter's to choose (`target_batch_share`).
pub const DEFAULT_TARGET_BATCH_SHARE: f64 = 1.0;

/// A loss over a source and a target batch, with whatever state it keeps between steps (its
/// own parameters and optimiser, say), which goes into the training checkpoint.
pub trait AdaptationObjective {
    fn evaluate(&mut self, batch: &AdaptationBatch<'_>) -> AdaptationTerms;
    /// The same loss as burn operations on the batch's tensors, where the objective has them;
    /// None: the tensor path hands the host values to [`AdaptationObjective::evaluate`].
    fn evaluate_tensors(&mut self, _batch: &TensorAdaptationBatch<'_>) -> Option<TensorTerm> {
        None
    }
    /// The state a resumed training needs to continue to the same bits.
    fn state(&self) -> serde_json::Value {
        serde_json::Value::Null
    }
    fn restore(&mut self, _state: &serde_json::Value) -> Result<(), crate::ModelError> {
        Ok(())
    }
}

/// The hyper-parameters of [`JointOt`]. The paper gives none; the defaults are DeepJDOT's own
/// (its `Deepjdot.py`: `jdot_alpha = 0.01`, `tloss = 1`), with the label part in the units of
/// the source loss (the scaled MSE), so that `lambda_t = 1` weighs the transported target loss
/// as the source loss. Epsilon is a tenth of the batch's mean cross cost.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct JointOtConfig {
    /// Weight of the latent distance in the joint cost.
    pub alpha: f64,
    /// Weight of the transported target loss in the joint cost.
    pub lambda_t: f64,
    /// Epsilon as a fraction of the batch's mean cross cost (scale-free: the latent distances
    /// change as the encoder trains, so an absolute epsilon would change meaning). The mean is
    /// taken as a constant of the step (no gradient flows through it).
    pub epsilon_relative: f64,
    /// An absolute epsilon instead, where given.
    pub epsilon: Option<f64>,
    /// At most this many states of each batch take part, evenly spaced over its states in
    /// time-major order (every k-th); all where the batch has fewer.
    pub max_points: usize,
    pub max_iterations: usize,
    /// Debias on the latents alone (the label coordinates left out of the self problems).
    pub debias_latents_only: bool,
    /// The weight of the divergence in the step's loss.
    pub weight: f64,
}

impl Default for JointOtConfig {
    fn default() -> Self {
        JointOtConfig {
            alpha: 0.01,
            lambda_t: 1.0,
            epsilon_relative: 0.1,
            epsilon: None,
            max_points: 256,
            max_iterations: 100,
            debias_latents_only: false,
            weight: 1.0,
        }
    }
}

/// The paper's optimal-transport alignment (module doc).
pub struct JointOt {
    pub config: JointOtConfig,
    /// Of the last step: the divergence, epsilon, points per side and iterations of the cross
    /// problem, for the training's log.
    pub last: Option<JointOtStep>,
}

#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct JointOtStep {
    pub divergence: f64,
    pub epsilon: f64,
    pub source_points: usize,
    pub target_points: usize,
    pub cross_iterations: usize,
}

/// The rows (time-major states) that take part: every k-th of `rows`, at most `max`.
pub fn chosen_rows(rows: usize, max: usize) -> Vec<usize> {
    let stride = rows.div_ceil(max.max(1)).max(1);
    (0..rows).step_by(stride).collect()
}

impl JointOt {
    pub fn new(config: JointOtConfig) -> JointOt {
        JointOt { config, last: None }
    }

    /// The joint points of one side: latents scaled by sqrt(alpha) beside the 2-D labels or
    /// predictions scaled by sqrt(lambda_t / 2) / sigma; and the two scales.
    fn joint_points(
        &self,
        rows: &[usize],
        latents: &[f32],
        outputs: &[f32],
        latent: usize,
        scale: [f32; 2],
    ) -> (Vec<f64>, f64, [f64; 2]) {
        let za = self.config.alpha.sqrt();
        let ya = [
            (self.config.lambda_t / 2.0).sqrt() / f64::from(scale[0]),
            (self.config.lambda_t / 2.0).sqrt() / f64::from(scale[1]),
        ];
        let mut points = Vec::with_capacity(rows.len() * (latent + 2));
        for &r in rows {
            points.extend(
                latents[r * latent..(r + 1) * latent]
                    .iter()
                    .map(|&z| za * f64::from(z)),
            );
            points.push(ya[0] * f64::from(outputs[r * 2]));
            points.push(ya[1] * f64::from(outputs[r * 2 + 1]));
        }
        (points, za, ya)
    }

    /// The Sinkhorn settings of one step: epsilon from the batch's mean cross cost unless
    /// given, at most `max_iterations` per problem, to a marginal error of 1e-6.
    fn sinkhorn_config(&self, mean_squared_distance: impl FnOnce() -> f64) -> SinkhornConfig {
        let epsilon = self
            .config
            .epsilon
            .unwrap_or_else(|| self.config.epsilon_relative * mean_squared_distance().max(1e-12));
        SinkhornConfig {
            epsilon,
            max_iterations: self.config.max_iterations,
            tolerance: 1e-6,
            check_every: 10,
            scaling: None,
        }
    }

    /// One side's joint points as a `[rows, Z + 2]` tensor: the chosen time-major states'
    /// latents (one `[B, Z]` tensor per state) and outputs (`[B, S, 2]`), scaled as
    /// [`JointOt::joint_points`] scales them.
    fn joint_tensor(
        &self,
        latents: &[Tensor<2>],
        outputs: &Tensor<3>,
        max: usize,
        scale: [f32; 2],
    ) -> Tensor<2> {
        let [batch, steps, _] = outputs.dims();
        let device = outputs.device();
        let rows = chosen_rows(steps * batch, max);
        let indices = Tensor::<1, Int>::from_data(
            TensorData::new(
                rows.iter().map(|&r| r as i64).collect::<Vec<_>>(),
                [rows.len()],
            ),
            &device,
        );
        let z = Tensor::cat(latents.to_vec(), 0).select(0, indices.clone());
        let y = outputs
            .clone()
            .swap_dims(0, 1)
            .reshape([steps * batch, 2])
            .select(0, indices);
        let label_scale = (self.config.lambda_t / 2.0).sqrt();
        let ya = Tensor::<2>::from_data(
            TensorData::new(
                vec![
                    (label_scale / f64::from(scale[0])) as f32,
                    (label_scale / f64::from(scale[1])) as f32,
                ],
                [1, 2],
            ),
            &device,
        );
        Tensor::cat(vec![z.mul_scalar(self.config.alpha.sqrt()), y * ya], 1)
    }
}

impl AdaptationObjective for JointOt {
    fn evaluate(&mut self, batch: &AdaptationBatch<'_>) -> AdaptationTerms {
        let z = batch.latent;
        let d = z + 2;
        let (source_rows, target_rows) = batch.chosen_rows(self.config.max_points);
        let (xs, za, ya) = self.joint_points(
            &source_rows,
            batch.source_latents,
            batch.source_labels,
            z,
            batch.target_scale,
        );
        let (ys, _, _) = self.joint_points(
            &target_rows,
            batch.target_latents,
            batch.target_predictions,
            z,
            batch.target_scale,
        );
        let (x, y) = (Cloud::new(&xs, d), Cloud::new(&ys, d));
        let sinkhorn = self.sinkhorn_config(|| x.mean_squared_distance(&y));
        let epsilon = sinkhorn.epsilon;
        // Debiased on the joint points, or on their latent coordinates alone.
        let self_dim = if self.config.debias_latents_only {
            z
        } else {
            d
        };
        let divergence =
            sinkhorn_divergence_debiased_on::<f32>(&x, &y, self_dim, &sinkhorn, Gradient::Wanted);
        let w = self.config.weight;
        let mut d_source_latents = vec![0.0f32; batch.source_latents.len()];
        for (k, &r) in source_rows.iter().enumerate() {
            for c in 0..z {
                d_source_latents[r * z + c] = (w * za * divergence.gradient_x[k * d + c]) as f32;
            }
        }
        let mut d_target_latents = vec![0.0f32; batch.target_latents.len()];
        let mut d_target_predictions = vec![0.0f32; batch.target_predictions.len()];
        for (k, &r) in target_rows.iter().enumerate() {
            for c in 0..z {
                d_target_latents[r * z + c] = (w * za * divergence.gradient_y[k * d + c]) as f32;
            }
            for c in 0..2 {
                d_target_predictions[r * 2 + c] =
                    (w * ya[c] * divergence.gradient_y[k * d + z + c]) as f32;
            }
        }
        self.last = Some(JointOtStep {
            divergence: divergence.value,
            epsilon,
            source_points: source_rows.len(),
            target_points: target_rows.len(),
            cross_iterations: divergence.cross.iterations,
        });
        AdaptationTerms {
            loss: w * divergence.value,
            d_source_latents: Some(d_source_latents),
            d_source_predictions: None,
            d_target_latents: Some(d_target_latents),
            d_target_predictions: Some(d_target_predictions),
        }
    }

    fn evaluate_tensors(&mut self, batch: &TensorAdaptationBatch<'_>) -> Option<TensorTerm> {
        let max = self.config.max_points;
        let x = self.joint_tensor(
            batch.source_latents,
            batch.source_labels,
            max,
            batch.target_scale,
        );
        let y = self.joint_tensor(
            batch.target_latents,
            batch.target_predictions,
            max,
            batch.target_scale,
        );
        let sinkhorn =
            self.sinkhorn_config(|| crate::sinkhorn::tensor::mean_squared_distance(&x, &y));
        let self_dim = if self.config.debias_latents_only {
            batch.latent
        } else {
            batch.latent + 2
        };
        let (source_points, target_points) = (x.dims()[0], y.dims()[0]);
        let divergence =
            crate::sinkhorn::tensor::sinkhorn_divergence_debiased_on(x, y, self_dim, &sinkhorn);
        let value = f64::from(divergence.value.clone().into_scalar::<f32>());
        self.last = Some(JointOtStep {
            divergence: value,
            epsilon: sinkhorn.epsilon,
            source_points,
            target_points,
            cross_iterations: divergence.iterations[0],
        });
        Some(TensorTerm {
            loss: divergence.value.mul_scalar(self.config.weight),
            value: self.config.weight * value,
        })
    }
}
