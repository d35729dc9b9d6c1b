//! Model and training configurations. The defaults are the canonical benchmark configuration
//! of the paper's tracker (and of the PyTorch reference,
//! `tests/benches/python/tracker_reference.py`).

use serde::{Deserialize, Serialize};

use crate::ModelError;

/// What the regressor predicts per state.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Head {
    /// (dx, dy) in the frame of the sequence's initial heading.
    Cartesian,
    /// (dd, dphi): distance travelled and heading change, dphi = pi * tanh(.) in [-pi, pi].
    Polar,
}

impl Head {
    pub fn parse(name: &str) -> Result<Head, ModelError> {
        match name {
            "cartesian" => Ok(Head::Cartesian),
            "polar" => Ok(Head::Polar),
            other => Err(ModelError::Config(format!(
                "head `{other}`: expected cartesian or polar"
            ))),
        }
    }
    pub fn name(self) -> &'static str {
        match self {
            Head::Cartesian => "cartesian",
            Head::Polar => "polar",
        }
    }
}

/// What the Polar head's tanh reads. The paper gives dphi = pi * tanh(.) and nothing about the
/// scale of its argument. Taken literally (`Raw`), dphi in the loss's units is
/// `pi * tanh(u) / sigma_phi`, a slope of pi / sigma_phi at u = 0 (9 on the simulated sessions,
/// whose course changes by 0.35 rad per window at one standard deviation; more on smoother
/// tracks), so the heading output moves that many times as far as the distance output under one
/// learning rate. `Scaled` reads
/// `u * sigma_phi / pi` instead: the same function class (the last layer absorbs any constant
/// factor) and the same bound of +-pi, with slope 1 in the loss's units, as the Cartesian head.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum PolarTanh {
    Raw,
    Scaled,
}

impl PolarTanh {
    pub fn parse(name: &str) -> Result<PolarTanh, ModelError> {
        match name {
            "raw" => Ok(PolarTanh::Raw),
            "scaled" => Ok(PolarTanh::Scaled),
            other => Err(ModelError::Config(format!(
                "polar_tanh `{other}`: expected raw or scaled"
            ))),
        }
    }
    /// Models written before the choice existed read their argument raw.
    fn written_before_the_choice() -> PolarTanh {
        PolarTanh::Raw
    }
    /// The factor on the argument of the tanh, given the heading change's target scale.
    pub fn gain(self, heading_scale: f32) -> f32 {
        match self {
            PolarTanh::Raw => 1.0,
            PolarTanh::Scaled => heading_scale / std::f32::consts::PI,
        }
    }
}

/// The deep inertial tracker: E = g_loc (CNN per window) -> g_ar (LSTM over states) -> L (FC),
/// then the feedback regressor R.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TrackerConfig {
    /// Input channels per sample (9-DoF: accelerometer, gyroscope, magnetometer).
    pub channels: usize,
    /// Samples per window (one state).
    pub window: usize,
    /// Convolution layers of g_loc and their channels.
    pub conv_layers: usize,
    pub conv_channels: usize,
    pub kernel: usize,
    pub lstm_layers: usize,
    pub lstm_hidden: usize,
    pub latent: usize,
    pub regressor_hidden: usize,
    pub head: Head,
    /// The Polar head's tanh argument (unused by the Cartesian head).
    #[serde(default = "PolarTanh::written_before_the_choice")]
    pub polar_tanh: PolarTanh,
    /// Feed the previous estimate back into the regressor (the paper's explicit feedback).
    pub feedback: bool,
    /// The last input channel is the sequence's continuous domain index `u`, constant over the
    /// sequence (CIDA's encoder E(x, u)); an adapted step hands it to the objective. It enters
    /// with the raw samples, where the lever arm acts on every one of them.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub domain_index: bool,
}

impl Default for TrackerConfig {
    fn default() -> Self {
        TrackerConfig {
            channels: 9,
            window: 14,
            conv_layers: 2,
            conv_channels: 64,
            kernel: 3,
            lstm_layers: 2,
            lstm_hidden: 128,
            latent: 64,
            regressor_hidden: 64,
            head: Head::Cartesian,
            polar_tanh: PolarTanh::Scaled,
            feedback: true,
            domain_index: false,
        }
    }
}

