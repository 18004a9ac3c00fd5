//! Offline database builder: reads an area config, loads the maps, quantises candidate poses, renders
//! each view, extracts local and global features, and writes the memory-mapped localization database
//! (resumable, shardable, atomically published).

pub mod build;
pub mod check_map;
pub mod chunk;
pub mod codebook;
pub mod config;
pub mod error;
pub mod grid;
pub mod merge;
pub mod plan;
mod progress;
pub mod shard;
pub mod simulate;
pub mod view;

pub use build::{build, load_map, train_shared_codebook, BuildOptions, BuildReport};
pub use config::AreaConfig;
pub use error::{io_exit_code, BuildError};
pub use plan::{plan, Plan, PlanOptions};
