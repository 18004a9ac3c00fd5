//! PX4's own estimator flies on our fixes: the pipeline runs a simulated flight in real time, the
//! bridge sends what PX4 reads (ODOMETRY over UDP; UBX NAV-PVT on a serial line), the harness
//! (`tests/ekf2`: PX4-ECL's EKF2 compiled from `../shared/autopilot`) receives it as PX4 does and
//! replays it into EKF2 beside IMU, baro and magnetometer simulated from the flight's truth, and the
//! test judges EKF2's own state: when it starts fusing, that it keeps fusing, its innovation test
//! ratios, its error and its lag against the truth, and its variance through an outage. Each break
//! of the judgement (sigmas claimed 5x too small, samples dated 300 ms wrong, north and east
//! swapped, ArduPilot's frames sent to PX4) is replayed from the same flight and must be caught.

use std::collections::HashMap;
use std::net::UdpSocket;
use std::path::Path;
use std::process::Command;

use geoloc_core::camera::Pose;
use geoloc_core::db::Database;
use geoloc_core::geodesy::{EnuFrame, Geodetic};
use geoloc_ekf2::px4::{self, EvRules, Inbox, PoseFrame, Receiver};
use geoloc_ekf2::replay::{self, Inputs, Run, Summary};
use geoloc_ekf2::sensors::{self, Noise, Trajectory, TruthPoint};
use geoloc_ekf2::{flag, mask};
use geoloc_tests::*;
use nalgebra::{Matrix3, Rotation3, UnitQuaternion, Vector3};

use crate::mavlink::{capture_line, filtered, fixture, num, pty_pair};

/// The flight's replay rate (80 frames: 32 s at ~4.4 m/s) and the camera mount the bridge is told.
const RATE_HZ: f64 = 2.5;
const MOUNT_PITCH_DEG: f64 = 45.0;
/// The estimator starts this long before the first frame (tilt and yaw alignment).
const LEAD_US: u64 = 5_000_000;
/// The outage: no samples for 10 s, from 10 s after the first (vision) or 20 s (GPS, whose fusion
/// starts after 10 s of passing checks); fusion may be lost, and reset once, until `RECOVERY_US`
/// after it (GPS: ECL restarts GPS fusion after its checks pass again).
const OUTAGE_START_US: [u64; 2] = [10_000_000, 20_000_000];
const OUTAGE_US: u64 = 10_000_000;
const RECOVERY_US: [u64; 2] = [3_000_000, 8_000_000];
/// `EKF2_REQ_SACC` for the UBX emulation (launch/README.md; PX4's default is 0.5 m/s).
const PX4_UBX_REQ_SACC: f32 = 5.0;
/// The most the estimator's track may lead or lag the truth (s): a timing error shows here first.
const MAX_LAG_S: f64 = 0.15;

/// ENU <-> NED.
fn enu_ned() -> Matrix3<f64> {
    Matrix3::new(0.0, 1.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, -1.0)
}

/// Camera axes in the body frame (FRD) for a camera pitched `pitch_deg` below the nose, image top
/// toward the nose at nadir (the `[mavlink] camera_pitch_deg` convention), written here from its
/// definition rather than taken from the bridge.
fn body_from_camera(pitch_deg: f64) -> Matrix3<f64> {
    let (s, c) = pitch_deg.to_radians().sin_cos();
    // Columns: camera x (right) = body y; camera y (image down) and z (optical axis) in the
    // body's x-z plane.
    Matrix3::new(0.0, -s, c, 1.0, 0.0, 0.0, 0.0, c, s)
}

/// One pipeline run into the harness, and the truth to judge it by.
struct Flight {
    inbox: Inbox,
    rows: Vec<HashMap<String, String>>,
    truth: Vec<TruthPoint>,
    traj: Trajectory,
    origin: Geodetic,
    /// Our raw fixes against the truth of their frames: (RMS, max) horizontal, m.
    raw: (f64, f64),
    /// Each raw fix from its arrival at the bridge (mavlink.csv) on: (arrival us, north, east),
    /// what an autopilot fed the raw fixes would know at each moment.
    raw_held: Vec<(u64, f64, f64)>,
    /// The bridge's own filtered track (its outgoing rows) against the truth: (RMS, max).
    bridge: (f64, f64),
    log: String,
}

