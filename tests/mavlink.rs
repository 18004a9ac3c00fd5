//! The mavlink bridge against a real MAVLink peer (pymavlink, `tests/mavlink_peer.py`, from the
//! project's `.venv`): every message kind decoded field by field, the autopilot's streams
//! republished on iceoryx2, the gate, the attitude and baro checks, a TCP link that drops and comes
//! back, a hostile byte stream, and a replayed flight through the whole pipeline whose filtered
//! track beats the raw fixes. Fixes are published by the test on the real `fixes` service.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::OnceLock;
use std::time::{Duration, Instant};

use geoloc_core::db::Database;
use geoloc_core::geodesy::{EnuFrame, Geodetic};
use geoloc_db_builder::simulate::FlightOptions;
use geoloc_ipc_types::{AutopilotMsg, PoseMsg, ServiceNames};
use geoloc_services::ipc::{fixed_service, now_ns, Attrs, PoseOut};
use geoloc_tests::*;
use serde_json::Value;

pub(crate) struct Fixture {
    pub(crate) dir: PathBuf,
}

/// One database (and an 80-frame flight, 7 m/s when replayed at 4 Hz) for every test of this module,
/// made once per test run ([`once_per_run`]); the tests only read it.
pub(crate) fn fixture() -> &'static Fixture {
    static F: OnceLock<Fixture> = OnceLock::new();
    F.get_or_init(|| {
        let dir = once_per_run("mavlink-fixture", |dir| {
            // The flight is rendered from this same map, so the map is exact: the integrator
            // declares it (the fixes' error model then holds only what the images and the solve show).
            let text = small_synthetic_config("sift", "").replace(
                "[map]\n",
                "[map]\ncoregistration_sigma_m = 0.0\ndsm_sigma_m = 0.0\n",
            );
            let cfg = geoloc_db_builder::AreaConfig::from_str(&text, dir).expect("config");
            geoloc_db_builder::build(
                &cfg,
                &geoloc_db_builder::BuildOptions {
                    out: dir.join("db"),
                    ..Default::default()
                },
            )
            .expect("build");
            let flight = FlightOptions {
                frames: 80,
                extent: 0.6,
                ..Default::default()
            };
            geoloc_db_builder::simulate::simulate_flight(&cfg, &dir.join("flight"), &flight)
                .expect("flight");
        });
        Fixture { dir }
    })
}

fn python() -> PathBuf {
    repo_root().join(".venv/bin/python")
}

fn free_port() -> u16 {
    std::net::UdpSocket::bind("127.0.0.1:0")
        .and_then(|s| s.local_addr())
        .map(|a| a.port())
        .expect("port")
}

fn free_tcp_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .and_then(|s| s.local_addr())
        .map(|a| a.port())
        .expect("port")
}

fn peer(endpoint: &str, out: &Path, seconds: f64, extra: &[&str]) -> Child {
    assert!(
        python().exists(),
        "{} is missing: run ./scripts/setup.sh (it installs pymavlink)",
        python().display()
    );
    let child = Command::new(python())
        .arg(repo_root().join("tests/mavlink_peer.py"))
        .args(["--endpoint", endpoint, "--out"])
        .arg(out)
        .args(["--seconds", &seconds.to_string()])
        .args(extra)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("spawn pymavlink peer");
    // A UDP peer hears nothing sent before it binds its port (Python and pymavlink take a second or
    // more to start on a loaded machine): wait until the kernel lists the port as bound
    // (/proc/net/udp, without binding it ourselves), so that the bridge's first messages (STANDBY,
    // "geoloc: started") are not lost to the race.
    if let Some(port) = endpoint
        .strip_prefix("udpin:127.0.0.1:")
        .and_then(|p| p.parse::<u16>().ok())
    {
        let t = Instant::now();
        let bound = || {
            let want = format!(":{port:04X} ");
            std::fs::read_to_string("/proc/net/udp")
                .map(|t| {
                    t.lines().skip(1).any(|l| {
                        l.split_whitespace()
                            .nth(1)
                            .is_some_and(|a| format!("{a} ").ends_with(&want))
                    })
                })
                .unwrap_or(true)
        };
        while !bound() {
            assert!(
                t.elapsed() < Duration::from_secs(20),
                "the pymavlink peer did not bind udp port {port} in 20 s"
            );
            std::thread::sleep(Duration::from_millis(20));
        }
    }
    child
}

/// Two linked pseudo-terminals at `a` and `b` (socat, installed by the set-up script), as a serial
/// line between the bridge and the flight controller; kill the child to close them.
pub(crate) fn pty_pair(a: &Path, b: &Path) -> Child {
    let socat = Command::new("socat")
        .arg(format!("pty,raw,echo=0,link={}", a.display()))
        .arg(format!("pty,raw,echo=0,link={}", b.display()))
        .stderr(Stdio::null())
        .spawn()
        .expect("socat (run ./scripts/setup.sh)");
    let t = Instant::now();
    while !(a.exists() && b.exists()) && t.elapsed() < Duration::from_secs(5) {
        std::thread::sleep(Duration::from_millis(20));
    }
    socat
}

/// A pipeline config (the bridge reads `[pipeline]` for the database and output folder).
fn bridge_config(dir: &Path, name: &str, mavlink: &str) -> (PathBuf, String) {
    let instance = format!("m{}_{name}", std::process::id());
    let fx = fixture();
    // The peer speaks as ArduPilot unless the test says otherwise.
    let mavlink = if mavlink.contains("autopilot") {
        mavlink.to_string()
    } else {
        format!("autopilot = \"ardupilot\"\n{mavlink}")
    };
    let text = format!(
        "[pipeline]\ndb = \"{}\"\nsource = \"{}\"\nout = \"out\"\ninstance = \"{instance}\"\n\n\
         [stages.capture]\n[stages.global-encode]\n[stages.retrieve]\n[stages.local-match]\n[stages.pnp]\n[stages.sink]\n\n\
         [mavlink]\n{mavlink}\n",
        fx.dir.join("db").display(),
        fx.dir.join("flight").display()
    );
    let p = dir.join("pipeline.toml");
    std::fs::write(&p, text).expect("write config");
    (p, instance)
}

fn bridge_bin() -> PathBuf {
    geoloc_bin().with_file_name("geoloc-mavlink")
}

fn start_bridge(cfg: &Path) -> Child {
    Command::new(bridge_bin())
        .arg("--config")
        .arg(cfg)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("spawn geoloc-mavlink")
}

fn stop(child: Child) -> (bool, String) {
    let _ = nix::sys::signal::kill(
        nix::unistd::Pid::from_raw(child.id() as i32),
        nix::sys::signal::Signal::SIGTERM,
    );
    let o = child.wait_with_output().expect("wait");
    (
        o.status.success(),
        format!(
            "{}{}",
            String::from_utf8_lossy(&o.stdout),
            String::from_utf8_lossy(&o.stderr)
        ),
    )
}

fn messages(path: &Path) -> Vec<Value> {
    std::fs::read_to_string(path)
        .unwrap_or_default()
        .lines()
        .filter_map(|l| serde_json::from_str(l).ok())
        .collect()
}

fn of_type<'a>(msgs: &'a [Value], t: &str) -> Vec<&'a Value> {
    msgs.iter().filter(|m| m["mavpackettype"] == t).collect()
}

/// `filtered.csv` rows as maps of column -> text.
pub(crate) fn filtered(out: &Path) -> Vec<HashMap<String, String>> {
    let text = std::fs::read_to_string(out.join("filtered.csv")).expect("filtered.csv");
    let mut lines = text.lines();
    let head: Vec<String> = lines
        .next()
        .expect("header")
        .split(',')
        .map(String::from)
        .collect();
    lines
        .map(|l| {
            head.iter()
                .cloned()
                .zip(l.split(',').map(String::from))
                .collect()
        })
        .collect()
}

pub(crate) fn num(row: &HashMap<String, String>, k: &str) -> f64 {
    row.get(k).and_then(|v| v.parse().ok()).unwrap_or(f64::NAN)
}

fn summary(out: &Path) -> Value {
    let t = std::fs::read_to_string(out.join("mavlink_summary.json")).expect("summary");
    serde_json::from_str(&t).expect("json")
}

/// Publishes fixes on the `fixes` service like the sink does.
struct FixSource {
    node: iceoryx2::prelude::Node<geoloc_services::ipc::Svc>,
    out: PoseOut,
    frame: EnuFrame,
    seq: u64,
}

