//! The area configuration (`AREA.toml`): map sources, camera, pose grid, features, renderer.
//!
//! Unknown keys are errors; relative paths are relative to the config file. Every default is here.

use std::path::{Path, PathBuf};

use geoloc_core::camera::Camera;
use geoloc_core::features::{FeatureConfig, GlobalKind, LocalKind};
use serde::{Deserialize, Serialize};

use crate::error::BuildError;

/// The whole area config.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AreaConfig {
    pub map: MapSection,
    pub camera: CameraSection,
    pub grid: GridSection,
    #[serde(default)]
    pub features: FeaturesSection,
    #[serde(default)]
    pub render: RenderSection,
    /// `[retrieval]`: which views may be retrieval candidates (`min_valid_fraction`, `min_keypoints`).
    #[serde(default)]
    pub retrieval: geoloc_core::db::RetrievalRule,
    /// `[index]`: the compact retrieval index (`build` = "auto" from `min_views` retrievable views,
    /// "always", "never"; `dims` after PCA-whitening; `nlist` lists, 0 = about sqrt(views)).
    #[serde(default)]
    pub index: geoloc_core::index::IndexSettings,
    /// Directory of the config file (paths are resolved against it); not read from the file.
    #[serde(skip)]
    pub base_dir: PathBuf,
    /// Where ONNX Runtime runs the models (`build-db --execution-provider`); not read from the file.
    #[serde(skip)]
    pub execution: geoloc_core::onnx::Execution,
}

/// `[map]`: either `ortho` + `dem` (anything GDAL reads, any CRS) or `synthetic`.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MapSection {
    pub ortho: Option<PathBuf>,
    pub dem: Option<PathBuf>,
    pub synthetic: Option<SynthSection>,
    /// Area-average the orthophoto to this ground resolution (m) after loading, e.g. to see how a
    /// database from a satellite-grade ortho behaves when only a finer one is at hand.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub ortho_resolution_m: Option<f64>,
    /// Move the orthophoto by (east, north) metres against the surface model after loading: apply a
    /// known co-registration correction, or see what an uncorrected one does to the fixes.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub ortho_shift_m: Option<[f64; 2]>,
    /// 1-sigma horizontal co-registration error (m, per axis) of the ortho against the surface model
    /// and the world, when the integrator knows it (e.g. from check points); default: the rasters'
    /// quantisation. Stored in the manifest; every fix's uncertainty includes it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub coregistration_sigma_m: Option<f64>,
    /// 1-sigma height error of the surface model (m); default: its cell size.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub dsm_sigma_m: Option<f64>,
}

/// `[map.synthetic]`: the built-in demo area.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SynthSection {
    #[serde(default = "default_seed")]
    pub seed: u64,
    #[serde(default = "default_synth_size")]
    pub size_m: f64,
    /// Geodetic origin (lat, lon) of the synthetic area.
    #[serde(default = "default_synth_origin")]
    pub origin: [f64; 2],
}

fn default_seed() -> u64 {
    1
}
fn default_synth_size() -> f64 {
    700.0
}
fn default_synth_origin() -> [f64; 2] {
    [47.3769, 8.5417]
}

/// `[camera]`: `width`, `height`, and `hfov_deg` or all of `fx, fy, cx, cy`.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CameraSection {
    pub width: u32,
    pub height: u32,
    pub hfov_deg: Option<f64>,
    pub fx: Option<f64>,
    pub fy: Option<f64>,
    pub cx: Option<f64>,
    pub cy: Option<f64>,
}

/// A latitude/longitude box.
#[derive(Debug, Clone, Copy, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LatLonBox {
    pub min_lat: f64,
    pub min_lon: f64,
    pub max_lat: f64,
    pub max_lon: f64,
}

/// `[grid]`: the candidate poses.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GridSection {
    pub area: Option<LatLonBox>,
    /// Alternative to `area`: a polygon of `[lat, lon]` vertices.
    pub polygon: Option<Vec<[f64; 2]>>,
    pub altitudes_agl_m: Vec<f64>,
    /// Degrees below the horizon (90 = nadir).
    pub tilts_deg: Vec<f64>,
    pub heading_step_deg: f64,
    /// x/y spacing; default: the published rule, a quarter of the shorter side of the nadir ground
    /// footprint at the lowest altitude.
    pub spacing_m: Option<f64>,
}