/// Runs the fixture's flight through the pipeline with `[mavlink]` = `mavlink`, `receiver`
/// listening on the endpoint from before the launch; `keep` (a serial line) is stopped after it.
fn fly(
    name: &str,
    source: &Path,
    mavlink: &str,
    receiver: Receiver,
    keep: Vec<std::process::Child>,
) -> Flight {
    let fx = fixture();
    let rate = RATE_HZ;
    let tmp = tempfile::tempdir().expect("tmp");
    let instance = format!("e{}_{name}", std::process::id());
    let text = format!(
        "[pipeline]\ndb = \"{}\"\nsource = \"{}\"\nout = \"out\"\ninstance = \"{instance}\"\nmode = \"realtime\"\nrate_hz = {rate}\ntracking = true\n\n\
         [stages.capture]\n[stages.global-encode]\n[stages.retrieve]\n[stages.local-match]\n[stages.pnp]\n[stages.sink]\n[stages.mavlink]\n\n\
         [mavlink]\ncamera_pitch_deg = {MOUNT_PITCH_DEG}\nattitude_check_deg = 0.0\n{mavlink}\n",
        fx.dir.join("db").display(),
        source.display()
    );
    let cfg = tmp.path().join("pipeline.toml");
    std::fs::write(&cfg, text).expect("config");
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
    std::thread::sleep(std::time::Duration::from_millis(300));
    // A serial line's reader ends when its line closes.
    for mut k in keep {
        let _ = k.kill();
        let _ = k.wait();
    }
    let inbox = receiver.finish();
    let out = tmp.path().join("out");
    let rows = filtered(&out);

    // The truth, dated by the capture times the pipeline gave its frames (a line through the
    // fixes' capture times by image index; a real-time source is regular).
    let db = Database::open(&fx.dir.join("db")).expect("db");
    let origin = db.manifest.origin;
    let frame = EnuFrame::new(origin);
    let set = geoloc_core::queryset::QuerySet::open(source).expect("flight");
    let n_fixes = rows.iter().filter(|r| r["kind"] == "fix").count();
    assert!(n_fixes >= 40, "{n_fixes} fixes reached the bridge\n{log}");
    // In microseconds, EKF2's clock.
    let (a, b, worst) = capture_line(&rows);
    let (a, b, worst) = (a * 1e-3, b * 1e-3, worst * 1e-3);
    assert!(
        (b * 1e-6 * rate - 1.0).abs() < 0.02 && worst < 50_000.0,
        "capture times are not a {rate} Hz clock: {b:.0} us per frame, {worst:.0} us off"
    );
    let mount = body_from_camera(MOUNT_PITCH_DEG);
    let truth: Vec<TruthPoint> = set
        .images
        .iter()
        .enumerate()
        .map(|(k, img)| {
            let name = img
                .file_name()
                .map(|n| n.to_string_lossy().to_string())
                .unwrap_or_default();
            let t = &set.truth[&name];
            let enu = frame.to_enu(Geodetic {
                lat_deg: t.lat,
                lon_deg: t.lon,
                alt_m: t.alt_m,
            });
            let pose = Pose {
                position: enu,
                heading_deg: t.heading_deg.expect("heading"),
                tilt_deg: t.tilt_deg.expect("tilt"),
                roll_deg: t.roll_deg.expect("roll"),
            };
            let r_nb = enu_ned() * pose.r_world_from_cam() * mount.transpose();
            TruthPoint {
                t_us: (a + b * k as f64) as u64,
                pos_ned: [enu[1], enu[0], -enu[2]],
                q_nb: UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(r_nb)),
            }
        })
        .collect();
    let traj = Trajectory::new(&truth).expect("trajectory");
    let err_of =
        |kind: &str, e: &str, n: &str, at: &dyn Fn(&HashMap<String, String>) -> Vector3<f64>| {
            let errs: Vec<f64> = rows
                .iter()
                .filter(|r| r["kind"] == kind && num(r, e).is_finite())
                .map(|r| {
                    let p = at(r);
                    ((num(r, n) - p.x).powi(2) + (num(r, e) - p.y).powi(2)).sqrt()
                })
                .collect();
            assert!(
                errs.len() >= 20,
                "{} {kind} rows with a position",
                errs.len()
            );
            (
                (errs.iter().map(|x| x * x).sum::<f64>() / errs.len() as f64).sqrt(),
                errs.iter().copied().fold(0.0, f64::max),
            )
        };
    let raw = err_of("fix", "raw_e", "raw_n", &|r| {
        let k = num(r, "image_index") as usize;
        Vector3::from(truth[k.min(truth.len() - 1)].pos_ned)
    });
    let bridge = err_of("out", "e", "n", &|r| {
        traj.at((num(r, "t_ns") * 1e-3) as u64).pos
    });
    let arrivals: HashMap<u64, u64> = std::fs::read_to_string(out.join("mavlink.csv"))
        .expect("mavlink.csv")
        .lines()
        .skip(1)
        .filter_map(|l| {
            let f: Vec<&str> = l.split(',').collect();
            Some((
                f.get(1)?.parse().ok()?,
                f.get(3)?.parse::<u64>().ok()? / 1000,
            ))
        })
        .collect();
    let mut raw_held: Vec<(u64, f64, f64)> = rows
        .iter()
        .filter(|r| r["kind"] == "fix" && num(r, "raw_e").is_finite())
        .filter_map(|r| {
            let at = arrivals.get(&(num(r, "image_index") as u64))?;
            Some((*at, num(r, "raw_n"), num(r, "raw_e")))
        })
        .collect();
    raw_held.sort_by_key(|x| x.0);
    assert!(
        raw_held.len() >= 40,
        "{} fixes traced to their arrival",
        raw_held.len()
    );
    Flight {
        inbox,
        rows,
        truth,
        traj,
        origin,
        raw,
        raw_held,
        bridge,
        log,
    }
}

