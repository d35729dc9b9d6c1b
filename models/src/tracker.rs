//! The paper's deep inertial tracker (section "Representation Learning").
//!
//! E: g_loc, a CNN over each window of `window` raw samples (conv layers of `conv_channels`,
//! kernel `kernel`, ReLU, then the mean over the window), g_ar, a stacked LSTM over the S window
//! summaries, and L, a linear layer giving the latent z_s. R: at state s, two linear layers with
//! a ReLU between them, fed z_s and the previous estimate y_{s-1} (y_0 = 0): the explicit
//! feedback, not detached. Heads: Cartesian (dx, dy) or Polar (dd, dphi = pi * tanh(.)).
//!
//! Parameter names and shapes are those of the PyTorch reference,
//! `tests/benches/python/tracker_reference.py` (`conv1` .. `convN`, `lstm`, `fc_latent`, `r1`,
//! `r2`), so model files load there with `load_state_dict`.

use burn::tensor::activation::relu;
use burn::tensor::module::conv1d;
use burn::tensor::ops::ConvOptions;
use burn::tensor::{Device, Tensor, TensorData};

use crate::config::{Head, TrackerConfig};
use crate::host_conv::{self, ConvTape, ConvWeights};
use crate::host_head::{self, HeadWeights};
use crate::host_lstm::swap_batch_and_time;
use crate::host_lstm::{stack_backward, stack_forward, stack_states, LayerWeights, StackTape};
use crate::lstm::Lstm;
use crate::params::{tensor_to_vec, with_tensor_values};
use crate::params::{Init, Params};
use crate::phases::{self, Phase};
use crate::rng::SplitMix64;
use crate::train::{combine_gradients, step_tensors};
use crate::LstmPath;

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
    conv_tape: ConvTape,
    weights: Vec<LayerWeights>,
    lstm_tape: StackTape,
    batch: usize,
    steps: usize,
}

/// One batch through the whole tracker on the host, kept for its backward pass: what an
/// adaptation objective sees (latents and predictions) and what [`Tracker::host_gradients`]
/// takes back.
pub struct HostPass {
    tapes: HostTapes,
    head: HeadWeights,
    head_tape: host_head::HeadTape,
    /// [S, B, 2] time major, physical units.
    pub prediction: Vec<f32>,
}

impl HostPass {
    pub fn steps(&self) -> usize {
        self.tapes.steps
    }
    pub fn batch(&self) -> usize {
        self.tapes.batch
    }
    /// [S, B, Z] time major.
    pub fn latents(&self) -> &[f32] {
        self.head_tape.latents()
    }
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
            let (top, b, s) = self.host_states(p, x);
            return step_tensors(&top, s, b, self.config.lstm_hidden, &p.device)
                .into_iter()
                .map(|a| linear(p, self.latent, a))
                .collect();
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

    /// g_loc's layers laid out for the host kernels.
    fn host_convolutions(&self, p: &Params) -> Vec<ConvWeights> {
        self.conv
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
            .collect()
    }

    /// g_loc and the LSTM on the host for a training step: the top layer's hidden states
    /// [S, B, H] and the tapes of both for the backward pass.
    fn host_encoder(&self, p: &Params, x: Tensor<3>) -> (Vec<f32>, HostTapes) {
        let [b, t, _] = x.dims();
        let w = self.config.window;
        let s = t / w;
        let convs = self.host_convolutions(p);
        let (summaries, conv_tape) = with_tensor_values(x, |x| {
            phases::time(Phase::ConvForward, || {
                host_conv::forward(&convs, x, b * s, w, host_conv::Tape::Keep)
            })
        });
        let weights = self.lstm.host_layers(p);
        let (top, lstm_tape) = phases::time(Phase::LstmForward, || {
            stack_forward(&weights, &summaries, b, s)
        });
        (
            top,
            HostTapes {
                convs,
                conv_tape,
                weights,
                lstm_tape,
                batch: b,
                steps: s,
            },
        )
    }

