//! The paper's deep inertial tracker (section "Representation Learning").
//!
//! E: g_loc, a CNN over each window of `window` raw samples (conv layers of `conv_channels`,
//! kernel `kernel`, ReLU, then the mean over the window), g_ar, a stacked LSTM over the S window
//! summaries, and L, a linear layer giving the latent z_s. R: at state s, two linear layers with
//! a ReLU between them, fed z_s and the previous estimate y_{s-1} (y_0 = 0): the explicit
//! feedback, not detached. Heads: Cartesian (dx, dy) or Polar (dd, dphi = pi * tanh(.)).
//!
//! Parameter names and shapes are those of `shared/bench/pytorch-reference/model.py` for the
//! default two conv layers (`conv1`, `conv2`, `lstm`, `fc_latent`, `r1`, `r2`).

use burn::tensor::activation::relu;
use burn::tensor::module::conv1d;
use burn::tensor::ops::ConvOptions;
use burn::tensor::{Device, Tensor, TensorData};

use crate::config::{Head, TrackerConfig};
use crate::host_conv::{self, ConvTape, ConvWeights};
use crate::host_lstm::{swap_batch_and_time, LayerGrads, LayerTape, LayerWeights};
use crate::lstm::Lstm;
use crate::params::tensor_to_vec;
use crate::params::{Init, Params};
use crate::rng::SplitMix64;

#[derive(Clone, Debug)]
pub struct Tracker {
    pub config: TrackerConfig,
    /// Per-component scale of the targets: the regressor works in units of it.
    pub target_scale: [f32; 2],
    conv: Vec<(usize, usize)>,
    lstm: Lstm,
    /// Run the LSTM with `host_lstm` (set for the CPU backend).
    host_lstm: bool,
    latent: (usize, usize),
    r1: (usize, usize),
    r2: (usize, usize),
}

fn linear_params(
    params: &mut Params,
    name: &str,
    fan_in: usize,
    fan_out: usize,
    rng: &mut SplitMix64,
) -> (usize, usize) {
    let init = Init::Uniform(1.0 / (fan_in as f64).sqrt());
    (
        params.add(&format!("{name}.weight"), &[fan_out, fan_in], init, rng),
        params.add(&format!("{name}.bias"), &[fan_out], init, rng),
    )
}

/// What the host encoder's backward pass needs.
struct HostTapes {
    convs: Vec<ConvWeights>,
    conv_tape: Option<ConvTape>,
    weights: Vec<(LayerWeights, [usize; 4])>,
    ranges: Vec<std::ops::Range<usize>>,
    /// Per batch part, per layer.
    parts: Vec<Vec<LayerTape>>,
}

const LSTM_PARTS: usize = 2;

fn batch_parts(b: usize) -> Vec<std::ops::Range<usize>> {
    let size = b.div_ceil(LSTM_PARTS).max(1);
    (0..LSTM_PARTS)
        .map(|i| (i * size).min(b)..((i + 1) * size).min(b))
        .filter(|r| !r.is_empty())
        .collect()
}

/// The CPU backend, where the host LSTM is faster than tensor operations.
pub fn is_cpu(device: &Device) -> bool {
    device.clone().without_autodiff() == Device::flex()
}

/// x [N, in] -> x W^T + b.
pub(crate) fn linear(p: &Params, (w, b): (usize, usize), x: Tensor<2>) -> Tensor<2> {
    x.matmul(p.matrix(w).transpose()) + p.vector(b).unsqueeze::<2>()
}

impl Tracker {
    /// A tracker with fresh parameters drawn from `seed` (PyTorch's default initialisation).
    pub fn new(config: TrackerConfig, seed: u64, device: &Device) -> (Tracker, Params) {
        let mut rng = SplitMix64::new(seed ^ 0x7472_6163_6b65_7221);
        let mut params = Params::new(device);
        let mut conv = Vec::new();
        let mut in_channels = config.channels;
        for l in 0..config.conv_layers {
            let fan_in = in_channels * config.kernel;
            let init = Init::Uniform(1.0 / (fan_in as f64).sqrt());
            conv.push((
                params.add(
                    &format!("conv{}.weight", l + 1),
                    &[config.conv_channels, in_channels, config.kernel],
                    init,
                    &mut rng,
                ),
                params.add(
                    &format!("conv{}.bias", l + 1),
                    &[config.conv_channels],
                    init,
                    &mut rng,
                ),
            ));
            in_channels = config.conv_channels;
        }
        let lstm = Lstm::new(
            "lstm",
            config.conv_channels,
            config.lstm_hidden,
            config.lstm_layers,
            &mut params,
            &mut rng,
        );
        let latent = linear_params(
            &mut params,
            "fc_latent",
            config.lstm_hidden,
            config.latent,
            &mut rng,
        );
        let r1 = linear_params(
            &mut params,
            "r1",
            config.latent + 2,
            config.regressor_hidden,
            &mut rng,
        );
        let r2 = linear_params(&mut params, "r2", config.regressor_hidden, 2, &mut rng);
        (
            Tracker {
                config,
                target_scale: [1.0, 1.0],
                conv,
                lstm,
                host_lstm: is_cpu(device),
                latent,
                r1,
                r2,
            },
            params,
        )
    }