/// The GPS path's flight: the vehicle hovers at the first frame's pose for this many frames
/// (12 s) before it flies, as a vehicle waits for its GPS: EKF2 fuses GPS only after 10 s of passing
/// checks, and a vehicle that flies unaided that long, turning, has lost its yaw (tried).
const HOVER_FRAMES: usize = 30;

/// Copies the flight at `from` to `to` with its first frame repeated `n` times after itself.
fn hover_first(from: &Path, to: &Path, n: usize) {
    copy_dir(from, to);
    let set = geoloc_core::queryset::QuerySet::open(from).expect("flight");
    let first = &set.images[0];
    let stem = first
        .file_stem()
        .expect("stem")
        .to_string_lossy()
        .to_string();
    let ext = first
        .extension()
        .map(|e| e.to_string_lossy().to_string())
        .unwrap_or_default();
    let name = |k: usize| format!("{stem}_hover{k:03}.{ext}");
    for k in 0..n {
        std::fs::copy(first, to.join("images").join(name(k))).expect("copy frame");
    }
    // truth.csv and attitude.csv: the first frame's row again for each copy.
    for csv in ["truth.csv", "attitude.csv"] {
        let Ok(text) = std::fs::read_to_string(to.join(csv)) else {
            continue;
        };
        let first_name = first
            .file_name()
            .expect("name")
            .to_string_lossy()
            .to_string();
        let row = text
            .lines()
            .find(|l| l.starts_with(&format!("{first_name},")))
            .expect("the first frame's row")
            .to_string();
        let mut out = text.clone();
        if !out.ends_with('\n') {
            out.push('\n');
        }
        for k in 0..n {
            out.push_str(&row.replacen(&first_name, &name(k), 1));
            out.push('\n');
        }
        std::fs::write(to.join(csv), out).expect("write");
    }
}

/// What is done to the received samples before EKF2 sees them (the breaks).
#[derive(Debug, Clone, Copy, PartialEq)]
enum Break {
    None,
    /// Claimed sigmas x 0.2.
    Overconfident,
    /// Each sample dated 300 ms earlier than it arrived.
    Late300ms,
    /// North and east swapped.
    SwapNe,
}

/// One replay's verdict: EKF2's summary, what it showed over the outage, and its lag.
#[derive(Debug)]
struct Verdict {
    summary: Summary,
    lag_s: f64,
    var_at_outage_start: f64,
    var_at_outage_end: f64,
    resumed_after_s: f64,
    /// The raw fixes held from their arrival, against the truth at the moments EKF2's error is
    /// taken: (RMS, max).
    raw_held: (f64, f64),
    /// How often the truth lay within 3 of EKF2's claimed sigmas (at the same moments).
    within_3_sigma: f64,
}

