//! The builder's errors and the exit codes a batch engine sees for them.

/// Errors of the builder.
#[derive(Debug, thiserror::Error)]
pub enum BuildError {
    #[error("config: {0}")]
    Config(String),
    #[error(transparent)]
    Core(#[from] geoloc_core::Error),
    #[error("{0}")]
    State(String),
    /// Stopped on request (SIGTERM/SIGINT) between two checkpoints; `--resume` continues.
    #[error("stopped on request after {done} of {total} views of this shard; the checkpoints in {partial} are kept: run the same command with --resume to continue")]
    Interrupted {
        done: usize,
        total: usize,
        partial: std::path::PathBuf,
    },
}

impl BuildError {
    /// The process exit code a batch engine (Slurm, Kubernetes) should see: 2 for bad input (do not
    /// retry), 75 (EX_TEMPFAIL) for an I/O error that may pass (retry), 143 for a stop on request
    /// with the checkpoints kept (resubmit with `--resume`), 1 otherwise.
    pub fn exit_code(&self) -> u8 {
        match self {
            BuildError::Interrupted { .. } => 143,
            BuildError::Core(geoloc_core::Error::Io { source, .. }) => io_exit_code(source),
            BuildError::Core(_) | BuildError::Config(_) | BuildError::State(_) => 2,
        }
    }
}

/// Exit code of an I/O error: missing or forbidden paths and bad data are the user's to fix (2); the
/// rest (disk full, EIO, a network file system timing out, ...) may pass on a retry (75).
pub fn io_exit_code(e: &std::io::Error) -> u8 {
    use std::io::ErrorKind::*;
    match e.kind() {
        NotFound | PermissionDenied | InvalidInput | InvalidData | AlreadyExists | IsADirectory
        | NotADirectory | ReadOnlyFilesystem | InvalidFilename => 2,
        _ => 75,
    }
}