impl FixSource {
    fn new(instance: &str) -> Self {
        let db = Database::open(&fixture().dir.join("db")).expect("db");
        let attrs = Attrs::of_database(&db);
        let node = geoloc_services::ipc::node(instance, "test_fixes").expect("node");
        let names = ServiceNames::new(instance);
        let out = PoseOut::open(&node, &names.fixes, &attrs).expect("fixes publisher");
        Self {
            node,
            out,
            frame: EnuFrame::new(db.manifest.origin),
            seq: 0,
        }
    }

    /// A fix at ENU `p`, captured `latency` ago, camera nadir with the image top to `yaw` (rad).
    fn send(&mut self, p: [f64; 3], latency: Duration, yaw: f64, tilt_off_deg: f64) {
        self.seq += 1;
        let g = self.frame.to_geodetic(p);
        let mount = geoloc_services::mavlink::camera_to_body(90.0, 0.0);
        let r_nb = nalgebra::Rotation3::from_euler_angles(tilt_off_deg.to_radians(), 0.0, yaw);
        let ned = nalgebra::Matrix3::new(0.0, 1.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, -1.0);
        let r_ec = ned * r_nb.matrix() * mount;
        let q = nalgebra::UnitQuaternion::from_rotation_matrix(
            &nalgebra::Rotation3::from_matrix_unchecked(r_ec),
        );
        let mut m = PoseMsg {
            ok: 1,
            lat_deg: g.lat_deg,
            lon_deg: g.lon_deg,
            alt_m: g.alt_m,
            quaternion: [q.w, q.i, q.j, q.k],
            enu: p,
            sigma_h_m: 1.0,
            sigma_v_m: 1.0,
            inliers: 100,
            ..Default::default()
        };
        m.header.sequence = self.seq;
        m.header.image_index = self.seq as u32;
        m.header.capture_ns = now_ns().saturating_sub(latency.as_nanos() as u64);
        self.out.send(m).expect("send fix");
    }
}

/// A straight track at 8 m/s east, 4 fixes per second, 250 ms late; then `extra` at the end.
fn fly(src: &mut FixSource, seconds: f64, start: Instant, yaw: f64) {
    while start.elapsed().as_secs_f64() < seconds {
        let t = start.elapsed().as_secs_f64() - 0.25;
        src.send([8.0 * t, 3.0, 80.0], Duration::from_millis(250), yaw, 0.0);
        std::thread::sleep(Duration::from_millis(250));
    }
}

fn gps_week_ms(unix_us: u64) -> (u64, u64) {
    // Independent of the bridge's code: days since 1980-01-06, plus 18 leap seconds.
    let gps_ms = unix_us / 1000 - 315_964_800_000 + 18_000;
    (gps_ms / 604_800_000, gps_ms % 604_800_000)
}

/// What one run of the bridge left: the peer's messages, filtered.csv, the summary and the
/// autopilot states received on iceoryx2.
struct KindRun {
    _tmp: tempfile::TempDir,
    /// The peer's judgement as the autopilot (`--profile`): drops, violations, intervals.
    report: Value,
    msgs: Vec<Value>,
    rows: Vec<HashMap<String, String>>,
    sum: Value,
    aps: Vec<AutopilotMsg>,
}

