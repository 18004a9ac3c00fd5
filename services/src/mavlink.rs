//! The `mavlink` stage: the bridge to an ArduPilot or PX4 flight controller. It follows the sink's
//! `fixes`, checks each fix against the autopilot's attitude and barometric altitude, fuses it in
//! the filter between fixes (`geoloc_core::filter`) at its capture time, and sends the filtered
//! state at a fixed rate as GPS_INPUT, VISION_POSITION_ESTIMATE, ODOMETRY or
//! GLOBAL_VISION_POSITION_ESTIMATE (rust-mavlink, MAVLink 2), with HEARTBEAT at 1 Hz. It reads
//! ATTITUDE, ALTITUDE, GLOBAL_POSITION_INT and SYSTEM_TIME from the autopilot and republishes them
//! on the `autopilot` service. The link is (re)connected by its own thread: a dropped or hostile
//! link never stops or blocks the stage.
//!
//! Outputs in the pipeline's `out` folder: `filtered.csv` (every fix with the filter's decision and
//! its state at the fix's capture time; every outgoing message with its state and the newest frame
//! in it), `mavlink.csv` (per frame: capture, fix arrival and first message that carries it, for
//! `geoloc profile`) and, on shutdown, `mavlink_summary.json` (counters; raw and filtered errors
//! against the source's truth when it has one).

use std::collections::VecDeque;
use std::io::Write;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use geoloc_core::filter::{FilterConfig, FixFilter, Measurement, State};
use geoloc_core::geodesy::{EnuFrame, Geodetic};
use geoloc_ipc_types::{AutopilotMsg, PoseMsg, ServiceNames};
use mavlink::dialects::common::{self as mav, MavMessage};
use mavlink::{MavConnection, MavHeader, MavlinkVersion};
use nalgebra::{Matrix3, Rotation3, UnitQuaternion, Vector3};

use crate::config::MavlinkSection;
use crate::ipc::{event_service, fixed_service, now_ns, FixedOut, IpcError};
use crate::stages::{Ctx, StageError};

type Conn = mavlink::Connection<MavMessage>;

/// The header of `filtered.csv`. `kind` = `fix` (a fix and the filter's state at its capture time)
/// or `out` (a message sent: the state at its time, `sequence` = the newest frame fused into it).
pub const FILTERED_HEADER: &str = "kind,sequence,image_index,t_ns,outcome,d2,raw_e,raw_n,raw_u,raw_sigma_h,e,n,u,ve,vn,vu,sigma_h,sigma_v,lat,lon,alt,message_time_us";

/// Seconds from the UNIX epoch to the GPS epoch (1980-01-06).
const GPS_EPOCH_UNIX_S: u64 = 315_964_800;
/// GPS - UTC leap seconds (unchanged since 2017-01-01; none announced since).
const GPS_LEAP_S: u64 = 18;
/// A HEARTBEAT within this long means the link is up.
const LINK_TIMEOUT: Duration = Duration::from_secs(3);
/// Attitude samples kept to find the one nearest a fix's capture time.
const ATTITUDE_HISTORY: usize = 128;
/// An attitude sample farther than this from a fix's capture time is not used to check it.
const ATTITUDE_MAX_AGE_NS: u64 = 300_000_000;
/// Baro offsets (fix altitude - baro altitude) kept for the median.
const BARO_OFFSETS: usize = 32;
/// 1-sigma attitude credited to a fix's orientation in the covariance fields (rad^2 = this^2).
const ATTITUDE_SIGMA_RAD: f64 = 0.035;

/// The camera-to-body rotation of a mount: optical axis `pitch_deg` below the body's forward
/// axis (90 = nadir, image top toward the nose), then yawed clockwise by `yaw_deg`. Body axes
/// are forward-right-down.
pub fn camera_to_body(pitch_deg: f64, yaw_deg: f64) -> Matrix3<f64> {
    // A forward-looking camera: x right = body y, y down = body z, z forward = body x.
    let fwd = Matrix3::new(0.0, 0.0, 1.0, 1.0, 0.0, 0.0, 0.0, 1.0, 0.0);
    let pitch = Rotation3::from_axis_angle(&Vector3::y_axis(), -pitch_deg.to_radians());
    let yaw = Rotation3::from_axis_angle(&Vector3::z_axis(), yaw_deg.to_radians());
    yaw.matrix() * pitch.matrix() * fwd
}

/// ENU <-> NED (its own inverse).
fn enu_ned() -> Matrix3<f64> {
    Matrix3::new(0.0, 1.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, -1.0)
}

/// A fix's camera-to-ENU rotation from its (w, x, y, z) quaternion.
fn camera_to_enu(q: [f64; 4]) -> UnitQuaternion<f64> {
    UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(q[0], q[1], q[2], q[3]))
}

/// The body attitude (roll, pitch, yaw in rad, NED) of a fix's camera-to-ENU quaternion.
pub fn body_attitude(q_wxyz: [f64; 4], cam_to_body: &Matrix3<f64>) -> (f64, f64, f64) {
    let q = camera_to_enu(q_wxyz);
    let r_nb = enu_ned() * q.to_rotation_matrix().matrix() * cam_to_body.transpose();
    let r = Rotation3::from_matrix_unchecked(r_nb);
    r.euler_angles()
}

/// The optical axis (ENU unit vector) the autopilot's attitude predicts for the mounted camera.
pub fn predicted_axis(roll: f64, pitch: f64, yaw: f64, cam_to_body: &Matrix3<f64>) -> Vector3<f64> {
    let r_nb = Rotation3::from_euler_angles(roll, pitch, yaw);
    let r_nc = r_nb.matrix() * cam_to_body;
    enu_ned() * r_nc.column(2)
}

