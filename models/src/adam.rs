//! Adam (Kingma and Ba 2015, PyTorch's defaults) over a [`Params`], with optional L2 weight
//! decay and clipping of the gradient's global L2 norm. Its state is keyed by parameter order and
//! travels in the checkpoint, so a resumed run continues exactly.

use burn::tensor::Tensor;

use crate::params::Params;

pub const BETA1: f64 = 0.9;
pub const BETA2: f64 = 0.999;
pub const EPSILON: f64 = 1e-8;

#[derive(Clone, Debug)]
pub struct Adam {
    pub step: u64,
    pub m: Vec<Tensor<1>>,
    pub v: Vec<Tensor<1>>,
}

impl Adam {
    pub fn new(params: &Params) -> Adam {
        let zeros = || {
            params
                .entries
                .iter()
                .map(|p| p.value.zeros_like())
                .collect::<Vec<_>>()
        };
        Adam {
            step: 0,
            m: zeros(),
            v: zeros(),
        }
    }

    /// Updates `params` in place with `grads` (one per parameter; `None` counts as zero).
    /// Returns the gradient's global norm before clipping.
    pub fn update(
        &mut self,
        params: &mut Params,
        grads: Vec<Option<Tensor<1>>>,
        lr: f64,
        clip_norm: f64,
        weight_decay: f64,
    ) -> f64 {
        let squares: f64 = grads
            .iter()
            .flatten()
            .map(|g| g.clone().powi_scalar(2).sum().into_scalar::<f32>() as f64)
            .sum();
        let norm = squares.sqrt();
        let factor = if clip_norm > 0.0 && norm > clip_norm {
            clip_norm / (norm + 1e-6)
        } else {
            1.0
        };
        self.step += 1;
        let t = self.step as i32;
        let correction1 = 1.0 - BETA1.powi(t);
        let correction2 = 1.0 - BETA2.powi(t);
        for (i, grad) in grads.into_iter().enumerate() {
            let Some(mut g) = grad else { continue };
            if factor != 1.0 {
                g = g.mul_scalar(factor as f32);
            }
            let p = &mut params.entries[i];
            if weight_decay > 0.0 {
                g = g + p.value.clone().mul_scalar(weight_decay as f32);
            }
            let m = self.m[i].clone().mul_scalar(BETA1 as f32)
                + g.clone().mul_scalar((1.0 - BETA1) as f32);
            let v = self.v[i].clone().mul_scalar(BETA2 as f32)
                + g.powi_scalar(2).mul_scalar((1.0 - BETA2) as f32);
            let denominator = (v.clone().div_scalar(correction2 as f32))
                .sqrt()
                .add_scalar(EPSILON as f32);
            let delta = m
                .clone()
                .div(denominator)
                .mul_scalar((lr / correction1) as f32);
            p.value = p.value.clone() - delta;
            self.m[i] = m;
            self.v[i] = v;
        }
        norm
    }
}
