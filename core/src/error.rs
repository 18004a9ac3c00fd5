//! The typed error of the domain library.

use std::path::PathBuf;

/// Everything that can go wrong in the domain library.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    #[error("invalid configuration: {0}")]
    Config(String),
    #[error("cannot read map {path}: {msg}")]
    Map { path: PathBuf, msg: String },
    #[error("map geometry: {0}")]
    Geometry(String),
    #[error("feature backend: {0}")]
    Backend(String),
    #[error("model {path}: {msg}")]
    Model { path: PathBuf, msg: String },
    #[error("database {path}: {msg}")]
    Database { path: PathBuf, msg: String },
    #[error("{path}: {msg}")]
    Output { path: PathBuf, msg: String },
    #[error("image: {0}")]
    Image(String),
    #[error("I/O on {path}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("invalid localizer setting: {0}")]
    Setting(#[from] InvalidSetting),
    #[error("OpenCV: {0}")]
    OpenCv(#[from] opencv::Error),
}

impl Error {
    /// Wraps an I/O error with the path it concerns.
    pub fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Error::Io {
            path: path.into(),
            source,
        }
    }
}

/// A setting out of its range (the key as the TOML and, with `-`, the flag spell it).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{key} {why}")]
pub struct InvalidSetting {
    pub key: &'static str,
    pub why: String,
}