/// The optical axis (ENU) of a fix.
pub fn fix_axis(q_wxyz: [f64; 4]) -> Vector3<f64> {
    camera_to_enu(q_wxyz) * Vector3::z()
}

/// GPS week and milliseconds of the week of a UNIX time (us).
pub fn gps_week_ms(unix_us: u64) -> (u16, u32) {
    let gps_ms = (unix_us / 1000).saturating_sub(GPS_EPOCH_UNIX_S * 1000) + GPS_LEAP_S * 1000;
    let week_ms = 7 * 24 * 3600 * 1000;
    ((gps_ms / week_ms) as u16, (gps_ms % week_ms) as u32)
}

/// Upper triangle (21 values, row-major) of a 6x6 covariance with a 3x3 position block and an
/// isotropic second block.
fn covariance21(pos: &Matrix3<f64>, second: f64) -> [f32; 21] {
    let mut full = [[0.0f64; 6]; 6];
    for r in 0..3 {
        for c in 0..3 {
            full[r][c] = pos[(r, c)];
        }
        full[r + 3][r + 3] = second;
    }
    let mut out = [0f32; 21];
    let mut k = 0;
    for r in 0..6 {
        for c in r..6 {
            out[k] = full[r][c] as f32;
            k += 1;
        }
    }
    out
}

/// What a message needs besides the filter state.
#[derive(Debug, Clone, Copy)]
pub struct MessageContext {
    /// The state's time as UNIX us (GPS_INPUT) and in the autopilot's time base (local frames).
    pub unix_us: u64,
    pub local_us: u64,
    /// Body attitude of the newest fix (roll, pitch, yaw rad, NED).
    pub attitude: Option<(f64, f64, f64)>,
    /// Filter resets so far (the local-frame messages' reset counter).
    pub resets: u8,
}

/// The fused message of `output` for a state (None: nothing to claim in this mode).
pub fn fused_message(
    cfg: &MavlinkSection,
    frame: &EnuFrame,
    s: &State,
    ctx: &MessageContext,
) -> Option<MavMessage> {
    let good = s.sigma_h_m() <= cfg.max_sigma_h_m;
    let g = frame.to_geodetic(s.position());
    let [e, n, u] = s.position();
    let [ve, vn, vu] = s.velocity();
    let p_ned = enu_ned() * s.p.fixed_view::<3, 3>(0, 0) * enu_ned();
    let (roll, pitch, yaw) = ctx.attitude.unwrap_or((f64::NAN, f64::NAN, f64::NAN));
    let att_var = ATTITUDE_SIGMA_RAD * ATTITUDE_SIGMA_RAD;
    match cfg.output.as_str() {
        "gps_input" => {
            let (week, week_ms) = gps_week_ms(ctx.unix_us);
            Some(MavMessage::GPS_INPUT(mav::GPS_INPUT_DATA {
                time_usec: ctx.unix_us,
                gps_id: 0,
                ignore_flags: mav::GpsInputIgnoreFlags::empty(),
                time_week_ms: week_ms,
                time_week: week,
                fix_type: if good {
                    mav::GpsFixType::GPS_FIX_TYPE_3D_FIX
                } else {
                    mav::GpsFixType::GPS_FIX_TYPE_NO_FIX
                },
                lat: (g.lat_deg * 1e7).round() as i32,
                lon: (g.lon_deg * 1e7).round() as i32,
                alt: g.alt_m as f32,
                hdop: (s.sigma_h_m() / cfg.uere_m) as f32,
                vdop: (s.sigma_v_m() / cfg.uere_m) as f32,
                vn: vn as f32,
                ve: ve as f32,
                vd: -vu as f32,
                speed_accuracy: s.sigma_speed_mps() as f32,
                horiz_accuracy: s.sigma_h_m() as f32,
                vert_accuracy: s.sigma_v_m() as f32,
                satellites_visible: if good { 10 } else { 0 },
                yaw: 0,
            }))
        }
        // The same fields in two messages: local NED about the database origin.
        "vision_position" | "global_vision" if good => {
            macro_rules! local_vision {
                ($variant:ident, $data:ident) => {
                    MavMessage::$variant(mav::$data {
                        usec: ctx.local_us,
                        x: n as f32,
                        y: e as f32,
                        z: -u as f32,
                        roll: roll as f32,
                        pitch: pitch as f32,
                        yaw: yaw as f32,
                        covariance: covariance21(&p_ned, att_var),
                        reset_counter: ctx.resets,
                    })
                };
            }
            Some(if cfg.output == "vision_position" {
                local_vision!(VISION_POSITION_ESTIMATE, VISION_POSITION_ESTIMATE_DATA)
            } else {
                local_vision!(
                    GLOBAL_VISION_POSITION_ESTIMATE,
                    GLOBAL_VISION_POSITION_ESTIMATE_DATA
                )
            })
        }
        "odometry" if good => {
            let q = ctx
                .attitude
                .map(|(r, p, y)| {
                    let q = UnitQuaternion::from_euler_angles(r, p, y);
                    [q.w as f32, q.i as f32, q.j as f32, q.k as f32]
                })
                .unwrap_or([f32::NAN, 0.0, 0.0, 0.0]);
            let v_ned = enu_ned() * s.p.fixed_view::<3, 3>(3, 3) * enu_ned();
            let mut vel_cov = covariance21(&v_ned, f64::NAN);
            // Angular rates are not estimated: NaN on their variances.
            for k in [15, 18, 20] {
                vel_cov[k] = f32::NAN;
            }
            Some(MavMessage::ODOMETRY(mav::ODOMETRY_DATA {
                time_usec: ctx.local_us,
                x: n as f32,
                y: e as f32,
                z: -u as f32,
                q,
                vx: vn as f32,
                vy: ve as f32,
                vz: -vu as f32,
                rollspeed: f32::NAN,
                pitchspeed: f32::NAN,
                yawspeed: f32::NAN,
                pose_covariance: covariance21(&p_ned, att_var),
                velocity_covariance: vel_cov,
                frame_id: mav::MavFrame::MAV_FRAME_LOCAL_NED,
                child_frame_id: mav::MavFrame::MAV_FRAME_LOCAL_NED,
                reset_counter: ctx.resets,
                estimator_type: mav::MavEstimatorType::MAV_ESTIMATOR_TYPE_VISION,
                quality: (100.0 * (1.0 - s.sigma_h_m() / cfg.max_sigma_h_m)).clamp(0.0, 100.0)
                    as i8,
            }))
        }
        _ => None,
    }
}

