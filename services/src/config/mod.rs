//! The pipeline config (`PIPELINE.toml`), shared by the stages and the launcher. Unknown keys are
//! errors; relative paths are relative to the config file; every default is here, one file per
//! section (`pipeline.rs`, `stages.rs`, `mavlink.rs`, `view.rs`; `[localize]` is the localizer's
//! own `LocalizerConfig`), with the errors in `error.rs`. This file reads and validates the whole.

mod error;
mod mavlink;
mod pipeline;
mod stages;
mod view;

pub use error::{ConfigError, Refusal};
pub use mavlink::MavlinkSection;
pub use pipeline::{Mode, PipelineSection, SourceKind, Wakeup};
pub use stages::{RestartPolicy, StageSection, StagesSection};
pub use view::ViewSection;

use std::path::{Path, PathBuf};

pub use crate::autopilot::{Autopilot, Output};
use geoloc_core::localize::LocalizerConfig;
use geoloc_ipc_types::Stage;
use serde::{Deserialize, Serialize};

// The localizer's limits are the messages' capacities.
const _: () = assert!(geoloc_core::localize::MAX_KEYPOINTS == geoloc_ipc_types::MAX_KEYPOINTS);
const _: () = assert!(geoloc_core::localize::MAX_TOP_N <= geoloc_ipc_types::MAX_CANDIDATES);

/// The whole config.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PipelineConfig {
    pub pipeline: PipelineSection,
    /// `[localize]`: the localizer's settings, the same struct, names, defaults and checks as
    /// `geoloc localize`'s flags (`geoloc_core::localize::LocalizerConfig`; `models_dir` is
    /// relative to the config's folder; `[stages.X] threads` overrides `threads` per stage).
    #[serde(default)]
    pub localize: LocalizerConfig,
    pub stages: StagesSection,
    /// The flight-controller bridge; present = the launcher starts the `mavlink` stage.
    pub mavlink: Option<MavlinkSection>,
    /// The live map view; present = the launcher starts the `view` process (`geoloc launch
    /// --view ADDR` starts it without this section).
    pub view: Option<ViewSection>,
    #[serde(skip)]
    pub base_dir: PathBuf,
}

/// This machine's cores.
fn cores() -> usize {
    std::thread::available_parallelism()
        .map(|n| n.get())
        .unwrap_or(1)
}

/// A localizer setting written in `[pipeline]`, where earlier versions read eleven of them (some
/// under other names): refused with where it goes now, rather than as an unknown key.
fn moved_to_localize(text: &str) -> Result<(), Refusal> {
    let Ok(doc) = text.parse::<toml::Table>() else {
        return Ok(()); // the typed parse reports the syntax error with its position
    };
    let Some(p) = doc.get("pipeline").and_then(|p| p.as_table()) else {
        return Ok(());
    };
    let keys = serde_json::to_value(LocalizerConfig::default()).unwrap_or_default();
    if let Some(k) = p.keys().find(|k| keys.get(k.as_str()).is_some()) {
        return Err(format!(
            "[pipeline] {k}: the localizer's settings are in [localize] now (`{k} = ...` there, \
             as `geoloc localize --{}`)",
            k.replace('_', "-")
        )
        .into());
    }
    Ok(())
}

