//! A stacked LSTM in PyTorch's parameterisation (gates i, f, g, o; `weight_ih_l{k}`,
//! `weight_hh_l{k}`, `bias_ih_l{k}`, `bias_hh_l{k}`), run step by step over lists of per-step
//! tensors.
//!
//! Why lists and not one [B, S, F] tensor: burn's autodiff differentiates a slice by writing
//! the gradient into a zero tensor of the parent's full shape, so slicing S steps out of one
//! tracked tensor costs S full-size allocations and additions in the backward pass. Keeping
//! every step's tensors separate (and stacking only the final outputs, whose backward is a
//! cheap split) avoids that.
//!
//! This is the device-generic path (any burn backend, e.g. CUDA) and the reference the CPU's
//! hand-written `host_lstm` is tested against; on the CPU the tracker uses `host_lstm`.

use burn::tensor::activation::sigmoid;
use burn::tensor::Tensor;

use crate::host_lstm::{LayerGrads, LayerWeights};
use crate::params::{tensor_to_vec, Init, Params};
use crate::rng::SplitMix64;

#[derive(Clone, Debug)]
struct LstmLayer {
    w_ih: usize,
    w_hh: usize,
    b_ih: usize,
    b_hh: usize,
}

#[derive(Clone, Debug)]
pub struct Lstm {
    layers: Vec<LstmLayer>,
    pub hidden: usize,
}

impl Lstm {
    /// Adds the parameters of a `layers`-deep LSTM named `{prefix}.…` to `params`, initialised
    /// as PyTorch does (uniform in ±1/sqrt(hidden)).
    pub fn new(
        prefix: &str,
        input: usize,
        hidden: usize,
        layers: usize,
        params: &mut Params,
        rng: &mut SplitMix64,
    ) -> Lstm {
        let bound = 1.0 / (hidden as f64).sqrt();
        let init = Init::Uniform(bound);
        let layers = (0..layers)
            .map(|l| {
                let fan_in = if l == 0 { input } else { hidden };
                LstmLayer {
                    w_ih: params.add(
                        &format!("{prefix}.weight_ih_l{l}"),
                        &[4 * hidden, fan_in],
                        init,
                        rng,
                    ),
                    w_hh: params.add(
                        &format!("{prefix}.weight_hh_l{l}"),
                        &[4 * hidden, hidden],
                        init,
                        rng,
                    ),
                    b_ih: params.add(&format!("{prefix}.bias_ih_l{l}"), &[4 * hidden], init, rng),
                    b_hh: params.add(&format!("{prefix}.bias_hh_l{l}"), &[4 * hidden], init, rng),
                }
            })
            .collect();
        Lstm { layers, hidden }
    }

    /// The layers' weights as host vectors, for `host_lstm`.
    pub fn host_layers(&self, p: &Params) -> Vec<LayerWeights> {
        self.layers
            .iter()
            .map(|l| {
                let bias: Vec<f32> = tensor_to_vec(p.vector(l.b_ih))
                    .iter()
                    .zip(tensor_to_vec(p.vector(l.b_hh)))
                    .map(|(a, b)| a + b)
                    .collect();
                LayerWeights::new(
                    self.hidden,
                    tensor_to_vec(p.vector(l.w_ih)),
                    tensor_to_vec(p.vector(l.w_hh)),
                    bias,
                )
            })
            .collect()
    }

    /// `host_lstm`'s gradients as (parameter index, values); the summed bias gradient goes to
    /// both b_ih and b_hh.
    pub fn host_grads(&self, grads: Vec<LayerGrads>) -> Vec<(usize, Vec<f32>)> {
        let mut out = Vec::new();
        for (l, g) in self.layers.iter().zip(grads) {
            out.push((l.w_ih, g.w_ih));
            out.push((l.w_hh, g.w_hh));
            out.push((l.b_ih, g.bias.clone()));
            out.push((l.b_hh, g.bias));
        }
        out
    }

    /// Runs all layers over the per-step inputs ([B, F] each) from zero states; returns the last
    /// layer's hidden state per step.
    pub fn forward(&self, p: &Params, mut steps: Vec<Tensor<2>>) -> Vec<Tensor<2>> {
        for layer in &self.layers {
            steps = self.layer_forward(p, layer, steps);
        }
        steps
    }

    fn layer_forward(&self, p: &Params, l: &LstmLayer, inputs: Vec<Tensor<2>>) -> Vec<Tensor<2>> {
        let h_dim = self.hidden;
        let w_ih_t = p.matrix(l.w_ih).transpose();
        let w_hh_t = p.matrix(l.w_hh).transpose();
        let bias = (p.vector(l.b_ih) + p.vector(l.b_hh)).unsqueeze::<2>();
        let mut state: Option<(Tensor<2>, Tensor<2>)> = None;
        let mut out = Vec::with_capacity(inputs.len());
        for x in inputs {
            let mut gates = x.matmul(w_ih_t.clone()) + bias.clone();
            if let Some((h, _)) = &state {
                gates = gates + h.clone().matmul(w_hh_t.clone());
            }
            // One sigmoid over all four gates (the g quarter is unused) costs less than three
            // separate ones on this backend.
            let act = sigmoid(gates.clone());
            let i = act.clone().narrow(1, 0, h_dim);
            let f = act.clone().narrow(1, h_dim, h_dim);
            let o = act.narrow(1, 3 * h_dim, h_dim);
            let g = gates.narrow(1, 2 * h_dim, h_dim).tanh();
            let c = match state {
                Some((_, c)) => f * c + i * g,
                None => i * g,
            };
            let h = o * c.clone().tanh();
            out.push(h.clone());
            state = Some((h, c));
        }
        out
    }
}

/// Where a model's LSTM runs: on the host, by the hand-written kernels of `host_lstm` (the CPU
/// backend's default), or as burn tensor operations (every other device, and the reference the
/// kernels are tested against).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum LstmPath {
    Host,
    Tensor,
}