/// Runs the bridge for `autopilot` with one output kind against a pymavlink peer that judges the
/// messages as `judge` would (the same autopilot, unless a test shows what another would drop).
fn run_kind(autopilot: &str, output: &str, judge: &str) -> KindRun {
    let tmp = tempfile::tempdir().expect("tmp");
    let port = free_port();
    let (cfg, instance) = bridge_config(
        tmp.path(),
        &format!("{autopilot}_{output}"),
        &format!("endpoint = \"udpout:127.0.0.1:{port}\"\nautopilot = \"{autopilot}\"\noutput = \"{output}\"\nattitude_check_deg = 0.0\n"),
    );
    let jsonl = tmp.path().join("peer.jsonl");
    let p = peer(
        &format!("udpin:127.0.0.1:{port}"),
        &jsonl,
        6.0,
        &[
            "--attitude",
            "0.1,-0.05,1.0",
            "--baro-amsl",
            "123.5",
            "--unix-us",
            "1704067200000000",
            "--profile",
            judge,
        ],
    );
    let bridge = start_bridge(&cfg);
    let mut src = FixSource::new(&instance);
    // Subscribe to the autopilot state the bridge republishes.
    let names = ServiceNames::new(&instance);
    let db = Database::open(&fixture().dir.join("db")).expect("db");
    std::thread::sleep(Duration::from_millis(500));
    let sub = fixed_service::<AutopilotMsg>(&src.node, &names.autopilot, &Attrs::of_database(&db))
        .expect("autopilot service")
        .subscriber_builder()
        .create()
        .expect("autopilot subscriber");
    let start = Instant::now();
    fly(&mut src, 3.0, start, 1.0);
    // A fix 50 m off the track.
    let t = start.elapsed().as_secs_f64() - 0.25;
    src.send([8.0 * t, 53.0, 80.0], Duration::from_millis(250), 1.0, 0.0);
    std::thread::sleep(Duration::from_millis(250));
    fly(&mut src, 4.5, start, 1.0);
    let mut aps = Vec::new();
    while let Ok(Some(s)) = sub.receive() {
        aps.push(*s);
    }
    let (ok, log) = stop(bridge);
    assert!(ok, "bridge did not stop cleanly:\n{log}");
    let o = p.wait_with_output().expect("peer");
    assert!(
        o.status.success(),
        "peer: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    let out = tmp.path().join("out");
    let report: Value = serde_json::from_slice(&o.stdout).expect("peer report");
    // Every byte the bridge sent parsed as a frame with a good CRC.
    assert_eq!(report["bad_data"], 0, "the peer could not parse: {report}");
    KindRun {
        report,
        msgs: messages(&jsonl),
        rows: filtered(&out),
        sum: summary(&out),
        aps,
        _tmp: tmp,
    }
}

fn out_rows_by_time(rows: &[HashMap<String, String>]) -> HashMap<u64, &HashMap<String, String>> {
    rows.iter()
        .filter(|r| r["kind"] == "out")
        .map(|r| (r["message_time_us"].parse::<u64>().unwrap_or(0), r))
        .collect()
}

fn common_checks(msgs: &[Value], sum: &Value, aps: &[AutopilotMsg]) {
    let hb = of_type(msgs, "HEARTBEAT");
    assert!(hb.len() >= 4, "heartbeats at 1 Hz: {}", hb.len());
    for h in &hb {
        assert_eq!(h["_sys"], 1);
        assert_eq!(h["_comp"], 197);
        assert_eq!(h["_v2"], true, "MAVLink 2");
        assert_eq!(h["type"], 18, "MAV_TYPE_ONBOARD_CONTROLLER");
    }
    // The 50 m fix is gated, the rest fused.
    assert!(sum["gated"].as_u64() >= Some(1), "{sum}");
    assert!(sum["fused"].as_u64() >= Some(10), "{sum}");
    assert!(sum["messages_received"].as_u64() > Some(20), "{sum}");
    // The autopilot state is republished with the peer's values.
    let last = aps.last().expect("autopilot messages on iceoryx2");
    assert!((last.roll_rad - 0.1).abs() < 1e-6 && (last.pitch_rad + 0.05).abs() < 1e-6);
    assert!((last.yaw_rad - 1.0).abs() < 1e-6);
    assert!((last.altitude_amsl_m - 123.5).abs() < 1e-4, "{last:?}");
    assert!(
        last.time_unix_us >= 1_704_067_200_000_000 && last.time_unix_us < 1_704_067_300_000_000
    );
    assert!(last.attitude_ns > 0 && last.system_time_ns > 0);
    assert_eq!(last.link_up, 1);
}

#[test]
fn gps_input_is_decoded_field_by_field_by_pymavlink() {
    let KindRun {
        report,
        msgs,
        rows,
        sum,
        aps,
        ..
    } = run_kind("ardupilot", "gps_input", "ardupilot");
    common_checks(&msgs, &sum, &aps);
    autopilot_takes_everything(&report, &sum);
    let by_time = out_rows_by_time(&rows);
    let gps = of_type(&msgs, "GPS_INPUT");
    assert!(gps.len() >= 30, "GPS_INPUT at 10 Hz: {}", gps.len());
    let mut matched = 0;
    let t_first = gps[0]["_t"].as_f64().unwrap_or(0.0);
    for g in &gps {
        let t = g["time_usec"].as_u64().expect("time_usec");
        // Once the autopilot's SYSTEM_TIME has arrived it is the time base (2024-01-01 plus the
        // run's seconds); before, the system clock.
        if g["_t"].as_f64().unwrap_or(0.0) > t_first + 1.0 {
            assert!(
                (1_704_067_200_000_000..1_704_067_230_000_000).contains(&t),
                "{t}"
            );
        }
        let (week, ms) = gps_week_ms(t);
        assert_eq!(g["time_week"].as_u64(), Some(week));
        assert_eq!(g["time_week_ms"].as_u64(), Some(ms));
        assert_eq!(g["ignore_flags"], 0);
        let Some(r) = by_time.get(&t) else { continue };
        matched += 1;
        let lat = (num(r, "lat") * 1e7).round() as i64;
        let lon = (num(r, "lon") * 1e7).round() as i64;
        assert!(
            (g["lat"].as_i64().expect("lat") - lat).abs() <= 1,
            "{g} {r:?}"
        );
        assert!(
            (g["lon"].as_i64().expect("lon") - lon).abs() <= 1,
            "{g} {r:?}"
        );
        let close = |k: &str, v: f64| {
            let x = g[k].as_f64().unwrap_or(f64::NAN);
            assert!((x - v).abs() <= 2e-3 * v.abs().max(1.0), "{k}: {x} vs {v}");
        };
        close("alt", num(r, "alt"));
        close("horiz_accuracy", num(r, "sigma_h"));
        close("vert_accuracy", num(r, "sigma_v"));
        close("hdop", num(r, "sigma_h") / 3.0);
        close("vn", num(r, "vn"));
        close("ve", num(r, "ve"));
        close("vd", -num(r, "vu"));
        let good = num(r, "sigma_h") <= 50.0;
        assert_eq!(g["fix_type"], if good { 3 } else { 1 });
        assert_eq!(g["satellites_visible"], if good { 10 } else { 0 });
    }
    assert!(
        matched >= 30,
        "GPS_INPUT messages traced to filtered.csv: {matched}"
    );
    // The track stays on the line: the 50 m fix never moved it.
    for r in rows.iter().filter(|r| r["kind"] == "out") {
        assert!((num(r, "n") - 3.0).abs() < 5.0, "{r:?}");
    }
    // Velocity estimated (8 m/s east) by the end.
    let last = rows
        .iter()
        .rev()
        .find(|r| r["kind"] == "out")
        .expect("out row");
    assert!((num(last, "ve") - 8.0).abs() < 1.5, "{last:?}");
    // Output gaps from the peer's receive times.
    let ts: Vec<f64> = gps.iter().filter_map(|g| g["_t"].as_f64()).collect();
    let gap = ts.windows(2).map(|w| w[1] - w[0]).fold(0.0, f64::max);
    assert!(
        gap < 0.2,
        "longest gap between GPS_INPUT messages {gap:.3} s"
    );
}

fn local_frame_checks(msgs: &[Value], rows: &[HashMap<String, String>], kind: &str, usec: &str) {
    let by_time = out_rows_by_time(rows);
    let ms = of_type(msgs, kind);
    assert!(ms.len() >= 30, "{kind} at 10 Hz: {}", ms.len());
    let mut matched = 0;
    let mut scales = Vec::new();
    for m in &ms {
        let Some(r) = m[usec].as_u64().and_then(|t| by_time.get(&t)) else {
            continue;
        };
        matched += 1;
        let close = |k: &str, v: f64| {
            let x = m[k].as_f64().unwrap_or(f64::NAN);
            assert!(
                (x - v).abs() <= 2e-3 * v.abs().max(1.0),
                "{kind}.{k}: {x} vs {v}"
            );
        };
        close("x", num(r, "n"));
        close("y", num(r, "e"));
        close("z", -num(r, "u"));
        let cov_key = if kind == "ODOMETRY" {
            "pose_covariance"
        } else {
            "covariance"
        };
        let c: Vec<f64> = m[cov_key]
            .as_array()
            .expect("covariance")
            .iter()
            .map(|v| v.as_f64().unwrap_or(f64::NAN))
            .collect();
        assert_eq!(c.len(), 21);
        // The filter's covariance times the messages per fix (cov_scale: >= 1, and about
        // rate_hz / the fix rate once fixes flow).
        let k = num(r, "cov_scale");
        assert!((1.0..=50.0).contains(&k), "cov_scale {k}");
        let sh = num(r, "sigma_h");
        assert!(
            (c[0] + c[6] - k * sh * sh).abs() <= 2e-3 * (k * sh * sh).max(1.0),
            "{c:?} {sh} x{k}"
        );
        let sv = num(r, "sigma_v");
        assert!(
            (c[11] - k * sv * sv).abs() <= 2e-3 * (k * sv * sv).max(1.0),
            "{c:?} {sv} x{k}"
        );
        scales.push(k);
        // The attitude: the body attitude of the newest fix (nadir camera, yaw 1 rad).
        if kind != "ODOMETRY" {
            assert!((m["yaw"].as_f64().unwrap_or(9.0) - 1.0).abs() < 1e-3, "{m}");
            assert!(m["roll"].as_f64().unwrap_or(9.0).abs() < 1e-3, "{m}");
        }
    }
    assert!(matched >= 30, "{kind} traced to filtered.csv: {matched}");
    // The fixes of this test come every 0.25 s and the messages at 10 Hz: once fixes flow, each
    // message carries a fix's covariance times about 2.5.
    let last = scales.last().copied().unwrap_or(f64::NAN);
    assert!(
        (2.0..=3.2).contains(&last),
        "cov_scale at the end {last} ({scales:?})"
    );
    // The EKF origin is the database's origin.
    let db = Database::open(&fixture().dir.join("db")).expect("db");
    let o = db.manifest.origin;
    let orig = of_type(msgs, "SET_GPS_GLOBAL_ORIGIN");
    let first = orig.first().expect("SET_GPS_GLOBAL_ORIGIN");
    assert_eq!(
        first["latitude"].as_i64(),
        Some((o.lat_deg * 1e7).round() as i64)
    );
    assert_eq!(
        first["longitude"].as_i64(),
        Some((o.lon_deg * 1e7).round() as i64)
    );
    assert_eq!(
        first["altitude"].as_i64(),
        Some((o.alt_m * 1000.0).round() as i64)
    );
    assert_eq!(first["target_system"], 1);
}

/// The peer, judging as the autopilot, dropped nothing and saw every estimator rule kept, except
/// for the silences the bridge chose (nothing claimed while its filter was unsure, as after the
/// 50 m fix): each of those may stretch one interval past the estimator's limit.
fn autopilot_takes_everything(report: &Value, sum: &Value) {
    assert_eq!(report["drops"], serde_json::json!({}), "{report}");
    let violations: u64 = report["violations"]
        .as_object()
        .map(|m| m.values().filter_map(Value::as_u64).sum())
        .unwrap_or(0);
    let silences = sum["withheld_stretches"]
        .as_u64()
        .expect("withheld_stretches");
    assert!(silences <= 1, "one unsure stretch in this flight: {sum}");
    assert!(violations <= silences, "{report} {sum}");
    // Intervals measured by the peer from the messages' own time fields.
    let iv = &report["intervals"];
    if report["profile"] == "ardupilot" {
        if let Some(min) = iv["ext_nav"]["min_ms"].as_f64() {
            assert!(min >= 20.0, "extNavIntervalMin_ms: {min} ms");
        }
    }
    if report["profile"] == "px4" {
        let max = iv["ext_vision"]["max_ms"].as_f64().expect("px4 intervals");
        assert!(max < 200.0 || silences > 0, "EV_MAX_INTERVAL: {max} ms");
        // ... and by the peer's receive clock: what arrives late is as late as what was sent so.
        let rx = iv["ext_vision"]["max_rx_gap_ms"]
            .as_f64()
            .expect("px4 receive gaps");
        assert!(
            rx < 200.0 || silences > 0,
            "EV_MAX_INTERVAL by the receive clock: {rx:.0} ms"
        );
    }
}

#[test]
fn vision_odometry_and_global_vision_are_decoded_by_pymavlink() {
    for (autopilot, output, kind, usec) in [
        (
            "ardupilot",
            "vision_position",
            "VISION_POSITION_ESTIMATE",
            "usec",
        ),
        ("ardupilot", "odometry", "ODOMETRY", "time_usec"),
        (
            "ardupilot",
            "global_vision",
            "GLOBAL_VISION_POSITION_ESTIMATE",
            "usec",
        ),
        ("px4", "odometry", "ODOMETRY", "time_usec"),
        ("px4", "vision_position", "VISION_POSITION_ESTIMATE", "usec"),
        ("generic", "odometry", "ODOMETRY", "time_usec"),
    ] {
        let KindRun {
            report,
            msgs,
            rows,
            sum,
            aps,
            ..
        } = run_kind(autopilot, output, autopilot);
        common_checks(&msgs, &sum, &aps);
        autopilot_takes_everything(&report, &sum);
        local_frame_checks(&msgs, &rows, kind, usec);
        if kind == "ODOMETRY" {
            let m = of_type(&msgs, kind);
            let last = m.last().expect("odometry");
            assert_eq!(last["estimator_type"], 2, "MAV_ESTIMATOR_TYPE_VISION");
            let v = |k: &str| last[k].as_f64().unwrap_or(f64::NAN);
            if autopilot == "ardupilot" {
                // LOCAL_FRD / BODY_FRD, the velocity (8 m/s east) in the body frame (yaw 1 rad).
                assert_eq!(last["frame_id"], 20, "MAV_FRAME_LOCAL_FRD");
                assert_eq!(last["child_frame_id"], 12, "MAV_FRAME_BODY_FRD");
                assert!((v("vx") - 8.0 * 1f64.sin()).abs() < 1.5, "{last}");
                assert!((v("vy") - 8.0 * 1f64.cos()).abs() < 1.5, "{last}");
            } else {
                assert_eq!(last["frame_id"], 1, "MAV_FRAME_LOCAL_NED");
                assert_eq!(last["child_frame_id"], 1, "MAV_FRAME_LOCAL_NED");
                assert!((v("vy") - 8.0).abs() < 1.5, "{last}");
            }
        }
    }
}

#[test]
fn the_old_bridge_odometry_is_what_ardupilot_drops() {
    // The bridge before the profiles sent ODOMETRY in LOCAL_NED / LOCAL_NED (what `generic` still
    // sends): judged as ArduPilot, every one of them is dropped by handle_odometry.
    let KindRun { report, msgs, .. } = run_kind("generic", "odometry", "ardupilot");
    let n = of_type(&msgs, "ODOMETRY").len() as u64;
    assert!(n >= 30, "{n}");
    let dropped = report["drops"]
        ["ODOMETRY: frame_id/child_frame_id not LOCAL_FRD/BODY_FRD (handle_odometry)"]
        .as_u64();
    assert_eq!(dropped, Some(n), "{report}");
}

#[test]
fn a_config_the_autopilot_would_ignore_is_refused_with_exit_2() {
    let tmp = tempfile::tempdir().expect("tmp");
    for (name, mavlink, why) in [
        (
            "px4gps",
            "endpoint = \"udpout:127.0.0.1:9\"\nautopilot = \"px4\"\noutput = \"gps_input\"\n",
            "mavlink_receiver.cpp",
        ),
        (
            "apfast",
            "endpoint = \"udpout:127.0.0.1:9\"\nautopilot = \"ardupilot\"\noutput = \"odometry\"\nrate_hz = 50.0\n",
            "extNavIntervalMin_ms",
        ),
        (
            "px4slow",
            "endpoint = \"udpout:127.0.0.1:9\"\nautopilot = \"px4\"\noutput = \"odometry\"\nrate_hz = 5.0\n",
            "EV_MAX_INTERVAL",
        ),
    ] {
        let dir = tmp.path().join(name);
        std::fs::create_dir_all(&dir).expect("dir");
        let (cfg, _) = bridge_config(&dir, name, mavlink);
        let o = Command::new(bridge_bin())
            .arg("--config")
            .arg(&cfg)
            .output()
            .expect("run geoloc-mavlink");
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(2), "{name}: {err}");
        assert!(err.contains(why), "{name}: {err}");
    }
}