    /// The same for inference, keeping nothing: (top states [S, B, H], B, S).
    fn host_states(&self, p: &Params, x: Tensor<3>) -> (Vec<f32>, usize, usize) {
        let [b, t, _] = x.dims();
        let w = self.config.window;
        let s = t / w;
        let convs = self.host_convolutions(p);
        let (summaries, _) = with_tensor_values(x, |x| {
            phases::time(Phase::ConvForward, || {
                host_conv::forward(&convs, x, b * s, w, host_conv::Tape::Discard)
            })
        });
        let layers = self.lstm.host_layers(p);
        let top = phases::time(Phase::LstmForward, || {
            stack_states(&layers, &summaries, b, s)
        });
        (top, b, s)
    }

    fn host_head(&self, p: &Params) -> HeadWeights {
        HeadWeights {
            hidden: self.config.lstm_hidden,
            latent: self.config.latent,
            width: self.config.regressor_hidden,
            polar: self.config.head == Head::Polar,
            polar_gain: self.config.polar_tanh.gain(self.target_scale[1]),
            feedback: self.config.feedback,
            scale: self.target_scale,
            latent_w: tensor_to_vec(p.vector(self.latent.0)),
            latent_b: tensor_to_vec(p.vector(self.latent.1)),
            w1: tensor_to_vec(p.vector(self.r1.0)),
            b1: tensor_to_vec(p.vector(self.r1.1)),
            w2: tensor_to_vec(p.vector(self.r2.0)),
            b2: tensor_to_vec(p.vector(self.r2.1)),
        }
    }

    /// Where the LSTM runs: on the host (the CPU backend's default) or as tensor operations.
    pub fn with_lstm(mut self, path: LstmPath) -> Tracker {
        self.host_lstm = path == LstmPath::Host;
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
                    let gain = self.config.polar_tanh.gain(self.target_scale[1]);
                    let dphi = u
                        .narrow(1, 1, 1)
                        .mul_scalar(gain)
                        .tanh()
                        .mul_scalar(std::f32::consts::PI)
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
        if self.host_lstm && !p.device.is_autodiff() {
            let (top, b, s) = self.host_states(p, x);
            let head = self.host_head(p);
            let (out, _) = phases::time(Phase::HeadForward, || head.forward(top, s, b));
            return Tensor::from_data(
                TensorData::new(swap_batch_and_time(&out, s, b, 2), [b, s, 2]),
                &p.device,
            );
        }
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
    /// The encoder's output z, the input of the regressor.
    fn latents(&self, p: &Params, x: Tensor<3>) -> Option<(Vec<f32>, usize)> {
        Some((self.host_pass(p, x).latents().to_vec(), self.config.latent))
    }

    /// With the host kernels the whole step runs on the host: g_loc, the LSTM, L, R and the loss,
    /// forward and backward. Extra loss terms built with burn operations on `p` add their own
    /// gradients, summed here.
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
        let [b, t, _] = x.dims();
        let target = swap_batch_and_time(&tensor_to_vec(y), b, t / self.config.window, 2);
        let pass = self.host_pass(p, x);
        let (mut value, d_prediction) =
            host_head::scaled_mse(&pass.prediction, &target, self.target_scale);
        // Extra terms are burn graphs on the tracked parameters; their gradients join ours.
        let extra_grads = extra(p).map(|term| {
            value += term.clone().into_scalar::<f32>() as f64;
            term.backward()
        });
        let host = self.host_gradients(&pass, &d_prediction, None);
        let grads = combine_gradients(p, extra_grads.as_ref(), host);
        crate::train::Step { loss: value, grads }
    }

    fn adapted_step(
        &self,
        p: &Params,
        source: (Tensor<3>, Tensor<3>),
        target_inputs: Tensor<3>,
        objective: &mut dyn crate::adapt::AdaptationObjective,
    ) -> Result<(crate::train::Step, f64), crate::ModelError> {
        if !self.host_lstm {
            return Ok(self.tensor_adapted_step(p, source, target_inputs, objective));
        }
        Ok(Tracker::adapted_step(
            self,
            p,
            source,
            target_inputs,
            objective,
        ))
    }
}