/// The estimator's lag behind the truth (s): the time shift, within +-1 s, that best lines its
/// horizontal track up with the truth's, from 2 s after the first fusion, outside `excused`.
fn lag_s(run: &Run, traj: &Trajectory, flag_bit: u32, excused: (u64, u64)) -> f64 {
    let Some(first) = run
        .snapshots
        .iter()
        .find(|s| s.state.control_status & flag_bit != 0)
    else {
        return f64::NAN;
    };
    let pts: Vec<(u64, [f32; 3])> = run
        .snapshots
        .iter()
        .filter(|s| s.t_us > first.t_us + 2_000_000 && !(s.t_us >= excused.0 && s.t_us < excused.1))
        .filter(|s| s.t_us + 1_000_000 < traj.t1_us)
        .step_by(25)
        .map(|s| (s.t_us, s.state.pos_ned))
        .collect();
    let cost = |d: i64| -> f64 {
        pts.iter()
            .map(|(t, p)| {
                let q = traj.at((*t as i64 - d) as u64).pos;
                (p[0] as f64 - q.x).powi(2) + (p[1] as f64 - q.y).powi(2)
            })
            .sum()
    };
    let best = (-100..=100)
        .map(|k| k * 10_000)
        .min_by(|a, b| cost(*a).total_cmp(&cost(*b)));
    best.map_or(f64::NAN, |d| d as f64 * 1e-6)
}

