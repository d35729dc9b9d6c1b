//! Adam (Kingma and Ba 2015, PyTorch's defaults) over a [`Params`], with optional L2 weight
//! decay and clipping of the gradient's global L2 norm. Its state is keyed by parameter order and
//! travels in the checkpoint, so a resumed run continues exactly.
//!
//! On the CPU the update is one pass over each parameter's values, its gradient and its two
//! moments, in the same f32 operations in the same order as the tensor path's (so the two give
//! the same bits, tested): a dozen tensor operations per parameter would each allocate and
//! sweep a buffer of its size.

use burn::tensor::{Tensor, TensorData};

use crate::params::{tensor_to_vec, Param, Params};
use crate::tracker::is_cpu;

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
        if is_cpu(&params.device) {
            self.update_host(params, grads, lr, clip_norm, weight_decay)
        } else {
            self.update_tensors(params, grads, lr, clip_norm, weight_decay)
        }
    }

    /// [`Adam::update`] in tensor operations, for the devices.
    fn update_tensors(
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
        let coefficients = self.next_step(norm, lr, clip_norm, weight_decay);
        for (i, grad) in grads.into_iter().enumerate() {
            let Some(mut g) = grad else { continue };
            if let Some(factor) = coefficients.factor {
                g = g.mul_scalar(factor);
            }
            let p = &mut params.entries[i];
            if let Some(decay) = coefficients.weight_decay {
                g = g + p.value.clone().mul_scalar(decay);
            }
            let m = self.m[i].clone().mul_scalar(coefficients.beta1)
                + g.clone().mul_scalar(coefficients.one_minus_beta1);
            let v = self.v[i].clone().mul_scalar(coefficients.beta2)
                + g.powi_scalar(2).mul_scalar(coefficients.one_minus_beta2);
            let denominator = (v.clone().div_scalar(coefficients.correction2))
                .sqrt()
                .add_scalar(coefficients.epsilon);
            let delta = m.clone().div(denominator).mul_scalar(coefficients.step);
            p.value = p.value.clone() - delta;
            self.m[i] = m;
            self.v[i] = v;
        }
        norm
    }

    /// [`Adam::update`] on host vectors: the tensors' buffers are taken, not copied (each is
    /// the only handle on its values here), and given back as tensors.
    fn update_host(
        &mut self,
        params: &mut Params,
        grads: Vec<Option<Tensor<1>>>,
        lr: f64,
        clip_norm: f64,
        weight_decay: f64,
    ) -> f64 {
        let grads: Vec<Option<Vec<f32>>> =
            grads.into_iter().map(|g| g.map(tensor_to_vec)).collect();
        let squares: f64 = grads
            .iter()
            .flatten()
            .map(|g| g.iter().map(|&x| f64::from(x) * f64::from(x)).sum::<f64>())
            .sum();
        let norm = squares.sqrt();
        let coefficients = self.next_step(norm, lr, clip_norm, weight_decay);
        let device = params.device.clone();
        let entries = std::mem::take(&mut params.entries);
        let (moments1, moments2) = (std::mem::take(&mut self.m), std::mem::take(&mut self.v));
        let parts = entries.into_iter().zip(moments1).zip(moments2).zip(grads);
        for (((param, m), v), grad) in parts {
            let Some(g) = grad else {
                params.entries.push(param);
                self.m.push(m);
                self.v.push(v);
                continue;
            };
            let Param { name, shape, value } = param;
            let (mut value, mut m, mut v) =
                (tensor_to_vec(value), tensor_to_vec(m), tensor_to_vec(v));
            coefficients.apply(&mut value, &mut m, &mut v, &g);
            let tensor = |values: Vec<f32>| {
                let n = values.len();
                Tensor::<1>::from_data(TensorData::new(values, [n]), &device)
            };
            params.entries.push(Param {
                name,
                shape,
                value: tensor(value),
            });
            self.m.push(tensor(m));
            self.v.push(tensor(v));
        }
        norm
    }

    /// Counts a step and gives its scalars, from the gradient's global norm: what both paths
    /// apply, in f32.
    fn next_step(&mut self, norm: f64, lr: f64, clip_norm: f64, weight_decay: f64) -> Coefficients {
        let factor = if clip_norm > 0.0 && norm > clip_norm {
            clip_norm / (norm + 1e-6)
        } else {
            1.0
        };
        self.step += 1;
        let t = self.step as i32;
        Coefficients {
            factor: (factor != 1.0).then_some(factor as f32),
            weight_decay: (weight_decay > 0.0).then_some(weight_decay as f32),
            beta1: BETA1 as f32,
            one_minus_beta1: (1.0 - BETA1) as f32,
            beta2: BETA2 as f32,
            one_minus_beta2: (1.0 - BETA2) as f32,
            correction2: (1.0 - BETA2.powi(t)) as f32,
            epsilon: EPSILON as f32,
            step: (lr / (1.0 - BETA1.powi(t))) as f32,
        }
    }
}