#[test]
fn the_autopilot_sees_fixes_lost_and_regained() {
    let tmp = tempfile::tempdir().expect("tmp");
    let port = free_port();
    let (cfg, instance) = bridge_config(
        tmp.path(),
        "health",
        &format!("endpoint = \"udpout:127.0.0.1:{port}\"\nattitude_check_deg = 0.0\n"),
    );
    let jsonl = tmp.path().join("peer.jsonl");
    let p = peer(&format!("udpin:127.0.0.1:{port}"), &jsonl, 13.0, &[]);
    let bridge = start_bridge(&cfg);
    let mut src = FixSource::new(&instance);
    std::thread::sleep(Duration::from_millis(1500));
    let start = Instant::now();
    fly(&mut src, 2.5, start, 0.0);
    // The camera pipeline goes silent for 5 s, then fixes flow again.
    std::thread::sleep(Duration::from_secs(5));
    fly(&mut src, 11.0, start, 0.0);
    let _ = p.wait_with_output();
    let (ok, log) = stop(bridge);
    assert!(ok, "{log}");
    let msgs = messages(&jsonl);
    // HEARTBEAT system_status as the autopilot received it, in order, repeats folded.
    let mut states: Vec<i64> = Vec::new();
    for h in of_type(&msgs, "HEARTBEAT") {
        let s = h["system_status"].as_i64().unwrap_or(-1);
        if states.last() != Some(&s) {
            states.push(s);
        }
    }
    // STANDBY (3) before the first fix, ACTIVE (4), CRITICAL (5) while silent, ACTIVE again.
    assert_eq!(states, [3, 4, 5, 4], "{states:?}");
    let texts: Vec<String> = of_type(&msgs, "STATUSTEXT")
        .iter()
        .map(|m| m["text"].as_str().unwrap_or("").to_string())
        .collect();
    for want in [
        "geoloc: started",
        "geoloc: first fix",
        "geoloc: no frames for 3 s",
        "geoloc: fixes back",
    ] {
        assert!(
            texts.iter().any(|t| t.starts_with(want)),
            "{want}: {texts:?}"
        );
    }
    let sum = summary(&tmp.path().join("out"));
    assert_eq!(sum["fix_losses"], 1, "{sum}");
    assert_eq!(sum["health"], "active", "{sum}");
}

#[test]
fn attitude_and_baro_checks_refuse_fixes_the_autopilot_contradicts() {
    let tmp = tempfile::tempdir().expect("tmp");
    let port = free_port();
    let (cfg, instance) = bridge_config(
        tmp.path(),
        "checks",
        &format!("endpoint = \"udpout:127.0.0.1:{port}\"\nattitude_check_deg = 15.0\nbaro_check_m = 20.0\n"),
    );
    let jsonl = tmp.path().join("peer.jsonl");
    let p = peer(
        &format!("udpin:127.0.0.1:{port}"),
        &jsonl,
        5.0,
        &["--attitude", "0,0,0.5", "--baro-amsl", "40.0"],
    );
    let bridge = start_bridge(&cfg);
    let mut src = FixSource::new(&instance);
    std::thread::sleep(Duration::from_millis(1200));
    let start = Instant::now();
    fly(&mut src, 1.5, start, 0.5);
    let t = start.elapsed().as_secs_f64() - 0.25;
    // A fix whose camera is rolled 40 deg from what the autopilot reports, 2.5 m off the track
    // (within the filter's gate, so that only the attitude check keeps it from the autopilot).
    src.send([8.0 * t, 5.5, 80.0], Duration::from_millis(250), 0.5, 40.0);
    std::thread::sleep(Duration::from_millis(250));
    // A fix 60 m above the track (the baro says otherwise).
    let t = start.elapsed().as_secs_f64() - 0.25;
    src.send([8.0 * t, 3.0, 140.0], Duration::from_millis(250), 0.5, 0.0);
    std::thread::sleep(Duration::from_millis(250));
    fly(&mut src, 3.0, start, 0.5);
    let (ok, log) = stop(bridge);
    assert!(ok, "{log}");
    let _ = p.wait_with_output();
    let sum = summary(&tmp.path().join("out"));
    assert_eq!(sum["attitude_refused"], 1, "{sum}");
    assert_eq!(sum["baro_refused"], 1, "{sum}");
    assert!(sum["attitude_checked"].as_u64() >= Some(8), "{sum}");
    assert_eq!(
        sum["gated"], 0,
        "the refused fixes never reached the filter: {sum}"
    );
    let rows = filtered(&tmp.path().join("out"));
    let outcomes: Vec<&str> = rows
        .iter()
        .filter(|r| r["kind"] == "fix")
        .map(|r| r["outcome"].as_str())
        .collect();
    assert!(outcomes.contains(&"attitude_mismatch") && outcomes.contains(&"baro_mismatch"));
    // What the autopilot received: every fix on the track is exactly 3 m north at 80 m, so a
    // refused fix that reached the filter would show in the positions the peer decoded.
    let frame = EnuFrame::new(
        Database::open(&fixture().dir.join("db"))
            .expect("db")
            .manifest
            .origin,
    );
    let received: Vec<[f64; 3]> = of_type(&messages(&jsonl), "GPS_INPUT")
        .iter()
        .filter(|m| m["fix_type"].as_u64().unwrap_or(0) >= 3)
        .filter_map(|m| {
            Some(frame.to_enu(Geodetic {
                lat_deg: m["lat"].as_f64()? * 1e-7,
                lon_deg: m["lon"].as_f64()? * 1e-7,
                alt_m: m["alt"].as_f64()?,
            }))
        })
        .collect();
    assert!(received.len() >= 20, "{} GPS_INPUT fixes", received.len());
    let off_n = received
        .iter()
        .map(|p| (p[1] - 3.0).abs())
        .fold(0.0, f64::max);
    let off_u = received
        .iter()
        .map(|p| (p[2] - 80.0).abs())
        .fold(0.0, f64::max);
    eprintln!(
        "peer: {} fixes, at most {off_n:.2} m off north, {off_u:.2} m off up",
        received.len()
    );
    assert!(
        off_n < 0.3 && off_u < 1.0,
        "a refused fix reached the autopilot: {off_n:.2} m north, {off_u:.2} m up"
    );
}