/// Replays `flight`'s samples (EV or GPS, after `brk`) into EKF2 with an outage and judges it.
fn replay_path(flight: &Flight, gps: bool, brk: Break, ardupilot_frames: bool) -> Verdict {
    let first_rx = if gps {
        flight.inbox.nav_pvt.first().map(|p| p.0)
    } else {
        flight
            .inbox
            .messages
            .iter()
            .find(|m| px4::ev_sample(m, &EvRules::default()).is_some())
            .map(|m| m.rx_us)
    }
    .expect("the harness received no sample");
    let start = first_rx + OUTAGE_START_US[usize::from(gps)];
    let outage = (start, start + OUTAGE_US);
    let in_outage = |t: u64| t >= outage.0 && t < outage.1;
    let shift = |t: u64| {
        if brk == Break::Late300ms {
            t - 300_000
        } else {
            t
        }
    };
    let o = flight.origin;
    let mut inputs = Inputs::default();
    if gps {
        let (lat0, lon0) = (o.lat_deg * 1e7, o.lon_deg * 1e7);
        for (rx, p) in &flight.inbox.nav_pvt {
            let Some(mut g) = px4::gps_sample(*rx, p) else {
                continue;
            };
            if in_outage(*rx) {
                continue;
            }
            g.time_us = shift(g.time_us);
            match brk {
                Break::Overconfident => {
                    g.eph *= 0.2;
                    g.epv *= 0.2;
                    g.sacc *= 0.2;
                }
                Break::SwapNe => {
                    // The offsets from the origin exchanged, as metres.
                    let k = (o.lat_deg.to_radians()).cos();
                    let (dn, de) = (g.lat_e7 as f64 - lat0, (g.lon_e7 as f64 - lon0) * k);
                    g.lat_e7 = (lat0 + de) as i32;
                    g.lon_e7 = (lon0 + dn / k) as i32;
                    g.vel_ned.swap(0, 1);
                }
                _ => {}
            }
            inputs.gps.push(g);
        }
    } else {
        inputs.origin = flight
            .inbox
            .messages
            .iter()
            .find_map(|m| px4::origin(m).map(|(la, lo, al)| (m.rx_us, la, lo, al)));
        for m in &flight.inbox.messages {
            let Some((mut s, frame)) = px4::ev_sample(m, &EvRules::default()) else {
                continue;
            };
            assert_eq!(
                frame == PoseFrame::Frd,
                ardupilot_frames,
                "the bridge sent a pose frame PX4 reads as {frame:?}"
            );
            if in_outage(m.rx_us) {
                continue;
            }
            s.time_us = shift(s.time_us);
            match brk {
                Break::Overconfident => {
                    s.pos_var
                        .iter_mut()
                        .for_each(|v| *v = (*v * 0.04).max(px4::EVP_NOISE_M.powi(2)));
                }
                Break::SwapNe => {
                    s.pos.swap(0, 1);
                    s.vel.swap(0, 1);
                    s.pos_var.swap(0, 1);
                }
                _ => {}
            }
            inputs.ev.push(s);
        }
    }
    let (decl, incl, gauss) = geoloc_ekf2::mag_field(o.lat_deg, o.lon_deg);
    let defaults = replay::default_params().expect("EKF2");
    let mut params = if gps {
        // PX4's EKF2_GPS_* and EKF2_REQ_* defaults (src/modules/ekf2/ekf2_params.c), the link's
        // delay as EKF2_GPS_DELAY (the emulation dates nothing: 0).
        let mut p = replay::px4_gps_params(&defaults, decl, 0.0);
        p.gps_check_mask = 245;
        p.req_hacc = 3.0;
        p.req_vacc = 5.0;
        // ... except EKF2_REQ_SACC: NAV-PVT's sAcc is the bridge filter's 1-sigma speed error
        // (about 3 m/s on this flight), which PX4's default 0.5 m/s refuses forever;
        // launch/README.md tells the integrator to raise it.
        p.req_sacc = PX4_UBX_REQ_SACC;
        p.req_nsats = 6;
        p.req_pdop = 2.5;
        p.gps_pos_innov_gate = 5.0;
        p
    } else {
        // launch/README.md's PX4 set-up: vision horizontal position and velocity
        // (EKF2_EV_CTRL = 5; EKF2_AID_MASK bits 3 and 8 in this EKF2), baro height, EKF2_EV_DELAY
        // 0 (the bridge predicts its state to the moment it sends).
        replay::px4_vision_params(&defaults, true, decl, 0.0)
    };
    if ardupilot_frames {
        // PX4 takes LOCAL_FRD as a frame of unknown heading and rotates it into its own.
        params.fusion_mode |= mask::ROTATE_EV;
    }
    let alt0 = o.alt_m;
    let field = sensors::field_ned(decl as f64, incl as f64, gauss as f64);
    let from = flight.truth[0].t_us - LEAD_US;
    let to = flight.traj.t1_us + 1_000_000;
    let mut run = replay::replay(
        &flight.traj,
        &params,
        &inputs,
        from,
        to,
        alt0,
        field,
        &Noise::default(),
        11,
    )
    .expect("replay");
    if gps {
        // EKF2's local frame starts at the first good GPS position (ECL's origin), not at the
        // database's: its positions are moved into the truth's frame through the origin it reports.
        let frame = EnuFrame::new(o);
        if let Some(s) = run.snapshots.iter().find(|s| s.state.origin_valid != 0) {
            let st = s.state;
            let d = frame.to_enu(Geodetic {
                lat_deg: st.origin_lat,
                lon_deg: st.origin_lon,
                alt_m: st.origin_alt as f64,
            });
            for s in run.snapshots.iter_mut() {
                s.state.pos_ned[0] += d[1] as f32;
                s.state.pos_ned[1] += d[0] as f32;
            }
        }
    }
    let bit = if gps { flag::GPS } else { flag::EV_POS };
    let excused = (outage.0, outage.1 + RECOVERY_US[usize::from(gps)]);
    let summary = replay::summarise(&run, &flight.traj, bit, first_rx, Some(excused));
    let hvar = |s: &replay::Snapshot| (s.state.pos_var[0] + s.state.pos_var[1]) as f64;
    // The variance EKF2 claims while it still navigates on the source: at the outage's start and
    // at its last update with the source's flag set (once it stops, ECL falls back to holding
    // the last position, says so by clearing the flag, and its variance is no longer a claim about
    // where the vehicle is).
    let var_start = run
        .snapshots
        .iter()
        .find(|s| s.t_us >= outage.0)
        .map_or(f64::NAN, hvar);
    let var_end = run
        .snapshots
        .iter()
        .filter(|s| s.t_us >= outage.0 && s.t_us < outage.1)
        .take_while(|s| s.state.control_status & bit != 0)
        .last()
        .map_or(f64::NAN, hvar);
    let resumed = run
        .snapshots
        .iter()
        .find(|s| s.t_us >= outage.1 && s.state.control_status & bit != 0)
        .map_or(f64::INFINITY, |s| (s.t_us - outage.1) as f64 * 1e-6);
    // The baseline at the same moments as EKF2's error (from 2 s after its first fusion, outside
    // the outage and its recovery, at 10 Hz).
    let first_fused = run
        .snapshots
        .iter()
        .find(|s| s.state.control_status & bit != 0)
        .map_or(u64::MAX, |s| s.t_us);
    let mut held = Vec::new();
    let mut within3 = Vec::new();
    let mut next = first_fused.saturating_add(2_000_000);
    for s in &run.snapshots {
        if s.t_us < next || (s.t_us >= excused.0 && s.t_us < excused.1) {
            continue;
        }
        next = s.t_us + 100_000;
        let k = flight.raw_held.partition_point(|x| x.0 <= s.t_us);
        if k == 0 {
            continue;
        }
        let (_, n, e) = flight.raw_held[k - 1];
        let p = flight.traj.at(s.t_us).pos;
        held.push(((n - p.x).powi(2) + (e - p.y).powi(2)).sqrt());
        // EKF2's own claim: the truth within 3 of its sigmas (the larger axis's).
        let q = s.state.pos_ned;
        let err = ((q[0] as f64 - p.x).powi(2) + (q[1] as f64 - p.y).powi(2)).sqrt();
        let sigma = (s.state.pos_var[0].max(s.state.pos_var[1]) as f64).sqrt();
        within3.push(err <= 3.0 * sigma);
    }
    let within_3_sigma =
        within3.iter().filter(|w| **w).count() as f64 / within3.len().max(1) as f64;
    let raw_held = (
        (held.iter().map(|x| x * x).sum::<f64>() / held.len().max(1) as f64).sqrt(),
        held.iter().copied().fold(0.0, f64::max),
    );
    Verdict {
        within_3_sigma,
        raw_held,
        lag_s: lag_s(&run, &flight.traj, bit, excused),
        var_at_outage_start: var_start,
        var_at_outage_end: var_end,
        resumed_after_s: resumed,
        summary,
    }
}

