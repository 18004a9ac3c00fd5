//! The multi-process pipeline through real processes and real shared memory: same poses as one
//! process, recovery from kill -9 of each stage, hang detection, and config errors before start.
//! Each test uses its own iceoryx2 instance (prefix and service names), so they run in parallel.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use geoloc_db_builder::simulate::{simulate_flight, FlightOptions};
use geoloc_db_builder::{build, AreaConfig, BuildOptions};
use geoloc_tests::*;

struct Setup {
    _tmp: tempfile::TempDir,
    dir: PathBuf,
}

fn setup(frames: usize) -> Setup {
    let tmp = tempfile::tempdir().expect("tmp");
    let dir = tmp.path().to_path_buf();
    small_db_and_flight(
        &dir,
        FlightOptions {
            frames,
            ..Default::default()
        },
    );
    Setup { _tmp: tmp, dir }
}

fn instance(tag: &str) -> String {
    format!("t{}_{tag}", std::process::id())
}

/// CSV rows by image name: (status, lat, lon, alt).
fn poses(path: &Path) -> Vec<(String, String, f64, f64, f64)> {
    let text = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    text.lines()
        .skip(1)
        .map(|l| {
            let f: Vec<&str> = l.split(',').collect();
            let num = |i: usize| f.get(i).and_then(|v| v.parse().ok()).unwrap_or(f64::NAN);
            (f[0].to_string(), f[1].to_string(), num(2), num(3), num(4))
        })
        .collect()
}

/// What a stopped pipeline left in shared memory and iceoryx2's folders, by the test's own walk: all
/// but the node counter (`*global_mgmt`), which iceoryx2 keeps for the next launch of the instance.
fn shm_leftovers(instance: &str) -> Vec<String> {
    iceoryx_files(instance)
        .iter()
        .map(|p| p.to_string_lossy().to_string())
        .filter(|p| !p.ends_with("global_mgmt"))
        .collect()
}

/// The per-stage profile of a run, read from outside: `out/trace.json` parsed against
/// `out/timings.csv` (the sink's stamps). Every stage has its track, every one of the `frames`
/// frames one event on each, at the stamps' times; a frame's stages follow one another without
/// overlap, their durations and the queueing between them add up to the frame's end-to-end time
/// (capture -> pnp) within 1 us per stage (the trace's rounding), and the whole trace spans no
/// more than the launch took by the test's own clock (`wall`: units right).
fn check_trace(out: &Path, frames: usize, wall: Duration) {
    let stages = geoloc_ipc_types::Stage::ALL.map(geoloc_ipc_types::Stage::name);
    let text = std::fs::read_to_string(out.join("timings.csv")).expect("timings.csv");
    let mut lines = text.lines();
    let head: Vec<&str> = lines.next().expect("header").split(',').collect();
    let col = |n: &str| {
        head.iter()
            .position(|h| *h == n)
            .unwrap_or_else(|| panic!("timings.csv has no {n}: {head:?}"))
    };
    let rows: Vec<Vec<u64>> = lines
        .map(|l| l.split(',').map(|v| v.parse().unwrap_or(0)).collect())
        .collect();
    assert_eq!(rows.len(), frames, "timings.csv rows");
    let t0 = rows
        .iter()
        .map(|r| r[col("capture_ns")])
        .filter(|&c| c > 0)
        .min()
        .expect("capture times");
    let trace: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("trace.json")).expect("trace.json"))
            .expect("trace.json is JSON");
    let ev = trace["traceEvents"].as_array().expect("traceEvents");
    let track: std::collections::HashMap<u64, String> = ev
        .iter()
        .filter(|e| e["ph"] == "M" && e["name"] == "thread_name")
        .map(|e| {
            (
                e["tid"].as_u64().expect("tid"),
                e["args"]["name"].as_str().expect("name").to_string(),
            )
        })
        .collect();
    for st in stages {
        assert!(
            track.values().any(|n| n == st),
            "no {st} track in trace.json: {track:?}"
        );
    }
    // (frame, stage) -> (ts, dur) in microseconds.
    let mut got: std::collections::HashMap<(u64, String), Vec<(f64, f64)>> = Default::default();
    for e in ev.iter().filter(|e| e["ph"] == "X") {
        let seq: u64 = e["name"]
            .as_str()
            .and_then(|n| n.strip_prefix("frame "))
            .and_then(|n| n.parse().ok())
            .unwrap_or_else(|| panic!("event name {}", e["name"]));
        let st = track
            .get(&e["tid"].as_u64().expect("tid"))
            .expect("event on a named track")
            .clone();
        let (ts, dur) = (
            e["ts"].as_f64().expect("ts"),
            e["dur"].as_f64().expect("dur"),
        );
        assert!(ts >= 0.0 && dur > 0.0, "{e}");
        got.entry((seq, st)).or_default().push((ts, dur));
    }
    assert_eq!(
        got.len(),
        frames * stages.len(),
        "one event per frame and stage"
    );
    let mut span_us: f64 = 0.0;
    for r in &rows {
        let seq = r[col("sequence")];
        let mut prev_end = (r[col("capture_ns")] - t0) as f64 / 1e3;
        let e2e = (r[col("pnp_end_ns")] - r[col("capture_ns")]) as f64 / 1e3;
        let (mut busy, mut queued) = (0.0, 0.0);
        for st in stages {
            let v = &got[&(seq, st.to_string())];
            assert_eq!(v.len(), 1, "frame {seq} {st}: {v:?}");
            let (ts, dur) = v[0];
            let (a, b) = (
                r[col(&format!("{st}_start_ns"))],
                r[col(&format!("{st}_end_ns"))],
            );
            assert!(
                (ts - (a - t0) as f64 / 1e3).abs() <= 1.0
                    && (dur - (b - a) as f64 / 1e3).abs() <= 1.0,
                "frame {seq} {st}: trace ({ts}, {dur}) us vs stamps ({a}, {b}) ns"
            );
            assert!(
                ts + 1.0 >= prev_end,
                "frame {seq}: {st} starts before the stage before ends"
            );
            if st != "sink" {
                queued += ts - prev_end;
                busy += dur;
            }
            prev_end = ts + dur;
            span_us = span_us.max(prev_end);
        }
        assert!(
            (busy + queued - e2e).abs() <= stages.len() as f64,
            "frame {seq}: stages {busy} us + queues {queued} us != end to end {e2e} us"
        );
    }
    assert!(
        span_us <= wall.as_secs_f64() * 1e6,
        "trace spans {span_us} us, the launch took {wall:?}"
    );
}

