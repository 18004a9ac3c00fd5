//! Shared fixtures of the end-to-end tests: small area configs, paths to `../shared`, and the
//! `geoloc` binary built by the workspace.

pub mod cdp;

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

/// A folder made once per test run and shared by every test process of the run (`cargo test` runs
/// the tests in one process, `cargo nextest` in one process each): the first test that asks makes it
/// under an exclusive lock, the others wait for it and reuse it. It lies beside the build
/// (`target/<profile>/test-tmp/NAME-RUN`, RUN nextest's run id or this process's id; a static would
/// never be dropped, so a temporary folder would stay in /tmp), and earlier runs' folders of the same
/// name are removed. Callers must only read it (or copy it first).
pub fn once_per_run(name: &str, make: impl FnOnce(&Path)) -> PathBuf {
    let root = geoloc_bin().with_file_name("test-tmp");
    std::fs::create_dir_all(&root).expect("test folder");
    let run = std::env::var("NEXTEST_RUN_ID").unwrap_or_else(|_| std::process::id().to_string());
    let lock = std::fs::File::create(root.join(format!("{name}.lock"))).expect("lock file");
    let _held = nix::fcntl::Flock::lock(lock, nix::fcntl::FlockArg::LockExclusive)
        .map_err(|(_, e)| e)
        .expect("lock");
    let at = root.join(format!("{name}-{run}"));
    if at.join(".complete").is_file() {
        return at;
    }
    for e in std::fs::read_dir(&root).into_iter().flatten().flatten() {
        let n = e.file_name().to_string_lossy().to_string();
        if n.strip_prefix(name)
            .and_then(|r| r.strip_prefix('-'))
            .is_some()
            && e.path() != at
        {
            let _ = std::fs::remove_dir_all(e.path());
        }
    }
    let _ = std::fs::remove_dir_all(&at);
    std::fs::create_dir_all(&at).expect("test folder");
    make(&at);
    std::fs::write(at.join(".complete"), b"").expect("marker");
    at
}

/// The small synthetic SIFT database (`dir/db`) and its area config. Built once per test run
/// ([`once_per_run`]) and copied for each test (the builds are deterministic: a copy is the database a
/// build of `dir` would give, and each test may alter its own copy); the tests of the builder itself
/// build theirs.
pub fn small_db(dir: &Path) -> geoloc_db_builder::AreaConfig {
    static BUILT: std::sync::OnceLock<PathBuf> = std::sync::OnceLock::new();
    let text = small_synthetic_config("sift", "");
    let built = BUILT.get_or_init(|| {
        once_per_run("small-db", |at| {
            let cfg = geoloc_db_builder::AreaConfig::from_str(&text, at).expect("config");
            geoloc_db_builder::build(
                &cfg,
                &geoloc_db_builder::BuildOptions {
                    out: at.join("db"),
                    ..Default::default()
                },
            )
            .expect("build");
        })
    });
    copy_dir(&built.join("db"), &dir.join("db"));
    geoloc_db_builder::AreaConfig::from_str(&text, dir).expect("config")
}

/// The folder of databases kept between test runs ([`cached_db`]): `GEOLOC_TEST_CACHE`, else
/// `$XDG_CACHE_HOME/geoloc-tests`, else `~/.cache/geoloc-tests`.
pub fn test_cache_dir() -> PathBuf {
    if let Some(d) = std::env::var_os("GEOLOC_TEST_CACHE") {
        return PathBuf::from(d);
    }
    let base = std::env::var_os("XDG_CACHE_HOME")
        .map(PathBuf::from)
        .or_else(|| std::env::var_os("HOME").map(|h| PathBuf::from(h).join(".cache")))
        .unwrap_or_else(std::env::temp_dir);
    base.join("geoloc-tests")
}

/// Feeds a file or every file under a folder (sorted, by relative path and content) into the hash.
fn hash_tree(h: &mut sha2::Sha256, root: &Path, path: &Path) {
    use sha2::Digest;
    if path.is_dir() {
        let mut entries: Vec<PathBuf> = std::fs::read_dir(path)
            .unwrap_or_else(|e| panic!("{}: {e}", path.display()))
            .flatten()
            .map(|e| e.path())
            .collect();
        entries.sort();
        for e in entries {
            hash_tree(h, root, &e);
        }
    } else {
        let rel = path.strip_prefix(root).unwrap_or(path);
        h.update(rel.to_string_lossy().as_bytes());
        h.update([0]);
        let bytes = std::fs::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
        h.update((bytes.len() as u64).to_le_bytes());
        h.update(&bytes);
    }
}

