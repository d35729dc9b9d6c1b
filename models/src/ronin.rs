//! The RoNIN baseline (Herath et al. 2020), LSTM variant, adapted as the paper did: the IMU's
//! accelerometer and gyroscope are rotated with the BNO055 heading into a gravity-aligned world
//! frame (done by the caller), a stacked LSTM runs over them, and Linear -> Linear (no
//! nonlinearity between, as `LSTMSeqNetwork`) regresses the planar displacement per step in that
//! frame. The loss compares integrated positions (RoNIN's `GlobalPosLoss`, mode "full"), and
//! training rotates each sequence by a random yaw (`RandomHoriRotateSeq`).
//!
//! Input channels: [gyr_x, gyr_y, gyr_z, acc_x, acc_y, acc_z] in the world frame, with the
//! horizontal pairs (0, 1) and (3, 4) scaled alike so that a yaw rotation keeps them consistent.

use burn::tensor::{Device, Tensor};

use crate::config::RoninConfig;
use crate::host_lstm::{stack_backward, stack_forward, stack_states};
use crate::lstm::Lstm;
use crate::params::tensor_to_vec;
use crate::params::{Init, Params};
use crate::rng::SplitMix64;
use crate::tracker::{is_cpu, linear};
use crate::train::{
    combine_gradients, default_step, leaf_gradients, scaled_mse, step_tensors, SequenceModel, Step,
};

#[derive(Clone, Debug)]
pub struct Ronin {
    pub config: RoninConfig,
    pub target_scale: [f32; 2],
    lstm: Lstm,
    /// Run the LSTM with `host_lstm` (set for the CPU backend).
    host_lstm: bool,
    fc1: (usize, usize),
    fc2: (usize, usize),
}

impl Ronin {
    /// Where the LSTM runs: on the host (the CPU backend's default) or as tensor operations.
    pub fn with_lstm(mut self, path: crate::LstmPath) -> Ronin {
        self.host_lstm = path == crate::LstmPath::Host;
        self
    }

    pub fn new(config: RoninConfig, seed: u64, device: &Device) -> (Ronin, Params) {
        let mut rng = SplitMix64::new(seed ^ 0x726f_6e69_6e21);
        let mut params = Params::new(device);
        let lstm = Lstm::new(
            "lstm",
            config.channels,
            config.lstm_hidden,
            config.lstm_layers,
            &mut params,
            &mut rng,
        );
        let mut linear_params = |name: &str, fan_in: usize, fan_out: usize| {
            let init = Init::Uniform(1.0 / (fan_in as f64).sqrt());
            (
                params.add(
                    &format!("{name}.weight"),
                    &[fan_out, fan_in],
                    init,
                    &mut rng,
                ),
                params.add(&format!("{name}.bias"), &[fan_out], init, &mut rng),
            )
        };
        let fc1 = linear_params("linear1", config.lstm_hidden, config.bottleneck);
        let fc2 = linear_params("linear2", config.bottleneck, 2);
        (
            Ronin {
                config,
                target_scale: [1.0, 1.0],
                lstm,
                host_lstm: is_cpu(device),
                fc1,
                fc2,
            },
            params,
        )
    }
}

impl Ronin {
    /// The mean of each window of samples: [B, S, C] on the host.
    fn window_means(&self, x: Tensor<3>) -> (Vec<f32>, usize, usize) {
        let [b, t, c] = x.dims();
        let w = self.config.window;
        let s = t / w;
        let values = tensor_to_vec(x);
        let mut means = vec![0.0f32; b * s * c];
        for row in 0..b * s {
            for k in 0..w {
                let at = (row * w + k) * c;
                for j in 0..c {
                    means[row * c + j] += values[at + j];
                }
            }
        }
        let inv = 1.0 / w as f32;
        means.iter_mut().for_each(|v| *v *= inv);
        (means, b, s)
    }

    /// Linear -> Linear on each step's LSTM state, scaled to physical units: [B, S, 2].
    fn head(&self, p: &Params, states: Vec<Tensor<2>>) -> Tensor<3> {
        let scale = Tensor::<2>::from_data(
            burn::tensor::TensorData::new(self.target_scale.to_vec(), [1, 2]),
            &p.device,
        );
        let out: Vec<Tensor<2>> = states
            .into_iter()
            .map(|h| linear(p, self.fc2, linear(p, self.fc1, h)) * scale.clone())
            .collect();
        Tensor::stack(out, 1)
    }
}

