//! Named parameter tensors. A model is an architecture (its config and the indices of its
//! parameters) plus a [`Params`]; the forward pass takes the parameters explicitly, so training
//! swaps in gradient-tracked copies and inference uses the plain ones.
//!
//! Each parameter is stored flat (rank 1) with its logical shape beside it; the forward pass
//! reshapes, which is free, and the optimiser and the checkpoint treat all parameters alike.

use burn::tensor::{Device, Tensor, TensorData};

use crate::rng::SplitMix64;
use crate::ModelError;

/// One parameter: a PyTorch-style name, its logical shape, its value.
#[derive(Clone, Debug)]
pub struct Param {
    pub name: String,
    pub shape: Vec<usize>,
    pub value: Tensor<1>,
}

#[derive(Clone, Debug)]
pub struct Params {
    pub device: Device,
    pub entries: Vec<Param>,
}

/// How a parameter starts.
#[derive(Clone, Copy, Debug)]
pub enum Init {
    /// Uniform in [-bound, bound] (PyTorch's default for Linear, Conv1d and LSTM weights).
    Uniform(f64),
    Zeros,
}

impl Params {
    pub fn new(device: &Device) -> Params {
        Params {
            device: device.clone(),
            entries: Vec::new(),
        }
    }

    /// Adds a parameter drawn from `rng`; returns its index.
    pub fn add(&mut self, name: &str, shape: &[usize], init: Init, rng: &mut SplitMix64) -> usize {
        let n: usize = shape.iter().product();
        let values: Vec<f32> = match init {
            Init::Uniform(bound) => (0..n)
                .map(|_| ((rng.uniform() * 2.0 - 1.0) * bound) as f32)
                .collect(),
            Init::Zeros => vec![0.0; n],
        };
        self.entries.push(Param {
            name: name.to_owned(),
            shape: shape.to_vec(),
            value: Tensor::from_data(TensorData::new(values, [n]), &self.device),
        });
        self.entries.len() - 1
    }

    pub fn len(&self) -> usize {
        self.entries.len()
    }
    pub fn is_empty(&self) -> bool {
        self.entries.is_empty()
    }
    /// Number of scalar parameters.
    pub fn count(&self) -> usize {
        self.entries
            .iter()
            .map(|p| p.shape.iter().product::<usize>())
            .sum()
    }

    pub fn vector(&self, i: usize) -> Tensor<1> {
        self.entries[i].value.clone()
    }
    pub fn matrix(&self, i: usize) -> Tensor<2> {
        let s = &self.entries[i].shape;
        self.entries[i].value.clone().reshape([s[0], s[1]])
    }
    pub fn cube(&self, i: usize) -> Tensor<3> {
        let s = &self.entries[i].shape;
        self.entries[i].value.clone().reshape([s[0], s[1], s[2]])
    }

    /// Gradient-tracked leaf copies for one training step.
    pub fn tracked(&self) -> Params {
        let device = self.device.clone().autodiff();
        Params {
            device: device.clone(),
            entries: self
                .entries
                .iter()
                .map(|p| Param {
                    name: p.name.clone(),
                    shape: p.shape.clone(),
                    value: p.value.clone().detach().autodiff().require_grad(),
                })
                .collect(),
        }
    }

    /// The values as host vectors, in order.
    pub fn to_host(&self) -> Vec<Vec<f32>> {
        self.entries
            .iter()
            .map(|p| tensor_to_vec(p.value.clone()))
            .collect()
    }

    /// Replaces the values with `values` (same order and sizes).
    pub fn set_host(&mut self, values: Vec<Vec<f32>>) -> Result<(), ModelError> {
        if values.len() != self.entries.len() {
            return Err(ModelError::Config(format!(
                "{} parameter tensors given, the model has {}",
                values.len(),
                self.entries.len()
            )));
        }
        for (p, v) in self.entries.iter_mut().zip(values) {
            let n: usize = p.shape.iter().product();
            if v.len() != n {
                return Err(ModelError::Config(format!(
                    "parameter {} has {} values, expected {n} for shape {:?}",
                    p.name,
                    v.len(),
                    p.shape
                )));
            }
            p.value = Tensor::from_data(TensorData::new(v, [n]), &self.device);
        }
        Ok(())
    }

    /// The index of the parameter called `name`.
    pub fn index(&self, name: &str) -> Option<usize> {
        self.entries.iter().position(|p| p.name == name)
    }
}

/// `read` of a tensor's values on the host as f32, read where `into_data` left them: for a
/// batch, one copy fewer than [`tensor_to_vec`] (13 MB for 256 sequences, on one core).
pub fn with_tensor_values<const D: usize, R>(t: Tensor<D>, read: impl FnOnce(&[f32]) -> R) -> R {
    let data = t.into_data().convert::<f32>();
    read(
        data.as_slice::<f32>()
            .expect("a float tensor converts to f32"),
    )
}

/// A tensor's values on the host as f32.
pub fn tensor_to_vec<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    t.into_data()
        .convert::<f32>()
        .try_into_vec::<f32>()
        .expect("a float tensor converts to f32")
}