/// SET_GPS_GLOBAL_ORIGIN at the database origin: the local frames' (0, 0, 0).
#[allow(deprecated)] // ArduPilot and PX4 still take it; MAV_CMD_DO_SET_GLOBAL_ORIGIN is newer.
pub fn origin_message(target_system: u8, origin: Geodetic, unix_us: u64) -> MavMessage {
    MavMessage::SET_GPS_GLOBAL_ORIGIN(mav::SET_GPS_GLOBAL_ORIGIN_DATA {
        latitude: (origin.lat_deg * 1e7).round() as i32,
        longitude: (origin.lon_deg * 1e7).round() as i32,
        altitude: (origin.alt_m * 1000.0).round() as i32,
        target_system,
        time_usec: unix_us,
    })
}

fn heartbeat() -> MavMessage {
    MavMessage::HEARTBEAT(mav::HEARTBEAT_DATA {
        custom_mode: 0,
        mavtype: mav::MavType::MAV_TYPE_ONBOARD_CONTROLLER,
        autopilot: mav::MavAutopilot::MAV_AUTOPILOT_INVALID,
        base_mode: mav::MavModeFlag::empty(),
        system_status: mav::MavState::MAV_STATE_ACTIVE,
        mavlink_version: 3,
    })
}

/// What the link thread learns from the autopilot.
#[derive(Debug, Default)]
struct Shared {
    msg: AutopilotMsg,
    /// (monotonic ns at receipt, roll, pitch, yaw).
    attitudes: VecDeque<(u64, f64, f64, f64)>,
    last_heartbeat: Option<Instant>,
    connects: u64,
    link_errors: u64,
    last_error: String,
}

/// Messages waiting for the link thread (a few ticks at most: never a backlog of stale states).
const OUTBOX: usize = 8;
/// A queued message older than this when the link thread gets to it is dropped, not sent.
const STALE: Duration = Duration::from_millis(250);

/// The link: a connection that its thread re-establishes whenever it drops. The stage only queues
/// messages (bounded, never blocking); the link thread writes them, so a peer that stops reading
/// (a full TCP window, a stuck serial port) can stall the link thread but never the stage.
struct Link {
    conn: Mutex<Option<Arc<Conn>>>,
    shared: Mutex<Shared>,
    stop: AtomicBool,
    outbox: std::sync::mpsc::SyncSender<(Instant, MavMessage)>,
    sent: AtomicU64,
    send_errors: AtomicU64,
    /// Messages not sent: the outbox was full, or they went stale while the link was stalled.
    not_sent: AtomicU64,
}

impl Link {
    fn current(&self) -> Option<Arc<Conn>> {
        self.conn.lock().ok().and_then(|c| c.clone())
    }

    fn drop_connection(&self, why: &str) {
        if let Ok(mut c) = self.conn.lock() {
            if c.take().is_some() {
                eprintln!("mavlink: link lost ({why}); reconnecting");
                if let Ok(mut s) = self.shared.lock() {
                    s.link_errors += 1;
                    s.last_error = why.to_string();
                }
            }
        }
    }

    /// Queues a message for the link thread; `false` when there is no link or the outbox is full.
    fn send(&self, msg: MavMessage) -> bool {
        if self.current().is_none() {
            return false;
        }
        match self.outbox.try_send((Instant::now(), msg)) {
            Ok(()) => true,
            Err(_) => {
                self.not_sent.fetch_add(1, Ordering::Relaxed);
                false
            }
        }
    }

    /// Writes one message (link thread).
    fn write(&self, c: &Conn, header: &MavHeader, msg: &MavMessage) {
        match c.send(header, msg) {
            Ok(_) => {
                self.sent.fetch_add(1, Ordering::Relaxed);
            }
            Err(e) => {
                self.send_errors.fetch_add(1, Ordering::Relaxed);
                // UDP to a port nobody listens on yet is not a broken link.
                let refused = matches!(&e, mavlink::error::MessageWriteError::Io(io)
                    if io.kind() == std::io::ErrorKind::ConnectionRefused);
                if !refused {
                    self.drop_connection(&format!("send: {e}"));
                }
            }
        }
    }
}

