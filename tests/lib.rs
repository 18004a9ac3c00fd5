//! Shared fixtures of the end-to-end tests: small area configs, paths to `../shared`, and the
//! `geoloc` binary built by the workspace.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

/// The repository root.
pub fn repo_root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .map(Path::to_path_buf)
        .unwrap_or_default()
}

/// `../shared` beside the repository, when present.
pub fn shared() -> Option<PathBuf> {
    let p = repo_root().join("..").join("shared");
    p.is_dir().then_some(p)
}

/// The `geoloc` binary (built by `cargo build --workspace` before the tests).
pub fn geoloc_bin() -> PathBuf {
    let exe = std::env::current_exe().unwrap_or_default();
    // target/<profile>/deps/tests-HASH -> target/<profile>/geoloc
    let dir = exe
        .parent()
        .and_then(Path::parent)
        .map(Path::to_path_buf)
        .unwrap_or_default();
    dir.join("geoloc")
}

/// Runs `geoloc` with arguments.
pub fn geoloc(args: &[&str]) -> Output {
    let bin = geoloc_bin();
    assert!(
        bin.exists(),
        "{} is missing: run `cargo build --workspace` first",
        bin.display()
    );
    Command::new(&bin)
        .args(args)
        .output()
        .unwrap_or_else(|e| panic!("running {}: {e}", bin.display()))
}

/// A small synthetic area config (a 60 m square search area, 3 x 3 positions, 4 headings).
pub fn small_synthetic_config(local: &str, extra: &str) -> String {
    synthetic_config(local, (47.3769, 8.5417), 31.0, 400.0, extra)
}

/// A synthetic area config: a map of `map_size_m` about `origin` (lat, lon), a search area of
/// +-`half_m`, 320x240 camera at 60 m AGL, 50 deg tilt, 4 headings, 30 m spacing.
pub fn synthetic_config(
    local: &str,
    origin: (f64, f64),
    half_m: f64,
    map_size_m: f64,
    extra: &str,
) -> String {
    let (lat, lon) = origin;
    let dlat = half_m / 111_195.0;
    let dlon = half_m / (111_195.0 * lat.to_radians().cos());
    format!(
        r#"
[map]
synthetic = {{ seed = 3, size_m = {map_size_m:.1}, origin = [{lat}, {lon}] }}

[camera]
width = 320
height = 240
hfov_deg = 80.0

[grid]
area = {{ min_lat = {}, min_lon = {}, max_lat = {}, max_lon = {} }}
altitudes_agl_m = [60.0]
tilts_deg = [50.0]
heading_step_deg = 90.0
spacing_m = 30.0

[features]
local = "{local}"
{extra}

[render]
max_range_m = 300.0
"#,
        lat - dlat,
        lon - dlon,
        lat + dlat,
        lon + dlon
    )
}

/// Writes `text` as `area.toml` in `dir` and returns its path.
pub fn write_config(dir: &Path, text: &str) -> PathBuf {
    let p = dir.join("area.toml");
    std::fs::write(&p, text).unwrap_or_else(|e| panic!("writing {}: {e}", p.display()));
    p
}

/// Builds the small synthetic SIFT database (`dir/db`) and a simulated flight over it (`dir/flight`).
pub fn small_db_and_flight(dir: &Path, flight: geoloc_db_builder::simulate::FlightOptions) {
    let cfg = geoloc_db_builder::AreaConfig::from_str(&small_synthetic_config("sift", ""), dir)
        .expect("config");
    geoloc_db_builder::build(
        &cfg,
        &geoloc_db_builder::BuildOptions {
            out: dir.join("db"),
            ..Default::default()
        },
    )
    .expect("build");
    geoloc_db_builder::simulate::simulate_flight(&cfg, &dir.join("flight"), &flight)
        .expect("flight");
}