/// Runs `geoloc localize --no-tracking` with `localize_extra` and the pipeline with
/// `pipeline_extra` on the same 6 frames, checks that they give the same poses (at least 5 fixes)
/// and leave no shared memory, and returns the pipeline's stderr.
fn same_poses_as_one_process(name: &str, pipeline_extra: &str, localize_extra: &[&str]) -> String {
    let s = setup(6);
    let inst = instance(name);
    let cfg = pipeline_config(&s.dir, &inst, pipeline_extra, "");
    let d = |p: &str| s.dir.join(p).to_string_lossy().to_string();
    let mut args = vec![
        "localize".to_string(),
        "--db".into(),
        d("db"),
        "--queries".into(),
        d("flight"),
        "--out".into(),
        d("single"),
        "--no-tracking".into(),
    ];
    args.extend(localize_extra.iter().map(|a| a.to_string()));
    let o = geoloc(&args.iter().map(String::as_str).collect::<Vec<_>>());
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let t = Instant::now();
    let o = geoloc(&["launch", "--config", cfg.to_str().expect("utf8")]);
    let wall = t.elapsed();
    assert!(
        o.status.success(),
        "{}\n{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
    check_trace(&s.dir.join("out"), 6, wall);
    let a = poses(&s.dir.join("single/poses.csv"));
    let b = poses(&s.dir.join("out/poses.csv"));
    assert_eq!(a.len(), 6);
    assert_eq!(a.len(), b.len());
    let mut ok = 0;
    for (x, y) in a.iter().zip(&b) {
        assert_eq!(x.0, y.0, "same image order");
        assert_eq!(x.1, y.1, "{}: status", x.0);
        if x.1 == "ok" {
            ok += 1;
            assert!(
                (x.2 - y.2).abs() < 1e-8 && (x.3 - y.3).abs() < 1e-8 && (x.4 - y.4).abs() < 1e-3,
                "{}: {x:?} vs {y:?}",
                x.0
            );
        }
    }
    assert!(ok >= 5, "only {ok} fixes");
    assert!(s.dir.join("out/summary.json").exists());
    // A pipeline run exports as a localize run does: the same fixes, read back with OGR.
    run_ok(&["export", &d("out"), "--format", "geojson"]);
    let fixes: Vec<OgrFeature> = ogr_read(&s.dir.join("out/fixes.geojson"))
        .into_iter()
        .filter(|f| f.fields.get("kind").map(String::as_str) == Some("fix"))
        .collect();
    assert_eq!(fixes.len(), b.len(), "one feature per frame");
    for (f, y) in fixes.iter().zip(&b) {
        assert_eq!(f.fields["name"], y.0);
        if y.1 == "ok" {
            let (lon, lat, _) = f.points[0];
            assert!(
                (lat - y.2).abs() < 1e-8 && (lon - y.3).abs() < 1e-8,
                "{f:?} vs {y:?}"
            );
        }
    }
    assert!(
        shm_leftovers(&inst).is_empty(),
        "left behind: {:?}",
        shm_leftovers(&inst)
    );
    String::from_utf8_lossy(&o.stderr).to_string()
}

#[test]
fn pipeline_gives_the_same_poses_as_one_process() {
    let err = same_poses_as_one_process("same", "", &[]);
    // Zero copy: every stage reports the payload bytes it copied per frame, and none copies any.
    let copied = |stage: &str| -> Option<u64> {
        let marker = format!("{stage}: copied ");
        err.lines()
            .find_map(|l| l.find(&marker).map(|i| &l[i..]))
            .and_then(|l| l.split_whitespace().nth(2))
            .and_then(|n| n.parse().ok())
    };
    for stage in ["capture", "global-encode", "retrieve", "local-match", "pnp"] {
        assert_eq!(copied(stage), Some(0), "{stage} copies payloads:\n{err}");
    }
    // The matching cascade is on by default: on this easy flight its first match decides frames
    // (the pipeline's poses equal the single process's, which runs the same cascade).
    let [matched, offered, decided, frames] = local_match_counts(&err);
    assert!(
        decided >= 1 && decided <= frames && matched < offered,
        "the cascade decided {decided} of {frames} frames, {matched} of {offered} candidates matched"
    );
}

#[test]
fn early_exit_and_keypoint_budget_in_the_pipeline_give_the_same_poses() {
    // Without the cascade, 10 inliers: the first accepted candidate of a frame on this easy flight
    // ends its matching. The matcher sees 120 of each view's stored keypoints and 200 of the
    // frame's, in both runs: a pipeline that dropped either budget would match other keypoints
    // and give other poses.
    let err = same_poses_as_one_process(
        "early",
        "[localize]\nearly_accept = 10\nview_keypoints = 120\nquery_keypoints = 200\ncascade = false",
        &[
            "--early-accept",
            "10",
            "--view-keypoints",
            "120",
            "--query-keypoints",
            "200",
            "--no-cascade",
        ],
    );
    let [matched, offered, decided, _] = local_match_counts(&err);
    assert!(matched < offered && matched >= 6, "{matched} of {offered}");
    assert_eq!(decided, 0, "the cascade is off");
}

/// [matched, offered, decided by the cascade's first match, frames] from local-match's report.
fn local_match_counts(err: &str) -> [usize; 4] {
    let line = err
        .lines()
        .find_map(|l| l.find("local-match: matched ").map(|i| &l[i..]))
        .unwrap_or_else(|| panic!("no local-match report:\n{err}"));
    let n: Vec<usize> = line
        .split_whitespace()
        .filter_map(|w| w.parse().ok())
        .collect();
    n.try_into().unwrap_or_else(|n| panic!("{line}: {n:?}"))
}

fn pid_of(binary: &str, cfg: &Path) -> Option<i32> {
    for e in std::fs::read_dir("/proc").ok()?.flatten() {
        let Ok(pid) = e.file_name().to_string_lossy().parse::<i32>() else {
            continue;
        };
        let Ok(cmd) = std::fs::read(e.path().join("cmdline")) else {
            continue;
        };
        let cmd = String::from_utf8_lossy(&cmd).replace('\0', " ");
        if cmd.contains(binary) && cmd.contains(cfg.to_string_lossy().as_ref()) {
            return Some(pid);
        }
    }
    None
}

fn start_launch(cfg: &Path) -> Child {
    Command::new(geoloc_bin())
        .args(["launch", "--config", cfg.to_str().expect("utf8")])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("spawn launch")
}

fn finish(child: Child) -> (bool, String) {
    let o = child.wait_with_output().expect("wait");
    (
        o.status.success(),
        format!(
            "{}\n{}",
            String::from_utf8_lossy(&o.stdout),
            String::from_utf8_lossy(&o.stderr)
        ),
    )
}

/// Truth positions by image (lat, lon).
fn truth(dir: &Path) -> std::collections::HashMap<String, (f64, f64)> {
    let t = geoloc_core::queryset::read_truth(&dir.join("flight/truth.csv")).expect("truth");
    t.into_iter().map(|(k, v)| (k, (v.lat, v.lon))).collect()
}

/// Counts the fixes, checking that each lies at its own frame's truth (consecutive frames are
/// about 20 m apart: a pose of another frame would be far off) and that other rows are dropped or
/// rejected frames.
fn fixes_of_their_own_frame(
    what: &str,
    rows: &[(String, String, f64, f64, f64)],
    tr: &std::collections::HashMap<String, (f64, f64)>,
) -> usize {
    let mut fixes = 0;
    for r in rows {
        if r.1 == "ok" {
            fixes += 1;
            let (la, lo) = tr[&r.0];
            let dn = (r.2 - la) * 111_195.0;
            let de = (r.3 - lo) * 111_195.0 * la.to_radians().cos();
            assert!(
                (dn * dn + de * de).sqrt() < 5.0,
                "{what}: {} got a pose {:.1} m from its truth",
                r.0,
                (dn * dn + de * de).sqrt()
            );
        } else {
            // A frame whose held features went with a killed process fails as stage_error (by
            // design, never a pose of another frame); a frame lost in flight is dropped.
            assert!(
                r.1 == "dropped"
                    || r.1 == "stage_error"
                    || r.1.starts_with("too_few")
                    || r.1 == "correction_too_large",
                "{what}: status {}",
                r.1
            );
        }
    }
    fixes
}

/// The pid of replica `replica` of a stage binary running for `cfg` (from its environment).
fn pid_of_replica(binary: &str, cfg: &Path, replica: usize) -> Option<i32> {
    let want = format!("{}={replica}", geoloc_ipc_types::REPLICA_ENV);
    std::fs::read_dir("/proc").ok()?.flatten().find_map(|e| {
        let pid = e.file_name().to_string_lossy().parse::<i32>().ok()?;
        let cmd = String::from_utf8_lossy(&std::fs::read(e.path().join("cmdline")).ok()?)
            .replace('\0', " ");
        let env = std::fs::read(e.path().join("environ")).ok()?;
        let mine = cmd.contains(binary) && cmd.contains(cfg.to_string_lossy().as_ref());
        (mine && env.split(|&b| b == 0).any(|v| v == want.as_bytes())).then_some(pid)
    })
}

#[test]
fn replicas_share_the_frames_and_one_restarts_alone() {
    let s = setup(12);
    let tr = truth(&s.dir);
    let inst = instance("replicas");
    let cfg = pipeline_config(
        &s.dir,
        &inst,
        "frame_timeout_s = 4.0\nmax_in_flight = 4",
        "",
    );
    let text = std::fs::read_to_string(&cfg).expect("config");
    let text = ["global-encode", "local-match"].iter().fold(text, |t, st| {
        t.replace(
            &format!("[stages.{st}]\nbackoff_ms = 100\n"),
            &format!("[stages.{st}]\nbackoff_ms = 100\nreplicas = 2\n"),
        )
    });
    std::fs::write(&cfg, text).expect("write config");
    let child = start_launch(&cfg);
    let t0 = Instant::now();
    while (poses_so_far(&s.dir) < 3 || pid_of_replica("geoloc-local-match", &cfg, 1).is_none())
        && t0.elapsed() < Duration::from_secs(60)
    {
        std::thread::sleep(Duration::from_millis(20));
    }
    let pid = pid_of_replica("geoloc-local-match", &cfg, 1).expect("local-match#1 is running");
    assert!(pid_of_replica("geoloc-local-match", &cfg, 0).is_some_and(|p| p != pid));
    nix::sys::signal::kill(
        nix::unistd::Pid::from_raw(pid),
        nix::sys::signal::Signal::SIGKILL,
    )
    .expect("kill");
    let (ok, log) = finish(child);
    assert!(ok, "launch failed:\n{log}");
    assert!(log.contains("restarted local-match#1"), "{log}");
    assert!(
        !log.contains("restarted local-match#0"),
        "the other replica was left alone: {log}"
    );
    let rows = poses(&s.dir.join("out/poses.csv"));
    assert_eq!(rows.len(), 12, "every frame has a row");
    let fixes = fixes_of_their_own_frame("replicas", &rows, &tr);
    assert!(fixes >= 8, "only {fixes} fixes:\n{log}");
    // Both replicas of both stages did work, and the profile shows each.
    let timings = std::fs::read_to_string(s.dir.join("out/timings.csv")).expect("timings");
    let used = |st: geoloc_ipc_types::Stage| -> std::collections::BTreeSet<usize> {
        timings
            .lines()
            .skip(1)
            .filter_map(|l| l.rsplit(',').next()?.parse::<u32>().ok())
            .map(|r| {
                geoloc_ipc_types::FrameHeader {
                    replicas: r,
                    ..Default::default()
                }
                .replica(st)
            })
            .collect()
    };
    for st in [
        geoloc_ipc_types::Stage::GlobalEncode,
        geoloc_ipc_types::Stage::LocalMatch,
    ] {
        assert_eq!(used(st).len(), 2, "{st:?} frames went to both replicas");
    }
    let o = geoloc(&["profile", s.dir.join("out").to_str().expect("utf8")]);
    let prof = String::from_utf8_lossy(&o.stdout);
    assert!(
        prof.contains("local-match#0") && prof.contains("local-match#1"),
        "profile: {prof}"
    );
    let report = std::fs::read_to_string(s.dir.join("out/launch.json")).expect("launch.json");
    assert!(report.contains("\"local-match#1\""), "{report}");
    assert!(
        shm_leftovers(&inst).is_empty(),
        "left behind {:?}",
        shm_leftovers(&inst)
    );
}

#[test]
fn killing_each_stage_mid_flight_recovers_without_mixing_frames() {
    let s = setup(12);
    let tr = truth(&s.dir);
    for (k, (stage, binary)) in [
        ("global-encode", "geoloc-global-encode"),
        ("retrieve", "geoloc-retrieve"),
        ("local-match", "geoloc-local-match"),
        ("pnp", "geoloc-pnp"),
        ("sink", "geoloc-sink"),
        ("capture", "geoloc-capture"),
    ]
    .iter()
    .enumerate()
    {
        let inst = instance(&format!("kill{k}"));
        let cfg = pipeline_config(
            &s.dir,
            &inst,
            "frame_timeout_s = 4.0\nmax_in_flight = 2",
            "",
        );
        let _ = std::fs::remove_dir_all(s.dir.join("out"));
        let child = start_launch(&cfg);
        // Kill the stage once a few frames went through.
        let t0 = Instant::now();
        while (poses_so_far(&s.dir) < 3 || pid_of(binary, &cfg).is_none())
            && t0.elapsed() < Duration::from_secs(60)
        {
            std::thread::sleep(Duration::from_millis(20));
        }
        let pid = pid_of(binary, &cfg).unwrap_or_else(|| panic!("{stage} is not running"));
        nix::sys::signal::kill(
            nix::unistd::Pid::from_raw(pid),
            nix::sys::signal::Signal::SIGKILL,
        )
        .expect("kill");
        let (ok, log) = finish(child);
        assert!(ok, "{stage}: launch failed:\n{log}");
        assert!(
            log.contains(&format!("restarted {stage}")),
            "{stage} was not restarted:\n{log}"
        );
        let rows = poses(&s.dir.join("out/poses.csv"));
        assert_eq!(rows.len(), 12, "{stage}: every frame has a row");
        let fixes = fixes_of_their_own_frame(stage, &rows, &tr);
        assert!(
            fixes >= 8,
            "{stage}: only {fixes} fixes after the restart:\n{log}"
        );
        assert!(
            shm_leftovers(&inst).is_empty(),
            "{stage}: left behind {:?}",
            shm_leftovers(&inst)
        );
    }
}

#[test]
fn a_hung_stage_is_detected_and_restarted() {
    let s = setup(8);
    let inst = instance("hang");
    let cfg = pipeline_config(
        &s.dir,
        &inst,
        "frame_timeout_s = 4.0",
        "hang_timeout_s = 2.0",
    );
    let _ = std::fs::remove_dir_all(s.dir.join("out"));
    let child = start_launch(&cfg);
    let t0 = Instant::now();
    while poses_so_far(&s.dir) < 2 && t0.elapsed() < Duration::from_secs(60) {
        std::thread::sleep(Duration::from_millis(20));
    }
    let pid = pid_of("geoloc-retrieve", &cfg).expect("retrieve runs");
    nix::sys::signal::kill(
        nix::unistd::Pid::from_raw(pid),
        nix::sys::signal::Signal::SIGSTOP,
    )
    .expect("stop");
    let (ok, log) = finish(child);
    assert!(ok, "{log}");
    assert!(log.contains("retrieve hung"), "{log}");
    assert!(log.contains("restarted retrieve"), "{log}");
    // The fixes judged against the flight's truth, not only counted.
    let j = judge_run(&s.dir.join("db"), &s.dir.join("out"), &s.dir.join("flight"));
    assert!(
        j.correct >= 5 && j.false_accepts == 0 && j.marginal == 0,
        "{j:?}"
    );
}

/// A stage (or the launcher) stopped and continued (SIGSTOP/SIGCONT, below the hang timeout: job
/// control, a debugger, a starved CPU) carries on: nothing exits, nothing is restarted, every frame
/// gets its pose. (iceoryx2's waits return early with EINTR then, which once ended the stages.)
#[test]
fn stages_stopped_and_continued_carry_on() {
    let s = setup(14);
    let inst = instance("cont");
    // 1 Hz: a 300 ms stop leaves 700 ms of a frame's slot, so a stage slowed by a loaded 2-core
    // machine (this flaked at 2 Hz, where realtime mode drops a frame a late stage cannot take)
    // still takes every frame; the stops stay far below the 5 s hang timeout.
    let cfg = pipeline_config(
        &s.dir,
        &inst,
        "mode = \"realtime\"\nrate_hz = 1.0",
        "hang_timeout_s = 5.0",
    );
    let _ = std::fs::remove_dir_all(s.dir.join("out"));
    let child = start_launch(&cfg);
    let t0 = Instant::now();
    while poses_so_far(&s.dir) < 1 && t0.elapsed() < Duration::from_secs(60) {
        std::thread::sleep(Duration::from_millis(20));
    }
    let launcher = nix::unistd::Pid::from_raw(child.id() as i32);
    for bin in [
        "geoloc-capture",
        "geoloc-global-encode",
        "geoloc-retrieve",
        "geoloc-local-match",
        "geoloc-pnp",
        "geoloc-sink",
        "launcher",
    ] {
        let pid = if bin == "launcher" {
            launcher
        } else {
            nix::unistd::Pid::from_raw(pid_of(bin, &cfg).expect("stage runs"))
        };
        nix::sys::signal::kill(pid, nix::sys::signal::Signal::SIGSTOP).expect("stop");
        std::thread::sleep(Duration::from_millis(300));
        nix::sys::signal::kill(pid, nix::sys::signal::Signal::SIGCONT).expect("cont");
        std::thread::sleep(Duration::from_millis(200));
    }
    let (ok, log) = finish(child);
    assert!(ok, "{log}");
    assert!(!log.contains("died"), "{log}");
    assert!(!log.contains("restarts 1"), "{log}");
    let rows = poses(&s.dir.join("out/poses.csv"));
    assert_eq!(rows.len(), 14, "{rows:?}");
    assert!(
        rows.iter().all(|r| r.1 != "dropped"),
        "a frame was lost: {rows:?}"
    );
}

#[test]
fn bad_pipeline_configs_fail_before_anything_starts() {
    let s = setup(1);
    let inst = instance("bad");
    let good = std::fs::read_to_string(pipeline_config(&s.dir, &inst, "", "")).expect("cfg");
    let cases = [
        (
            good.replace("[pipeline]\n", "[pipeline]\ncolour = 1\n"),
            "unknown field",
        ),
        (
            good.replace("[stages.pnp]\nbackoff_ms = 100\n", ""),
            "missing field `pnp`",
        ),
        (
            good.replace("[stages.retrieve]\n", "[stages.retrieve]\ncores = [999]\n"),
            "core 999 does not exist",
        ),
        (
            good.replace(
                "[stages.global-encode]\n",
                "[stages.global-encode]\nexecution_provider = \"npu\"\n",
            ),
            "unknown variant `npu`, expected one of `cpu`, `cuda`, `tensorrt`",
        ),
        (good.replace("db = \"db\"", "db = \"nowhere\""), "nowhere"),
        (
            format!("{good}\n[localize]\nquery_keypoints = 0\n"),
            "[localize] query_keypoints must be in 16..=4096",
        ),
        (
            format!("{good}\n[localize]\nview_keypoints = 5000\n"),
            "[localize] view_keypoints must be in 16..=4096",
        ),
        (
            format!("{good}\n[localize]\n[localize.accept]\nmin_height_factor = 9.0\n"),
            "[localize] min_height_factor must not exceed max_height_factor",
        ),
        (
            good.replace("[pipeline]\n", "[pipeline]\nearly_accept = 60\n"),
            "[pipeline] early_accept: the localizer's settings are in [localize] now",
        ),
        (
            good.replace("[stages.retrieve]\n", "[stages.retrieve]\nreplicas = 2\n"),
            "only global-encode, local-match and pnp may have replicas",
        ),
        (
            good.replace("[stages.pnp]\n", "[stages.pnp]\nreplicas = 9\n"),
            "replicas must be 1 to 4",
        ),
        (
            good.replace(
                "[stages.local-match]\n",
                "[stages.local-match]\nreplicas = 2\ncores = [0, 1, 1]\n",
            ),
            "cannot be split evenly",
        ),
        (
            format!("{good}\n[localize]\nretrieval = \"fast\"\n"),
            "unknown variant `fast`, expected one of `auto`, `exact`, `index`",
        ),
    ];
    for (i, (text, want)) in cases.iter().enumerate() {
        let p = s.dir.join(format!("bad{i}.toml"));
        std::fs::write(&p, text).expect("write");
        let o = geoloc(&["launch", "--config", p.to_str().expect("utf8")]);
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(2), "case {i}: {err}");
        assert!(err.contains(want), "case {i}: expected '{want}' in {err}");
        assert!(
            !err.contains("started"),
            "case {i}: something started: {err}"
        );
    }
}

