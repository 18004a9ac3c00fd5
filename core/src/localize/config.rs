//! The localizer's settings, written once: one struct that is both `geoloc localize`'s flags
//! (clap, `#[command(flatten)]`) and the pipeline config's `[localize]` table (serde), so that a
//! setting has one name, one default (the `Default` impls here) and one doc comment everywhere.
//!
//! A flag is the field's name with `-` for `_` (`early_accept` = `--early-accept`); a setting that
//! is on by default is turned off by `--no-<name>` (`cascade = false` = `--no-cascade`). The two
//! nested tables are flattened on the command line: `[localize.accept] min_inlier_ratio` =
//! `--min-inlier-ratio`, `[localize.map_error] dsm_sigma_m` = `--dsm-sigma-m`. [`validate`]
//! checks the ranges once, for both.
//!
//! [`validate`]: LocalizerConfig::validate

use std::path::PathBuf;

use clap::{ArgAction, Args, ValueEnum};
use serde::{Deserialize, Serialize};

use super::types::CandidateResult;
use crate::db::MapError;

/// Fewest keypoints a keypoint budget may name.
pub const MIN_KEYPOINTS: usize = 16;
/// Most query keypoints (the pipeline's messages carry at most this many).
pub const MAX_KEYPOINTS: usize = 4096;
/// Most candidates a frame may try (the pipeline's messages carry at most this many).
pub const MAX_TOP_N: usize = 64;

pub use crate::error::InvalidSetting;

/// Global retrieval.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Retrieval {
    /// The database's compact index when it has one, else the exact scan.
    #[default]
    Auto,
    /// Inner product with every f32 descriptor (the reference).
    Exact,
    /// The compact index (refused for a database without one).
    Index,
}

/// The minimal solver inside RANSAC.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum PnpMethod {
    #[default]
    Epnp,
    Ap3p,
    Sqpnp,
}

/// Which rule turns a PnP solution into a fix.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum AcceptanceRule {
    /// Inlier evidence, footprint overlap, the database's flight envelope, uncertainty and
    /// ambiguity ([`Acceptance`]; ARCHITECTURE.md).
    #[default]
    Geometric,
    /// The published method's: most inliers with a correction of at most twice the grid spacing.
    Published,
}

/// The closed choices print as the config and the flags spell them.
macro_rules! display_as_value {
    ($($t:ty),*) => {$(
        impl std::fmt::Display for $t {
            fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
                let v = self.to_possible_value().ok_or(std::fmt::Error)?;
                f.write_str(v.get_name())
            }
        }
    )*};
}
display_as_value!(Retrieval, PnpMethod, AcceptanceRule);