fn on_message(shared: &mut Shared, msg: &MavMessage, t: u64) {
    shared.msg.messages += 1;
    match msg {
        MavMessage::HEARTBEAT(_) => shared.last_heartbeat = Some(Instant::now()),
        MavMessage::ATTITUDE(a) => {
            shared.msg.attitude_ns = t;
            shared.msg.roll_rad = a.roll;
            shared.msg.pitch_rad = a.pitch;
            shared.msg.yaw_rad = a.yaw;
            if shared.attitudes.len() >= ATTITUDE_HISTORY {
                shared.attitudes.pop_front();
            }
            shared
                .attitudes
                .push_back((t, a.roll as f64, a.pitch as f64, a.yaw as f64));
        }
        MavMessage::ALTITUDE(a) if a.altitude_amsl.is_finite() => {
            shared.msg.altitude_ns = t;
            shared.msg.altitude_amsl_m = a.altitude_amsl as f64;
        }
        // GLOBAL_POSITION_INT's altitude is used only when no ALTITUDE message arrives.
        MavMessage::GLOBAL_POSITION_INT(g)
            if shared.msg.altitude_ns == 0
                || t.saturating_sub(shared.msg.altitude_ns) > 2_000_000_000 =>
        {
            shared.msg.altitude_ns = t;
            shared.msg.altitude_amsl_m = g.alt as f64 / 1000.0;
        }
        MavMessage::SYSTEM_TIME(s) => {
            shared.msg.system_time_ns = t;
            shared.msg.time_unix_us = s.time_unix_usec;
            shared.msg.time_boot_ms = s.time_boot_ms;
        }
        _ => {}
    }
}

/// The link thread: connect (with back-off), write the queued messages, receive, reconnect on any
/// I/O error.
fn run_link(
    link: Arc<Link>,
    endpoint: String,
    header: MavHeader,
    outbox: std::sync::mpsc::Receiver<(Instant, MavMessage)>,
) {
    let mut backoff = Duration::from_millis(100);
    while !link.stop.load(Ordering::Relaxed) {
        if let Some(c) = link.current() {
            while let Ok((queued, msg)) = outbox.try_recv() {
                if queued.elapsed() > STALE {
                    link.not_sent.fetch_add(1, Ordering::Relaxed);
                } else {
                    link.write(&c, &header, &msg);
                }
            }
        }
        let conn = match link.current() {
            Some(c) => c,
            None => match mavlink::connect::<MavMessage>(&endpoint) {
                Ok(mut c) => {
                    c.set_protocol_version(MavlinkVersion::V2);
                    c.set_allow_recv_any_version(true);
                    let c = Arc::new(c);
                    if let Ok(mut g) = link.conn.lock() {
                        *g = Some(c.clone());
                    }
                    if let Ok(mut s) = link.shared.lock() {
                        s.connects += 1;
                        eprintln!(
                            "mavlink: connected to {endpoint} (connection {})",
                            s.connects
                        );
                    }
                    backoff = Duration::from_millis(100);
                    c
                }
                Err(e) => {
                    if let Ok(mut s) = link.shared.lock() {
                        s.link_errors += 1;
                        let msg = format!("connect {endpoint}: {e}");
                        // Said once per distinct error, not at every retry.
                        if msg != s.last_error {
                            eprintln!("mavlink: {msg}; retrying");
                        }
                        s.last_error = msg;
                    }
                    std::thread::sleep(backoff);
                    backoff = (backoff * 2).min(Duration::from_secs(2));
                    continue;
                }
            },
        };
        match conn.try_recv() {
            Ok((_, msg)) => {
                if let Ok(mut s) = link.shared.lock() {
                    on_message(&mut s, &msg, now_ns());
                }
            }
            Err(mavlink::error::MessageReadError::Io(e)) => match e.kind() {
                std::io::ErrorKind::WouldBlock
                | std::io::ErrorKind::TimedOut
                | std::io::ErrorKind::Interrupted => std::thread::sleep(Duration::from_millis(2)),
                // UDP: an ICMP "port unreachable" from a peer not listening yet.
                std::io::ErrorKind::ConnectionRefused if endpoint.starts_with("udp") => {
                    std::thread::sleep(Duration::from_millis(20))
                }
                _ => {
                    link.drop_connection(&format!("receive: {e}"));
                    std::thread::sleep(backoff);
                }
            },
            // A frame that does not parse (unknown id, bad enum, oversized payload): skipped.
            Err(_) => {
                if let Ok(mut s) = link.shared.lock() {
                    s.msg.bad_frames += 1;
                }
            }
        }
    }
}

/// Most frames waiting for their first message (more only while the link is down).
const PENDING: usize = 64;

/// Per-frame latency record for `mavlink.csv`.
#[derive(Debug, Clone, Copy)]
struct Trace {
    sequence: u64,
    image_index: u32,
    capture_ns: u64,
    received_ns: u64,
    first_out_ns: u64,
}

/// Counters of the checks before the filter.
#[derive(Debug, Default, Clone, Copy, serde::Serialize)]
struct CheckStats {
    fixes: u64,
    not_ok: u64,
    attitude_refused: u64,
    attitude_checked: u64,
    baro_refused: u64,
    baro_checked: u64,
}

fn median(v: &VecDeque<f64>) -> Option<f64> {
    if v.is_empty() {
        return None;
    }
    let mut s: Vec<f64> = v.iter().copied().collect();
    s.sort_by(f64::total_cmp);
    Some(s[s.len() / 2])
}

fn io(e: impl std::fmt::Display) -> StageError {
    StageError::Io(e.to_string())
}