    /// g_loc: x [B, S * window, channels] -> one summary per state, [B, S, conv_channels].
    pub fn summaries(&self, p: &Params, x: Tensor<3>) -> Tensor<3> {
        let [b, t, c] = x.dims();
        let w = self.config.window;
        let s = t / w;
        assert_eq!(s * w, t, "the sequence is not a whole number of windows");
        let pad = self.config.kernel / 2;
        let options = ConvOptions::new([1], [pad], [1], 1);
        // g_loc over all windows at once: [B*S, C, W].
        let mut h = x.reshape([b * s, w, c]).swap_dims(1, 2);
        for &(weight, bias) in &self.conv {
            h = relu(conv1d(
                h,
                p.cube(weight),
                Some(p.vector(bias)),
                options.clone(),
            ));
        }
        h.mean_dim(2).reshape([b, s, self.config.conv_channels])
    }

    /// x [B, S * window, channels] -> the latent z_s per state, each [B, latent].
    pub fn encode(&self, p: &Params, x: Tensor<3>) -> Vec<Tensor<2>> {
        if self.host_lstm && !p.device.is_autodiff() {
            // Inference: burn's conv1d (multi-threaded) beats the host convolution here.
            let (top, _, _) = self.host_encoder(p, x, false);
            return top.into_iter().map(|a| linear(p, self.latent, a)).collect();
        }
        let summaries = self.summaries(p, x);
        let [b, s, _] = summaries.dims();
        // One slice per state of this small tensor; the LSTM then runs on per-step tensors.
        let steps: Vec<Tensor<2>> = (0..s)
            .map(|k| {
                summaries
                    .clone()
                    .narrow(1, k, 1)
                    .reshape([b, self.config.conv_channels])
            })
            .collect();
        self.lstm
            .forward(p, steps)
            .into_iter()
            .map(|a| linear(p, self.latent, a))
            .collect()
    }

    /// g_loc and the LSTM on the host: the top layer's hidden state per step as [B, H] tensors
    /// on the parameters' device, and the tapes of both for the backward pass.
    fn host_encoder(
        &self,
        p: &Params,
        x: Tensor<3>,
        host_convolutions: bool,
    ) -> (Vec<Tensor<2>>, HostTapes, [usize; 2]) {
        let [b, t, _] = x.dims();
        let w = self.config.window;
        let s = t / w;
        let convs: Vec<ConvWeights> = self
            .conv
            .iter()
            .enumerate()
            .map(|(l, &(weight, bias))| {
                let input = if l == 0 {
                    self.config.channels
                } else {
                    self.config.conv_channels
                };
                ConvWeights::new(
                    &tensor_to_vec(p.vector(weight)),
                    tensor_to_vec(p.vector(bias)),
                    input,
                    self.config.conv_channels,
                    self.config.kernel,
                )
            })
            .collect();
        let (summaries, conv_tape) = if host_convolutions {
            let (summaries, tape) = host_conv::forward(&convs, &tensor_to_vec(x), b * s, w);
            (summaries, Some(tape))
        } else {
            (tensor_to_vec(self.summaries(p, x)), None)
        };
        let f = self.config.conv_channels;
        let weights = self.lstm.host_layers(p);
        // Batch rows are independent: the recurrence runs on LSTM_PARTS slices of the batch in
        // threads (a fixed count, so results do not depend on the machine).
        let ranges = batch_parts(b);
        let parts: Vec<Vec<LayerTape>> = std::thread::scope(|scope| {
            let handles: Vec<_> = ranges
                .iter()
                .map(|r| {
                    let rows = &summaries[r.start * s * f..r.end * s * f];
                    let count = r.len();
                    let weights = &weights;
                    scope.spawn(move || {
                        let mut input = swap_batch_and_time(rows, count, s, f);
                        let mut tapes = Vec::new();
                        for (layer, _) in weights {
                            let tape = layer.forward(input, s, count);
                            input = tape.h.clone();
                            tapes.push(tape);
                        }
                        tapes
                    })
                })
                .collect();
            handles
                .into_iter()
                .map(|h| h.join().expect("an LSTM worker panicked"))
                .collect()
        });
        // The top layer's states back into one [S, B, H] array.
        let h_dim = self.config.lstm_hidden;
        let mut input = vec![0.0f32; s * b * h_dim];
        for (r, tapes) in ranges.iter().zip(&parts) {
            let top = &tapes.last().expect("at least one layer").h;
            for k in 0..s {
                let from = k * r.len() * h_dim;
                let to = (k * b + r.start) * h_dim;
                input[to..to + r.len() * h_dim].copy_from_slice(&top[from..from + r.len() * h_dim]);
            }
        }
        let h = self.config.lstm_hidden;
        let steps = (0..s)
            .map(|k| {
                Tensor::from_data(
                    TensorData::new(input[k * b * h..(k + 1) * b * h].to_vec(), [b, h]),
                    &p.device,
                )
            })
            .collect();
        (
            steps,
            HostTapes {
                convs,
                conv_tape,
                weights,
                ranges,
                parts,
            },
            [b, s],
        )
    }

