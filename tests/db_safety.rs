//! A database changed underneath a running pipeline: databases are immutable and a new one is
//! installed by rename, which the stages notice and restart onto; a file modified in place is
//! never read (no SIGBUS, no wrong pose); a database moved away is used on from its mapping.

use std::path::Path;
use std::time::{Duration, Instant};

use geoloc_core::db::{Database, FileCheck};
use geoloc_db_builder::simulate::FlightOptions;
use geoloc_tests::*;

#[test]
fn check_files_tells_replaced_moved_and_modified_apart() {
    let tmp = tempfile::tempdir().expect("tmp");
    let d = tmp.path();
    small_db_and_flight(
        d,
        FlightOptions {
            frames: 1,
            ..Default::default()
        },
    );
    let db_dir = d.join("db");
    let db = Database::open(&db_dir).expect("open");
    assert_eq!(db.check_files().expect("check"), FileCheck::Unchanged);
    // Moved away: the mapping is still good.
    std::fs::rename(&db_dir, d.join("away")).expect("mv");
    assert!(matches!(
        db.check_files().expect("check"),
        FileCheck::Detached(_)
    ));
    // A copy installed by rename: replaced.
    copy_dir(&d.join("away"), &d.join("new"));
    std::fs::rename(d.join("new"), &db_dir).expect("install");
    assert!(matches!(
        db.check_files().expect("check"),
        FileCheck::Replaced(_)
    ));
    // The mapped file itself modified in place: an error, before anything reads it.
    let mapped = Database::open(&db_dir).expect("open new");
    let p = db_dir.join("global.bin");
    truncate_to_half(&p);
    let e = mapped.check_files().expect_err("modified in place");
    assert!(e.to_string().contains("modified in place"), "{e}");
}

fn wait_for(dir: &Path, n: usize, what: &str) {
    let t = Instant::now();
    while poses_so_far(dir) < n {
        assert!(t.elapsed() < Duration::from_secs(90), "no {what}");
        std::thread::sleep(Duration::from_millis(50));
    }
}

#[test]
fn a_running_pipeline_restarts_onto_a_replaced_database_and_never_reads_an_altered_one() {
    let tmp = tempfile::tempdir().expect("tmp");
    let d = tmp.path();
    small_db_and_flight(
        d,
        FlightOptions {
            frames: 6,
            ..Default::default()
        },
    );
    let cfg = pipeline_config(
        d,
        &format!("t{}_dbswap", std::process::id()),
        "mode = \"realtime\"\nrate_hz = 2.0\nrepeat = true",
        "max_restarts = 3\nrestart_window_s = 30",
    );
    let mut child = launch_until_poses(&cfg, d, 2);
    // Install a copy by rename: every stage restarts onto it, the poses go on.
    copy_dir(&d.join("db"), &d.join("db.new"));
    std::fs::rename(d.join("db"), d.join("db.old")).expect("mv old");
    std::fs::rename(d.join("db.new"), d.join("db")).expect("mv new");
    let before = poses_so_far(d);
    wait_for(d, before + 4, "pose after the swap");
    // Now alter the installed database in place.
    let p = d.join("db/keypoints.bin");
    truncate_to_half(&p);
    let t = Instant::now();
    while child.try_wait().expect("wait").is_none() {
        assert!(
            t.elapsed() < Duration::from_secs(60),
            "the pipeline kept running on an altered database"
        );
        std::thread::sleep(Duration::from_millis(100));
    }
    let o = child.wait_with_output().expect("output");
    let log = format!(
        "{}\n{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
    assert!(log.contains("database replaced"), "{log}");
    assert!(log.contains("modified in place"), "{log}");
    assert!(
        log.contains("truncated or altered"),
        "the restarts must refuse it: {log}"
    );
    // No stage died of a signal other than the launcher's own kills (SIGBUS is 7).
    assert!(!log.contains("signal 7"), "{log}");
    assert!(!o.status.success(), "{log}");
}