/// Runs the bridge until shutdown.
pub fn mavlink_stage(mut ctx: Ctx) -> Result<(), StageError> {
    let Some(mcfg) = ctx.cfg.mavlink.clone() else {
        return Err(StageError::Config(
            "the mavlink stage needs a [mavlink] section".into(),
        ));
    };
    let frame = EnuFrame::new(ctx.db.manifest.origin);
    let fcfg = FilterConfig {
        accel_sigma_mps2: mcfg.accel_sigma_mps2,
        vertical_accel_sigma_mps2: mcfg.vertical_accel_sigma_mps2,
        gate_chi2: mcfg.gate_chi2,
        max_accel_mps2: mcfg.max_accel_mps2,
        history_s: mcfg.history_s,
        fix_sigma_floor_m: mcfg.fix_sigma_floor_m,
        // The fixes' covariance already holds the map's errors (core's error model); this is only
        // an integrator's extra term.
        map_sigma_m: mcfg.map_sigma_m.unwrap_or(0.0),
        ..FilterConfig::default()
    };
    let mut filter = FixFilter::new(fcfg);
    let mount = camera_to_body(mcfg.camera_pitch_deg, mcfg.camera_yaw_deg);
    let fixes = fixed_service::<PoseMsg>(&ctx.node, &ctx.names.fixes, &ctx.attrs)?
        .subscriber_builder()
        .create()
        .map_err(|e| IpcError {
            what: "fixes subscriber".into(),
            msg: format!("{e:?}"),
        })?;
    let wake = event_service(&ctx.node, &ServiceNames::event_of(&ctx.names.fixes))?
        .listener_builder()
        .create()
        .map_err(|e| IpcError {
            what: "fixes listener".into(),
            msg: format!("{e:?}"),
        })?;
    let autopilot_out: FixedOut<AutopilotMsg> =
        FixedOut::open(&ctx.node, &ctx.names.autopilot, &ctx.attrs)?;
    let out = ctx.out_dir();
    std::fs::create_dir_all(&out).map_err(io)?;
    // Appended to after a restart (the launcher removes it for a fresh run).
    let filtered_path = out.join("filtered.csv");
    let fresh = !filtered_path.exists();
    let mut filtered = std::io::BufWriter::new(
        std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&filtered_path)
            .map_err(io)?,
    );
    if fresh {
        writeln!(filtered, "{FILTERED_HEADER}").map_err(io)?;
    }

    let (outbox, outbox_rx) = std::sync::mpsc::sync_channel(OUTBOX);
    let link = Arc::new(Link {
        conn: Mutex::new(None),
        shared: Mutex::new(Shared::default()),
        stop: AtomicBool::new(false),
        outbox,
        sent: AtomicU64::new(0),
        send_errors: AtomicU64::new(0),
        not_sent: AtomicU64::new(0),
    });
    let header = MavHeader {
        system_id: u32::from(mcfg.system_id),
        component_id: mcfg.component_id,
        sequence: 0,
    };
    let link_thread = {
        let (l, ep) = (link.clone(), mcfg.endpoint.clone());
        std::thread::Builder::new()
            .name("mavlink-link".into())
            .spawn(move || run_link(l, ep, header, outbox_rx))
            .map_err(io)?
    };
    // Our monotonic clock -> UNIX time (system clock, replaced by the autopilot's SYSTEM_TIME).
    let sys_offset_ns = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_nanos() as i128)
        .unwrap_or(0)
        - now_ns() as i128;
    let period = Duration::from_secs_f64(1.0 / mcfg.rate_hz);
    let mut next_out = Instant::now();
    let mut next_beat = Instant::now();
    let mut next_origin = Instant::now();
    let local_mode = mcfg.output != "gps_input";
    let mut attitude: Option<(f64, f64, f64)> = None;
    let mut baro_offsets: VecDeque<f64> = VecDeque::new();
    let mut checks = CheckStats::default();
    // Bounded state only: the frames waiting for their first message, the newest frames' image
    // indices, running sums for the evaluation and the output statistics.
    let mut pending: VecDeque<Trace> = VecDeque::new();
    let mut recent: VecDeque<(u64, u32)> = VecDeque::new();
    let mut traces = TraceFile::open(&out.join("mavlink.csv"))?;
    let mut eval = Evaluation::new(crate::source::source_set(&ctx.cfg).ok());
    let mut outputs = OutputStats::default();
    loop {
        if crate::ipc::stop_requested(&ctx.node, Duration::ZERO) {
            break;
        }
        // (A zero timeout would block: wait at least 1 ms.)
        let wait = next_out
            .saturating_duration_since(Instant::now())
            .max(Duration::from_millis(1));
        // A wait cut short by a signal (EINTR) is a spurious wake-up; the loop's top ends on a
        // termination request.
        let _ = wake.timed_wait(|_| {}, wait);
        ctx.beat()?;
        let (ap, unix_offset_ns, boot_offset) = {
            let s = link.shared.lock().map_err(|_| io("link state poisoned"))?;
            let mut m = s.msg;
            m.link_up = u32::from(s.last_heartbeat.is_some_and(|t| t.elapsed() < LINK_TIMEOUT));
            let unix = (m.time_unix_us > 0)
                .then(|| m.time_unix_us as i128 * 1000 - m.system_time_ns as i128);
            let boot = (m.system_time_ns > 0)
                .then(|| m.time_boot_ms as i128 * 1_000_000 - m.system_time_ns as i128);
            (m, unix.unwrap_or(sys_offset_ns), boot)
        };
        while let Some(p) = fixes.receive().map_err(|e| IpcError {
            what: "receive fix".into(),
            msg: format!("{e:?}"),
        })? {
            let p = *p;
            let received = now_ns();
            checks.fixes += 1;
            let h = p.header;
            if p.ok != 1 {
                checks.not_ok += 1;
                continue;
            }
            let mut refused: Option<&str> = None;
            // Attitude check against the autopilot's attitude nearest the capture time.
            if mcfg.attitude_check_deg > 0.0 {
                let near = link.shared.lock().ok().and_then(|s| {
                    s.attitudes
                        .iter()
                        .min_by_key(|a| a.0.abs_diff(h.capture_ns))
                        .copied()
                });
                if let Some((_, r, pi, y)) =
                    near.filter(|a| a.0.abs_diff(h.capture_ns) <= ATTITUDE_MAX_AGE_NS)
                {
                    checks.attitude_checked += 1;
                    let angle = predicted_axis(r, pi, y, &mount)
                        .angle(&fix_axis(p.quaternion))
                        .to_degrees();
                    if angle > mcfg.attitude_check_deg {
                        checks.attitude_refused += 1;
                        refused = Some("attitude_mismatch");
                    }
                }
            }
            // Barometric check: the fix's altitude minus the baro's, against the usual offset.
            let baro_fresh =
                ap.altitude_ns > 0 && h.capture_ns.abs_diff(ap.altitude_ns) < 1_000_000_000;
            let offset = p.alt_m - ap.altitude_amsl_m;
            if refused.is_none() && mcfg.baro_check_m > 0.0 && baro_fresh {
                if let Some(med) = median(&baro_offsets).filter(|_| baro_offsets.len() >= 3) {
                    checks.baro_checked += 1;
                    if (offset - med).abs() > mcfg.baro_check_m {
                        checks.baro_refused += 1;
                        refused = Some("baro_mismatch");
                    }
                }
            }
            let m = Measurement {
                t_ns: h.capture_ns,
                sequence: h.sequence,
                position: p.enu,
                sigma_h_m: p.sigma_h_m,
                sigma_v_m: p.sigma_v_m,
            };
            let fused = match refused {
                None => Some(filter.fuse(m)),
                Some(_) => None,
            };
            let accepted = fused.is_some_and(|o| o.is_accepted());
            let (outcome, d2) = match fused {
                Some(o) => (o.name(), o.d2().unwrap_or(f64::NAN)),
                None => (refused.unwrap_or("refused"), f64::NAN),
            };
            if accepted && baro_fresh {
                if baro_offsets.len() >= BARO_OFFSETS {
                    baro_offsets.pop_front();
                }
                baro_offsets.push_back(offset);
            }
            if accepted {
                let b = body_attitude(p.quaternion, &mount);
                attitude = Some(b);
                if pending.len() >= PENDING {
                    if let Some(old) = pending.pop_front() {
                        traces.write(&old)?; // never carried (no link)
                    }
                }
                pending.push_back(Trace {
                    sequence: h.sequence,
                    image_index: h.image_index,
                    capture_ns: h.capture_ns,
                    received_ns: received,
                    first_out_ns: 0,
                });
                if recent.len() >= PENDING {
                    recent.pop_front();
                }
                recent.push_back((h.sequence, h.image_index));
            }
            let st = filter.state_at(h.capture_ns);
            if let Some(s) = &st {
                eval.add(&frame, h.image_index, p.enu, s, accepted);
            }
            write_row(
                &mut filtered,
                &frame,
                "fix",
                h.sequence,
                h.image_index,
                h.capture_ns,
                outcome,
                d2,
                Some((p.enu, p.sigma_h_m)),
                st.as_ref(),
                0,
            )?;
        }
        let now = Instant::now();
        if now >= next_beat {
            link.send(heartbeat());
            next_beat = now + Duration::from_secs(1);
        }
        if now < next_out {
            continue;
        }
        next_out += period;
        if next_out < now {
            next_out = now + period; // fell behind (a stall): no burst of catch-up messages
        }
        let t = now_ns();
        let unix_us = ((t as i128 + unix_offset_ns) / 1000).max(0) as u64;
        let local_us = boot_offset
            .map(|b| ((t as i128 + b) / 1000).max(0) as u64)
            .unwrap_or(t / 1000);
        if local_mode && now >= next_origin && filter.is_initialised() {
            link.send(origin_message(
                mcfg.target_system,
                ctx.db.manifest.origin,
                unix_us,
            ));
            next_origin = now + Duration::from_secs_f64(mcfg.origin_interval_s);
        }
        let mut snapshot = ap;
        snapshot.stamp_ns = t;
        autopilot_out.send(snapshot)?;
        let Some(s) = filter.predict(t) else {
            continue;
        };
        let mctx = MessageContext {
            unix_us,
            local_us,
            attitude,
            resets: (filter.stats.resets % 256) as u8,
        };
        let Some(msg) = fused_message(&mcfg, &frame, &s, &mctx) else {
            continue;
        };
        let msg_time = match &msg {
            MavMessage::GPS_INPUT(g) => g.time_usec,
            _ => local_us,
        };
        if link.send(msg) {
            for mut tr in pending.drain(..) {
                tr.first_out_ns = t;
                traces.write(&tr)?;
            }
            outputs.add(t);
        }
        write_row(
            &mut filtered,
            &frame,
            "out",
            s.last_sequence,
            recent
                .iter()
                .find(|r| r.0 == s.last_sequence)
                .map(|r| r.1)
                .unwrap_or(0),
            t,
            "sent",
            f64::NAN,
            None,
            Some(&s),
            msg_time,
        )?;
    }
    link.stop.store(true, Ordering::Relaxed);
    filtered.flush().map_err(io)?;
    for tr in pending.drain(..) {
        traces.write(&tr)?;
    }
    traces.flush()?;
    let summary = summarize(&filter, &checks, &link, &eval, &outputs);
    std::fs::write(
        out.join("mavlink_summary.json"),
        serde_json::to_string_pretty(&summary).map_err(io)?,
    )
    .map_err(io)?;
    // The link thread may be blocked in a connect or accept; it ends with the process.
    drop(link_thread);
    Ok(())
}