/// One step's scalars in f32, as both paths apply them.
struct Coefficients {
    factor: Option<f32>,
    weight_decay: Option<f32>,
    beta1: f32,
    one_minus_beta1: f32,
    beta2: f32,
    one_minus_beta2: f32,
    correction2: f32,
    epsilon: f32,
    step: f32,
}

impl Coefficients {
    /// The update of one parameter, element by element, in the tensor path's order of
    /// operations (no fused multiply-adds: the bits are the tensor path's).
    fn apply(&self, value: &mut [f32], m: &mut [f32], v: &mut [f32], grad: &[f32]) {
        for (((p, m), v), &g) in value.iter_mut().zip(m).zip(v).zip(grad) {
            let mut g = g;
            if let Some(factor) = self.factor {
                g *= factor;
            }
            if let Some(decay) = self.weight_decay {
                g += *p * decay;
            }
            *m = *m * self.beta1 + g * self.one_minus_beta1;
            *v = *v * self.beta2 + (g * g) * self.one_minus_beta2;
            let denominator = (*v / self.correction2).sqrt() + self.epsilon;
            *p -= (*m / denominator) * self.step;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::params::Init;
    use crate::rng::SplitMix64;
    use crate::Device;

    fn random(n: usize, scale: f64, rng: &mut SplitMix64) -> Vec<f32> {
        (0..n)
            .map(|_| ((rng.uniform() * 2.0 - 1.0) * scale) as f32)
            .collect()
    }

    /// Three steps of each path from the same start. Without clipping the host pass gives the
    /// tensor operations' bits; with it, the clipping factor comes from a norm summed in f64 on
    /// the host and in f32 by the tensor sum, so the two agree to f32's precision.
    #[test]
    fn the_host_update_gives_the_tensor_operations_bits() {
        let device = Device::flex();
        let mut rng = SplitMix64::new(7);
        let mut params = Params::new(&device);
        params.add("w", &[3, 5], Init::Uniform(0.5), &mut rng);
        params.add("b", &[5], Init::Zeros, &mut rng);
        params.add("frozen", &[4], Init::Uniform(1.0), &mut rng);
        for (clip, decay) in [(0.0, 0.0), (0.0, 1e-2), (0.05, 1e-2)] {
            let (mut host, mut tensors) = (params.clone(), params.clone());
            let (mut host_adam, mut tensor_adam) = (Adam::new(&host), Adam::new(&tensors));
            for step in 0..3 {
                let grads = || -> Vec<Option<Tensor<1>>> {
                    let mut draw = SplitMix64::new(100 + step);
                    let mut g = |n: usize| {
                        let values = random(n, 0.1 * (step + 1) as f64, &mut draw);
                        Some(Tensor::from_data(TensorData::new(values, [n]), &device))
                    };
                    vec![g(15), g(5), None]
                };
                let host_norm = host_adam.update_host(&mut host, grads(), 1e-2, clip, decay);
                let tensor_norm =
                    tensor_adam.update_tensors(&mut tensors, grads(), 1e-2, clip, decay);
                if clip > 0.0 {
                    assert!(host_norm > clip, "the clipping case clips");
                }
                assert!((host_norm - tensor_norm).abs() <= 1e-6 * tensor_norm);
                let (h, t) = (host.to_host(), tensors.to_host());
                if clip == 0.0 {
                    assert_eq!(h, t, "decay {decay}, step {step}");
                } else {
                    for (a, b) in h.iter().flatten().zip(t.iter().flatten()) {
                        assert!((a - b).abs() <= 1e-6 * b.abs().max(1e-3), "{a} {b}");
                    }
                }
            }
            let moments = |a: &Adam| -> Vec<Vec<f32>> {
                a.m.iter()
                    .chain(&a.v)
                    .map(|t| tensor_to_vec(t.clone()))
                    .collect()
            };
            if clip == 0.0 {
                assert_eq!(moments(&host_adam), moments(&tensor_adam));
            }
            let names: Vec<&str> = host.entries.iter().map(|p| p.name.as_str()).collect();
            assert_eq!(names, ["w", "b", "frozen"]);
            assert_ne!(host.to_host()[0], params.to_host()[0], "the steps moved w");
            assert_eq!(
                host.to_host()[2],
                params.to_host()[2],
                "a parameter without a gradient stays"
            );
        }
    }
}
