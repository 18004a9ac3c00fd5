//! The Jetson AGX Xavier deployment files as shipped (`launch/jetson-xavier/`): the start script is
//! valid bash, the systemd unit passes `systemd-analyze verify` with its paths laid out as they are
//! installed (the checkout at /opt/geoloc, in a scratch root), and the pipeline config parses and
//! validates (stages, cores, execution providers, the MAVLink profile).

use std::os::unix::fs::PermissionsExt;
use std::path::Path;
use std::process::Command;

use geoloc_tests::*;

/// Where Debian installs `systemd-analyze` (the systemd package, installed by scripts/setup.sh).
const SYSTEMD_ANALYZE: &str = "/usr/bin/systemd-analyze";

/// The Jetson AGX Xavier's eight Carmel cores.
const XAVIER_CORES: usize = 8;

fn jetson() -> std::path::PathBuf {
    repo_root().join("launch/jetson-xavier")
}

#[test]
fn the_start_script_is_valid_bash_and_starts_the_launcher_on_the_config() {
    let script = jetson().join("run.sh");
    let o = Command::new("bash")
        .arg("-n")
        .arg(&script)
        .output()
        .expect("bash");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let mode = std::fs::metadata(&script)
        .expect("run.sh")
        .permissions()
        .mode();
    assert!(mode & 0o100 != 0, "run.sh is not executable ({mode:o})");
    let text = std::fs::read_to_string(&script).expect("run.sh");
    let exec = text
        .lines()
        .find(|l| l.trim_start().starts_with("exec "))
        .expect("run.sh ends in exec");
    assert!(
        exec.contains("geoloc launch --config"),
        "run.sh does not start the launcher: {exec}"
    );
}

#[test]
fn the_systemd_unit_verifies_with_its_paths_installed() {
    assert!(
        Path::new(SYSTEMD_ANALYZE).is_file(),
        "{SYSTEMD_ANALYZE} is missing: run scripts/setup.sh (it installs systemd)"
    );
    let unit = std::fs::read_to_string(jetson().join("geoloc.service")).expect("unit");
    // The unit's ExecStart is the checkout's run.sh under /opt/geoloc.
    let exec = unit
        .lines()
        .find_map(|l| l.strip_prefix("ExecStart="))
        .expect("ExecStart");
    let rel = exec
        .strip_prefix("/opt/geoloc/")
        .unwrap_or_else(|| panic!("ExecStart {exec} is not under /opt/geoloc"));
    assert!(
        repo_root().join(rel).is_file(),
        "ExecStart names {rel}, which the checkout does not have"
    );
    // A scratch root: the unit where systemd reads it, the script where the unit says, the
    // system's own units (multi-user.target and the default dependencies).
    let tmp = tempfile::tempdir().expect("tmp");
    let root = tmp.path();
    let put = |rel: &str, from: &Path| {
        let to = root.join(rel);
        std::fs::create_dir_all(to.parent().expect("parent")).expect("mkdir");
        std::fs::copy(from, &to).unwrap_or_else(|e| panic!("{}: {e}", from.display()));
    };
    put(
        "etc/systemd/system/geoloc.service",
        &jetson().join("geoloc.service"),
    );
    put(exec.trim_start_matches('/'), &repo_root().join(rel));
    let system = root.join("usr/lib/systemd/system");
    std::fs::create_dir_all(&system).expect("mkdir");
    for e in std::fs::read_dir("/usr/lib/systemd/system")
        .expect("/usr/lib/systemd/system")
        .flatten()
    {
        if e.path().is_file() {
            let _ = std::fs::copy(e.path(), system.join(e.file_name()));
        }
    }
    let verify = || {
        Command::new(SYSTEMD_ANALYZE)
            .arg("verify")
            .arg(format!("--root={}", root.display()))
            .arg("/etc/systemd/system/geoloc.service")
            .output()
            .expect("systemd-analyze")
    };
    let o = verify();
    let err = String::from_utf8_lossy(&o.stderr).to_string();
    assert!(o.status.success() && err.trim().is_empty(), "{err}");
    // The check can fail: the same unit whose script is not executable is refused.
    let installed = root.join(exec.trim_start_matches('/'));
    std::fs::set_permissions(&installed, std::fs::Permissions::from_mode(0o644)).expect("chmod");
    let o = verify();
    assert!(
        !o.status.success(),
        "a unit with a non-executable ExecStart passed"
    );
}

#[test]
fn the_xavier_pipeline_config_parses_and_validates() {
    let path = jetson().join("pipeline.toml");
    let text = std::fs::read_to_string(&path).expect("config");
    // As the launcher checks it on the Xavier's eight Carmel cores.
    let parse = |t: &str| {
        geoloc_services::config::PipelineConfig::from_str_for_cores(t, &jetson(), XAVIER_CORES)
    };
    let cfg = parse(&text).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    assert_eq!(cfg.pipeline.mode, geoloc_services::config::Mode::Realtime);
    assert!(
        cfg.mavlink.is_some(),
        "the vehicle config feeds the autopilot"
    );
    // Every pinned core exists on the Xavier (the parse checks it too).
    for s in geoloc_ipc_types::Stage::every() {
        for k in 0..cfg.stages.get(s).replicas.max(1) {
            for c in cfg.replica_cores(s, k) {
                assert!(c < XAVIER_CORES, "{s:?} pinned to core {c}");
            }
        }
    }
    // What the launcher checks before it starts anything (`geoloc launch` refuses the config
    // otherwise): the same text with one bad value is refused, so the parse above is a check.
    for (from, to, why) in [
        (
            "rate_hz = 10.0",
            "rate_hz = 100.0",
            "ArduPilot's 20 ms minimum interval",
        ),
        ("cores = [7]", "cores = [8]", "a ninth core"),
        (
            "execution_provider = \"tensorrt\"",
            "execution_provider = \"trt\"",
            "a provider",
        ),
    ] {
        let bad = text.replacen(from, to, 1);
        assert_ne!(bad, text, "{from} is not in the config any more");
        assert!(
            parse(&bad).is_err(),
            "{why} is not checked on the Xavier config"
        );
    }
}