/// A requested execution provider that does not load is an error, not a silent CPU fallback (this
/// machine's ONNX Runtime is the CPU-only wheel; on a CUDA machine the stage would run on the GPU).
#[test]
fn an_unavailable_execution_provider_is_an_error() {
    let Some(shared) = require_shared() else {
        return;
    };
    let tmp = tempfile::tempdir().expect("tmp");
    let dir = tmp.path();
    let models = format!("models_dir = \"{}\"", shared.join("models").display());
    let text =
        small_synthetic_config("xfeat", &models).replace("spacing_m = 30.0", "spacing_m = 60.0");
    let cfg = AreaConfig::from_str(&text, dir).expect("config");
    build(
        &cfg,
        &BuildOptions {
            out: dir.join("db"),
            ..Default::default()
        },
    )
    .expect("build");
    simulate_flight(
        &cfg,
        &dir.join("flight"),
        &FlightOptions {
            frames: 1,
            ..Default::default()
        },
    )
    .expect("flight");
    let inst = instance("ep");
    let text = std::fs::read_to_string(pipeline_config(
        dir,
        &inst,
        &format!("[localize]\n{models}"),
        "",
    ))
    .expect("cfg")
    .replace(
        "[stages.global-encode]\n",
        "[stages.global-encode]\nexecution_provider = \"cuda\"\n",
    );
    let p = dir.join("ep.toml");
    std::fs::write(&p, text).expect("write");
    let o = geoloc(&["launch", "--config", p.to_str().expect("utf8")]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(
        err.contains("execution provider cuda did not load"),
        "{err}"
    );
    assert!(
        shm_leftovers(&inst).is_empty(),
        "left behind: {:?}",
        shm_leftovers(&inst)
    );
}

/// A video file as the capture source (OpenCV videoio, MJPEG AVI): every frame gets a row, most a fix.
#[test]
fn a_video_file_source_localizes() {
    use opencv::prelude::*;
    let s = setup(6);
    let qs = geoloc_core::queryset::QuerySet::open(&s.dir.join("flight")).expect("flight");
    let video = s.dir.join("flight.avi");
    let c = qs.camera.camera;
    let fourcc = opencv::videoio::VideoWriter::fourcc('M', 'J', 'P', 'G').expect("fourcc");
    let mut w = opencv::videoio::VideoWriter::new(
        video.to_str().expect("utf8"),
        fourcc,
        2.0,
        opencv::core::Size::new(c.width as i32, c.height as i32),
        true,
    )
    .expect("writer");
    assert!(
        w.is_opened().expect("opened"),
        "OpenCV cannot write MJPEG AVI here"
    );
    for p in &qs.images {
        let m =
            opencv::imgcodecs::imread(p.to_str().expect("utf8"), opencv::imgcodecs::IMREAD_COLOR)
                .expect("read");
        w.write(&m).expect("write frame");
    }
    drop(w);
    let inst = instance("video");
    let text = std::fs::read_to_string(pipeline_config(&s.dir, &inst, "", ""))
        .expect("cfg")
        .replace(
            "source = \"flight\"",
            "source = \"flight.avi\"\nsource_kind = \"video\"\ncamera = \"flight/camera.toml\"",
        );
    let p = s.dir.join("video.toml");
    std::fs::write(&p, text).expect("write");
    let o = geoloc(&["launch", "--config", p.to_str().expect("utf8")]);
    assert!(
        o.status.success(),
        "{}\n{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
    let rows = poses(&s.dir.join("out/poses.csv"));
    assert_eq!(rows.len(), 6, "{rows:?}");
    assert_eq!(rows[0].0, "frame_000000");
    // The fixes judged against the flight's truth under the video's frame names (frame k is the
    // flight's k-th image), not only counted.
    let vq = s.dir.join("video-truth");
    std::fs::create_dir_all(&vq).expect("mkdir");
    let truth = std::fs::read_to_string(s.dir.join("flight/truth.csv")).expect("truth.csv");
    let mut renamed = String::new();
    for (i, l) in truth.lines().enumerate() {
        let (name, rest) = l.split_once(',').expect("truth row");
        let k = qs
            .images
            .iter()
            .position(|p| p.file_name().is_some_and(|f| f.to_string_lossy() == name));
        match (i, k) {
            (0, _) => renamed.push_str(l),
            (_, Some(k)) => renamed.push_str(&format!("frame_{k:06},{rest}")),
            (_, None) => panic!("truth row {name} is no image of the flight"),
        }
        renamed.push('\n');
    }
    std::fs::write(vq.join("truth.csv"), renamed).expect("write");
    let j = judge_run(&s.dir.join("db"), &s.dir.join("out"), &vq);
    assert!(
        j.correct >= 4 && j.false_accepts == 0 && j.marginal == 0,
        "{j:?}"
    );
}

/// A stage started against another database, or a stage of another build, than the running
/// pipeline's refuses to connect (the services' attributes differ) with a clear message, instead
/// of producing wrong poses.
#[test]
fn a_stage_of_another_database_or_build_refuses_to_connect() {
    let s = setup(1);
    let db = geoloc_core::db::Database::open(&s.dir.join("db")).expect("db");
    let ours = geoloc_services::ipc::Attrs::of_database(&db);
    let other_db = geoloc_services::ipc::Attrs {
        db_id: "0123456789abcdef".into(),
        image: "320x240".into(),
        descriptors: "U8/128/4096".into(),
        build: ours.build.clone(),
    };
    let other_build = geoloc_services::ipc::Attrs {
        build: "0.0.0-0123456789abcdef".into(),
        ..ours.clone()
    };
    for (k, other) in [other_db, other_build].into_iter().enumerate() {
        let inst = instance(&format!("attr{k}"));
        // The running pipeline: a publisher on the frames service with other attributes.
        let node = geoloc_services::ipc::node(&inst, "other").expect("node");
        let names = geoloc_ipc_types::ServiceNames::new(&inst);
        let _out: geoloc_services::ipc::Out<geoloc_ipc_types::FrameMeta> =
            geoloc_services::ipc::Out::open(&node, &names.frames, &other, 320 * 240 * 3)
                .expect("publisher");
        let cfg = pipeline_config(&s.dir, &inst, "", "");
        let bin = geoloc_bin().with_file_name("geoloc-global-encode");
        let o = Command::new(&bin)
            .args(["--config", cfg.to_str().expect("utf8")])
            .output()
            .expect("run stage");
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(2), "{other:?}: {err}");
        assert!(err.contains("another database, camera or build"), "{err}");
    }
}
