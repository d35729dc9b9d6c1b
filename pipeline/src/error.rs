use crate::config::ConfigError;

/// Everything the pipeline can fail with. `exit_code` classifies it for the binary.
#[derive(Debug, thiserror::Error)]
pub enum PipelineError {
    #[error("{0}")]
    Config(#[from] ConfigError),
    /// Bad usage that is not in a file: an unknown target, an unknown node.
    #[error("{0}")]
    Usage(String),
    #[error(transparent)]
    Store(#[from] xslider_store::StoreError),
    #[error("internal error: {0}")]
    Internal(String),
    /// A batch scheduler's command failed (`sbatch`, `squeue`, `scancel`).
    #[error("{program}: {message}")]
    Scheduler { program: String, message: String },
}

impl PipelineError {
    /// 2 for bad input or usage, 1 otherwise (a failed node is reported by the run summary, not
    /// as an error).
    pub fn exit_code(&self) -> i32 {
        match self {
            PipelineError::Config(_) | PipelineError::Usage(_) => 2,
            PipelineError::Store(_)
            | PipelineError::Internal(_)
            | PipelineError::Scheduler { .. } => 1,
        }
    }

    /// What the user can do about it, where the cause is one they can remove (a full disk).
    pub fn advice(&self) -> Option<&'static str> {
        match self {
            PipelineError::Store(e) => e.advice(),
            _ => None,
        }
    }
}
