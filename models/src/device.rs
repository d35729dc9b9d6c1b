//! Which burn device a run uses. Only the binary (and the stages, from a parameter) call this.

use burn::tensor::Device;

use crate::ModelError;

/// The device names this build knows besides `cpu`, for the error that lists them.
#[cfg(all(feature = "cuda", feature = "tch"))]
const GPU_NAMES: &str = ", cuda, cuda:N, libtorch, libtorch-cuda, libtorch-cuda:N";
#[cfg(all(feature = "cuda", not(feature = "tch")))]
const GPU_NAMES: &str = ", cuda, cuda:N";
#[cfg(all(not(feature = "cuda"), feature = "tch"))]
const GPU_NAMES: &str = ", libtorch, libtorch-cuda, libtorch-cuda:N";
#[cfg(not(any(feature = "cuda", feature = "tch")))]
const GPU_NAMES: &str =
    "; build with --features cuda (burn's CUDA back end) or --features tch (LibTorch) for a GPU";

/// `cpu` (burn's flex backend); `cuda` / `cuda:N` when built with the `cuda` feature;
/// `libtorch` (LibTorch on the CPU) and `libtorch-cuda` / `libtorch-cuda:N` with `tch`.
pub fn pick(name: &str) -> Result<Device, ModelError> {
    #[cfg(any(feature = "cuda", feature = "tch"))]
    let index = |text: &str| {
        text.parse::<usize>()
            .map_err(|_| ModelError::Device(name.to_owned(), GPU_NAMES))
    };
    match name {
        "cpu" | "flex" => Ok(Device::flex()),
        #[cfg(feature = "cuda")]
        "cuda" => Ok(Device::cuda(0)),
        #[cfg(feature = "cuda")]
        other if other.starts_with("cuda:") => index(&other[5..]).map(Device::cuda),
        #[cfg(feature = "tch")]
        "libtorch" => Ok(Device::libtorch()),
        #[cfg(feature = "tch")]
        "libtorch-cuda" => Ok(Device::libtorch_cuda(0)),
        #[cfg(feature = "tch")]
        other if other.starts_with("libtorch-cuda:") => {
            index(&other["libtorch-cuda:".len()..]).map(Device::libtorch_cuda)
        }
        other => Err(ModelError::Device(other.to_owned(), GPU_NAMES)),
    }
}