/// The horizontal channel pairs a yaw rotation acts on.
const HORIZONTAL_PAIRS: [(usize, usize); 2] = [(0, 1), (3, 4)];

impl SequenceModel for Ronin {
    fn forward(&self, p: &Params, x: Tensor<3>) -> Tensor<3> {
        if self.host_lstm && !p.device.is_autodiff() {
            let (means, b, s) = self.window_means(x);
            let top = stack_states(&self.lstm.host_layers(p), &means, b, s);
            return self.head(
                p,
                step_tensors(&top, s, b, self.config.lstm_hidden, &p.device),
            );
        }
        let [b, t, c] = x.dims();
        let w = self.config.window;
        let s = t / w;
        // The inputs are data (no gradient), so cutting them into steps costs nothing backwards.
        let steps_in = x.reshape([b, s, w, c]).mean_dim(2).reshape([b, s, c]);
        let steps: Vec<Tensor<2>> = (0..s)
            .map(|k| steps_in.clone().narrow(1, k, 1).reshape([b, c]))
            .collect();
        self.head(p, self.lstm.forward(p, steps))
    }

    /// On the CPU: the LSTM on the host, burn's autodiff for the head and the loss.
    fn train_step(
        &self,
        p: &Params,
        x: Tensor<3>,
        y: Tensor<3>,
        extra: &mut dyn FnMut(&Params) -> Option<Tensor<1>>,
    ) -> Step {
        if !self.host_lstm {
            return default_step(self, p, x, y, extra);
        }
        let (means, b, s) = self.window_means(x);
        let weights = self.lstm.host_layers(p);
        let (top, tape) = stack_forward(&weights, &means, b, s);
        let leaves: Vec<Tensor<2>> = step_tensors(&top, s, b, self.config.lstm_hidden, &p.device)
            .into_iter()
            .map(|t| t.require_grad())
            .collect();
        let mut loss = self.loss(self.head(p, leaves.clone()), y);
        if let Some(term) = extra(p) {
            loss = loss + term;
        }
        let value = loss.clone().into_scalar::<f32>() as f64;
        let grads = loss.backward();
        let (_, lstm_grads) = stack_backward(&weights, &tape, &leaf_gradients(&leaves, &grads));
        Step {
            loss: value,
            grads: combine_gradients(p, Some(&grads), self.lstm.host_grads(lstm_grads)),
        }
    }

    fn loss(&self, prediction: Tensor<3>, target: Tensor<3>) -> Tensor<1> {
        let s = prediction.dims()[1] as f32;
        // Positions along the sequence, in units that keep the loss of order one.
        let scale = self.target_scale.map(|v| v * s.sqrt());
        scaled_mse(prediction.cumsum(1), target.cumsum(1), scale)
    }

    fn target_scale(&self) -> [f32; 2] {
        self.target_scale
    }
    fn set_target_scale(&mut self, scale: [f32; 2]) {
        // Rotations mix x and y: one scale for both.
        let common = (0.5 * (scale[0].powi(2) + scale[1].powi(2))).sqrt();
        self.target_scale = [common, common];
    }

    fn augment(&self, inputs: &mut [f32], targets: &mut [f32], batch: usize, rng: &mut SplitMix64) {
        let (per_input, per_target) = (inputs.len() / batch, targets.len() / batch);
        let c = self.config.channels;
        // One random yaw per sequence, applied to its inputs and targets alike.
        for q in 0..batch {
            let theta = rng.uniform() * std::f64::consts::TAU;
            let (sin, cos) = (theta.sin() as f32, theta.cos() as f32);
            let rotate = |v: &mut [f32], i: usize, j: usize| {
                let (a, b) = (v[i], v[j]);
                v[i] = cos * a - sin * b;
                v[j] = sin * a + cos * b;
            };
            for sample in inputs[q * per_input..(q + 1) * per_input].chunks_exact_mut(c) {
                for (i, j) in HORIZONTAL_PAIRS {
                    rotate(sample, i, j);
                }
            }
            for pair in targets[q * per_target..(q + 1) * per_target].chunks_exact_mut(2) {
                rotate(pair, 0, 1);
            }
        }
    }
}