/// `[features]`.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FeaturesSection {
    #[serde(default = "default_local")]
    pub local: LocalKind,
    #[serde(default = "default_global")]
    pub global: GlobalKind,
    /// Folder holding the ONNX files under their MANIFEST names.
    pub models_dir: Option<PathBuf>,
    /// Explicit model paths (override `models_dir`).
    pub local_model: Option<PathBuf>,
    pub global_model: Option<PathBuf>,
    /// Keypoints kept per view (default per backend, chosen to stay under 100 KB per view).
    pub max_keypoints: Option<usize>,
    /// VLAD codebook size (default 32; 16 for ORB).
    pub vlad_clusters: Option<usize>,
    /// ONNX Runtime threads (default: all cores).
    pub threads: Option<usize>,
    /// Path to libonnxruntime.so (after ORT_DYLIB_PATH, before the local .venv).
    pub onnxruntime: Option<PathBuf>,
}

fn default_local() -> LocalKind {
    LocalKind::Sift
}
fn default_global() -> GlobalKind {
    GlobalKind::Vlad
}

impl Default for FeaturesSection {
    fn default() -> Self {
        Self {
            local: default_local(),
            global: default_global(),
            models_dir: None,
            local_model: None,
            global_model: None,
            max_keypoints: None,
            vlad_clusters: None,
            threads: None,
            onnxruntime: None,
        }
    }
}

/// `[render]`.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RenderSection {
    /// Terrain farther than this (horizontal m) is not rendered; the map is loaded this far beyond
    /// the search area where a tilted camera can see that far.
    #[serde(default = "default_range")]
    pub max_range_m: f64,
}

fn default_range() -> f64 {
    1500.0
}

impl Default for RenderSection {
    fn default() -> Self {
        Self {
            max_range_m: default_range(),
        }
    }
}

