//! Where ONNX Runtime runs the models: the execution provider and its settings, given to each
//! session as it loads (`onnx::open_session`); no process-wide state.

use std::path::PathBuf;

/// Where ONNX Runtime runs the models.
#[derive(
    Debug,
    Clone,
    Copy,
    PartialEq,
    Eq,
    Default,
    serde::Serialize,
    serde::Deserialize,
    clap::ValueEnum,
)]
#[serde(rename_all = "lowercase")]
pub enum Provider {
    #[default]
    Cpu,
    Cuda,
    Tensorrt,
}

impl std::fmt::Display for Provider {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        use clap::ValueEnum;
        let v = self.to_possible_value().ok_or(std::fmt::Error)?;
        f.write_str(v.get_name())
    }
}

/// How a session runs: passed to each model as it loads (no process-wide setting). A provider that
/// does not load makes model loading fail; there is no silent CPU fallback.
#[derive(Debug, Clone, PartialEq, Eq, Default, clap::Args)]
pub struct Execution {
    /// ONNX Runtime execution provider of the feature and matcher models: cpu, cuda or tensorrt.
    /// A provider that does not load is an error, never a silent CPU fallback.
    #[arg(
        long = "execution-provider",
        env = "GEOLOC_EXECUTION_PROVIDER",
        value_enum,
        default_value_t
    )]
    pub provider: Provider,
    /// TensorRT engine cache folder (with --execution-provider tensorrt).
    #[arg(long = "trt-cache", env = "GEOLOC_TRT_CACHE")]
    pub trt_cache: Option<PathBuf>,
    /// Let TensorRT use fp16 kernels (with --execution-provider tensorrt). Off by default: the
    /// query's features then differ from the database's fp32 ones by fp16 rounding; measure it on
    /// your data first (perf/gpu.sh).
    #[arg(long = "trt-fp16", env = "GEOLOC_TRT_FP16")]
    pub trt_fp16: bool,
    /// GPU (CUDA device id) of --execution-provider cuda or tensorrt.
    #[arg(long, env = "GEOLOC_GPU", default_value_t = 0)]
    pub gpu: u32,
}
