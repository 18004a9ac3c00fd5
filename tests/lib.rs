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

/// The one variable that lets a test skip when a real part it needs is missing (`../shared`, root):
/// `GEOLOC_TEST_ALLOW_SKIP=1`. Without it such a test fails and says what is missing; CI never sets
/// it, so a missing precondition there is a failure, never a pass.
pub const ALLOW_SKIP: &str = "GEOLOC_TEST_ALLOW_SKIP";

/// Fails the test for a missing precondition, unless skipping is allowed (then says so and the
/// caller returns).
pub fn missing(what: &str) {
    if std::env::var(ALLOW_SKIP).as_deref() == Ok("1") {
        eprintln!("skipped ({ALLOW_SKIP}=1): {what}");
    } else {
        panic!("{what} (set {ALLOW_SKIP}=1 to skip this test knowingly)");
    }
}

/// `../shared`, or a failure (a skip with [`ALLOW_SKIP`]).
pub fn require_shared() -> Option<PathBuf> {
    let s = shared();
    if s.is_none() {
        missing("../shared must lie beside the repository for this test");
    }
    s
}

/// True when running as root; otherwise a failure (a skip with [`ALLOW_SKIP`]).
pub fn require_root() -> bool {
    let root = nix::unistd::getuid().is_root();
    if !root {
        missing("this test switches to another uid and needs root (CI runs as root)");
    }
    root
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

/// Builds the small synthetic SIFT database (`dir/db`) and returns its area config.
pub fn small_db(dir: &Path) -> geoloc_db_builder::AreaConfig {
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
    cfg
}

/// Builds the small synthetic SIFT database (`dir/db`) and a simulated flight over it (`dir/flight`).
pub fn small_db_and_flight(dir: &Path, flight: geoloc_db_builder::simulate::FlightOptions) {
    let cfg = small_db(dir);
    geoloc_db_builder::simulate::simulate_flight(&cfg, &dir.join("flight"), &flight)
        .expect("flight");
}

/// Cuts a file to half its length in place (a database file altered underneath its readers).
pub fn truncate_to_half(path: &Path) {
    let len = std::fs::metadata(path)
        .unwrap_or_else(|e| panic!("{}: {e}", path.display()))
        .len();
    std::fs::OpenOptions::new()
        .write(true)
        .open(path)
        .and_then(|f| f.set_len(len / 2))
        .unwrap_or_else(|e| panic!("truncating {}: {e}", path.display()));
}

/// Writes `pipeline.toml` in `dir` for the database `dir/db` and the query set `dir/flight`, output
/// `dir/out`, with `extra_pipeline` lines in `[pipeline]` and, in every stage, a 100 ms restart delay
/// and the `stage_extra` lines.
pub fn pipeline_config(
    dir: &Path,
    instance: &str,
    extra_pipeline: &str,
    stage_extra: &str,
) -> PathBuf {
    let mut s = format!("[pipeline]\ndb = \"db\"\nsource = \"flight\"\nout = \"out\"\ninstance = \"{instance}\"\n{extra_pipeline}\n");
    for st in [
        "capture",
        "global-encode",
        "retrieve",
        "local-match",
        "pnp",
        "sink",
    ] {
        s.push_str(&format!("[stages.{st}]\nbackoff_ms = 100\n{stage_extra}\n"));
    }
    let p = dir.join("pipeline.toml");
    std::fs::write(&p, s).unwrap_or_else(|e| panic!("writing {}: {e}", p.display()));
    p
}

/// Poses the sink has recorded so far in `dir/out`.
pub fn poses_so_far(dir: &Path) -> usize {
    std::fs::read_to_string(dir.join("out/timings.csv"))
        .map(|t| t.lines().count().saturating_sub(1))
        .unwrap_or(0)
}

/// Starts `geoloc launch` on `cfg` (stdout and stderr piped) and waits until the sink in `dir/out`
/// has `poses` poses (at most 90 s; panics if the launch ends before).
pub fn launch_until_poses(cfg: &Path, dir: &Path, poses: usize) -> std::process::Child {
    let mut child = Command::new(geoloc_bin())
        .arg("launch")
        .arg("--config")
        .arg(cfg)
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .expect("spawn geoloc launch");
    let t = std::time::Instant::now();
    while poses_so_far(dir) < poses {
        assert!(
            t.elapsed() < std::time::Duration::from_secs(90),
            "the pipeline produced no {poses} poses in 90 s"
        );
        if let Ok(Some(st)) = child.try_wait() {
            panic!("the launch ended ({st}) before {poses} poses");
        }
        std::thread::sleep(std::time::Duration::from_millis(50));
    }
    child
}

/// Copies a folder tree.
pub fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap_or_else(|e| panic!("{}: {e}", to.display()));
    for e in std::fs::read_dir(from)
        .unwrap_or_else(|e| panic!("{}: {e}", from.display()))
        .flatten()
    {
        if e.path().is_dir() {
            copy_dir(&e.path(), &to.join(e.file_name()));
        } else {
            std::fs::copy(e.path(), to.join(e.file_name()))
                .unwrap_or_else(|err| panic!("{}: {err}", e.path().display()));
        }
    }
}

/// Runs `geoloc` and returns its stdout; panics with its stderr when it fails.
pub fn run_ok(args: &[&str]) -> String {
    let o = geoloc(args);
    assert!(
        o.status.success(),
        "geoloc {args:?} failed: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    String::from_utf8_lossy(&o.stdout).to_string()
}

/// A path as `&str` for command lines.
pub fn s(p: &Path) -> &str {
    p.to_str().expect("utf8 path")
}

/// Localizes a query set and returns summary.json.
pub fn localize_summary(
    db: &Path,
    queries: &Path,
    out: &Path,
    extra: &[&str],
) -> serde_json::Value {
    let mut args = vec![
        "localize",
        "--db",
        s(db),
        "--queries",
        s(queries),
        "--out",
        s(out),
    ];
    args.extend_from_slice(extra);
    let stdout = run_ok(&args);
    eprintln!("{stdout}");
    serde_json::from_str(&std::fs::read_to_string(out.join("summary.json")).expect("summary"))
        .expect("json")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_missing_precondition_fails_unless_skipping_is_allowed() {
        // The only test of this binary that touches the variable.
        std::env::remove_var(ALLOW_SKIP);
        let failed = std::panic::catch_unwind(|| missing("a missing part"));
        let msg = failed
            .expect_err("fails without the variable")
            .downcast::<String>()
            .map(|s| *s)
            .unwrap_or_default();
        assert!(
            msg.contains(ALLOW_SKIP) && msg.contains("a missing part"),
            "{msg}"
        );
        std::env::set_var(ALLOW_SKIP, "1");
        assert!(std::panic::catch_unwind(|| missing("a missing part")).is_ok());
        std::env::remove_var(ALLOW_SKIP);
    }
}
