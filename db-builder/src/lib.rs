//! Offline database builder: reads an area config, loads the maps, quantises candidate poses, renders
//! each view, extracts local and global features, and writes the memory-mapped localization database
//! (resumable, shardable, atomically published).

pub mod build;
pub mod chunk;
pub mod config;
pub mod grid;
pub mod merge;
pub mod simulate;

pub use build::{build, load_map, BuildOptions, BuildReport};
pub use config::AreaConfig;

/// Errors of the builder.
#[derive(Debug, thiserror::Error)]
pub enum BuildError {
    #[error("config: {0}")]
    Config(String),
    #[error(transparent)]
    Core(#[from] geoloc_core::Error),
    #[error("{0}")]
    State(String),
}
