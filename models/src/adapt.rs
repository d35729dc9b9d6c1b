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

/// An objective's loss and its gradients (None: zero) in the batch's layouts.
#[derive(Default)]
pub struct AdaptationTerms {
    pub loss: f64,
    pub d_source_latents: Option<Vec<f32>>,
    pub d_source_predictions: Option<Vec<f32>>,
    pub d_target_latents: Option<Vec<f32>>,
    pub d_target_predictions: Option<Vec<f32>>,
}

/// Target sequences per adapted step as a share of the source batch, by default. The transport
/// and the discriminator see at most 256 states a side (`JointOtConfig::max_points`,
/// `DomainDiscriminatorConfig::max_points`); half of a batch of 32 sequences of 100 states still
/// gives 1,600 target states to draw them from (every 6th), while the target's forward and
/// backward, which cost as much per sequence as the source's, are half the work of an equal
/// batch. DeepJDOT's reference draws equal batches: a share of 1 reproduces that.
pub const DEFAULT_TARGET_BATCH_SHARE: f64 = 0.5;

/// A loss over a source and a target batch, with whatever state it keeps between steps (its
/// own parameters and optimiser, say), which goes into the training checkpoint.
pub trait AdaptationObjective {
    fn evaluate(&mut self, batch: &AdaptationBatch<'_>) -> AdaptationTerms;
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
        let epsilon = self.config.epsilon.unwrap_or_else(|| {
            self.config.epsilon_relative * x.mean_squared_distance(&y).max(1e-12)
        });
        let sinkhorn = SinkhornConfig {
            epsilon,
            max_iterations: self.config.max_iterations,
            tolerance: 1e-6,
            check_every: 10,
            scaling: None,
        };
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
}