impl PipelineConfig {
    /// Reads and validates a config file.
    pub fn from_file(path: &Path) -> Result<Self, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|err| ConfigError::Read {
            path: path.to_path_buf(),
            err,
        })?;
        let base = path.parent().map(Path::to_path_buf).unwrap_or_default();
        let base = std::path::absolute(&base).unwrap_or(base);
        Self::parse(&text, &base, cores()).map_err(|why| ConfigError::InFile {
            path: path.to_path_buf(),
            why,
        })
    }

    /// Parses and validates for this machine (its cores).
    pub fn from_str(text: &str, base: &Path) -> Result<Self, ConfigError> {
        Self::from_str_for_cores(text, base, cores())
    }

    /// Parses and validates for a machine with `ncpu` cores (a config checked before it is
    /// installed on the vehicle).
    pub fn from_str_for_cores(text: &str, base: &Path, ncpu: usize) -> Result<Self, ConfigError> {
        Self::parse(text, base, ncpu).map_err(ConfigError::Invalid)
    }

    /// Parses and validates; the message names the section and key.
    fn parse(text: &str, base: &Path, ncpu: usize) -> Result<Self, Refusal> {
        moved_to_localize(text)?;
        let mut c: PipelineConfig = toml::from_str(text)?;
        c.base_dir = base.to_path_buf();
        c.localize.validate()?;
        let p = &c.pipeline;
        if !(p.rate_hz > 0.0 && p.rate_hz <= 1000.0) {
            return Err("[pipeline] rate_hz must be in (0, 1000]".into());
        }
        if p.repeat && p.source_kind != SourceKind::Dir {
            return Err(format!(
                "[pipeline] repeat = true needs source_kind = \"dir\" (a {} source cannot be replayed)",
                p.source_kind.name()
            ).into());
        }
        if p.max_in_flight == 0 || p.max_in_flight > geoloc_ipc_types::BUFFER {
            return Err(format!(
                "[pipeline] max_in_flight must be in 1..={}",
                geoloc_ipc_types::BUFFER
            )
            .into());
        }
        if p.instance.is_empty()
            || !p
                .instance
                .chars()
                .all(|ch| ch.is_ascii_alphanumeric() || ch == '_' || ch == '-')
        {
            return Err("[pipeline] instance must be letters, digits, '_' or '-'".into());
        }
        if !(p.frame_timeout_s.is_finite() && p.frame_timeout_s > 0.0) {
            return Err("[pipeline] frame_timeout_s must be a positive number of seconds".into());
        }
        for s in Stage::every() {
            let st = c.stages.get(s);
            let name = s.name();
            if !(st.hang_timeout_s.is_finite() && st.hang_timeout_s > 0.0) {
                return Err(format!(
                    "[stages.{name}] hang_timeout_s must be a positive number of seconds"
                )
                .into());
            }
            if !(st.restart_window_s.is_finite() && st.restart_window_s >= 0.0) {
                return Err(format!(
                    "[stages.{name}] restart_window_s must be a number of seconds >= 0"
                )
                .into());
            }
            if st.threads == Some(0) {
                return Err(format!("[stages.{name}] threads must be at least 1").into());
            }
        }
        if let Some(m) = c.mavlink.as_mut() {
            // `udp:`/`tcp:` (as ground stations write them) mean sending to that address.
            for (short, long) in [("udp:", "udpout:"), ("tcp:", "tcpout:")] {
                if let Some(rest) = m.endpoint.strip_prefix(short) {
                    m.endpoint = format!("{long}{rest}");
                }
            }
            m.validate()?;
        }
        if let Some(v) = &c.view {
            v.validate()?;
        }
        for s in Stage::every() {
            let st = c.stages.get(s);
            if let Some(&bad) = st.cores.iter().find(|&&k| k >= ncpu) {
                return Err(format!(
                    "[stages.{}] core {bad} does not exist (this machine has cores 0..{})",
                    s.name(),
                    ncpu - 1
                )
                .into());
            }
            if st.replicas != 1 && !s.can_replicate() {
                return Err(format!(
                    "[stages.{}] replicas: only global-encode, local-match and pnp may have replicas",
                    s.name()
                ).into());
            }
            if !(1..=geoloc_ipc_types::MAX_REPLICAS).contains(&st.replicas) {
                return Err(format!(
                    "[stages.{}] replicas must be 1 to {}, not {}",
                    s.name(),
                    geoloc_ipc_types::MAX_REPLICAS,
                    st.replicas
                )
                .into());
            }
            if st.replicas > 1
                && !st.cores.is_empty()
                && !st.cores.len().is_multiple_of(st.replicas)
            {
                return Err(format!(
                    "[stages.{}] {} cores cannot be split evenly over {} replicas (give a multiple, or none)",
                    s.name(),
                    st.cores.len(),
                    st.replicas
                ).into());
            }
            if st.realtime_priority.is_some_and(|p| !(1..=99).contains(&p)) {
                return Err(
                    format!("[stages.{}] realtime_priority must be in 1..=99", s.name()).into(),
                );
            }
            if !st.gpus.is_empty() && st.execution_provider == geoloc_core::onnx::Provider::Cpu {
                return Err(format!(
                    "[stages.{}] gpus needs execution_provider = \"cuda\" or \"tensorrt\"",
                    s.name()
                )
                .into());
            }
        }
        Ok(c)
    }

    /// The cores replica `k` of a stage is pinned to (its share of `cores`; empty: no pinning).
    pub fn replica_cores(&self, s: Stage, k: usize) -> Vec<usize> {
        let st = self.stages.get(s);
        let n = st.replicas.max(1);
        let per = st.cores.len() / n;
        if per == 0 {
            return st.cores.clone();
        }
        st.cores.iter().skip(k * per).take(per).copied().collect()
    }

    /// The GPU (CUDA device id) replica `k` of a stage runs on (`gpus[k % len]`, default 0).
    pub fn replica_gpu(&self, s: Stage, k: usize) -> u32 {
        let g = &self.stages.get(s).gpus;
        if g.is_empty() {
            0
        } else {
            g[k % g.len()]
        }
    }

    /// A config path resolved against the config's folder.
    pub fn resolve(&self, p: &Path) -> PathBuf {
        if p.is_absolute() {
            p.to_path_buf()
        } else {
            self.base_dir.join(p)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const BASE: &str = "[pipeline]\ndb = \"db\"\nsource = \"q\"\nout = \"o\"\n[stages.capture]\n[stages.global-encode]\n[stages.retrieve]\n[stages.local-match]\n[stages.pnp]\n[stages.sink]\n";

    fn with(mavlink: &str) -> Result<PipelineConfig, ConfigError> {
        PipelineConfig::from_str(&format!("{BASE}[mavlink]\n{mavlink}\n"), Path::new("/tmp"))
    }

    #[test]
    fn mavlink_section_defaults_aliases_and_errors() {
        let c = PipelineConfig::from_str(BASE, Path::new("/tmp")).expect("no bridge");
        assert!(c.mavlink.is_none());
        let m = with("endpoint = \"udp:127.0.0.1:14550\"\nautopilot = \"ardupilot\"")
            .expect("defaults")
            .mavlink
            .expect("section");
        assert_eq!(m.endpoint, "udpout:127.0.0.1:14550");
        assert_eq!(m.output, Output::GpsInput);
        assert_eq!(m.autopilot(), Autopilot::Ardupilot);
        assert_eq!((m.system_id, m.component_id, m.rate_hz), (1, 197, 10.0));
        for (bad, why) in [
            ("endpoint = \"/dev/ttyTHS0\"", "must start with"),
            ("endpoint = \"tcp:h:1\"", "autopilot is required"),
            (
                "endpoint = \"tcp:h:1\"\nautopilot = \"px4\"\noutput = \"gps_input\"",
                "mavlink_receiver.cpp",
            ),
            (
                "endpoint = \"tcp:h:1\"\nautopilot = \"inav\"",
                "unknown variant",
            ),
            (
                "endpoint = \"serial:/dev/ttyTHS0:921600\"\nautopilot = \"ardupilot\"\noutput = \"gps\"",
                "unknown variant",
            ),
            ("endpoint = \"tcp:h:1\"\nrate_hz = 2.0", "rate_hz"),
            ("endpoint = \"tcp:h:1\"\ngate_chi2 = -1.0", "gate_chi2"),
            (
                "endpoint = \"tcp:h:1\"\ncamera_pitch_deg = 120.0",
                "camera_pitch_deg",
            ),
            ("endpoint = \"tcp:h:1\"\nbogus = 1", "unknown field"),
        ] {
            let e = with(bad).expect_err(bad);
            assert!(e.to_string().contains(why), "{bad}: {e}");
        }
    }

    #[test]
    fn each_replica_gets_its_gpu_and_gpus_need_a_gpu_provider() {
        let cfg = |stage: &str| {
            PipelineConfig::from_str(
                &BASE.replace(
                    "[stages.local-match]\n",
                    &format!("[stages.local-match]\n{stage}\n"),
                ),
                Path::new("/tmp"),
            )
        };
        let c = cfg("replicas = 3\nexecution_provider = \"cuda\"\ngpus = [2, 5]").expect("valid");
        let gpus: Vec<u32> = (0..3)
            .map(|k| c.replica_gpu(Stage::LocalMatch, k))
            .collect();
        assert_eq!(gpus, [2, 5, 2]);
        assert_eq!(c.replica_gpu(Stage::GlobalEncode, 0), 0, "default device 0");
        let e = cfg("gpus = [0]").expect_err("cpu with gpus");
        assert!(
            e.to_string().contains("gpus needs execution_provider"),
            "{e}"
        );
    }
}