    /// Whether the LSTM runs on the host (the CPU backend) or as tensor operations.
    pub fn with_host_lstm(mut self, on: bool) -> Tracker {
        self.host_lstm = on;
        self
    }

    /// The regressor with its feedback loop over the latents; returns [B, S, 2] in physical
    /// units (metres, or metres and radians for Polar).
    pub fn regress(&self, p: &Params, latents: Vec<Tensor<2>>) -> Tensor<3> {
        let device = latents[0].device();
        let latent = self.config.latent;
        let w1 = p.matrix(self.r1.0);
        let (w_z, w_y) = (
            w1.clone().narrow(1, 0, latent).transpose(),
            w1.narrow(1, latent, 2).transpose(),
        );
        let b1 = p.vector(self.r1.1).unsqueeze::<2>();
        let scale =
            Tensor::<2>::from_data(TensorData::new(self.target_scale.to_vec(), [1, 2]), &device);
        let mut previous: Option<Tensor<2>> = None; // the last estimate in units of the scale
        let mut out = Vec::with_capacity(latents.len());
        for z in latents {
            let mut pre = z.matmul(w_z.clone()) + b1.clone();
            if let (true, Some(y)) = (self.config.feedback, &previous) {
                pre = pre + y.clone().matmul(w_y.clone());
            }
            let u = linear(p, self.r2, relu(pre));
            let units = match self.config.head {
                Head::Cartesian => u,
                Head::Polar => {
                    let dd = u.clone().narrow(1, 0, 1);
                    let dphi = u.narrow(1, 1, 1).tanh().mul_scalar(std::f32::consts::PI)
                        / scale.clone().narrow(1, 1, 1);
                    Tensor::cat(vec![dd, dphi], 1)
                }
            };
            out.push(units.clone() * scale.clone());
            previous = Some(units);
        }
        Tensor::stack(out, 1)
    }

    pub fn forward(&self, p: &Params, x: Tensor<3>) -> Tensor<3> {
        self.regress(p, self.encode(p, x))
    }
}

impl crate::train::SequenceModel for Tracker {
    fn forward(&self, p: &Params, x: Tensor<3>) -> Tensor<3> {
        Tracker::forward(self, p, x)
    }
    fn loss(&self, prediction: Tensor<3>, target: Tensor<3>) -> Tensor<1> {
        crate::train::scaled_mse(prediction, target, self.target_scale)
    }
    fn target_scale(&self) -> [f32; 2] {
        self.target_scale
    }
    fn set_target_scale(&mut self, scale: [f32; 2]) {
        self.target_scale = scale;
    }