/// Settings of the localizer; every default is the published method's or stated here.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Args)]
#[serde(deny_unknown_fields, default)]
pub struct LocalizerConfig {
    /// Candidates from retrieval (published: 3). `geoloc localize --top-n` takes a list to
    /// evaluate each (the first is the main result).
    #[arg(skip = LocalizerConfig::default().top_n)]
    pub top_n: usize,
    /// Re-rank this many retrieved views by a cheap geometric check (mutual nearest neighbours on
    /// the stored keypoints + RANSAC PnP) before the learned matcher runs on the best top-n;
    /// 0 (or not more than top-n) = the published rule (top-n by global similarity).
    #[arg(long, default_value_t = LocalizerConfig::default().rerank)]
    pub rerank: usize,
    /// Keypoints per side in the re-ranking check.
    #[arg(long, default_value_t = LocalizerConfig::default().rerank_keypoints, value_parser = keypoint_budget)]
    pub rerank_keypoints: usize,
    /// Global retrieval: auto (the database's compact index when it has one, else the exact
    /// scan), exact (every f32 descriptor, the reference) or index (refused without one).
    #[arg(long, value_enum, default_value_t = LocalizerConfig::default().retrieval)]
    pub retrieval: Retrieval,
    /// Inverted lists searched per query with the compact index (0 = the index's default).
    #[arg(long, default_value_t = LocalizerConfig::default().nprobe)]
    pub nprobe: usize,
    /// RANSAC reprojection threshold (pixels; the published method used 1.0; 3.0 measured faster
    /// and more accurate with XFeat on the Autzen flight, see perf/results).
    #[arg(long, default_value_t = LocalizerConfig::default().ransac_px)]
    pub ransac_px: f64,
    /// RANSAC iterations (published: 1000).
    #[arg(long, default_value_t = LocalizerConfig::default().ransac_iters)]
    pub ransac_iters: i32,
    /// Fewest PnP inliers for a fix.
    #[arg(long, default_value_t = LocalizerConfig::default().min_inliers)]
    pub min_inliers: usize,
    /// Minimal solver inside RANSAC: epnp, ap3p or sqpnp.
    #[arg(long, value_enum, default_value_t = LocalizerConfig::default().pnp)]
    pub pnp: PnpMethod,
    /// Latency option: stop matching a frame's candidates once one is accepted with at least this
    /// many inliers (pnp then chooses among those matched). Default: try all top-n and keep the
    /// most inliers, as the published method does.
    #[arg(long)]
    pub early_accept: Option<usize>,
    /// The matching cascade (on by default; `--no-cascade` / `cascade = false` matches every
    /// candidate with every query keypoint, the conservative path): the first candidate is matched
    /// with the strongest `cascade_keypoints` query keypoints and, when PnP accepts it and the
    /// re-ranking's geometry of another view agrees (none disagreeing), the frame's other
    /// candidates are skipped; any doubt sends the frame down the conservative path. Off under the
    /// published acceptance rule (which compares every top-n candidate).
    #[arg(long = "no-cascade", action = ArgAction::SetFalse)]
    pub cascade: bool,
    /// Query keypoints of the cascade's first match (default: half the query's, at least 64).
    #[arg(long, value_parser = keypoint_budget)]
    pub cascade_keypoints: Option<usize>,
    /// Acceptance rule: geometric (inlier evidence, footprint overlap, flight envelope of the
    /// database, uncertainty, ambiguity; see ARCHITECTURE.md) or published (most inliers with a
    /// correction of at most twice the grid spacing, the published method's rule).
    #[arg(long, value_enum, default_value_t = LocalizerConfig::default().acceptance)]
    pub acceptance: AcceptanceRule,
    /// Reject fixes farther than this from their candidate's pose (m). The published rule's gate
    /// (default there: twice the grid spacing); the geometric rule applies it only when set.
    #[arg(long, value_parser = non_negative)]
    pub max_correction_m: Option<f64>,
    /// The geometric rule's thresholds (`[localize.accept]`).
    #[command(flatten)]
    pub accept: Acceptance,
    /// The integrator's overrides of the database's map error (`[localize.map_error]`), which
    /// every fix's uncertainty includes.
    #[command(flatten)]
    pub map_error: MapErrorOverride,
    /// With a prior fix (tracking), first search views within this horizontal radius of it (m).
    #[arg(long, default_value_t = LocalizerConfig::default().prior_radius_m, value_parser = non_negative)]
    pub prior_radius_m: f64,
    /// Keypoints extracted per query (default: the database's per-view count). The learned
    /// matcher's cost grows with it, and so does its robustness.
    #[arg(long, value_parser = keypoint_budget)]
    pub query_keypoints: Option<usize>,
    /// Stored keypoints per database view given to the matcher, the strongest by score (default:
    /// all the database holds). The other side of the matcher's keypoint budget.
    #[arg(long, value_parser = keypoint_budget)]
    pub view_keypoints: Option<usize>,
    /// Blur the query to the effective resolution of the database's renders, which come from an
    /// ortho of `map_resolution_m`, usually coarser than a drone photo (on by default;
    /// `--no-resolution-match` / `resolution_match = false` turns it off).
    #[arg(long = "no-resolution-match", action = ArgAction::SetFalse)]
    pub resolution_match: bool,
    /// Folder with the ONNX models (default: where the database's models were; in a pipeline
    /// config, relative to the config's folder).
    #[arg(long)]
    pub models_dir: Option<PathBuf>,
    /// Threads for ONNX Runtime (default: all cores; a pipeline stage's `[stages.X] threads`
    /// overrides it for that stage).
    #[arg(long)]
    pub threads: Option<usize>,
    /// Where ONNX Runtime runs the models: flags of `geoloc localize`, and in a pipeline each
    /// stage's own (`[stages.X] execution_provider`, `trt_cache_dir`, `trt_fp16`, `gpus`), so not a
    /// key of `[localize]`.
    #[command(flatten)]
    #[serde(skip)]
    pub execution: crate::onnx::Execution,
}