#[test]
fn a_tcp_link_that_drops_comes_back() {
    let tmp = tempfile::tempdir().expect("tmp");
    let port = free_tcp_port();
    let (cfg, instance) = bridge_config(
        tmp.path(),
        "tcp",
        &format!("endpoint = \"tcpout:127.0.0.1:{port}\"\nattitude_check_deg = 0.0\n"),
    );
    let first = tmp.path().join("first.jsonl");
    let second = tmp.path().join("second.jsonl");
    let p1 = peer(&format!("tcpin:127.0.0.1:{port}"), &first, 3.0, &[]);
    std::thread::sleep(Duration::from_millis(700)); // the peer listens first
    let bridge = start_bridge(&cfg);
    let mut src = FixSource::new(&instance);
    let start = Instant::now();
    fly(&mut src, 3.5, start, 0.0);
    let _ = p1.wait_with_output();
    // The autopilot is gone for a while, then listens again on the same port.
    fly(&mut src, 5.0, start, 0.0);
    let p2 = peer(&format!("tcpin:127.0.0.1:{port}"), &second, 4.0, &[]);
    fly(&mut src, 9.5, start, 0.0);
    let _ = p2.wait_with_output();
    let (ok, log) = stop(bridge);
    assert!(ok, "{log}");
    let (a, b) = (messages(&first), messages(&second));
    assert!(
        of_type(&a, "GPS_INPUT").len() >= 10,
        "first link: {}",
        a.len()
    );
    assert!(
        of_type(&b, "GPS_INPUT").len() >= 10,
        "after reconnecting: {}",
        b.len()
    );
    assert!(!of_type(&b, "HEARTBEAT").is_empty());
    let sum = summary(&tmp.path().join("out"));
    assert!(sum["connects"].as_u64() >= Some(2), "{sum}");
    // Localization went on while the link was down: every fix was fused.
    assert!(sum["fused"].as_u64() >= Some(30), "{sum}");
}

#[test]
fn a_serial_link_carries_the_messages_both_ways() {
    // Two linked pseudo-terminals (socat, installed by the set-up script): the bridge opens one as
    // its serial port (`serial:PATH:BAUD`, as /dev/ttyTHS0 on a Jetson), the peer the other.
    let tmp = tempfile::tempdir().expect("tmp");
    let (ap, br) = (tmp.path().join("ap"), tmp.path().join("bridge"));
    let mut socat = pty_pair(&ap, &br);
    let (cfg, instance) = bridge_config(
        tmp.path(),
        "serial",
        &format!(
            "endpoint = \"serial:{}:921600\"\nattitude_check_deg = 0.0\n",
            br.display()
        ),
    );
    let jsonl = tmp.path().join("peer.jsonl");
    let p = peer(
        ap.to_str().expect("utf8"),
        &jsonl,
        4.0,
        &["--baud", "921600", "--attitude", "0.1,-0.05,1.0"],
    );
    let bridge = start_bridge(&cfg);
    let mut src = FixSource::new(&instance);
    fly(&mut src, 4.0, Instant::now(), 1.0);
    let _ = p.wait_with_output();
    let (ok, log) = stop(bridge);
    let _ = socat.kill();
    let _ = socat.wait();
    assert!(ok, "{log}");
    let msgs = messages(&jsonl);
    assert!(of_type(&msgs, "GPS_INPUT").len() >= 20, "{}", msgs.len());
    assert!(!of_type(&msgs, "HEARTBEAT").is_empty());
    let sum = summary(&tmp.path().join("out"));
    assert!(sum["messages_received"].as_u64() > Some(20), "{sum}");
}

#[test]
fn a_hostile_byte_stream_never_crashes_or_blocks_the_bridge() {
    let tmp = tempfile::tempdir().expect("tmp");
    let port = free_port();
    let (cfg, instance) = bridge_config(
        tmp.path(),
        "hostile",
        &format!("endpoint = \"udpout:127.0.0.1:{port}\"\nattitude_check_deg = 0.0\n"),
    );
    let jsonl = tmp.path().join("peer.jsonl");
    let p = peer(
        &format!("udpin:127.0.0.1:{port}"),
        &jsonl,
        6.0,
        &["--hostile", "--attitude", "0.2,0.1,0.3"],
    );
    let bridge = start_bridge(&cfg);
    let mut src = FixSource::new(&instance);
    let start = Instant::now();
    fly(&mut src, 6.5, start, 0.0);
    let o = p.wait_with_output().expect("peer");
    let report: Value = serde_json::from_slice(&o.stdout).expect("peer counts");
    assert!(report["sent"]["junk"].as_u64() > Some(100), "{report}");
    let (ok, log) = stop(bridge);
    assert!(ok, "the bridge must survive and stop cleanly:\n{log}");
    let msgs = messages(&jsonl);
    let gps = of_type(&msgs, "GPS_INPUT");
    assert!(gps.len() >= 40, "{}", gps.len());
    let ts: Vec<f64> = gps.iter().filter_map(|g| g["_t"].as_f64()).collect();
    let gap = ts.windows(2).map(|w| w[1] - w[0]).fold(0.0, f64::max);
    assert!(gap < 0.25, "never blocked: longest gap {gap:.3} s");
    let sum = summary(&tmp.path().join("out"));
    // The valid messages between the garbage still got through.
    assert!(sum["messages_received"].as_u64() > Some(50), "{sum}");
}