    /// With the host encoder, burn's autodiff runs from the loss to the LSTM's outputs (leaves
    /// here), and the host backward passes take it through the LSTM and g_loc. Extra loss terms
    /// built with burn operations on `p` add their own gradients, summed here.
    fn train_step(
        &self,
        p: &Params,
        x: Tensor<3>,
        y: Tensor<3>,
        extra: &mut dyn FnMut(&Params) -> Option<Tensor<1>>,
    ) -> crate::train::Step {
        if !self.host_lstm {
            return crate::train::default_step(self, p, x, y, extra);
        }
        let (tops, tapes, [b, s]) = self.host_encoder(p, x, true);
        let leaves: Vec<Tensor<2>> = tops.into_iter().map(|t| t.require_grad()).collect();
        let latents = leaves
            .iter()
            .map(|h| linear(p, self.latent, h.clone()))
            .collect();
        let mut loss = crate::train::SequenceModel::loss(self, self.regress(p, latents), y);
        if let Some(term) = extra(p) {
            loss = loss + term;
        }
        let value = loss.clone().into_scalar::<f32>() as f64;
        let first = loss.backward();
        let h = self.config.lstm_hidden;
        let mut upstream = vec![0.0f32; s * b * h];
        for (k, leaf) in leaves.iter().enumerate() {
            if let Some(g) = leaf.grad(&first) {
                upstream[k * b * h..(k + 1) * b * h].copy_from_slice(&tensor_to_vec(g));
            }
        }
        // Each batch part back through its layers, in threads; parameter gradients summed over
        // the parts in order.
        let f_dim = self.config.conv_channels;
        let results: Vec<(Vec<f32>, Vec<LayerGrads>)> = std::thread::scope(|scope| {
            let handles: Vec<_> = tapes
                .ranges
                .iter()
                .zip(&tapes.parts)
                .map(|(r, part)| {
                    let mut d = vec![0.0f32; s * r.len() * h];
                    for k in 0..s {
                        let from = (k * b + r.start) * h;
                        d[k * r.len() * h..(k + 1) * r.len() * h]
                            .copy_from_slice(&upstream[from..from + r.len() * h]);
                    }
                    let weights = &tapes.weights;
                    scope.spawn(move || {
                        let mut grads = Vec::new();
                        for ((layer, _), tape) in weights.iter().zip(part).rev() {
                            let (dx, g) = layer.backward(tape, &d);
                            grads.push(g);
                            d = dx;
                        }
                        grads.reverse();
                        (d, grads)
                    })
                })
                .collect();
            handles
                .into_iter()
                .map(|h| h.join().expect("an LSTM worker panicked"))
                .collect()
        });
        // dL/d(summaries) as [B, S, F], and the LSTM's gradients.
        let mut d_summaries = vec![0.0f32; b * s * f_dim];
        let mut host: Vec<(usize, Vec<f32>)> = Vec::new();
        for (l, (_, [w_ih, w_hh, b_ih, b_hh])) in tapes.weights.iter().enumerate() {
            let mut sum: Option<(Vec<f32>, Vec<f32>, Vec<f32>)> = None;
            for (_, grads) in &results {
                let g = &grads[l];
                match &mut sum {
                    None => sum = Some((g.w_ih.clone(), g.w_hh.clone(), g.bias.clone())),
                    Some((a, b_, c)) => {
                        a.iter_mut().zip(&g.w_ih).for_each(|(x, y)| *x += y);
                        b_.iter_mut().zip(&g.w_hh).for_each(|(x, y)| *x += y);
                        c.iter_mut().zip(&g.bias).for_each(|(x, y)| *x += y);
                    }
                }
            }
            let (gw_ih, gw_hh, g_bias) = sum.expect("at least one batch part");
            host.push((*w_ih, gw_ih));
            host.push((*w_hh, gw_hh));
            host.push((*b_ih, g_bias.clone()));
            host.push((*b_hh, g_bias));
        }
        for (r, (dx, _)) in tapes.ranges.iter().zip(&results) {
            // dx is [S, part, F]; scatter into [B, S, F].
            for k in 0..s {
                for (q, row) in r.clone().enumerate() {
                    let from = (k * r.len() + q) * f_dim;
                    let to = (row * s + k) * f_dim;
                    d_summaries[to..to + f_dim].copy_from_slice(&dx[from..from + f_dim]);
                }
            }
        }
        let conv_tape = tapes
            .conv_tape
            .as_ref()
            .expect("the training step runs g_loc on the host");
        let conv_grads = host_conv::backward(&tapes.convs, conv_tape, &d_summaries);
        for (&(weight, bias), (d_weight, d_bias)) in self.conv.iter().zip(conv_grads) {
            host.push((weight, d_weight));
            host.push((bias, d_bias));
        }
        let mut grads: Vec<Option<Tensor<1>>> = p
            .entries
            .iter()
            .map(|param| param.value.grad(&first).map(|g| g.without_autodiff()))
            .collect();
        let device = p.device.clone().without_autodiff();
        for (index, values) in host {
            let n = values.len();
            let g = Tensor::<1>::from_data(TensorData::new(values, [n]), &device);
            grads[index] = Some(match grads[index].take() {
                Some(existing) => existing + g,
                None => g,
            });
        }
        crate::train::Step { loss: value, grads }
    }
}