/// The database `geoloc build-db --config CONFIG` gives, built once and kept between test runs in
/// [`test_cache_dir`] under a key of everything the build reads: the config's text, the files it
/// names (maps, models), the builder's sources (`core/`, `db-builder/`, `cli/`) and `Cargo.lock`.
/// Any change to one of them builds it again (the builds are deterministic, so a database from the
/// cache is the one a build would give). For large databases that tests only read; the tests of
/// the builder build their own.
pub fn cached_db(config: &Path) -> PathBuf {
    use sha2::Digest;
    let text =
        std::fs::read_to_string(config).unwrap_or_else(|e| panic!("{}: {e}", config.display()));
    let cfg =
        geoloc_db_builder::AreaConfig::from_str(&text, config.parent().unwrap_or(Path::new(".")))
            .unwrap_or_else(|e| panic!("{}: {e}", config.display()));
    let mut h = sha2::Sha256::new();
    h.update(text.as_bytes());
    let root = repo_root();
    let features = cfg
        .feature_config()
        .unwrap_or_else(|e| panic!("{}: {e}", config.display()));
    let inputs = [cfg.map.ortho.as_ref(), cfg.map.dem.as_ref()]
        .into_iter()
        .flatten()
        .map(|p| cfg.resolve(p))
        .chain(features.local_model)
        .chain(features.global_model);
    for input in inputs {
        hash_tree(&mut h, &input, &input);
    }
    for src in ["core", "db-builder", "cli", "Cargo.lock"] {
        hash_tree(&mut h, &root, &root.join(src));
    }
    let key: String = h.finalize()[..12]
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect();
    let stem = config
        .file_stem()
        .map(|s| s.to_string_lossy().to_string())
        .unwrap_or_default();
    let cache = test_cache_dir();
    let db = cache.join(format!("{stem}-{key}.db"));
    if db.join("manifest.json").is_file() {
        eprintln!("database from the test cache: {}", db.display());
        return db;
    }
    std::fs::create_dir_all(&cache).expect("test cache");
    let lock = std::fs::File::create(cache.join(format!("{stem}.lock"))).expect("lock file");
    let _held = nix::fcntl::Flock::lock(lock, nix::fcntl::FlockArg::LockExclusive)
        .map_err(|(_, e)| e)
        .expect("lock");
    if !db.join("manifest.json").is_file() {
        // Older keys of this config are stale: remove them, then build beside and rename.
        for e in std::fs::read_dir(&cache).into_iter().flatten().flatten() {
            let n = e.file_name().to_string_lossy().to_string();
            if n.starts_with(&format!("{stem}-")) && e.path() != db {
                let _ = std::fs::remove_dir_all(e.path());
            }
        }
        let tmp = cache.join(format!(".{stem}-{key}.building"));
        let _ = std::fs::remove_dir_all(&tmp);
        run_ok(&["build-db", "--config", s(config), "--out", s(&tmp)]);
        std::fs::rename(&tmp, &db).expect("rename into the cache");
    }
    db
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
    for st in geoloc_ipc_types::Stage::ALL.map(geoloc_ipc_types::Stage::name) {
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

/// Per image: ENU position from a CSV with lat, lon, alt_m columns (rows without a number in them
/// are left out), with the named extra columns (NaN where empty).
pub fn read_positions(
    path: &Path,
    frame: &geoloc_core::geodesy::EnuFrame,
    extra: &[&str],
) -> std::collections::BTreeMap<String, ([f64; 3], Vec<f64>)> {
    let text = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let mut lines = text.lines();
    let head: Vec<&str> = lines.next().expect("header").split(',').collect();
    let col = |n: &str| {
        head.iter()
            .position(|h| *h == n)
            .unwrap_or_else(|| panic!("{} has no column {n}: {head:?}", path.display()))
    };
    let (la, lo, al) = (col("lat"), col("lon"), col("alt_m"));
    let ex: Vec<usize> = extra.iter().map(|n| col(n)).collect();
    let mut out = std::collections::BTreeMap::new();
    for l in lines {
        let f: Vec<&str> = l.split(',').collect();
        let num = |i: usize| f.get(i).and_then(|v| v.parse::<f64>().ok());
        let (Some(lat), Some(lon), Some(alt)) = (num(la), num(lo), num(al)) else {
            continue;
        };
        let enu = frame.to_enu(geoloc_core::geodesy::Geodetic {
            lat_deg: lat,
            lon_deg: lon,
            alt_m: alt,
        });
        let vals: Vec<f64> = ex.iter().map(|&i| num(i).unwrap_or(f64::NAN)).collect();
        out.insert(f[0].to_string(), (enu, vals));
    }
    out
}

/// A run judged from its poses.csv and the query set's truth.csv alone (not from the code's own
/// summary.json): accept/reject as a classifier by 3D error.
#[derive(Debug, Clone, Default)]
pub struct Judged {
    /// Rows of poses.csv (every frame, accepted or not).
    pub frames: usize,
    pub accepted: usize,
    /// Accepted within 5 m of the truth.
    pub correct: usize,
    /// Accepted 5-10 m off.
    pub marginal: usize,
    /// Accepted more than 10 m off.
    pub false_accepts: usize,
    pub rejected: usize,
    /// RMSE of the accepted fixes' 3D errors (m).
    pub rmse_3d_m: Option<f64>,
}

/// Recomputes the classifier of a `localize` (or pipeline) output folder: every row of
/// `out/poses.csv` with status `ok` against its image's row of `queries/truth.csv` (by file name or
/// stem), in the database's ENU frame. A fix without a truth row fails the test.
pub fn judge_run(db: &Path, out: &Path, queries: &Path) -> Judged {
    let frame = geoloc_core::geodesy::EnuFrame::new(
        geoloc_core::db::Database::open(db)
            .expect("db")
            .manifest
            .origin,
    );
    let truth = read_positions(&queries.join("truth.csv"), &frame, &[]);
    let stem = |n: &str| {
        Path::new(n)
            .with_extension("")
            .to_string_lossy()
            .to_string()
    };
    let poses = out.join("poses.csv");
    let text =
        std::fs::read_to_string(&poses).unwrap_or_else(|e| panic!("{}: {e}", poses.display()));
    let fixes = read_positions(&poses, &frame, &[]);
    let mut j = Judged::default();
    let mut sq = Vec::new();
    for l in text.lines().skip(1) {
        let mut f = l.split(',');
        let (Some(name), Some(status)) = (f.next(), f.next()) else {
            continue;
        };
        j.frames += 1;
        if status != "ok" {
            j.rejected += 1;
            continue;
        }
        j.accepted += 1;
        let (p, _) = fixes
            .get(name)
            .unwrap_or_else(|| panic!("{name}: accepted without a position in poses.csv"));
        let (t, _) = truth
            .get(name)
            .or_else(|| truth.get(&stem(name)))
            .unwrap_or_else(|| panic!("{name}: no truth row"));
        let e = ((p[0] - t[0]).powi(2) + (p[1] - t[1]).powi(2) + (p[2] - t[2]).powi(2)).sqrt();
        sq.push(e * e);
        match e {
            e if e <= 5.0 => j.correct += 1,
            e if e <= 10.0 => j.marginal += 1,
            _ => j.false_accepts += 1,
        }
    }
    j.rmse_3d_m = (!sq.is_empty()).then(|| (sq.iter().sum::<f64>() / sq.len() as f64).sqrt());
    j
}

/// Asserts that summary.json's classifier is what poses.csv and truth.csv say (poses.csv rounds
/// positions, so a fix within a few millimetres of 5 or 10 m may change class: one frame's slack).
pub fn assert_summary_agrees(summary: &serde_json::Value, j: &Judged) {
    let n = |k: &str| summary[k].as_u64().unwrap_or(u64::MAX) as i64;
    for (k, v) in [
        ("correct_accepts", j.correct),
        ("marginal_accepts", j.marginal),
        ("false_accepts", j.false_accepts),
        ("accepted", j.accepted),
    ] {
        assert!(
            (n(k) - v as i64).abs() <= 1,
            "summary.json {k} = {} but poses.csv and truth.csv say {v} ({j:?})",
            n(k)
        );
    }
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

/// One feature of a vector file as OGR reads it back: its layer, its points (lon, lat, z; rings and
/// lines flattened in order), its geometry type name ("" without geometry) and its fields as text.
#[derive(Debug, Clone)]
pub struct OgrFeature {
    pub layer: String,
    pub geometry: String,
    pub points: Vec<(f64, f64, f64)>,
    pub fields: std::collections::BTreeMap<String, String>,
}

/// Every feature of every layer of a GeoJSON, KML or GPX file, read with GDAL/OGR.
pub fn ogr_read(path: &Path) -> Vec<OgrFeature> {
    use gdal::vector::LayerAccess;
    fn points(g: &gdal::vector::Geometry, out: &mut Vec<(f64, f64, f64)>) {
        if g.geometry_count() > 0 {
            for i in 0..g.geometry_count() {
                points(&g.get_geometry(i), out);
            }
        } else {
            g.get_points(out);
        }
    }
    let ds = gdal::Dataset::open(path)
        .unwrap_or_else(|e| panic!("OGR cannot open {}: {e}", path.display()));
    let mut out = Vec::new();
    for mut layer in ds.layers() {
        let name = layer.name();
        for f in layer.features() {
            let mut fields = std::collections::BTreeMap::new();
            for (k, v) in f.fields() {
                if let Some(v) = v {
                    let t = match v {
                        gdal::vector::FieldValue::RealValue(x) => x.to_string(),
                        gdal::vector::FieldValue::IntegerValue(x) => x.to_string(),
                        gdal::vector::FieldValue::Integer64Value(x) => x.to_string(),
                        gdal::vector::FieldValue::StringValue(s) => s,
                        other => format!("{other:?}"),
                    };
                    fields.insert(k, t);
                }
            }
            let mut pts = Vec::new();
            let geometry = match f.geometry() {
                Some(g) => {
                    points(g, &mut pts);
                    g.geometry_name()
                }
                None => String::new(),
            };
            out.push(OgrFeature {
                layer: name.clone(),
                geometry,
                points: pts,
                fields,
            });
        }
    }
    out
}

/// Debian's Chromium (scripts/setup.sh --tests installs it), or a failure (a skip with
/// `GEOLOC_TEST_ALLOW_SKIP`).
pub fn chromium() -> Option<PathBuf> {
    let p = PathBuf::from("/usr/bin/chromium");
    if p.is_file() {
        Some(p)
    } else {
        missing("/usr/bin/chromium (Debian's chromium package, scripts/setup.sh --tests) is needed for the browser tests");
        None
    }
}

/// The width in page pixels the report and the live view draw their map at (issue 33: readable,
/// not the overview's ~200 px): the tests hold the pages to it.
pub const MAP_DRAWN_WIDTH: f64 = 1000.0;

/// Where the report and the live view must draw each accepted fix of a run's `poses.csv`: its
/// position in the database's ENU frame on the database's overview, scaled to
/// [`MAP_DRAWN_WIDTH`] pixels wide at the page's top left. Returns (image, x, y) per accepted fix
/// and the map's drawn width.
pub fn fix_pixels(db: &Path, poses_csv: &Path) -> (Vec<(String, f64, f64)>, usize) {
    let db = geoloc_core::db::Database::open(db).expect("db");
    let (ov, info) = db.overview().expect("the database has an overview");
    let frame = geoloc_core::geodesy::EnuFrame::new(db.manifest.origin);
    assert!(
        ov.height <= 3 * ov.width,
        "the test area is not over 3 times taller than wide"
    );
    let m_per_px = (info.max_x - info.min_x) / MAP_DRAWN_WIDTH;
    let text = std::fs::read_to_string(poses_csv).expect("poses");
    let mut out = Vec::new();
    for l in text.lines().skip(1) {
        let f: Vec<&str> = l.split(',').collect();
        if f.get(1) != Some(&"ok") {
            continue;
        }
        let g = geoloc_core::geodesy::Geodetic {
            lat_deg: f[2].parse().expect("lat"),
            lon_deg: f[3].parse().expect("lon"),
            alt_m: f[4].parse().expect("alt"),
        };
        let e = frame.to_enu(g);
        out.push((
            f[0].to_string(),
            (e[0] - info.min_x) / m_per_px,
            (info.max_y - e[1]) / m_per_px,
        ));
    }
    (out, MAP_DRAWN_WIDTH as usize)
}

/// A screenshot has a red fix mark within 2 px of every expected place, and no red along the top
/// row of the map away from them (red where the fixes are, not everywhere).
pub fn assert_fixes_drawn(shot: &Path, expected: &[(String, f64, f64)], map_width: usize) {
    use opencv::prelude::*;
    let img =
        opencv::imgcodecs::imread(s(shot), opencv::imgcodecs::IMREAD_COLOR).expect("screenshot");
    assert!(img.cols() > 0, "no screenshot at {}", shot.display());
    let red = |x: i32, y: i32| -> bool {
        if x < 0 || y < 0 || x >= img.cols() || y >= img.rows() {
            return false;
        }
        let p = img.at_2d::<opencv::core::Vec3b>(y, x).expect("pixel");
        p[2] > 200 && p[1] < 70 && p[0] < 70
    };
    for (name, x, y) in expected {
        let (cx, cy) = (x.round() as i32, y.round() as i32);
        let found = (-2..=2).any(|dy| (-2..=2).any(|dx| red(cx + dx, cy + dy)));
        assert!(
            found,
            "{name}: no fix drawn at ({cx}, {cy}) of the screenshot"
        );
    }
    let far = (0..img.cols().min(map_width as i32))
        .step_by(7)
        .filter(|&x| {
            expected
                .iter()
                .all(|(_, ex, ey)| (ex - x as f64).hypot(*ey - 3.0) > 20.0)
        })
        .filter(|&x| red(x, 3))
        .count();
    assert_eq!(far, 0, "red marks away from every fix");
}

/// A screenshot with contrast (the map and the text), not a blank page.
pub fn assert_not_blank(shot: &Path) {
    let img =
        opencv::imgcodecs::imread(s(shot), opencv::imgcodecs::IMREAD_COLOR).expect("screenshot");
    let mut mean = opencv::core::Scalar::default();
    let mut dev = opencv::core::Scalar::default();
    opencv::core::mean_std_dev(&img, &mut mean, &mut dev, &opencv::core::no_array())
        .expect("stats");
    assert!(
        dev[0] + dev[1] + dev[2] > 30.0,
        "a blank page: mean {mean:?}, deviation {dev:?}"
    );
}

/// Every file and folder iceoryx2 made for the pipeline `instance`, found by the test itself (not by
/// the services' own clean-up code): names holding `geoloc_<instance>_` under /dev/shm and
/// /tmp/iceoryx2 at any depth, and the node folders (/tmp/iceoryx2/nodes/ID) that hold such files.
pub fn iceoryx_files(instance: &str) -> Vec<PathBuf> {
    let needle = format!("geoloc_{instance}_");
    let mut out = Vec::new();
    walk_named(Path::new("/dev/shm"), &needle, &mut out);
    walk_named(Path::new("/tmp/iceoryx2"), &needle, &mut out);
    out
}

fn walk_named(dir: &Path, needle: &str, out: &mut Vec<PathBuf>) {
    let Ok(rd) = std::fs::read_dir(dir) else {
        return;
    };
    for e in rd.flatten() {
        let p = e.path();
        let name = e.file_name().to_string_lossy().to_string();
        if p.is_dir() && !p.is_symlink() {
            walk_named(&p, needle, out);
        }
        if name.contains(needle) {
            // A node's folder (/tmp/iceoryx2/nodes/ID) holds its files: it is the pipeline's too.
            if let Some(parent) = p.parent() {
                if parent.parent() == Some(Path::new("/tmp/iceoryx2/nodes"))
                    && !out.iter().any(|q| q == parent)
                {
                    out.push(parent.to_path_buf());
                }
            }
            out.push(p);
        }
    }
}
