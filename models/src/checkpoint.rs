//! safetensors files: the model artifact (parameters under their PyTorch names and shapes, the
//! architecture in the metadata) and the training checkpoint (the same plus the best
//! parameters so far, Adam's moments and the loop's state), written to a temporary file and
//! renamed so that a killed run leaves either the old checkpoint or the new one.

use std::collections::HashMap;
use std::io::Write;
use std::path::Path;

use safetensors::tensor::{Dtype, TensorView};
use safetensors::SafeTensors;

use crate::ModelError;

/// A named f32 tensor on the host.
#[derive(Clone, Debug, PartialEq)]
pub struct HostTensor {
    pub name: String,
    pub shape: Vec<usize>,
    pub values: Vec<f32>,
}

/// Writes `tensors` and `metadata` to `path` atomically.
pub fn write(
    path: &Path,
    tensors: &[HostTensor],
    metadata: HashMap<String, String>,
) -> Result<(), ModelError> {
    let bytes: Vec<Vec<u8>> = tensors
        .iter()
        .map(|t| t.values.iter().flat_map(|v| v.to_le_bytes()).collect())
        .collect();
    let views: Vec<(String, TensorView<'_>)> = tensors
        .iter()
        .zip(&bytes)
        .map(|(t, b)| {
            TensorView::new(Dtype::F32, t.shape.clone(), b)
                .map(|v| (t.name.clone(), v))
                .map_err(|e| ModelError::Checkpoint {
                    path: path.to_owned(),
                    message: e.to_string(),
                })
        })
        .collect::<Result<_, _>>()?;
    let data =
        safetensors::serialize(views, Some(metadata)).map_err(|e| ModelError::Checkpoint {
            path: path.to_owned(),
            message: e.to_string(),
        })?;
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let temporary = path.with_file_name(format!(".{name}.tmp"));
    let mut file = std::fs::File::create(&temporary).map_err(|e| ModelError::io(&temporary, e))?;
    file.write_all(&data)
        .and_then(|_| file.sync_all())
        .map_err(|e| ModelError::io(&temporary, e))?;
    std::fs::rename(&temporary, path).map_err(|e| ModelError::io(path, e))
}

/// Reads every tensor (as f32) and the metadata of a safetensors file.
pub fn read(path: &Path) -> Result<(Vec<HostTensor>, HashMap<String, String>), ModelError> {
    let data = std::fs::read(path).map_err(|e| ModelError::io(path, e))?;
    let bad = |message: String| ModelError::Checkpoint {
        path: path.to_owned(),
        message,
    };
    let (_, header) = SafeTensors::read_metadata(&data).map_err(|e| bad(e.to_string()))?;
    let metadata = header.metadata().clone().unwrap_or_default();
    let file = SafeTensors::deserialize(&data).map_err(|e| bad(e.to_string()))?;
    let mut tensors = Vec::new();
    for (name, view) in file.tensors() {
        if view.dtype() != Dtype::F32 {
            return Err(bad(format!(
                "tensor {name} is {:?}, expected F32",
                view.dtype()
            )));
        }
        let values = view
            .data()
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            .collect();
        tensors.push(HostTensor {
            name,
            shape: view.shape().to_vec(),
            values,
        });
    }
    tensors.sort_by(|a, b| a.name.cmp(&b.name));
    Ok((tensors, metadata))
}