/// `x <= bound`, false when either is NaN (an unmeasured value never passes).
fn at_most(x: f64, bound: f64) -> bool {
    x <= bound
}

/// What is wrong with a verdict (empty: EKF2 flies on the fixes as it should).
/// `recovery_s`: with an outage, how soon fusion must resume after it.
fn judge(
    v: &Verdict,
    first_fusion_within_s: f64,
    recovery_s: Option<f64>,
    min_within_3: f64,
) -> Vec<String> {
    let raw = v.raw_held;
    let s = &v.summary;
    let mut bad = Vec::new();
    if !at_most(s.time_to_first_fusion_s, first_fusion_within_s) {
        bad.push(format!(
            "first fusion after {:.1} s (> {first_fusion_within_s} s)",
            s.time_to_first_fusion_s
        ));
    }
    if s.updates_without_fusion > 0 {
        bad.push(format!(
            "{} updates without fusion after the start",
            s.updates_without_fusion
        ));
    }
    if s.resets_after_start > 0 {
        bad.push(format!(
            "{} position resets outside the outage",
            s.resets_after_start
        ));
    }
    if !at_most(0.95, s.ratio_below_1) {
        bad.push(format!(
            "{:.1} % of test ratios below 1 (p95 {:.2})",
            s.ratio_below_1 * 100.0,
            s.ratio_p95
        ));
    }
    if !at_most(s.rms_h_m, raw.0) {
        bad.push(format!(
            "RMS error {:.2} m above the raw fixes' (held from their arrival) {:.2} m",
            s.rms_h_m, raw.0
        ));
    }
    if !at_most(s.max_h_m, raw.1) {
        bad.push(format!(
            "max error {:.2} m above the raw fixes' (held from their arrival) {:.2} m",
            s.max_h_m, raw.1
        ));
    }
    // EKF2's own claim holds: the truth within 3 of its sigmas (99 % for an honest Gaussian).
    if !at_most(min_within_3, v.within_3_sigma) {
        bad.push(format!(
            "the truth within 3 of EKF2's sigmas only {:.1} % of the time",
            v.within_3_sigma * 100.0
        ));
    }
    if !at_most(v.lag_s.abs(), MAX_LAG_S) {
        bad.push(format!("the track lags the truth by {:.2} s", v.lag_s));
    }
    if let Some(recovery_s) = recovery_s {
        if !at_most(2.0 * v.var_at_outage_start, v.var_at_outage_end) {
            bad.push(format!(
                "horizontal variance {:.2} -> {:.2} m^2 over the outage (did not grow)",
                v.var_at_outage_start, v.var_at_outage_end
            ));
        }
        if !at_most(v.resumed_after_s, recovery_s) {
            bad.push(format!(
                "fusion resumed {:.1} s after the outage (> {recovery_s} s)",
                v.resumed_after_s
            ));
        }
    }
    bad
}

