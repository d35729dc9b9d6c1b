//! Sequences as the learners see them: inputs [n, T, C] (normalised, f32) and per-state targets
//! [n, S, 2], held in host memory and cut into batches on the device.

use burn::tensor::{Device, Tensor, TensorData};

use crate::ModelError;

#[derive(Clone, Debug)]
pub struct SequenceSet {
    /// Input channels per sample.
    pub channels: usize,
    /// Samples per sequence.
    pub samples: usize,
    /// Target states per sequence.
    pub states: usize,
    /// [n, samples, channels], row major.
    pub inputs: Vec<f32>,
    /// [n, states, 2], row major.
    pub targets: Vec<f32>,
}

impl SequenceSet {
    pub fn new(
        channels: usize,
        samples: usize,
        states: usize,
        inputs: Vec<f32>,
        targets: Vec<f32>,
    ) -> Result<SequenceSet, ModelError> {
        if channels == 0 || samples == 0 || states == 0 {
            return Err(ModelError::Data("empty sequence shape".into()));
        }
        let n = inputs.len() / (samples * channels);
        if inputs.len() != n * samples * channels || targets.len() != n * states * 2 {
            return Err(ModelError::Data(format!(
                "{} input values and {} target values do not make whole sequences of {samples}x{channels} inputs and {states}x2 targets",
                inputs.len(),
                targets.len()
            )));
        }
        if let Some(i) = inputs.iter().position(|v| !v.is_finite()) {
            return Err(ModelError::Data(format!(
                "input value {i} (sequence {}) is not finite",
                i / (samples * channels)
            )));
        }
        if let Some(i) = targets.iter().position(|v| !v.is_finite()) {
            return Err(ModelError::Data(format!(
                "target value {i} (sequence {}) is not finite",
                i / (states * 2)
            )));
        }
        Ok(SequenceSet {
            channels,
            samples,
            states,
            inputs,
            targets,
        })
    }

    pub fn len(&self) -> usize {
        self.inputs.len() / (self.samples * self.channels)
    }
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The inputs of sequences `indices` on the host, [B, samples, channels].
    pub fn input_values(&self, indices: &[usize]) -> Vec<f32> {
        gather(&self.inputs, self.samples * self.channels, indices)
    }
    /// The targets of sequences `indices` on the host, [B, states, 2].
    pub fn target_values(&self, indices: &[usize]) -> Vec<f32> {
        gather(&self.targets, self.states * 2, indices)
    }
    pub fn to_input_tensor(&self, values: Vec<f32>, batch: usize, device: &Device) -> Tensor<3> {
        Tensor::from_data(
            TensorData::new(values, [batch, self.samples, self.channels]),
            device,
        )
    }
    pub fn to_target_tensor(&self, values: Vec<f32>, batch: usize, device: &Device) -> Tensor<3> {
        Tensor::from_data(TensorData::new(values, [batch, self.states, 2]), device)
    }
    /// The inputs of sequences `indices`, [B, samples, channels], on `device`.
    pub fn input_batch(&self, indices: &[usize], device: &Device) -> Tensor<3> {
        self.to_input_tensor(self.input_values(indices), indices.len(), device)
    }
    /// The targets of sequences `indices`, [B, states, 2], on `device`.
    pub fn target_batch(&self, indices: &[usize], device: &Device) -> Tensor<3> {
        self.to_target_tensor(self.target_values(indices), indices.len(), device)
    }

    /// Root mean square of each target component over sequences `indices` (floored, so a
    /// component that never moves does not divide by zero).
    pub fn target_scale(&self, indices: &[usize]) -> [f32; 2] {
        let mut sums = [0.0f64; 2];
        let per = self.states * 2;
        for &i in indices {
            for pair in self.targets[i * per..(i + 1) * per].chunks_exact(2) {
                sums[0] += (pair[0] as f64).powi(2);
                sums[1] += (pair[1] as f64).powi(2);
            }
        }
        let n = (indices.len() * self.states).max(1) as f64;
        sums.map(|s| ((s / n).sqrt().max(1e-6)) as f32)
    }
}

fn gather(values: &[f32], per: usize, indices: &[usize]) -> Vec<f32> {
    let mut out = Vec::with_capacity(indices.len() * per);
    for &i in indices {
        out.extend_from_slice(&values[i * per..(i + 1) * per]);
    }
    out
}
