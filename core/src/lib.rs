//! Domain library of the geoloc system, shared by the offline database builder and the onboard services:
//! camera model, geodesy, map reading, rendering, feature backends and the database format.

pub mod camera;
pub mod error;
pub mod geodesy;
pub mod map;
pub mod maploader;
pub mod render;
pub mod synth;

pub use error::Error;
pub mod db;
pub mod eval;
pub mod execution;
pub mod export;
pub mod extractors;
pub mod features;
pub mod filter;
pub mod image;
pub mod index;
pub mod localize;
pub mod matcher;
pub mod onnx;
pub mod queryset;
pub mod report;
pub mod stats;
pub mod vlad;
pub mod xfeat;
pub mod xmp;