fn ekf2_available() -> bool {
    match replay::default_params() {
        Ok(_) => true,
        Err(e) => {
            missing(&e.to_string());
            false
        }
    }
}

fn report(name: &str, f: &Flight, v: &Verdict) {
    let s = &v.summary;
    eprintln!(
        "{name}: first fusion {:.2} s, {} fusions, ratio<1 {:.1} % (p50 {:.3} p95 {:.3} p99 {:.3} max {:.3}), \
         EKF2 {:.2}/{:.2} m (RMS/max) vs raw held {:.2}/{:.2}, raw at capture {:.2}/{:.2}, bridge sent {:.2}/{:.2}, lag {:.2} s, \
         truth within 3 sigma {:.1} %, var {:.2}->{:.2} m^2 over the outage, resumed {:.1} s after, resets {}, unfused {}",
        s.time_to_first_fusion_s,
        s.fusions,
        s.ratio_below_1 * 100.0,
        s.ratio_p50,
        s.ratio_p95,
        s.ratio_p99,
        s.ratio_max,
        s.rms_h_m,
        s.max_h_m,
        v.raw_held.0,
        v.raw_held.1,
        f.raw.0,
        f.raw.1,
        f.bridge.0,
        f.bridge.1,
        v.lag_s,
        v.within_3_sigma * 100.0,
        v.var_at_outage_start,
        v.var_at_outage_end,
        v.resumed_after_s,
        s.resets_after_start,
        s.updates_without_fusion
    );
}

/// The received stream itself: no damaged frame, and (ODOMETRY) PX4's interval rule from the
/// receive clock.
fn check_stream(f: &Flight, gps: bool) {
    assert_eq!(f.inbox.crc_errors, 0, "MAVLink frames with a bad checksum");
    assert_eq!(
        f.inbox.ubx_checksum_errors, 0,
        "UBX frames with a bad checksum"
    );
    let rx: Vec<u64> = if gps {
        f.inbox.nav_pvt.iter().map(|p| p.0).collect()
    } else {
        f.inbox
            .messages
            .iter()
            .filter(|m| px4::ev_sample(m, &EvRules::default()).is_some())
            .map(|m| m.rx_us)
            .collect()
    };
    assert!(rx.len() > 150, "{} samples received\n{}", rx.len(), f.log);
    let gap = rx.windows(2).map(|w| w[1] - w[0]).max().unwrap_or(0);
    // PX4's EV_MAX_INTERVAL (200 ms) on the vision path; the GPS driver's own timeout on UBX.
    assert!(gap < 200_000, "longest gap between samples {gap} us");
    let fixes = f.rows.iter().filter(|r| r["kind"] == "fix").count();
    eprintln!(
        "{fixes} fixes, {} samples, longest gap {} ms",
        rx.len(),
        gap / 1000
    );
    if gps {
        return;
    }
    // The ODOMETRY attitude is the body attitude of the newest fix (its camera's rotation and the
    // mount): against the truth of that frame, traced through the message's time field.
    let index_of: HashMap<u64, usize> = f
        .rows
        .iter()
        .filter(|r| r["kind"] == "out")
        .filter_map(|r| {
            Some((
                r["message_time_us"].parse().ok()?,
                num(r, "image_index") as usize,
            ))
        })
        .collect();
    let mut errs: Vec<f64> = f
        .inbox
        .messages
        .iter()
        .filter_map(|m| match &m.msg {
            mavlink::dialects::common::MavMessage::ODOMETRY(o) => {
                let k = *index_of.get(&o.time_usec)?;
                let q = o.q.map(f64::from);
                let msg = UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(
                    q[0], q[1], q[2], q[3],
                ));
                Some(msg.angle_to(&f.truth.get(k)?.q_nb).to_degrees())
            }
            _ => None,
        })
        .collect();
    errs.sort_by(f64::total_cmp);
    assert!(
        errs.len() > 150,
        "{} ODOMETRY attitudes traced to their frame",
        errs.len()
    );
    let p95 = errs[errs.len() * 95 / 100];
    eprintln!(
        "ODOMETRY attitude vs the truth of its frame: p50 {:.2} p95 {p95:.2} deg",
        errs[errs.len() / 2]
    );
    assert!(
        p95 < 3.0,
        "ODOMETRY attitude off the truth by {p95:.2} deg (p95)"
    );
}