impl Default for LocalizerConfig {
    fn default() -> Self {
        Self {
            top_n: 3,
            rerank: 40,
            rerank_keypoints: 256,
            retrieval: Retrieval::Auto,
            nprobe: 0,
            ransac_px: 3.0,
            ransac_iters: 1000,
            min_inliers: 15,
            pnp: PnpMethod::Epnp,
            early_accept: None,
            cascade: true,
            cascade_keypoints: None,
            acceptance: AcceptanceRule::Geometric,
            max_correction_m: None,
            accept: Acceptance::default(),
            map_error: MapErrorOverride::default(),
            prior_radius_m: 150.0,
            query_keypoints: None,
            view_keypoints: None,
            resolution_match: true,
            models_dir: None,
            threads: None,
            execution: crate::onnx::Execution::default(),
        }
    }
}

impl LocalizerConfig {
    /// The early exit: a candidate accepted with at least `early_accept` inliers ends the
    /// matching of its frame (in one process and in the pipeline's local-match alike).
    pub fn ends_matching(&self, r: &CandidateResult) -> bool {
        r.reject.is_none() && self.early_accept.is_some_and(|n| r.inliers >= n)
    }

    /// Query keypoints of the cascade's first match for a frame with `query_n` keypoints (`None`:
    /// no cascade).
    pub fn cascade_budget(&self, query_n: usize) -> Option<usize> {
        (self.cascade && self.acceptance != AcceptanceRule::Published).then(|| {
            self.cascade_keypoints
                .unwrap_or((query_n / 2).max(64))
                .min(query_n)
        })
    }

    /// Checks every setting's range (the command line's parsers check some of them early; a
    /// config file is checked here).
    pub fn validate(&self) -> Result<(), InvalidSetting> {
        let bad = |key, why: String| Err(InvalidSetting { key, why });
        if !(1..=MAX_TOP_N).contains(&self.top_n) {
            return bad("top_n", format!("must be in 1..={MAX_TOP_N}"));
        }
        for (key, v) in [
            ("query_keypoints", self.query_keypoints),
            ("view_keypoints", self.view_keypoints),
            ("cascade_keypoints", self.cascade_keypoints),
            ("rerank_keypoints", Some(self.rerank_keypoints)),
        ] {
            if v.is_some_and(|k| !(MIN_KEYPOINTS..=MAX_KEYPOINTS).contains(&k)) {
                return bad(key, format!("must be in {MIN_KEYPOINTS}..={MAX_KEYPOINTS}"));
            }
        }
        if !(self.ransac_px.is_finite() && self.ransac_px > 0.0) {
            return bad("ransac_px", "must be a positive number of pixels".into());
        }
        if self.ransac_iters < 1 {
            return bad("ransac_iters", "must be at least 1".into());
        }
        if self.min_inliers < 4 {
            return bad(
                "min_inliers",
                "must be at least 4 (PnP needs 4 points)".into(),
            );
        }
        if self.early_accept == Some(0) {
            return bad("early_accept", "must be at least 1 inlier".into());
        }
        if self.threads == Some(0) {
            return bad("threads", "must be at least 1".into());
        }
        for (key, v) in [
            ("max_correction_m", self.max_correction_m),
            ("prior_radius_m", Some(self.prior_radius_m)),
            (
                "coregistration_sigma_m",
                self.map_error.coregistration_sigma_m,
            ),
            ("dsm_sigma_m", self.map_error.dsm_sigma_m),
        ] {
            if v.is_some_and(|x| !(x.is_finite() && x >= 0.0)) {
                return bad(key, "must be a number >= 0".into());
            }
        }
        self.accept.validate()
    }
}