impl Tracker {
    /// Each sequence's domain index (the last channel of its first sample) where the tracker
    /// takes one; empty otherwise.
    pub fn domain_index(&self, x: &Tensor<3>) -> Vec<f32> {
        if !self.config.domain_index {
            return Vec::new();
        }
        let [b, _, c] = x.dims();
        tensor_to_vec(x.clone().narrow(1, 0, 1).narrow(2, c - 1, 1).reshape([b]))
    }

    /// One batch [B, T, C] forward on the host, kept for [`Tracker::host_gradients`].
    pub fn host_pass(&self, p: &Params, x: Tensor<3>) -> HostPass {
        let (top, tapes) = self.host_encoder(p, x);
        let head = self.host_head(p);
        let (prediction, head_tape) = phases::time(Phase::HeadForward, || {
            head.forward(top, tapes.steps, tapes.batch)
        });
        HostPass {
            tapes,
            head,
            head_tape,
            prediction,
        }
    }

    /// Every parameter's gradient (by index) from the loss's gradients at the predictions
    /// [S, B, 2] and, where an objective has one, at the latents [S, B, Z].
    pub fn host_gradients(
        &self,
        pass: &HostPass,
        d_prediction: &[f32],
        d_latent: Option<&[f32]>,
    ) -> Vec<(usize, Vec<f32>)> {
        let tapes = &pass.tapes;
        let (upstream, head_grads) = phases::time(Phase::HeadBackward, || {
            pass.head
                .backward_with_latent(&pass.head_tape, d_prediction, d_latent)
        });
        let (d_summaries, lstm_grads) = phases::time(Phase::LstmBackward, || {
            stack_backward(&tapes.weights, &tapes.lstm_tape, &upstream)
        });
        let mut host = self.lstm.host_grads(lstm_grads);
        let conv_grads = phases::time(Phase::ConvBackward, || {
            host_conv::backward(&tapes.convs, &tapes.conv_tape, &d_summaries)
        });
        for (&(weight, bias), (d_weight, d_bias)) in self.conv.iter().zip(conv_grads) {
            host.push((weight, d_weight));
            host.push((bias, d_bias));
        }
        host.extend([
            (self.latent.0, head_grads.latent_w),
            (self.latent.1, head_grads.latent_b),
            (self.r1.0, head_grads.w1),
            (self.r1.1, head_grads.b1),
            (self.r2.0, head_grads.w2),
            (self.r2.1, head_grads.b2),
        ]);
        host
    }

    /// An adapted training step on the host: the source batch's scaled MSE plus an adaptation
    /// objective over both batches' latents and predictions, backward through both batches.
    /// Returns the total loss, the objective's share, and every parameter's gradient.
    ///
    /// Where both batches have sequences of one shape they go through the host kernels as one
    /// batch (the source's sequences first): one forward and one backward over `B_s + B_t`
    /// sequences keep both cores busier than two passes over half as many, and the gradient is
    /// the same sum (the sequences of a batch are independent).
    pub fn adapted_step(
        &self,
        p: &Params,
        source: (Tensor<3>, Tensor<3>),
        target_inputs: Tensor<3>,
        objective: &mut dyn crate::adapt::AdaptationObjective,
    ) -> (crate::train::Step, f64) {
        let (x, y) = source;
        let [b, t, c] = x.dims();
        let [_, tt, ct] = target_inputs.dims();
        let labels = swap_batch_and_time(&tensor_to_vec(y), b, t / self.config.window, 2);
        let (source_index, target_index) =
            (self.domain_index(&x), self.domain_index(&target_inputs));
        let (source_loss, terms, host) = if (t, c) == (tt, ct) {
            let joint = self.host_pass(p, Tensor::cat(vec![x, target_inputs], 0));
            self.joint_adapted_gradients(
                &joint,
                b,
                &labels,
                objective,
                &source_index,
                &target_index,
            )
        } else {
            let source_pass = self.host_pass(p, x);
            let target_pass = self.host_pass(p, target_inputs);
            self.separate_adapted_gradients(
                (&source_pass, &target_pass),
                &labels,
                objective,
                &source_index,
                &target_index,
            )
        };
        let grads = combine_gradients(p, None, host);
        (
            crate::train::Step {
                loss: source_loss + terms.loss,
                grads,
            },
            terms.loss,
        )
    }