impl AreaConfig {
    /// Reads and validates a config file.
    pub fn from_file(path: &Path) -> Result<Self, BuildError> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| BuildError::Config(format!("cannot read {}: {e}", path.display())))?;
        // A bare file name has an empty parent, which `absolute` refuses: that is the working directory.
        let base = match path.parent() {
            Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
            _ => PathBuf::from("."),
        };
        // Absolute, so that paths recorded in a database stay valid from any working directory.
        let base = std::path::absolute(&base).unwrap_or(base);
        Self::from_str(&text, &base).map_err(|e| match e {
            BuildError::Config(m) => BuildError::Config(format!("{}: {m}", path.display())),
            other => other,
        })
    }

    /// Parses a config whose relative paths are relative to `base_dir`.
    pub fn from_str(text: &str, base_dir: &Path) -> Result<Self, BuildError> {
        let mut c: AreaConfig =
            toml::from_str(text).map_err(|e| BuildError::Config(e.to_string()))?;
        c.base_dir = base_dir.to_path_buf();
        c.validate()?;
        Ok(c)
    }

    /// Resolves a config path against the config's directory.
    pub fn resolve(&self, p: &Path) -> PathBuf {
        if p.is_absolute() {
            p.to_path_buf()
        } else {
            self.base_dir.join(p)
        }
    }

    fn validate(&self) -> Result<(), BuildError> {
        let m = &self.map;
        match (&m.ortho, &m.dem, &m.synthetic) {
            (Some(_), Some(_), None) | (None, None, Some(_)) => {}
            _ => {
                return Err(BuildError::Config(
                    "[map] needs either both `ortho` and `dem`, or `synthetic`".into(),
                ))
            }
        }
        if let Some(r) = m.ortho_resolution_m {
            if !(r > 0.0 && r.is_finite()) {
                return Err(BuildError::Config(format!(
                    "[map] ortho_resolution_m must be a positive number of metres, not {r}"
                )));
            }
        }
        for (key, v) in [
            ("coregistration_sigma_m", m.coregistration_sigma_m),
            ("dsm_sigma_m", m.dsm_sigma_m),
        ] {
            if let Some(v) = v {
                if !(v >= 0.0 && v.is_finite()) {
                    return Err(BuildError::Config(format!(
                        "[map] {key} must be a number of metres >= 0, not {v}"
                    )));
                }
            }
        }
        if let Some(s) = m.ortho_shift_m {
            if s.iter().any(|v| !v.is_finite()) {
                return Err(BuildError::Config(
                    "[map] ortho_shift_m must be two finite numbers of metres [east, north]".into(),
                ));
            }
        }
        self.index
            .validate()
            .map_err(|e| BuildError::Config(e.to_string()))?;
        let r = &self.retrieval;
        if !(0.0..=1.0).contains(&r.min_valid_fraction) {
            return Err(BuildError::Config(format!(
                "[retrieval] min_valid_fraction must be within 0..1, not {}",
                r.min_valid_fraction
            )));
        }
        let g = &self.grid;
        if g.area.is_some() == g.polygon.is_some() {
            return Err(BuildError::Config(
                "[grid] needs exactly one of `area` or `polygon`".into(),
            ));
        }
        if g.altitudes_agl_m.is_empty()
            || g.altitudes_agl_m
                .iter()
                .any(|a| !(a.is_finite() && *a > 0.0))
        {
            return Err(BuildError::Config(
                "[grid] altitudes_agl_m must be a non-empty list of positive heights".into(),
            ));
        }
        if g.tilts_deg.is_empty() || g.tilts_deg.iter().any(|t| !(*t > 0.0 && *t <= 90.0)) {
            return Err(BuildError::Config(
                "[grid] tilts_deg must be a non-empty list in (0, 90] (90 = nadir)".into(),
            ));
        }
        if !(g.heading_step_deg > 0.0 && g.heading_step_deg <= 360.0) {
            return Err(BuildError::Config(
                "[grid] heading_step_deg must be in (0, 360]".into(),
            ));
        }
        if let Some(s) = g.spacing_m {
            if !(s.is_finite() && s > 0.0) {
                return Err(BuildError::Config(
                    "[grid] spacing_m must be positive".into(),
                ));
            }
        }
        if self.render.max_range_m.is_nan() || self.render.max_range_m <= 10.0 {
            return Err(BuildError::Config(
                "[render] max_range_m must be above 10".into(),
            ));
        }
        if let Some(b) = g.area {
            if !(b.min_lat < b.max_lat && b.min_lon < b.max_lon)
                || b.min_lat < -90.0
                || b.max_lat > 90.0
            {
                return Err(BuildError::Config(
                    "[grid] area must have min_lat < max_lat and min_lon < max_lon".into(),
                ));
            }
        }
        if let Some(p) = &g.polygon {
            if p.len() < 3 {
                return Err(BuildError::Config(
                    "[grid] polygon needs at least 3 [lat, lon] vertices".into(),
                ));
            }
        }
        self.camera()?;
        Ok(())
    }

    /// The camera.
    pub fn camera(&self) -> Result<Camera, BuildError> {
        let c = &self.camera;
        let cam = match (c.hfov_deg, c.fx, c.fy, c.cx, c.cy) {
            (Some(h), None, None, None, None) => Camera::from_hfov(c.width, c.height, h)?,
            (None, Some(fx), Some(fy), Some(cx), Some(cy)) => Camera::new(c.width, c.height, fx, fy, cx, cy)?,
            _ => {
                return Err(BuildError::Config(
                    "[camera] needs `width`, `height`, and either `hfov_deg` or all of `fx, fy, cx, cy`".into(),
                ))
            }
        };
        Ok(cam)
    }

    /// The search area as a lat/lon polygon.
    pub fn area_polygon(&self) -> Vec<[f64; 2]> {
        match (&self.grid.polygon, self.grid.area) {
            (Some(p), _) => p.clone(),
            (None, Some(b)) => vec![
                [b.min_lat, b.min_lon],
                [b.min_lat, b.max_lon],
                [b.max_lat, b.max_lon],
                [b.max_lat, b.min_lon],
            ],
            (None, None) => Vec::new(),
        }
    }

    /// The centre (lat, lon) of the search area's bounding box: the origin of the ENU frame a map
    /// loaded from files is resampled into.
    pub fn area_centre(&self) -> (f64, f64) {
        let (la0, lo0, la1, lo1) = self
            .area_polygon()
            .iter()
            .fold((f64::MAX, f64::MAX, f64::MIN, f64::MIN), |b, p| {
                (b.0.min(p[0]), b.1.min(p[1]), b.2.max(p[0]), b.3.max(p[1]))
            });
        ((la0 + la1) / 2.0, (lo0 + lo1) / 2.0)
    }

    /// Resolved feature settings (model paths checked to exist).
    pub fn feature_config(&self) -> Result<FeatureConfig, BuildError> {
        let f = &self.features;
        if let Some(p) = &f.onnxruntime {
            geoloc_core::onnx::set_runtime_path(self.resolve(p));
        }
        let threads = f.threads.unwrap_or_else(|| {
            std::thread::available_parallelism()
                .map(|n| n.get())
                .unwrap_or(2)
        });
        let model = |explicit: &Option<PathBuf>,
                     name: Option<&str>|
         -> Result<Option<PathBuf>, BuildError> {
            let Some(name) = name else { return Ok(None) };
            let p = match (explicit, &f.models_dir) {
                (Some(p), _) => self.resolve(p),
                (None, Some(d)) => self.resolve(d).join(name),
                (None, None) => {
                    return Err(BuildError::Config(format!(
                        "[features] uses {name}: set `models_dir` (a folder holding it) or an explicit model path"
                    )))
                }
            };
            if !p.is_file() {
                return Err(BuildError::Config(format!(
                    "model file {} does not exist",
                    p.display()
                )));
            }
            Ok(Some(p))
        };
        let local_model = model(&f.local_model, f.local.model_file())?;
        let global_model = model(
            &f.global_model,
            (f.global == GlobalKind::Effnet).then_some("effnet_lite0_gem.onnx"),
        )?;
        let max_keypoints = f
            .max_keypoints
            .unwrap_or_else(|| f.local.default_max_keypoints());
        if max_keypoints == 0 || max_keypoints > 8192 {
            return Err(BuildError::Config(
                "[features] max_keypoints must be in 1..=8192".into(),
            ));
        }
        let vlad_clusters =
            f.vlad_clusters
                .unwrap_or(if f.local == LocalKind::Orb { 16 } else { 32 });
        if !(2..=256).contains(&vlad_clusters) {
            return Err(BuildError::Config(
                "[features] vlad_clusters must be in 2..=256".into(),
            ));
        }
        Ok(FeatureConfig {
            local: f.local,
            global: f.global,
            max_keypoints,
            vlad_clusters,
            local_model,
            global_model,
            threads,
            execution: self.execution.clone(),
        })
    }
}

