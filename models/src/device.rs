//! Which burn device a run uses. Only the binary (and the stages, from a parameter) call this.

use burn::tensor::Device;

use crate::ModelError;

#[cfg(feature = "cuda")]
const GPU_NAMES: &str = ", cuda, cuda:N";
#[cfg(not(feature = "cuda"))]
const GPU_NAMES: &str = "; build with --features cuda for cuda";

/// `cpu` (burn's flex backend), or `cuda` / `cuda:N` when built with the `cuda` feature.
pub fn pick(name: &str) -> Result<Device, ModelError> {
    match name {
        "cpu" | "flex" => Ok(Device::flex()),
        #[cfg(feature = "cuda")]
        "cuda" => Ok(Device::cuda(0)),
        #[cfg(feature = "cuda")]
        other if other.starts_with("cuda:") => other[5..]
            .parse::<usize>()
            .map(Device::cuda)
            .map_err(|_| ModelError::Device(other.to_owned(), GPU_NAMES)),
        other => Err(ModelError::Device(other.to_owned(), GPU_NAMES)),
    }
}