    /// The adapted step's loss, objective terms and gradients from one pass over the source's
    /// `source_batch` sequences followed by the target's.
    fn joint_adapted_gradients(
        &self,
        joint: &HostPass,
        source_batch: usize,
        labels: &[f32],
        objective: &mut dyn crate::adapt::AdaptationObjective,
        source_index: &[f32],
        target_index: &[f32],
    ) -> (f64, crate::adapt::AdaptationTerms, Vec<(usize, Vec<f32>)>) {
        let (steps, batch, z) = (joint.steps(), joint.batch(), self.config.latent);
        let (source, target) = (0..source_batch, source_batch..batch);
        let columns = |values: &[f32], range: std::ops::Range<usize>, features: usize| {
            batch_columns(values, steps, batch, range, features)
        };
        let source_prediction = columns(&joint.prediction, source.clone(), 2);
        let target_prediction = columns(&joint.prediction, target.clone(), 2);
        let source_latents = columns(joint.latents(), source.clone(), z);
        let target_latents = columns(joint.latents(), target.clone(), z);
        let (source_loss, mut d_source) =
            host_head::scaled_mse(&source_prediction, labels, self.target_scale);
        let terms = objective.evaluate(&crate::adapt::AdaptationBatch {
            latent: z,
            target_scale: self.target_scale,
            source_steps: steps,
            source_batch,
            target_steps: steps,
            target_batch: batch - source_batch,
            source_latents: &source_latents,
            source_predictions: &source_prediction,
            source_labels: labels,
            target_latents: &target_latents,
            target_predictions: &target_prediction,
            source_index,
            target_index,
        });
        if let Some(extra) = &terms.d_source_predictions {
            d_source.iter_mut().zip(extra).for_each(|(d, e)| *d += e);
        }
        let mut d_prediction = vec![0.0f32; joint.prediction.len()];
        put_columns(
            &mut d_prediction,
            steps,
            batch,
            source.clone(),
            2,
            &d_source,
        );
        if let Some(d) = &terms.d_target_predictions {
            put_columns(&mut d_prediction, steps, batch, target.clone(), 2, d);
        }
        let d_latent =
            (terms.d_source_latents.is_some() || terms.d_target_latents.is_some()).then(|| {
                let mut d_latent = vec![0.0f32; joint.latents().len()];
                if let Some(d) = &terms.d_source_latents {
                    put_columns(&mut d_latent, steps, batch, source.clone(), z, d);
                }
                if let Some(d) = &terms.d_target_latents {
                    put_columns(&mut d_latent, steps, batch, target.clone(), z, d);
                }
                d_latent
            });
        let host = self.host_gradients(joint, &d_prediction, d_latent.as_deref());
        (source_loss, terms, host)
    }