/// The built-in demo area config (synthetic map, no files).
pub fn demo_config(local: LocalKind) -> AreaConfig {
    let origin = default_synth_origin();
    // 260 m x 260 m search area about the origin.
    let dlat = 130.0 / 111_195.0;
    let dlon = 130.0 / (111_195.0 * origin[0].to_radians().cos());
    AreaConfig {
        map: MapSection {
            ortho: None,
            dem: None,
            synthetic: Some(SynthSection {
                seed: 1,
                size_m: 700.0,
                origin,
            }),
            ortho_resolution_m: None,
            ortho_shift_m: None,
            coregistration_sigma_m: None,
            dsm_sigma_m: None,
        },
        camera: CameraSection {
            width: 640,
            height: 480,
            hfov_deg: Some(84.0),
            fx: None,
            fy: None,
            cx: None,
            cy: None,
        },
        grid: GridSection {
            area: Some(LatLonBox {
                min_lat: origin[0] - dlat,
                min_lon: origin[1] - dlon,
                max_lat: origin[0] + dlat,
                max_lon: origin[1] + dlon,
            }),
            polygon: None,
            altitudes_agl_m: vec![70.0],
            tilts_deg: vec![45.0],
            heading_step_deg: 45.0,
            spacing_m: Some(40.0),
        },
        features: FeaturesSection {
            local,
            ..FeaturesSection::default()
        },
        render: RenderSection { max_range_m: 600.0 },
        retrieval: Default::default(),
        index: Default::default(),
        base_dir: PathBuf::from("."),
        execution: Default::default(),
    }
}