/// Thresholds of the geometric acceptance rule. A PnP solution is a fix only if every check holds;
/// none depends on the grid spacing, and the flight envelope comes from the database's own manifest.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Args)]
#[serde(deny_unknown_fields, default)]
pub struct Acceptance {
    /// Geometric rule: fewest inliers / matches. Matches of a wrong view are mostly inconsistent,
    /// so RANSAC keeps a small share of them; a right view keeps most.
    #[arg(long, default_value_t = Acceptance::default().min_inlier_ratio)]
    pub min_inlier_ratio: f64,
    /// Geometric rule: fewest share of the image covered by the convex hull of the inliers.
    /// Inliers bunched in a corner constrain the pose badly (and are how a local repeated pattern
    /// fakes a solution).
    #[arg(long, default_value_t = Acceptance::default().min_inlier_spread)]
    pub min_inlier_spread: f64,
    /// Geometric rule: fewest share of the candidate view's stored 3D points that the solved
    /// camera sees in its image: the solved pose's ground footprint must overlap the view it was
    /// matched with.
    #[arg(long, default_value_t = Acceptance::default().min_footprint_overlap)]
    pub min_footprint_overlap: f64,
    /// Geometric rule: the solved height above the ground it sees (camera height minus the median
    /// inlier height) must be at least this factor times the database's lowest altitude.
    #[arg(long, default_value_t = Acceptance::default().min_height_factor)]
    pub min_height_factor: f64,
    /// Geometric rule: ... and at most this factor times the database's highest altitude.
    #[arg(long, default_value_t = Acceptance::default().max_height_factor)]
    pub max_height_factor: f64,
    /// Geometric rule: solved tilt at most this far below the database's lowest tilt (deg; tilt is
    /// at most 90).
    #[arg(long, default_value_t = Acceptance::default().max_tilt_below_db_deg)]
    pub max_tilt_below_db_deg: f64,
    /// Geometric rule: largest 1-sigma horizontal uncertainty of the error model (m), of each
    /// candidate and of the fix with the spread between the accepted candidates.
    #[arg(long, default_value_t = Acceptance::default().max_sigma_h_m)]
    pub max_sigma_h_m: f64,
    /// Geometric rule: two accepted candidates farther apart than this (m) with inlier counts
    /// within `ambiguity_ratio` of each other make the frame ambiguous: no fix.
    #[arg(long, default_value_t = Acceptance::default().ambiguity_m)]
    pub ambiguity_m: f64,
    /// Geometric rule: see `ambiguity_m` (the smaller inlier count / the larger).
    #[arg(long, default_value_t = Acceptance::default().ambiguity_ratio)]
    pub ambiguity_ratio: f64,
}

impl Default for Acceptance {
    fn default() -> Self {
        Self {
            min_inlier_ratio: 0.2,
            min_inlier_spread: 0.03,
            min_footprint_overlap: 0.15,
            min_height_factor: 0.1,
            max_height_factor: 4.0,
            max_tilt_below_db_deg: 30.0,
            max_sigma_h_m: 5.0,
            ambiguity_m: 10.0,
            ambiguity_ratio: 0.8,
        }
    }
}

impl Acceptance {
    fn validate(&self) -> Result<(), InvalidSetting> {
        for (key, v) in [
            ("min_inlier_ratio", self.min_inlier_ratio),
            ("min_inlier_spread", self.min_inlier_spread),
            ("min_footprint_overlap", self.min_footprint_overlap),
            ("ambiguity_ratio", self.ambiguity_ratio),
        ] {
            if !(0.0..=1.0).contains(&v) {
                return Err(InvalidSetting {
                    key,
                    why: "must be a share in 0..=1".into(),
                });
            }
        }
        for (key, v) in [
            ("min_height_factor", self.min_height_factor),
            ("max_height_factor", self.max_height_factor),
            ("max_tilt_below_db_deg", self.max_tilt_below_db_deg),
            ("max_sigma_h_m", self.max_sigma_h_m),
            ("ambiguity_m", self.ambiguity_m),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(InvalidSetting {
                    key,
                    why: "must be a number >= 0".into(),
                });
            }
        }
        if self.min_height_factor > self.max_height_factor {
            return Err(InvalidSetting {
                key: "min_height_factor",
                why: format!(
                    "must not exceed max_height_factor ({})",
                    self.max_height_factor
                ),
            });
        }
        Ok(())
    }
}

/// The integrator's overrides of the database's map error at localization time.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize, Args)]
#[serde(deny_unknown_fields, default)]
pub struct MapErrorOverride {
    /// 1-sigma horizontal co-registration error (m, per axis) of the database's ortho against its
    /// surface model and the world; default: what the database's manifest says.
    #[arg(long, value_parser = non_negative)]
    pub coregistration_sigma_m: Option<f64>,
    /// 1-sigma height error of the database's surface model (m); default: the manifest's.
    #[arg(long, value_parser = non_negative)]
    pub dsm_sigma_m: Option<f64>,
}

impl MapErrorOverride {
    /// `base` with the overrides applied.
    pub fn apply(&self, base: MapError) -> MapError {
        MapError::new(
            base.ortho_resolution_m,
            base.dsm_resolution_m,
            self.coregistration_sigma_m
                .or(base.declared_coregistration_m),
            self.dsm_sigma_m.or(base.declared_dsm_sigma_m),
        )
    }
}