#[allow(clippy::too_many_arguments)]
fn write_row(
    w: &mut impl Write,
    frame: &EnuFrame,
    kind: &str,
    seq: u64,
    image_index: u32,
    t_ns: u64,
    outcome: &str,
    d2: f64,
    raw: Option<([f64; 3], f64)>,
    s: Option<&State>,
    msg_time_us: u64,
) -> Result<(), StageError> {
    let f = |v: f64| {
        if v.is_finite() {
            format!("{v:.3}")
        } else {
            String::new()
        }
    };
    let (re, rn, ru, rs) = raw
        .map(|(p, sh)| (f(p[0]), f(p[1]), f(p[2]), f(sh)))
        .unwrap_or_default();
    let state = s
        .map(|s| {
            let g = frame.to_geodetic(s.position());
            let [e, n, u] = s.position();
            let [ve, vn, vu] = s.velocity();
            format!(
                "{},{},{},{},{},{},{},{},{:.8},{:.8},{:.3}",
                f(e),
                f(n),
                f(u),
                f(ve),
                f(vn),
                f(vu),
                f(s.sigma_h_m()),
                f(s.sigma_v_m()),
                g.lat_deg,
                g.lon_deg,
                g.alt_m
            )
        })
        .unwrap_or_else(|| ",,,,,,,,,,".into());
    writeln!(
        w,
        "{kind},{seq},{image_index},{t_ns},{outcome},{},{re},{rn},{ru},{rs},{state},{msg_time_us}",
        f(d2)
    )
    .map_err(io)
}