impl TrackerConfig {
    pub fn validate(&self) -> Result<(), ModelError> {
        let positive = [
            ("channels", self.channels),
            ("window", self.window),
            ("conv_layers", self.conv_layers),
            ("conv_channels", self.conv_channels),
            ("lstm_layers", self.lstm_layers),
            ("lstm_hidden", self.lstm_hidden),
            ("latent", self.latent),
            ("regressor_hidden", self.regressor_hidden),
        ];
        for (name, value) in positive {
            if value == 0 {
                return Err(ModelError::Config(format!("{name} must be at least 1")));
            }
        }
        if self.domain_index && self.channels < 2 {
            return Err(ModelError::Config(
                "a domain index needs a sensor channel beside it".into(),
            ));
        }
        if self.kernel.is_multiple_of(2) {
            return Err(ModelError::Config(format!(
                "kernel {} must be odd so that padding keeps the window length",
                self.kernel
            )));
        }
        Ok(())
    }
}

/// RoNIN's LSTM variant (`LSTMSeqNetwork`): a stacked LSTM over per-sample features in a
/// gravity-aligned, heading-rotated frame, then Linear -> Linear (no nonlinearity) to a planar
/// velocity per sample.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RoninConfig {
    pub channels: usize,
    pub lstm_layers: usize,
    pub lstm_hidden: usize,
    pub bottleneck: usize,
    /// Samples averaged into one LSTM step: one step per target state (0.2 s by default, where
    /// RoNIN steps every frame of 200 Hz data; see docs/models.md).
    pub window: usize,
}

impl Default for RoninConfig {
    fn default() -> Self {
        RoninConfig {
            channels: 6,
            lstm_layers: 3,
            lstm_hidden: 100,
            bottleneck: 10,
            window: 14,
        }
    }
}

/// The learning-rate schedule over epochs.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Schedule {
    Constant,
    /// Cosine decay from the initial rate to `min_lr_factor` times it over all epochs.
    Cosine,
    /// Multiply by `factor` after `patience` epochs without validation improvement.
    Plateau,
}

impl Schedule {
    pub fn parse(name: &str) -> Result<Schedule, ModelError> {
        match name {
            "constant" => Ok(Schedule::Constant),
            "cosine" => Ok(Schedule::Cosine),
            "plateau" => Ok(Schedule::Plateau),
            other => Err(ModelError::Config(format!(
                "schedule `{other}`: expected constant, cosine or plateau"
            ))),
        }
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TrainConfig {
    pub epochs: usize,
    pub batch_size: usize,
    pub learning_rate: f64,
    pub schedule: Schedule,
    pub min_lr_factor: f64,
    pub plateau_factor: f64,
    pub plateau_patience: usize,
    /// Stop after this many epochs without a better validation loss (0: never).
    pub early_stopping_patience: usize,
    /// Share of training sequences held out for validation.
    pub validation_fraction: f64,
    /// Global L2 norm the gradient is clipped to (0: no clipping).
    pub clip_grad_norm: f64,
    /// A batch loss above this (in normalised units) fails the run as exploded.
    pub max_loss: f64,
    pub weight_decay: f64,
    pub seed: u64,
}

impl Default for TrainConfig {
    fn default() -> Self {
        TrainConfig {
            epochs: 60,
            batch_size: 32,
            learning_rate: 1e-3,
            schedule: Schedule::Cosine,
            min_lr_factor: 0.05,
            plateau_factor: 0.5,
            plateau_patience: 4,
            early_stopping_patience: 10,
            validation_fraction: 0.1,
            clip_grad_norm: 1.0,
            max_loss: 1e6,
            weight_decay: 0.0,
            seed: 0,
        }
    }
}

impl TrainConfig {
    pub fn validate(&self) -> Result<(), ModelError> {
        if self.epochs == 0 || self.batch_size == 0 {
            return Err(ModelError::Config(
                "epochs and batch_size must be at least 1".into(),
            ));
        }
        if !(self.learning_rate > 0.0 && self.learning_rate.is_finite()) {
            return Err(ModelError::Config(format!(
                "learning_rate {} must be positive",
                self.learning_rate
            )));
        }
        if !(0.0..0.9).contains(&self.validation_fraction) {
            return Err(ModelError::Config(format!(
                "validation_fraction {} must be in [0, 0.9)",
                self.validation_fraction
            )));
        }
        Ok(())
    }
}