    /// The adapted step's loss, objective terms and gradients from a pass over each batch
    /// (sequences of different shapes), the target's gradients added to the source's.
    fn separate_adapted_gradients(
        &self,
        (source_pass, target_pass): (&HostPass, &HostPass),
        labels: &[f32],
        objective: &mut dyn crate::adapt::AdaptationObjective,
        source_index: &[f32],
        target_index: &[f32],
    ) -> (f64, crate::adapt::AdaptationTerms, Vec<(usize, Vec<f32>)>) {
        let (source_loss, mut d_source) =
            host_head::scaled_mse(&source_pass.prediction, labels, self.target_scale);
        let terms = objective.evaluate(&crate::adapt::AdaptationBatch {
            latent: self.config.latent,
            target_scale: self.target_scale,
            source_steps: source_pass.steps(),
            source_batch: source_pass.batch(),
            target_steps: target_pass.steps(),
            target_batch: target_pass.batch(),
            source_latents: source_pass.latents(),
            source_predictions: &source_pass.prediction,
            source_labels: labels,
            target_latents: target_pass.latents(),
            target_predictions: &target_pass.prediction,
            source_index,
            target_index,
        });
        if let Some(extra) = &terms.d_source_predictions {
            d_source.iter_mut().zip(extra).for_each(|(d, e)| *d += e);
        }
        let zeros = vec![0.0f32; target_pass.prediction.len()];
        let d_target = terms.d_target_predictions.as_deref().unwrap_or(&zeros);
        let mut host =
            self.host_gradients(source_pass, &d_source, terms.d_source_latents.as_deref());
        // The target pass shares the parameters: its gradients add to the source pass's.
        for ((index, sum), (other, g)) in host.iter_mut().zip(self.host_gradients(
            target_pass,
            d_target,
            terms.d_target_latents.as_deref(),
        )) {
            debug_assert_eq!(*index, other);
            sum.iter_mut().zip(g).for_each(|(s, g)| *s += g);
        }
        (source_loss, terms, host)
    }

    /// The same step as tensor operations through burn's autodiff (the reference the host step
    /// is tested against, and the path of devices without the host kernels). An objective with
    /// a tensor form ([`crate::adapt::AdaptationObjective::evaluate_tensors`]: the OT alignment)
    /// adds its term on the device; any other sees the same host values as on the host path,
    /// and its gradients enter the backward pass as the constant coefficients of a linear
    /// term, `sum(z * dL/dz)`, whose gradient they are.
    pub fn tensor_adapted_step(
        &self,
        p: &Params,
        source: (Tensor<3>, Tensor<3>),
        target_inputs: Tensor<3>,
        objective: &mut dyn crate::adapt::AdaptationObjective,
    ) -> (crate::train::Step, f64) {
        let (x, y) = source;
        let (source_index, target_index) =
            (self.domain_index(&x), self.domain_index(&target_inputs));
        let source_latents = self.encode(p, x);
        let target_latents = self.encode(p, target_inputs);
        let source_prediction = self.regress(p, source_latents.clone());
        let target_prediction = self.regress(p, target_latents.clone());
        let passes = TensorPasses {
            source_latents: &source_latents,
            target_latents: &target_latents,
            source_prediction: &source_prediction,
            target_prediction: &target_prediction,
            labels: &y,
        };
        let tensor_term = objective.evaluate_tensors(&crate::adapt::TensorAdaptationBatch {
            latent: self.config.latent,
            target_scale: self.target_scale,
            source_latents: &source_latents,
            source_predictions: &source_prediction,
            source_labels: &y,
            target_latents: &target_latents,
            target_predictions: &target_prediction,
        });
        let (term, share) = match tensor_term {
            Some(term) => (Some(term.loss), term.value),
            None => self.host_objective_term(p, &passes, (&source_index, &target_index), objective),
        };
        let mut loss =
            crate::train::scaled_mse(source_prediction.clone(), y.clone(), self.target_scale);
        let source_value = loss.clone().into_scalar::<f32>() as f64;
        if let Some(term) = term {
            loss = loss + term;
        }
        let grads = loss.backward();
        (
            crate::train::Step {
                loss: source_value + share,
                grads: p
                    .entries
                    .iter()
                    .map(|param| param.value.grad(&grads).map(|g| g.without_autodiff()))
                    .collect(),
            },
            share,
        )
    }