/// A command-line value out of its range (clap prefixes the flag).
#[derive(Debug, thiserror::Error)]
#[error("expected {expected}, got '{got}'")]
struct BadValue {
    expected: String,
    got: String,
}

/// A keypoint budget on the command line.
fn keypoint_budget(s: &str) -> Result<usize, BadValue> {
    match s.trim().parse::<usize>() {
        Ok(k) if (MIN_KEYPOINTS..=MAX_KEYPOINTS).contains(&k) => Ok(k),
        _ => Err(BadValue {
            expected: format!("a keypoint count in {MIN_KEYPOINTS}..={MAX_KEYPOINTS}"),
            got: s.to_string(),
        }),
    }
}

/// A finite number >= 0 on the command line.
fn non_negative(s: &str) -> Result<f64, BadValue> {
    match s.trim().parse::<f64>() {
        Ok(v) if v.is_finite() && v >= 0.0 => Ok(v),
        _ => Err(BadValue {
            expected: "a number >= 0".into(),
            got: s.to_string(),
        }),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::{CommandFactory, Parser};

    #[derive(Parser)]
    struct Cli {
        #[command(flatten)]
        loc: LocalizerConfig,
    }

    /// The leaf keys of the TOML form (nested tables flattened), as serde writes them.
    fn toml_keys() -> Vec<String> {
        let v = serde_json::to_value(LocalizerConfig::default()).expect("json");
        let mut keys = Vec::new();
        for (k, v) in v.as_object().expect("object") {
            match v.as_object() {
                Some(inner) => keys.extend(inner.keys().cloned()),
                None => keys.push(k.clone()),
            }
        }
        keys.sort();
        keys
    }

    #[test]
    fn every_setting_is_a_flag_of_the_same_name_and_default() {
        let cmd = Cli::command();
        let mut flags: Vec<String> = cmd
            .get_arguments()
            .filter_map(|a| a.get_long())
            .filter(|l| *l != "help")
            .map(|l| l.strip_prefix("no-").unwrap_or(l).replace('-', "_"))
            .collect();
        flags.push("top_n".into()); // the CLI's own list (see the field)
                                    // Where the models run: per stage in a pipeline (see the field).
        flags.retain(|f| {
            !["execution_provider", "trt_cache", "trt_fp16", "gpu"].contains(&f.as_str())
        });
        flags.sort();
        assert_eq!(flags, toml_keys());
        // No flags: the same values as the TOML's empty table and Default.
        let parsed = Cli::try_parse_from(["x"]).expect("parse").loc;
        let from_toml: LocalizerConfig = toml::from_str("").expect("toml");
        assert_eq!(parsed, LocalizerConfig::default());
        assert_eq!(from_toml, LocalizerConfig::default());
        assert!(LocalizerConfig::default().validate().is_ok());
    }

    #[test]
    fn flags_and_toml_set_the_same_fields() {
        let cli = Cli::try_parse_from([
            "x",
            "--early-accept",
            "60",
            "--no-cascade",
            "--acceptance",
            "published",
            "--min-inlier-ratio",
            "0.3",
            "--dsm-sigma-m",
            "0.5",
            "--pnp",
            "sqpnp",
        ])
        .expect("parse")
        .loc;
        let toml: LocalizerConfig = toml::from_str(
            "early_accept = 60\ncascade = false\nacceptance = \"published\"\npnp = \"sqpnp\"\n\
             [accept]\nmin_inlier_ratio = 0.3\n[map_error]\ndsm_sigma_m = 0.5\n",
        )
        .expect("toml");
        assert_eq!(cli, toml);
        assert_eq!(cli.early_accept, Some(60));
        assert!(!cli.cascade);
        assert_eq!(cli.accept.min_inlier_ratio, 0.3);
    }

    #[test]
    fn out_of_range_settings_are_refused_by_name() {
        let mut c = LocalizerConfig::default();
        c.accept.min_height_factor = 5.0;
        assert_eq!(c.validate().map_err(|e| e.key), Err("min_height_factor"));
        let c = LocalizerConfig {
            view_keypoints: Some(5000),
            ..LocalizerConfig::default()
        };
        assert_eq!(c.validate().map_err(|e| e.key), Err("view_keypoints"));
        assert!(toml::from_str::<LocalizerConfig>("retrieval = \"fast\"").is_err());
        assert!(toml::from_str::<LocalizerConfig>("early_acept = 3").is_err());
        assert!(Cli::try_parse_from(["x", "--query-keypoints", "8"]).is_err());
    }
}