/// `mavlink.csv`, written as frames are carried (appended to after a restart).
struct TraceFile(std::io::BufWriter<std::fs::File>);

impl TraceFile {
    fn open(path: &std::path::Path) -> Result<Self, StageError> {
        let fresh = !path.exists();
        let f = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(path)
            .map_err(|e| StageError::Io(format!("{}: {e}", path.display())))?;
        let mut w = std::io::BufWriter::new(f);
        if fresh {
            writeln!(
                w,
                "sequence,image_index,capture_ns,fix_received_ns,first_message_ns"
            )
            .map_err(io)?;
        }
        Ok(Self(w))
    }

    fn write(&mut self, t: &Trace) -> Result<(), StageError> {
        writeln!(
            self.0,
            "{},{},{},{},{}",
            t.sequence, t.image_index, t.capture_ns, t.received_ns, t.first_out_ns
        )
        .map_err(io)
    }

    fn flush(&mut self) -> Result<(), StageError> {
        self.0.flush().map_err(io)
    }
}

/// Running raw vs filtered errors against the source's truth (when it has one).
struct Evaluation {
    qs: Option<geoloc_core::queryset::QuerySet>,
    n: usize,
    raw_sq: f64,
    filt_sq: f64,
    sigma_sq: f64,
    ratio_sum: f64,
    raw_far: usize,
    fused_far: usize,
    filt_far: usize,
}

impl Evaluation {
    fn new(qs: Option<geoloc_core::queryset::QuerySet>) -> Self {
        Self {
            qs,
            n: 0,
            raw_sq: 0.0,
            filt_sq: 0.0,
            sigma_sq: 0.0,
            ratio_sum: 0.0,
            raw_far: 0,
            fused_far: 0,
            filt_far: 0,
        }
    }

    /// One fix: its raw position and the filter's state at its capture time.
    fn add(&mut self, frame: &EnuFrame, index: u32, raw: [f64; 3], s: &State, accepted: bool) {
        let truth = self.qs.as_ref().and_then(|qs| {
            let name = qs
                .images
                .get(index as usize)?
                .file_name()?
                .to_string_lossy()
                .to_string();
            qs.truth.get(&name).copied()
        });
        let Some(t) = truth else {
            return;
        };
        let te = frame.to_enu(Geodetic {
            lat_deg: t.lat,
            lon_deg: t.lon,
            alt_m: t.alt_m,
        });
        let e = |p: [f64; 3]| ((p[0] - te[0]).powi(2) + (p[1] - te[1]).powi(2)).sqrt();
        let (er, ef, sh) = (e(raw), e(s.position()), s.sigma_h_m());
        self.n += 1;
        self.raw_sq += er * er;
        self.filt_sq += ef * ef;
        self.sigma_sq += sh * sh;
        if sh > 0.0 {
            self.ratio_sum += ef / sh;
        }
        self.raw_far += usize::from(er > 10.0);
        self.fused_far += usize::from(er > 10.0 && accepted);
        self.filt_far += usize::from(ef > 10.0);
    }

    fn rms(&self, sum_sq: f64) -> Option<f64> {
        (self.n > 0).then(|| (sum_sq / self.n as f64).sqrt())
    }
}

/// Messages sent: count, first and last time, longest gap.
#[derive(Debug, Default)]
struct OutputStats {
    count: usize,
    first_ns: u64,
    last_ns: u64,
    max_gap_ms: f64,
}

impl OutputStats {
    fn add(&mut self, t: u64) {
        if self.count == 0 {
            self.first_ns = t;
        } else {
            self.max_gap_ms = self
                .max_gap_ms
                .max(t.saturating_sub(self.last_ns) as f64 / 1e6);
        }
        self.last_ns = t;
        self.count += 1;
    }
}

/// Raw vs filtered errors against truth, the filter's consistency and the counters.
#[derive(Debug, serde::Serialize)]
struct Summary {
    fixes_received: u64,
    fixes_not_ok: u64,
    attitude_checked: u64,
    attitude_refused: u64,
    baro_checked: u64,
    baro_refused: u64,
    fused: u64,
    gated: u64,
    too_late: u64,
    invalid: u64,
    resets: u64,
    manoeuvres: u64,
    out_of_order: u64,
    messages_sent: u64,
    send_errors: u64,
    /// Messages dropped before the wire: the outbox was full or they went stale on a stalled link.
    not_sent: u64,
    messages_received: u64,
    bad_frames: u64,
    connects: u64,
    link_errors: u64,
    last_link_error: String,
    outputs: usize,
    output_rate_hz: Option<f64>,
    max_output_gap_ms: f64,
    evaluated_fixes: usize,
    raw_rmse_h_m: Option<f64>,
    filtered_rmse_h_m: Option<f64>,
    /// Fixes more than 10 m off (horizontally), those of them the filter fused, and filtered
    /// states more than 10 m off at the fixes' capture times.
    raw_over_10m: usize,
    fused_over_10m: usize,
    filtered_over_10m: usize,
    /// Mean of (horizontal error / claimed 1-sigma horizontal) of the filtered state at the
    /// fixes' capture times (0.89 for an honest Gaussian claim).
    filtered_error_over_sigma: Option<f64>,
    /// RMS horizontal error / RMS claimed 1-sigma (radial) of the filtered state at the fixes'
    /// capture times: 1 when the claimed accuracy is honest, < 1 when it is conservative.
    accuracy_ratio: Option<f64>,
}