    /// An objective without a tensor form on the tensor path: the host values out, its
    /// gradients back as one linear term of the graph; and its loss.
    fn host_objective_term(
        &self,
        p: &Params,
        passes: &TensorPasses<'_>,
        (source_index, target_index): (&[f32], &[f32]),
        objective: &mut dyn crate::adapt::AdaptationObjective,
    ) -> (Option<Tensor<1>>, f64) {
        let [b, states, _] = passes.source_prediction.dims();
        let [bt, target_states, _] = passes.target_prediction.dims();
        let time_major = |latents: &[Tensor<2>]| -> Vec<f32> {
            latents
                .iter()
                .flat_map(|z| tensor_to_vec(z.clone()))
                .collect()
        };
        let (zs, zt) = (
            time_major(passes.source_latents),
            time_major(passes.target_latents),
        );
        let host_outputs = |t: &Tensor<3>| {
            let [batch, states, _] = t.dims();
            swap_batch_and_time(&tensor_to_vec(t.clone()), batch, states, 2)
        };
        let (ps, pt) = (
            host_outputs(passes.source_prediction),
            host_outputs(passes.target_prediction),
        );
        let labels = host_outputs(passes.labels);
        let terms = objective.evaluate(&crate::adapt::AdaptationBatch {
            latent: self.config.latent,
            target_scale: self.target_scale,
            source_steps: states,
            source_batch: b,
            target_steps: target_states,
            target_batch: bt,
            source_latents: &zs,
            source_predictions: &ps,
            source_labels: &labels,
            target_latents: &zt,
            target_predictions: &pt,
            source_index,
            target_index,
        });
        let z = self.config.latent;
        let linear_in_latents = |latents: &[Tensor<2>], g: &Option<Vec<f32>>, (states, batch)| {
            g.as_ref().map(|g| {
                step_tensors(g, states, batch, z, &p.device)
                    .into_iter()
                    .zip(latents)
                    .map(|(g, z)| (z.clone() * g).sum())
                    .reduce(|a, b| a + b)
                    .expect("at least one state")
            })
        };
        let linear_in_predictions = |prediction: &Tensor<3>,
                                     g: &Option<Vec<f32>>,
                                     (states, batch)| {
            g.as_ref().map(|g| {
                let g = Tensor::<3>::from_data(
                    TensorData::new(swap_batch_and_time(g, states, batch, 2), [batch, states, 2]),
                    &p.device,
                );
                (prediction.clone() * g).sum()
            })
        };
        let term = [
            linear_in_latents(passes.source_latents, &terms.d_source_latents, (states, b)),
            linear_in_latents(
                passes.target_latents,
                &terms.d_target_latents,
                (target_states, bt),
            ),
            linear_in_predictions(
                passes.source_prediction,
                &terms.d_source_predictions,
                (states, b),
            ),
            linear_in_predictions(
                passes.target_prediction,
                &terms.d_target_predictions,
                (target_states, bt),
            ),
        ]
        .into_iter()
        .flatten()
        .reduce(|a, b| a + b);
        (term, terms.loss)
    }
}

/// The batch columns `range` of time-major values [S, B, F]: [S, |range|, F].
fn batch_columns(
    values: &[f32],
    steps: usize,
    batch: usize,
    range: std::ops::Range<usize>,
    features: usize,
) -> Vec<f32> {
    let mut out = Vec::with_capacity(steps * range.len() * features);
    for s in 0..steps {
        out.extend_from_slice(
            &values[(s * batch + range.start) * features..(s * batch + range.end) * features],
        );
    }
    out
}

/// Writes `part` [S, |range|, F] into the batch columns `range` of `values` [S, B, F].
fn put_columns(
    values: &mut [f32],
    steps: usize,
    batch: usize,
    range: std::ops::Range<usize>,
    features: usize,
    part: &[f32],
) {
    let width = range.len() * features;
    for s in 0..steps {
        let at = (s * batch + range.start) * features;
        values[at..at + width].copy_from_slice(&part[s * width..(s + 1) * width]);
    }
}

/// The tensors of both passes of a tensor-path adapted step.
struct TensorPasses<'a> {
    source_latents: &'a [Tensor<2>],
    target_latents: &'a [Tensor<2>],
    /// `[B, S, 2]`, physical units.
    source_prediction: &'a Tensor<3>,
    target_prediction: &'a Tensor<3>,
    labels: &'a Tensor<3>,
}
