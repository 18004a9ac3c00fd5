//! Why a pipeline config was refused.

use std::path::PathBuf;

/// Why a pipeline config was refused.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    /// (The I/O error is in the message, not a `source`, so that a chain prints it once.)
    #[error("cannot read {path}: {err}")]
    Read { path: PathBuf, err: std::io::Error },
    /// The file's text was refused.
    #[error("{path}: {why}")]
    InFile { path: PathBuf, why: Refusal },
    /// A text (not read from a file) was refused.
    #[error("{0}")]
    Invalid(Refusal),
}

/// What in a config's text was refused. (The causes are in the messages, not `source`s, so that
/// a chain prints each once.)
#[derive(Debug, thiserror::Error)]
pub enum Refusal {
    /// Not TOML, or a key or value of the wrong type (with its position).
    #[error("{0}")]
    Toml(#[from] toml::de::Error),
    /// A localizer setting out of its range.
    #[error("[localize] {0}")]
    Localize(#[from] geoloc_core::error::InvalidSetting),
    /// An output or rate the chosen autopilot would drop.
    #[error("{0}")]
    Autopilot(#[from] crate::autopilot::Unsupported),
    /// A setting out of its range or at odds with another: the message names its `[section]` and
    /// key.
    #[error("{0}")]
    Setting(String),
}

impl From<String> for Refusal {
    fn from(why: String) -> Self {
        Refusal::Setting(why)
    }
}

impl From<&str> for Refusal {
    fn from(why: &str) -> Self {
        Refusal::Setting(why.to_string())
    }
}
