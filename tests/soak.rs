//! The short soak (the long one is `perf/soak.sh`): the `soak` binary replays a flight in a loop
//! through `geoloc launch` in realtime mode for 4 minutes while it injects 20 seeded faults, each of
//! its 10 kinds twice (SIGKILL and SIGSTOP of stages and of the launcher, a stalled camera, an
//! exiting stage, a full output disk, the database moved away and replaced). It must end with every
//! fault injected, every pose belonging to its frame, no false accept, no orphaned process, no
//! shared memory left, accepted fixes after the last fault and at least 90 % of the frames with a
//! pose accepted, no restart for a stop shorter than the hang timeout, every fault-free stage
//! restart seen from outside within 2.5 s, frames lost (against the frames the camera made, across
//! restarts and relaunches) per fault within the rate x (outage + 4 s) bound per kind, each stage's
//! private memory growth within 256 KB/min where judged (joined over its restarts; at least one
//! stage judged) and descriptors flat (+2 at most), every stage stopped beyond its hang timeout
//! found hung and no hang found that such a fault does not explain, and a clean exit. The soak's
//! test-only switches (`GEOLOC_TEST_LEAK_KB_PER_MIN=1024`, `GEOLOC_TEST_SLOW_START_S=3`,
//! `GEOLOC_TEST_SKIP_ON_RESUME=20`) each make it fail (tests/README.md).

use std::process::Command;

use geoloc_tests::*;

#[test]
fn soak_with_faults_keeps_every_pose_with_its_frame() {
    let tmp = tempfile::tempdir().expect("tmp");
    let bin = geoloc_bin().with_file_name("soak");
    assert!(
        bin.is_file(),
        "{} is missing: build the workspace",
        bin.display()
    );
    let o = Command::new(&bin)
        .args(["--minutes", "4", "--faults", "20", "--seed", "5", "--work"])
        .arg(tmp.path())
        .output()
        .expect("run soak");
    let log = String::from_utf8_lossy(&o.stderr);
    let text = std::fs::read_to_string(tmp.path().join("soak.json"))
        .unwrap_or_else(|e| panic!("no soak.json ({e}):\n{log}"));
    let r: serde_json::Value = serde_json::from_str(&text).expect("json");
    // The verdict fields first and last: a long report is cut in the middle where CI shows it.
    let summary = [
        "wrong_image_index",
        "pose_of_another_frame",
        "false_accepts",
        "orphans",
        "processes_left",
        "shm_left",
        "restarts_after_short_pauses",
        "restarts",
        "poses_after_last_fault",
        "accepted_after_last_fault",
        "accepted_share",
        "faults_not_injected",
        "kinds_not_injected",
        "frames_lost_over_bound",
        "frames_made",
        "frames_lost",
        "restart_seen_ms_judged",
        "restart_over_bound",
        "growth_over_bound",
        "stage_minutes_judged",
        "stages_not_judged",
        "clean_exit",
        "failure",
    ]
    .iter()
    .map(|k| format!("{k}: {}", r[*k]))
    .collect::<Vec<_>>()
    .join("\n");
    let launcher_notes: String = std::fs::read_dir(tmp.path())
        .into_iter()
        .flatten()
        .flatten()
        .filter(|e| e.file_name().to_string_lossy().starts_with("launch-"))
        .filter_map(|e| std::fs::read_to_string(e.path()).ok())
        .flat_map(|t| {
            t.lines()
                // What was left, and which stage died or hung when (a restart counted in the
                // wrong window names itself here).
                .filter(|l| {
                    l.contains("left after the stop")
                        || l.contains(" died (")
                        || l.contains(" hung (")
                })
                .map(str::to_string)
                .collect::<Vec<_>>()
        })
        .collect::<Vec<_>>()
        .join("\n");
    let show =
        || format!("{summary}\n{launcher_notes}\n{text}\n{log}\n{summary}\n{launcher_notes}");
    // Every fault injected, every kind. The full disk needs root for its tmpfs: without root the
    // test fails (a precondition missing), unless skipping is allowed knowingly, and then the full
    // disk, and only it, is reported as not injected.
    let root = nix::unistd::geteuid().is_root();
    if !root {
        missing("the soak's full-disk fault needs root for its tmpfs (CI runs as root)");
    }
    let (want_faults, want_missing) = if root {
        (20, vec![])
    } else {
        (18, vec!["disk-full"])
    };
    assert_eq!(r["faults"], want_faults, "{}", show());
    assert_eq!(
        r["kinds_not_injected"],
        serde_json::json!(want_missing),
        "{}",
        show()
    );
    let empty = |k: &str| r[k].as_array().is_some_and(Vec::is_empty);
    assert!(empty("frames_lost_over_bound"), "{}", show());
    assert_eq!(r["restart_over_bound"], false, "{}", show());
    assert!(
        r["restart_seen_ms_judged"].as_f64().is_some(),
        "no restart was timed from outside: {}",
        show()
    );
    assert!(empty("growth_over_bound"), "{}", show());
    // The memory bound judged something: stage-minutes of samples after warm-up.
    assert!(
        r["stage_minutes_judged"].as_f64().unwrap_or(0.0) > 0.0,
        "no stage's memory was judged: {}",
        show()
    );
    // Frames lost are counted against the frames the camera made, across relaunches.
    let (made, with_pose) = (
        r["frames_made"].as_u64().unwrap_or(0),
        r["frames_with_pose"].as_u64().unwrap_or(0),
    );
    assert!(
        made >= with_pose && made > 0 && r["frames_lost"].as_u64() == Some(made - with_pose),
        "{}",
        show()
    );
    assert_eq!(r["wrong_image_index"], 0, "{}", show());
    assert_eq!(r["pose_of_another_frame"], 0, "{}", show());
    assert_eq!(r["false_accepts"], 0, "{}", show());
    assert_eq!(r["orphans"].as_array().map(Vec::len), Some(0), "{}", show());
    assert_eq!(
        r["processes_left"].as_array().map(Vec::len),
        Some(0),
        "{}",
        show()
    );
    assert_eq!(
        r["shm_left"].as_array().map(Vec::len),
        Some(0),
        "{}",
        show()
    );
    assert_eq!(r["restarts_after_short_pauses"], 0, "{}", show());
    // Hangs: every stage stopped beyond its timeout found hung in time (where no other fault
    // crowds the window), and no hang that a hang fault does not explain.
    assert!(empty("hangs_missed"), "{}", show());
    assert!(empty("hangs_unexplained"), "{}", show());
    assert!(
        r["hangs_detected"].as_u64().unwrap_or(0) > 0,
        "the hang faults were never found: {}",
        show()
    );
    assert!(
        r["restarts"].as_u64().unwrap_or(0) > 0,
        "no fault restarted anything: {}",
        show()
    );
    assert!(
        r["poses_after_last_fault"].as_u64().unwrap_or(0) > 0,
        "{}",
        show()
    );
    // The vehicle's fixes survive the faults: accepted after the last one, and a share of at least
    // the stated floor of the frames with a pose (every accepted one within 10 m: false_accepts).
    assert!(
        r["accepted_after_last_fault"].as_u64().unwrap_or(0) > 0,
        "{}",
        show()
    );
    assert!(
        r["accepted_share"].as_f64().unwrap_or(0.0) >= 0.9,
        "{}",
        show()
    );
    assert_eq!(r["clean_exit"], true, "{}", show());
    assert_eq!(r["passed"], true, "{}", show());
    assert!(o.status.success(), "{}", show());
}