fn summarize(
    filter: &FixFilter,
    checks: &CheckStats,
    link: &Link,
    eval: &Evaluation,
    outputs: &OutputStats,
) -> Summary {
    let (shared_msgs, bad, connects, errors, last) = link
        .shared
        .lock()
        .map(|s| {
            (
                s.msg.messages,
                s.msg.bad_frames,
                s.connects,
                s.link_errors,
                s.last_error.clone(),
            )
        })
        .unwrap_or_default();
    let span = outputs.last_ns.saturating_sub(outputs.first_ns) as f64 * 1e-9;
    let rate = (outputs.count > 1 && span > 0.0).then(|| (outputs.count - 1) as f64 / span);
    Summary {
        fixes_received: checks.fixes,
        fixes_not_ok: checks.not_ok,
        attitude_checked: checks.attitude_checked,
        attitude_refused: checks.attitude_refused,
        baro_checked: checks.baro_checked,
        baro_refused: checks.baro_refused,
        fused: filter.stats.fused,
        gated: filter.stats.gated,
        too_late: filter.stats.too_late,
        invalid: filter.stats.invalid,
        resets: filter.stats.resets,
        manoeuvres: filter.stats.manoeuvres,
        out_of_order: filter.stats.out_of_order,
        messages_sent: link.sent.load(Ordering::Relaxed),
        send_errors: link.send_errors.load(Ordering::Relaxed),
        not_sent: link.not_sent.load(Ordering::Relaxed),
        messages_received: shared_msgs,
        bad_frames: bad,
        connects,
        link_errors: errors,
        last_link_error: last,
        outputs: outputs.count,
        output_rate_hz: rate,
        max_output_gap_ms: outputs.max_gap_ms,
        evaluated_fixes: eval.n,
        raw_rmse_h_m: eval.rms(eval.raw_sq),
        filtered_rmse_h_m: eval.rms(eval.filt_sq),
        raw_over_10m: eval.raw_far,
        fused_over_10m: eval.fused_far,
        filtered_over_10m: eval.filt_far,
        accuracy_ratio: eval
            .rms(eval.filt_sq)
            .zip(eval.rms(eval.sigma_sq))
            .map(|(e, s)| e / s),
        filtered_error_over_sigma: (eval.n > 0).then(|| eval.ratio_sum / eval.n as f64),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nadir_mount_maps_the_optical_axis_to_body_down() {
        let m = camera_to_body(90.0, 0.0);
        let z = m * Vector3::z();
        assert!((z - Vector3::new(0.0, 0.0, 1.0)).norm() < 1e-9, "{z}");
        // Image top (camera -y) toward the nose.
        let up = m * -Vector3::y();
        assert!((up - Vector3::new(1.0, 0.0, 0.0)).norm() < 1e-9, "{up}");
        // Level vehicle: the predicted axis points down (ENU -z).
        let a = predicted_axis(0.0, 0.0, 0.3, &m);
        assert!((a - Vector3::new(0.0, 0.0, -1.0)).norm() < 1e-9, "{a}");
    }

    #[test]
    fn a_fix_attitude_round_trips_through_the_mount() {
        let m = camera_to_body(60.0, 10.0);
        let (r, p, y) = (0.05, -0.1, 1.2);
        // The camera-to-ENU rotation of that body attitude, as a fix would carry it.
        let r_nb = Rotation3::from_euler_angles(r, p, y);
        let r_ec = enu_ned() * r_nb.matrix() * m;
        let q = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(r_ec));
        let (r2, p2, y2) = body_attitude([q.w, q.i, q.j, q.k], &m);
        assert!((r - r2).abs() < 1e-9 && (p - p2).abs() < 1e-9 && (y - y2).abs() < 1e-9);
        let axis = fix_axis([q.w, q.i, q.j, q.k]);
        assert!(axis.angle(&predicted_axis(r, p, y, &m)) < 1e-9);
    }

    #[test]
    fn gps_time_of_a_known_date() {
        // 2024-01-01T00:00:00Z = GPS week 2295, 86418 s into the week (Monday + 18 leap s).
        let (w, ms) = gps_week_ms(1_704_067_200_000_000);
        assert_eq!(w, 2295);
        assert_eq!(ms, 86_418_000);
    }

    #[test]
    fn covariance_is_the_upper_triangle() {
        let p = Matrix3::new(1.0, 2.0, 3.0, 2.0, 4.0, 5.0, 3.0, 5.0, 6.0);
        let c = covariance21(&p, 9.0);
        assert_eq!(&c[..6], &[1.0, 2.0, 3.0, 0.0, 0.0, 0.0]);
        assert_eq!(&c[6..11], &[4.0, 5.0, 0.0, 0.0, 0.0]);
        assert_eq!(&c[11..15], &[6.0, 0.0, 0.0, 0.0]);
        assert_eq!(c[15], 9.0);
        assert_eq!(c[18], 9.0);
        assert_eq!(c[20], 9.0);
    }
}
