//! Who may talk to the pipeline: everything iceoryx2 creates for a running pipeline is owner-only
//! (its files under /dev/shm and /tmp/iceoryx2, the node counter and the node folders included),
//! and another user on the same machine can neither read the frames nor publish a pose. The probe runs as uid 65534
//! (`nobody`; the test needs root to switch users and says so when it cannot); the same probe as
//! the owner succeeds, so a probe that could not connect at all would fail the test.

use std::os::unix::fs::{MetadataExt, PermissionsExt};
use std::os::unix::process::CommandExt;
use std::path::Path;
use std::process::{Command, Stdio};

use geoloc_db_builder::simulate::FlightOptions;
use geoloc_tests::*;

fn probe(uid: Option<u32>, args: &[String]) -> serde_json::Value {
    // Another user may not be able to reach the build folder (a checkout under /root): run a copy
    // from a folder everybody can enter.
    let built = geoloc_bin().with_file_name("geoloc-intruder");
    let dir = tempfile::Builder::new()
        .prefix("geoloc-intruder")
        .tempdir_in("/tmp")
        .expect("tmp");
    let bin = dir.path().join("geoloc-intruder");
    std::fs::copy(&built, &bin).unwrap_or_else(|e| panic!("{}: {e}", built.display()));
    for p in [dir.path(), bin.as_path()] {
        std::fs::set_permissions(p, std::fs::Permissions::from_mode(0o755)).expect("chmod");
    }
    let mut c = Command::new(&bin);
    c.args(args).stdin(Stdio::null());
    if let Some(u) = uid {
        c.uid(u).gid(u).env_clear();
    }
    let o = c
        .output()
        .unwrap_or_else(|e| panic!("{}: {e}", bin.display()));
    let text = String::from_utf8_lossy(&o.stdout);
    serde_json::from_str(text.trim()).unwrap_or_else(|e| {
        panic!(
            "probe output {text:?} ({e}); stderr {}",
            String::from_utf8_lossy(&o.stderr)
        )
    })
}

#[test]
fn another_user_can_neither_read_frames_nor_publish_poses() {
    if !require_root() {
        return;
    }
    let tmp = tempfile::tempdir().expect("tmp");
    let dir = tmp.path();
    small_db_and_flight(
        dir,
        FlightOptions {
            frames: 40,
            ..Default::default()
        },
    );
    let inst = format!("t{}_sec", std::process::id());
    let cfg_path = pipeline_config(dir, &inst, "mode = \"realtime\"\nrate_hz = 2.0", "");
    let launch = launch_until_poses(&cfg_path, dir, 1);
    // Everything iceoryx2 created for this pipeline, and its modes.
    let files = iceoryx_files(&inst);
    // iceoryx2's own folders: another user who could write into them could remove or replace the
    // pipeline's files.
    let me = nix::unistd::getuid().as_raw();
    for d in [
        "/tmp/iceoryx2",
        "/tmp/iceoryx2/services",
        "/tmp/iceoryx2/nodes",
    ] {
        let m = std::fs::symlink_metadata(d).unwrap_or_else(|e| panic!("{d}: {e}"));
        assert!(m.is_dir(), "{d} is not a folder");
        assert_eq!(m.uid(), me, "{d} belongs to uid {}", m.uid());
        assert_eq!(
            m.permissions().mode() & 0o022,
            0,
            "{d} is writable by others: {:o}",
            m.permissions().mode()
        );
    }
    assert!(files.len() > 10, "too few iceoryx2 files found: {files:?}");
    assert!(
        files
            .iter()
            .any(|f| f.to_string_lossy().ends_with("global_mgmt")),
        "the node counter was not found: {files:?}"
    );
    assert!(
        files.iter().any(|f| f.is_dir()),
        "no node folder was found: {files:?}"
    );
    let mut open_to_others = Vec::new();
    for f in &files {
        let Ok(m) = std::fs::symlink_metadata(f) else {
            continue; // gone meanwhile
        };
        if m.permissions().mode() & 0o077 != 0 {
            open_to_others.push(format!("{} {:o}", f.display(), m.permissions().mode()));
        }
    }
    assert!(
        open_to_others.is_empty(),
        "files readable or writable by others: {open_to_others:?}"
    );
    let db = geoloc_core::db::Database::open(&dir.join("db")).expect("db");
    let a = geoloc_services::ipc::Attrs::of_database(&db);
    let mut args: Vec<String> = vec![
        "--instance".into(),
        inst.clone(),
        "--db-id".into(),
        a.db_id,
        "--image".into(),
        a.image,
        "--descriptors".into(),
        a.descriptors,
        "--build".into(),
        a.build,
    ];
    args.extend(files.iter().map(|f| f.to_string_lossy().to_string()));
    // Another user.
    let other = probe(Some(65534), &args);
    eprintln!(
        "uid 65534: node {}, subscribe {}, publish {}; {} files tried",
        other["node"],
        other["subscribe_frames"],
        other["publish_pose"],
        files.len()
    );
    assert_eq!(other["uid"], 65534, "{other}");
    for kind in ["read", "write"] {
        let opened: Vec<&String> = other[kind]
            .as_object()
            .map(|m| {
                m.iter()
                    .filter(|(_, v)| *v == "ok")
                    .map(|(k, _)| k)
                    .collect()
            })
            .unwrap_or_default();
        assert!(opened.is_empty(), "uid 65534 could {kind}: {opened:?}");
    }
    for what in ["subscribe_frames", "publish_pose"] {
        assert_ne!(other[what], "ok", "uid 65534 could {what}: {other}");
    }
    assert_ne!(other["node"], serde_json::Value::Null, "{other}");
    // The owner, with the same probe: it connects, reads frames and publishes a pose (the positive
    // control: the probe can publish where it is allowed to, so the other user's refusal is the
    // permissions' doing).
    let owner = probe(None, &args);
    assert_eq!(owner["node"], "ok", "{owner}");
    assert_eq!(owner["subscribe_frames"], "ok", "{owner}");
    assert_eq!(owner["publish_pose"], "ok", "{owner}");
    let _ = nix::sys::signal::kill(
        nix::unistd::Pid::from_raw(launch.id() as i32),
        nix::sys::signal::Signal::SIGTERM,
    );
    let o = launch.wait_with_output().expect("wait");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    // A node counter another user put there first (knowing the instance name) is refused: its
    // owner could renumber our nodes.
    let inst2 = format!("t{}_sec2", std::process::id());
    let planted = Path::new("/dev/shm").join(format!("geoloc_{inst2}_node.0_10_0.global_mgmt"));
    std::fs::write(&planted, [0u8; 16]).expect("plant");
    std::os::unix::fs::chown(&planted, Some(65534), Some(65534)).expect("chown");
    std::fs::set_permissions(&planted, std::fs::Permissions::from_mode(0o666)).expect("chmod");
    let cfg2 = pipeline_config(dir, &inst2, "mode = \"realtime\"\nrate_hz = 2.0", "");
    let o = Command::new(geoloc_bin())
        .args(["launch", "--config"])
        .arg(&cfg2)
        .stdin(Stdio::null())
        .output()
        .expect("launch");
    let _ = std::fs::remove_file(&planted);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success(), "ran on a planted node counter: {err}");
    assert!(
        err.contains("another user created it") && err.contains("uid 65534"),
        "{err}"
    );
}