#[test]
fn a_replayed_flight_is_filtered_better_than_the_raw_fixes() {
    let fx = fixture();
    let tmp = tempfile::tempdir().expect("tmp");
    let port = free_port();
    let instance = format!("m{}_flight", std::process::id());
    let text = format!(
        "[pipeline]\ndb = \"{}\"\nsource = \"{}\"\nout = \"out\"\ninstance = \"{instance}\"\nmode = \"realtime\"\nrate_hz = 4.0\ntracking = true\n\n\
         [stages.capture]\n[stages.global-encode]\n[stages.retrieve]\n[stages.local-match]\n[stages.pnp]\n[stages.sink]\n[stages.mavlink]\n\n\
         [mavlink]\nautopilot = \"ardupilot\"\nendpoint = \"udpout:127.0.0.1:{port}\"\n",
        fx.dir.join("db").display(),
        fx.dir.join("flight").display()
    );
    let cfg = tmp.path().join("pipeline.toml");
    std::fs::write(&cfg, text).expect("config");
    let jsonl = tmp.path().join("peer.jsonl");
    let p = peer(
        &format!("udpin:127.0.0.1:{port}"),
        &jsonl,
        40.0,
        &["--quiet"],
    );
    let o = Command::new(geoloc_bin())
        .args(["launch", "--config"])
        .arg(&cfg)
        .output()
        .expect("launch");
    let log = format!(
        "{}{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
    assert!(o.status.success(), "{log}");
    let _ = nix::sys::signal::kill(
        nix::unistd::Pid::from_raw(p.id() as i32),
        nix::sys::signal::Signal::SIGTERM,
    );
    let po = p.wait_with_output().expect("peer");
    let report: Value = serde_json::from_slice(&po.stdout).expect("peer report");
    assert_eq!(report["bad_data"], 0, "the peer could not parse: {report}");
    let out = tmp.path().join("out");
    let sum = summary(&out);
    eprintln!("{log}\n{sum}");
    if let Ok(keep) = std::env::var("GEOLOC_KEEP_FLIGHT") {
        let _ = Command::new("cp")
            .args(["-r"])
            .arg(&out)
            .arg(&keep)
            .status();
        let _ = Command::new("cp")
            .args(["-r"])
            .arg(fx.dir.join("flight"))
            .arg(&keep)
            .status();
        let _ = std::fs::copy(&jsonl, Path::new(&keep).join("peer.jsonl"));
    }
    // The bridge fuses each fix with the covariance the fix claims: filtered.csv's raw_sigma_h of
    // every fix is details.csv's sigma_h_m of its image.
    let details = std::fs::read_to_string(out.join("details.csv")).expect("details.csv");
    let mut dh = details.lines();
    let head: Vec<&str> = dh.next().expect("header").split(',').collect();
    let col = head
        .iter()
        .position(|h| *h == "sigma_h_m")
        .expect("sigma_h_m");
    let claimed: HashMap<String, f64> = dh
        .filter_map(|l| {
            let f: Vec<&str> = l.split(',').collect();
            Some((f[0].to_string(), f.get(col)?.parse().ok()?))
        })
        .collect();
    let images = geoloc_core::queryset::QuerySet::open(&fx.dir.join("flight"))
        .expect("flight")
        .images;
    let mut compared = 0;
    for r in filtered(&out).iter().filter(|r| r["kind"] == "fix") {
        let k: usize = r["image_index"].parse().expect("image_index");
        let name = images[k]
            .file_name()
            .map(|n| n.to_string_lossy().to_string())
            .unwrap_or_default();
        let Some(&sh) = claimed.get(&name) else {
            continue;
        };
        let raw = num(r, "raw_sigma_h");
        assert!(
            (raw - sh).abs() <= 1e-3 + 1e-3 * sh,
            "{name}: fused with sigma_h {raw}, the fix claims {sh}"
        );
        compared += 1;
    }
    assert!(compared >= 40, "fixes traced to details.csv: {compared}");
    // What the autopilot received, judged against the truth here, not by the bridge's summary.
    let msgs = messages(&jsonl);
    let rows = filtered(&out);
    let acc = received_accuracy(&msgs, &rows, &fx.dir.join("flight"));
    eprintln!(
        "received: {} GPS_INPUT; RMS {:.2} m (along {:.2}, mean {:+.2}; cross {:.2}), max {:.2}; \
         newest raw fix held {:.2} m; truth within 1/2/3 claimed sigma {:.0}/{:.0}/{:.0} %; \
         the bridge's summary: filtered {} raw {}",
        acc.n,
        acc.rms,
        acc.along_rms,
        acc.along_mean,
        acc.cross_rms,
        acc.max,
        acc.held_rms,
        acc.within[0] * 100.0,
        acc.within[1] * 100.0,
        acc.within[2] * 100.0,
        sum["filtered_rmse_h_m"],
        sum["raw_rmse_h_m"]
    );
    assert!(acc.n >= 60, "{} GPS_INPUT traced to their moment", acc.n);
    assert!(
        acc.rms < acc.held_rms,
        "the autopilot received {:.2} m RMS; the newest raw fix held was {:.2} m",
        acc.rms,
        acc.held_rms
    );
    // No lag or lead: the along-track error has no bias beyond what a 4 Hz fix's noise leaves.
    assert!(
        acc.along_mean.abs() < 0.5 * acc.along_rms.max(0.2) + 0.3,
        "along-track bias {:+.2} m (RMS {:.2})",
        acc.along_mean,
        acc.along_rms
    );
    // Honest accuracy: the truth within 3 of the claimed horiz_accuracy.
    assert!(
        acc.within[2] >= 0.95,
        "the truth within 3 claimed sigma only {:.1} % of the time",
        acc.within[2] * 100.0
    );
    assert!(sum["evaluated_fixes"].as_u64() >= Some(60), "{sum}");
    // Steady output while fixes arrive at 4 Hz, judged by the peer's own receive clock (not the
    // bridge's): GPS_INPUT at the configured 10 Hz from the first 3D fix to the last, with a
    // margin for a loaded 2-core machine (>= 9 Hz; no gap over ArduPilot's GPS_MAX_DELTA_MS,
    // 245 ms, after which it calls the GPS unhealthy).
    let rx: Vec<f64> = of_type(&msgs, "GPS_INPUT")
        .iter()
        .filter(|m| m["fix_type"].as_u64().unwrap_or(0) >= 3)
        .filter_map(|m| m["_t"].as_f64())
        .collect();
    assert!(rx.len() > 50, "{} GPS_INPUT with a 3D fix", rx.len());
    let span = rx[rx.len() - 1] - rx[0];
    let rate = (rx.len() - 1) as f64 / span.max(1e-9);
    assert!(
        rate >= 9.0,
        "the peer received {rate:.2} Hz over {span:.1} s"
    );
    let gap = rx.windows(2).map(|w| w[1] - w[0]).fold(0.0, f64::max) * 1e3;
    assert!(
        gap <= 245.0,
        "the peer's longest gap {gap:.0} ms (1/rate = 100 ms)"
    );
    eprintln!(
        "peer: {rate:.2} Hz, longest gap {gap:.0} ms; the bridge's own: {} Hz, {} ms",
        sum["output_rate_hz"], sum["max_output_gap_ms"]
    );
    // Every fused frame is traced to the first message that carries it (all but the newest).
    let traces = std::fs::read_to_string(out.join("mavlink.csv")).expect("mavlink.csv");
    let carried = traces
        .lines()
        .skip(1)
        .filter(|l| l.rsplit(',').next().is_some_and(|v| v != "0"))
        .count() as u64;
    let fused = sum["fused"].as_u64().unwrap_or(0);
    assert!(
        carried + 1 >= fused && carried <= fused,
        "{carried} traced of {fused} fused"
    );
    // geoloc profile shows the bridge as its own stage.
    let prof = geoloc(&["profile", out.to_str().expect("utf8")]);
    let text = String::from_utf8_lossy(&prof.stdout);
    assert!(text.contains("capture->mavlink message"), "{text}");
}

/// The capture clock of a real-time source, from filtered.csv's fix rows: the line
/// `t_ns = a + b * image_index` fitted through their capture times, and the farthest fix from it
/// (ns): `(a, b, worst)`.
pub(crate) fn capture_line(rows: &[HashMap<String, String>]) -> (f64, f64, f64) {
    let pts: Vec<(f64, f64)> = rows
        .iter()
        .filter(|r| r["kind"] == "fix")
        .map(|r| (num(r, "image_index"), num(r, "t_ns")))
        .collect();
    let n = pts.len().max(1) as f64;
    let (mx, my) = (
        pts.iter().map(|p| p.0).sum::<f64>() / n,
        pts.iter().map(|p| p.1).sum::<f64>() / n,
    );
    let b = pts.iter().map(|p| (p.0 - mx) * (p.1 - my)).sum::<f64>()
        / pts.iter().map(|p| (p.0 - mx).powi(2)).sum::<f64>();
    let a = my - b * mx;
    let worst = pts
        .iter()
        .map(|p| (p.1 - (a + b * p.0)).abs())
        .fold(0.0, f64::max);
    (a, b, worst)
}

/// The GPS_INPUT an autopilot received, against the truth at each message's moment.
struct Received {
    n: usize,
    rms: f64,
    max: f64,
    along_rms: f64,
    along_mean: f64,
    cross_rms: f64,
    /// The newest raw fix in each message (what an autopilot fed the raw fixes would hold then).
    held_rms: f64,
    /// How often the truth lay within 1, 2, 3 of the message's horiz_accuracy.
    within: [f64; 3],
}

/// Judges the received GPS_INPUT (`msgs`, 3D fixes) against the flight's truth: each message is
/// placed in time by its `time_usec` through the bridge's `out` row of that time (its state time
/// on the capture clock), and the truth at that time interpolated along a line fitted through the
/// fixes' capture times by image index (a real-time source is regular), between the first frame
/// and the last.
fn received_accuracy(msgs: &[Value], rows: &[HashMap<String, String>], flight: &Path) -> Received {
    let frame = EnuFrame::new(
        Database::open(&fixture().dir.join("db"))
            .expect("db")
            .manifest
            .origin,
    );
    let set = geoloc_core::queryset::QuerySet::open(flight).expect("flight");
    let truth: Vec<[f64; 3]> = set
        .images
        .iter()
        .map(|img| {
            let name = img
                .file_name()
                .map(|n| n.to_string_lossy().to_string())
                .unwrap_or_default();
            let t = &set.truth[&name];
            frame.to_enu(Geodetic {
                lat_deg: t.lat,
                lon_deg: t.lon,
                alt_m: t.alt_m,
            })
        })
        .collect();
    let fixes: Vec<&HashMap<String, String>> = rows.iter().filter(|r| r["kind"] == "fix").collect();
    assert!(
        fixes.len() >= 20,
        "{} fixes reached the bridge",
        fixes.len()
    );
    let (a, b, _) = capture_line(rows);
    // Within the frames' span only: after the last frame the bridge predicts on (its claimed
    // accuracy growing) where the truth is not known.
    let truth_at = |t_ns: f64| -> Option<([f64; 2], [f64; 2])> {
        let u = (t_ns - a) / b;
        if !(0.0..=(truth.len() - 1) as f64).contains(&u) {
            return None;
        }
        let k = (u.floor() as usize).min(truth.len().saturating_sub(2));
        let w = u - k as f64;
        let (p, q) = (truth[k], truth[k + 1]);
        let d = [q[0] - p[0], q[1] - p[1]];
        let len = d[0].hypot(d[1]).max(1e-9);
        Some(([p[0] + w * d[0], p[1] + w * d[1]], [d[0] / len, d[1] / len]))
    };
    let raw_of: HashMap<u64, [f64; 2]> = fixes
        .iter()
        .filter(|r| num(r, "raw_e").is_finite())
        .map(|r| {
            (
                num(r, "sequence") as u64,
                [num(r, "raw_e"), num(r, "raw_n")],
            )
        })
        .collect();
    let by_time = out_rows_by_time(rows);
    let (mut err, mut along, mut cross, mut held) = (vec![], vec![], vec![], vec![]);
    let mut within = [0usize; 3];
    for m in of_type(msgs, "GPS_INPUT") {
        if m["fix_type"].as_u64().unwrap_or(0) < 3 {
            continue;
        }
        let Some(row) = m["time_usec"].as_u64().and_then(|t| by_time.get(&t)) else {
            continue;
        };
        let (Some(lat), Some(lon), Some(acc)) = (
            m["lat"].as_f64(),
            m["lon"].as_f64(),
            m["horiz_accuracy"].as_f64(),
        ) else {
            continue;
        };
        let p = frame.to_enu(Geodetic {
            lat_deg: lat * 1e-7,
            lon_deg: lon * 1e-7,
            alt_m: 0.0,
        });
        let Some((tp, dir)) = truth_at(num(row, "t_ns")) else {
            continue;
        };
        let e = [p[0] - tp[0], p[1] - tp[1]];
        let r = e[0].hypot(e[1]);
        err.push(r);
        along.push(e[0] * dir[0] + e[1] * dir[1]);
        cross.push(e[1] * dir[0] - e[0] * dir[1]);
        for (k, w) in within.iter_mut().enumerate() {
            if r <= (k + 1) as f64 * acc {
                *w += 1;
            }
        }
        if let Some(h) = raw_of.get(&(num(row, "sequence") as u64)) {
            held.push((h[0] - tp[0]).hypot(h[1] - tp[1]));
        }
    }
    let rms = |v: &[f64]| (v.iter().map(|x| x * x).sum::<f64>() / v.len().max(1) as f64).sqrt();
    let n = err.len();
    Received {
        n,
        rms: rms(&err),
        max: err.iter().copied().fold(0.0, f64::max),
        along_rms: rms(&along),
        along_mean: along.iter().sum::<f64>() / n.max(1) as f64,
        cross_rms: rms(&cross),
        held_rms: rms(&held),
        within: within.map(|w| w as f64 / n.max(1) as f64),
    }
}

/// Runs the bridge as a GPS receiver (`output` nmea or ubx) on one end of a pty pair, the decoder
/// (`tests/gnss_peer.py`: pynmea2, pyubx2) on the other; returns the decoded lines, the decoder's
/// counts and filtered.csv.
fn run_gnss(output: &str) -> (Vec<Value>, Value, Vec<HashMap<String, String>>, Value) {
    let _ = fixture(); // built before the decoder's clock starts
    let tmp = tempfile::tempdir().expect("tmp");
    let (fc, br) = (tmp.path().join("fc"), tmp.path().join("gps"));
    let mut socat = pty_pair(&fc, &br);
    let jsonl = tmp.path().join("gnss.jsonl");
    let decoder = Command::new(python())
        .arg(repo_root().join("tests/gnss_peer.py"))
        .arg("--device")
        .arg(&fc)
        .args(["--baud", "115200", "--seconds", "7", "--out"])
        .arg(&jsonl)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("gnss decoder");
    std::thread::sleep(Duration::from_millis(800)); // the decoder opens its end first
    let (cfg, instance) = bridge_config(
        tmp.path(),
        output,
        &format!(
            "autopilot = \"generic\"\nendpoint = \"serial:{}:115200\"\noutput = \"{output}\"\nrate_hz = 5.0\nattitude_check_deg = 0.0\n",
            br.display()
        ),
    );
    let bridge = start_bridge(&cfg);
    let mut src = FixSource::new(&instance);
    // No fix for the first 1.5 s, then a straight track.
    std::thread::sleep(Duration::from_millis(1500));
    fly(&mut src, 4.0, Instant::now(), 0.0);
    let o = decoder.wait_with_output().expect("decoder");
    let (ok, log) = stop(bridge);
    let _ = socat.kill();
    let _ = socat.wait();
    assert!(ok, "{log}");
    assert!(
        o.status.success(),
        "decoder: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    let counts: Value = serde_json::from_slice(&o.stdout).expect("decoder counts");
    let out = tmp.path().join("out");
    (messages(&jsonl), counts, filtered(&out), summary(&out))
}

/// filtered.csv's output rows by their message time in 10 ms (the NMEA time's resolution).
fn out_rows_by_centisecond(
    rows: &[HashMap<String, String>],
) -> HashMap<u64, &HashMap<String, String>> {
    rows.iter()
        .filter(|r| r["kind"] == "out")
        .filter_map(|r| Some((r["message_time_us"].parse::<u64>().ok()? / 10_000, r)))
        .collect()
}

#[test]
fn nmea_gps_emulation_is_decoded_by_pynmea2_and_traced_to_filtered_csv() {
    let (lines, counts, rows, sum) = run_gnss("nmea");
    assert_eq!(counts["errors"], 0, "{counts}");
    let by_cs = out_rows_by_centisecond(&rows);
    let of = |k: &str| -> Vec<&Value> { lines.iter().filter(|l| l["kind"] == k).collect() };
    let gga = of("GGA");
    assert!(gga.len() >= 20, "GGA at 5 Hz: {} {counts} {sum}", gga.len());
    // Honest "no fix" before the first fix: quality 0, no position.
    let first = gga.first().expect("gga");
    assert_eq!(first["gps_qual"], 0, "{first}");
    assert!(first["latitude"].as_f64().unwrap_or(0.0) == 0.0, "{first}");
    assert!(of("RMC").iter().any(|r| r["status"] == "V"));
    // Every sentence with a fix traced to the output row of the same time.
    let unix_cs = |raw: &str| -> Option<u64> {
        // hhmmss.ss of today (UTC) against the rows' times: match on the time of day.
        let f: Vec<&str> = raw.split(',').collect();
        let t = f.get(1)?;
        let (h, m, s): (u64, u64, f64) = (
            t[0..2].parse().ok()?,
            t[2..4].parse().ok()?,
            t[4..].parse().ok()?,
        );
        Some(h * 360_000 + m * 6_000 + (s * 100.0).round() as u64)
    };
    let day_cs = 86_400 * 100;
    let rows_by_tod: HashMap<u64, &HashMap<String, String>> =
        by_cs.iter().map(|(k, v)| (k % day_cs, *v)).collect();
    let mut matched = 0;
    for g in gga.iter().filter(|g| g["gps_qual"] == 1) {
        let Some(r) = unix_cs(g["raw"].as_str().unwrap_or("")).and_then(|c| rows_by_tod.get(&c))
        else {
            continue;
        };
        matched += 1;
        let close = |x: &Value, v: f64, tol: f64, what: &str| {
            // pynmea2 gives some fields as numbers, others as the sentence's text.
            let x = x
                .as_f64()
                .or_else(|| x.as_str().and_then(|s| s.parse().ok()))
                .unwrap_or(f64::NAN);
            assert!((x - v).abs() <= tol, "{what}: {x} vs {v} ({g})");
        };
        close(&g["latitude"], num(r, "lat"), 2e-7, "lat");
        close(&g["longitude"], num(r, "lon"), 2e-7, "lon");
        close(&g["altitude"], num(r, "alt"), 0.01, "alt");
        close(&g["horizontal_dil"], num(r, "sigma_h") / 3.0, 0.006, "hdop");
        assert_eq!(g["num_sats"], "10");
    }
    assert!(matched >= 15, "GGA traced to filtered.csv: {matched}");
    // GST carries the covariance: the two axes' sigmas make sigma_h.
    let mut gst_matched = 0;
    for s in of("GST") {
        let Some(r) = unix_cs(s["raw"].as_str().unwrap_or("")).and_then(|c| rows_by_tod.get(&c))
        else {
            continue;
        };
        gst_matched += 1;
        let (a, b) = (
            s["std_dev_latitude"].as_f64().unwrap_or(f64::NAN),
            s["std_dev_longitude"].as_f64().unwrap_or(f64::NAN),
        );
        assert!((a.hypot(b) - num(r, "sigma_h")).abs() < 0.02, "{s} {r:?}");
        assert!((s["std_dev_altitude"].as_f64().unwrap_or(0.0) - num(r, "sigma_v")).abs() < 0.01);
    }
    assert!(gst_matched >= 15, "{gst_matched}");
    // RMC and VTG: 8 m/s east by the end.
    let last_rmc = of("RMC")
        .into_iter()
        .rev()
        .find(|r| r["status"] == "A")
        .expect("rmc fix");
    let kn = last_rmc["spd_over_grnd"].as_f64().unwrap_or(0.0);
    assert!((kn - 8.0 * 1.943_84).abs() < 3.0, "{last_rmc}");
    let crs = last_rmc["true_course"].as_f64().unwrap_or(0.0);
    assert!((crs - 90.0).abs() < 10.0, "{last_rmc}");
    let gsa = of("GSA");
    assert!(
        gsa.iter().any(|s| s["mode_fix_type"] == "3")
            && gsa.iter().any(|s| s["mode_fix_type"] == "1")
    );
    assert!(!of("VTG").is_empty());
    assert!(sum["gnss_bytes_written"].as_u64() > Some(5000), "{sum}");
}

#[test]
fn ubx_gps_emulation_is_decoded_by_pyubx2_and_traced_to_filtered_csv() {
    let (lines, counts, rows, sum) = run_gnss("ubx");
    assert_eq!(counts["errors"], 0, "{counts}");
    let pvt: Vec<&Value> = lines
        .iter()
        .filter(|l| l["kind"] == "UBX-NAV-PVT")
        .collect();
    assert!(pvt.len() >= 20, "NAV-PVT at 5 Hz: {}", pvt.len());
    assert_eq!(pvt[0]["fixType"], 0, "no fix before the first: {}", pvt[0]);
    assert_eq!(pvt[0]["gnssFixOk"], 0);
    // Matched on iTOW (GPS time of week, ms) against the rows' message times.
    let by_itow: HashMap<u64, &HashMap<String, String>> = rows
        .iter()
        .filter(|r| r["kind"] == "out")
        .filter_map(|r| {
            let us = r["message_time_us"].parse::<u64>().ok()?;
            Some((gps_week_ms(us).1, r))
        })
        .collect();
    let mut matched = 0;
    for p in pvt.iter().filter(|p| p["fixType"] == 3) {
        let Some(r) = p["iTOW"].as_u64().and_then(|t| by_itow.get(&t)) else {
            continue;
        };
        matched += 1;
        assert_eq!(p["gnssFixOk"], 1);
        assert_eq!(p["numSV"], 10);
        let close = |k: &str, v: f64, tol: f64| {
            let x = p[k].as_f64().unwrap_or(f64::NAN);
            assert!((x - v).abs() <= tol, "{k}: {x} vs {v} ({p})");
        };
        // pyubx2 scales lat/lon to degrees and reports the rest in the message's units.
        close("lat", num(r, "lat"), 2e-7);
        close("lon", num(r, "lon"), 2e-7);
        close("hMSL", num(r, "alt") * 1000.0, 1.0);
        close("hAcc", num(r, "sigma_h") * 1000.0, 1.0);
        close("vAcc", num(r, "sigma_v") * 1000.0, 1.0);
        close("velN", num(r, "vn") * 1000.0, 1.0);
        close("velE", num(r, "ve") * 1000.0, 1.0);
        close("velD", -num(r, "vu") * 1000.0, 1.0);
    }
    assert!(matched >= 15, "NAV-PVT traced to filtered.csv: {matched}");
    assert!(sum["gnss_bytes_written"].as_u64() > Some(2000), "{sum}");
}

#[test]
fn the_gnss_alarm_fires_on_a_dragged_track_stays_silent_on_a_true_one_and_sees_jamming() {
    let tmp = tempfile::tempdir().expect("tmp");
    let port = free_port();
    let (cfg, instance) = bridge_config(
        tmp.path(),
        "spoof",
        &format!("endpoint = \"udpout:127.0.0.1:{port}\"\nattitude_check_deg = 0.0\n"),
    );
    let frame = EnuFrame::new(
        Database::open(&fixture().dir.join("db"))
            .expect("db")
            .manifest
            .origin,
    );
    // The receiver's track, in wall-clock time from 3 s ahead: the truth (8 m/s east) with
    // 0.7 m of noise for 6 s, then dragged east at 4 m/s for 7 s, then no fix (jammed) for 3 s.
    let unix_now = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .expect("clock")
        .as_secs_f64();
    let t0 = unix_now + 3.0;
    let mut csv = String::from("unix_s,lat,lon,alt,fix_type,h_acc_m\n");
    let mut rng = 0x2545_f491_4f6c_dd1du64;
    let mut noise = || {
        rng ^= rng << 13;
        rng ^= rng >> 7;
        rng ^= rng << 17;
        (rng % 2001) as f64 / 1000.0 - 1.0
    };
    for k in 0..80 {
        let tau = k as f64 * 0.2;
        let drag = if tau >= 6.0 { 4.0 * (tau - 6.0) } else { 0.0 };
        let g = frame.to_geodetic([8.0 * tau + drag + 0.7 * noise(), 3.0 + 0.7 * noise(), 80.0]);
        let fix = if tau >= 13.0 { 0 } else { 3 };
        csv += &format!(
            "{:.3},{:.9},{:.9},{:.3},{fix},1.5\n",
            t0 + tau,
            g.lat_deg,
            g.lon_deg,
            g.alt_m
        );
    }
    let gnss_csv = tmp.path().join("gnss_in.csv");
    std::fs::write(&gnss_csv, csv).expect("gnss csv");
    let jsonl = tmp.path().join("peer.jsonl");
    let p = peer(
        &format!("udpin:127.0.0.1:{port}"),
        &jsonl,
        20.0,
        &["--gnss-csv", gnss_csv.to_str().expect("utf8")],
    );
    let bridge = start_bridge(&cfg);
    let mut src = FixSource::new(&instance);
    let wait = t0
        - std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .expect("clock")
            .as_secs_f64();
    std::thread::sleep(Duration::from_secs_f64(wait.max(0.0)));
    let start = Instant::now();
    fly(&mut src, 17.0, start, 0.0);
    let _ = p.wait_with_output();
    let (ok, log) = stop(bridge);
    assert!(ok, "{log}");
    // gnss.csv: the state of every compared sample, by its time from t0.
    let out = tmp.path().join("out");
    let text = std::fs::read_to_string(out.join("gnss.csv")).expect("gnss.csv");
    let mono_t0 = now_ns() as f64 * 1e-9 - start.elapsed().as_secs_f64();
    let rows: Vec<(f64, String)> = text
        .lines()
        .skip(1)
        .filter_map(|l| {
            let f: Vec<&str> = l.split(',').collect();
            Some((
                f[0].parse::<f64>().ok()? * 1e-9 - mono_t0,
                f.get(6)?.to_string(),
            ))
        })
        .collect();
    assert!(rows.len() >= 40, "{}", rows.len());
    let truthful: Vec<&(f64, String)> = rows.iter().filter(|r| r.0 < 6.0).collect();
    assert!(truthful.len() >= 20, "{}", truthful.len());
    assert!(
        truthful.iter().all(|r| r.1 == "agrees"),
        "false alarm on the truthful part: {truthful:?}"
    );
    let alarm = rows
        .iter()
        .find(|r| r.1 == "spoofing_alarm")
        .expect("alarm on the dragged track");
    assert!(alarm.0 > 6.0 && alarm.0 < 13.0, "{alarm:?}");
    let sum = summary(&out);
    assert_eq!(sum["gnss"]["alarms"], 1, "{sum}");
    assert_eq!(sum["gnss"]["losses"], 1, "{sum}");
    assert_eq!(sum["gnss"]["state"], "lost", "{sum}");
    let texts: Vec<String> = of_type(&messages(&jsonl), "STATUSTEXT")
        .iter()
        .map(|m| m["text"].as_str().unwrap_or("").to_string())
        .collect();
    assert!(texts.iter().any(|t| t.contains("spoofed?")), "{texts:?}");
    assert!(texts.iter().any(|t| t.contains("GNSS lost")), "{texts:?}");
}
