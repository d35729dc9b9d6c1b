//! The learners of xslider, in burn: the paper's deep inertial tracker (a CNN-LSTM-FC encoder and
//! a feedback regressor with Cartesian or Polar heads), the RoNIN-style LSTM baseline, and the
//! training loop they share (Adam, a learning-rate schedule, early stopping, gradient clipping,
//! safetensors checkpoints that resume bit for bit).
//!
//! Every model is written against a burn [`Device`]: the CPU backend `flex` is the default, and
//! the `cuda` feature adds burn's CUDA backend. Nothing here names a backend type; the binary
//! picks the device ([`device::pick`]).
//!
//! Parameters are plain named tensors with PyTorch's names and layouts (`conv1.weight`,
//! `lstm.weight_ih_l0`, ...), so a checkpoint loads into the PyTorch reference model with
//! `load_state_dict` after `safetensors.torch.load_file`.

pub mod adam;
pub mod adapt;
pub mod bench;
pub mod checkpoint;
pub mod config;
pub mod data;
pub mod device;
pub mod discriminator;
mod error;
pub mod host_conv;
pub mod host_gemm;
pub mod host_head;
pub mod host_lstm;
mod host_parts;
mod host_winograd;
pub mod lstm;
pub mod params;
pub mod phases;
pub mod product_rates;
pub mod rng;
pub mod ronin;
pub mod sinkhorn;
pub mod tracker;
pub mod train;

pub use burn::tensor::{Device, Tensor};
pub use config::{Head, PolarTanh, RoninConfig, TrackerConfig, TrainConfig};
pub use error::ModelError;
pub use lstm::LstmPath;
pub use params::Params;
