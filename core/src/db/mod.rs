//! The localization database: a directory the vehicle memory-maps and opens in milliseconds.
//! `manifest.rs` is the format (the manifest, its records, the descriptor encodings), `writer.rs`
//! writes a database atomically, `reader.rs` opens, checks and serves one.
//!
//! Files (all little-endian, fixed-size records, see ARCHITECTURE.md):
//! - `manifest.json`: format name and version, checksum of itself, origin, camera, grid, features,
//!   counts, and the size and SHA-256 of every other file;
//! - `poses.bin`: per view `[x, y, z, heading_deg, tilt_deg, roll_deg]` as f64 (ENU metres);
//! - `global.bin`: per view the global descriptor, f32 x `global_dim`;
//! - `kp_offsets.bin`: `views + 1` u64 prefix sums into the keypoint arrays;
//! - `keypoints.bin`: per keypoint a [`KeypointRecord`] (2D pixel, 3D ENU point, score);
//! - `descriptors.bin`: per keypoint `desc_bytes` bytes (f16, u8 or packed bits);
//! - `codebook.bin` (VLAD only): `k x dim` f32 centroids.
//!
//! Writing is atomic: files go to a temporary directory that is renamed into place only after the
//! manifest (written last) is synced, so an interrupted build never leaves a database that looks valid.
//! Databases are never rewritten in place (a mapped file truncated under a reader gives SIGBUS).

mod manifest;
mod reader;
mod writer;

pub use manifest::*;
pub use reader::*;
pub use writer::*;