#[test]
fn px4_ekf2_flies_on_the_bridge_odometry_and_catches_each_break() {
    if !ekf2_available() {
        return;
    }
    let sock = UdpSocket::bind("127.0.0.1:0").expect("udp");
    let port = sock.local_addr().expect("addr").port();
    let rx = Receiver::udp(sock).expect("receiver");
    let f = fly(
        "odom",
        &fixture().dir.join("flight"),
        &format!(
            "autopilot = \"px4\"\noutput = \"odometry\"\nendpoint = \"udpout:127.0.0.1:{port}\""
        ),
        rx,
        vec![],
    );
    check_stream(&f, false);
    let honest = replay_path(&f, false, Break::None, false);
    report("odometry", &f, &honest);
    let bad = judge(&honest, 3.0, Some(3.0), 0.95);
    assert!(bad.is_empty(), "honest fixes: {bad:?}\n{}", f.log);
    for brk in [Break::Overconfident, Break::Late300ms, Break::SwapNe] {
        let v = replay_path(&f, false, brk, false);
        report(&format!("{brk:?}"), &f, &v);
        let bad = judge(&v, 3.0, Some(3.0), 0.95);
        assert!(!bad.is_empty(), "{brk:?} was not caught: {v:?}");
        eprintln!("{brk:?} caught: {bad:?}");
    }
}

#[test]
fn px4_ekf2_flies_on_the_ubx_gps_emulation_and_catches_each_break() {
    if !ekf2_available() {
        return;
    }
    let _ = fixture();
    let dir = tempfile::tempdir().expect("tmp");
    let (fc, br) = (dir.path().join("fc"), dir.path().join("gps"));
    let socat = pty_pair(&fc, &br);
    let port = std::fs::File::open(&fc).expect("pty");
    let rx = Receiver::ubx(port);
    let hover = dir.path().join("hover");
    hover_first(&fixture().dir.join("flight"), &hover, HOVER_FRAMES);
    let f = fly(
        "ubx",
        &hover,
        &format!(
            "autopilot = \"px4\"\noutput = \"ubx\"\nendpoint = \"serial:{}:115200\"",
            br.display()
        ),
        rx,
        vec![socat],
    );
    check_stream(&f, true);
    // EKF2 needs 10 s of passing GPS checks before it fuses (gps_checks.cpp, gps_is_good).
    let honest = replay_path(&f, true, Break::None, false);
    report("ubx", &f, &honest);
    // EKF2 fuses each GPS sample as independent; 10 Hz samples of 2.5 Hz fixes are not (nor are a
    // receiver's), and the bridge does not inflate hAcc for it: each message's own claim is honest
    // (the MAVLink tests: 100 % within 3 sigma, 81 % within 1). So EKF2's integrated claim is judged
    // at >= 90 % here (measured 93.6-100 % on this machine); sigma x0.2 gives 24 %.
    let bad = judge(&honest, 13.0, Some(8.0), 0.90);
    assert!(bad.is_empty(), "honest fixes: {bad:?}\n{}", f.log);
    for brk in [Break::Overconfident, Break::Late300ms, Break::SwapNe] {
        let v = replay_path(&f, true, brk, false);
        report(&format!("ubx {brk:?}"), &f, &v);
        let bad = judge(&v, 13.0, Some(8.0), 0.90);
        assert!(!bad.is_empty(), "{brk:?} was not caught: {v:?}");
        eprintln!("{brk:?} caught: {bad:?}");
    }
}
