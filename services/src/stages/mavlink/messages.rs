//! The messages the bridge sends (part of the mavlink stage): the mount and attitude geometry,
//! GPS time, covariances, and the fused message of each output mode for a filter state.

use std::time::Duration;

use geoloc_core::filter::State;
use geoloc_core::geodesy::{EnuFrame, Geodetic};
use mavlink::dialects::common::{self as mav, MavMessage};
use nalgebra::{Matrix3, Rotation3, UnitQuaternion, Vector3};

use crate::config::MavlinkSection;

use crate::autopilot::Output;

/// Seconds from the UNIX epoch to the GPS epoch (1980-01-06).
pub(super) const GPS_EPOCH_UNIX_S: u64 = 315_964_800;
/// GPS - UTC leap seconds (unchanged since 2017-01-01; none announced since).
pub(super) const GPS_LEAP_S: u64 = 18;
/// A HEARTBEAT within this long means the link is up.
pub(super) const LINK_TIMEOUT: Duration = Duration::from_secs(3);
/// Attitude samples kept to find the one nearest a fix's capture time.
pub(super) const ATTITUDE_HISTORY: usize = 128;
/// An attitude sample farther than this from a fix's capture time is not used to check it.
pub const ATTITUDE_MAX_AGE_NS: u64 = 300_000_000;
/// Baro offsets (fix altitude - baro altitude) kept for the median.
pub(super) const BARO_OFFSETS: usize = 32;
/// 1-sigma attitude credited to a fix's orientation in the covariance fields (rad^2 = this^2).
pub(super) const ATTITUDE_SIGMA_RAD: f64 = 0.035;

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
pub(super) fn enu_ned() -> Matrix3<f64> {
    Matrix3::new(0.0, 1.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, -1.0)
}

/// A fix's camera-to-ENU rotation from its (w, x, y, z) quaternion.
pub(super) fn camera_to_enu(q: [f64; 4]) -> UnitQuaternion<f64> {
    UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(q[0], q[1], q[2], q[3]))
}

/// The body attitude (roll, pitch, yaw in rad, NED) of a fix's camera-to-ENU quaternion.
pub fn body_attitude(q_wxyz: [f64; 4], cam_to_body: &Matrix3<f64>) -> (f64, f64, f64) {
    let q = camera_to_enu(q_wxyz);
    let r_nb = enu_ned() * q.to_rotation_matrix().matrix() * cam_to_body.transpose();
    let r = Rotation3::from_matrix_unchecked(r_nb);
    r.euler_angles()
}

/// The camera's tilt and roll (deg, the `Pose` convention) that the autopilot's body attitude
/// (roll, pitch, yaw in rad, NED) gives for the mounted camera: the attitude prior of the solve.
pub fn camera_tilt_roll(roll: f64, pitch: f64, yaw: f64, cam_to_body: &Matrix3<f64>) -> (f64, f64) {
    let r_nb = Rotation3::from_euler_angles(roll, pitch, yaw);
    let r_ec = enu_ned() * r_nb.matrix() * cam_to_body;
    let p = geoloc_core::camera::Pose::from_rotation([0.0; 3], &r_ec);
    (p.tilt_deg, p.roll_deg)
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
pub(super) fn covariance21(pos: &Matrix3<f64>, second: f64) -> [f32; 21] {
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
    /// The factor on the covariances of the local-frame messages ([`FixInterval::cov_scale`]).
    pub cov_scale: f64,
}

/// The interval between accepted fixes, and what it means for the covariances sent. The bridge
/// sends its state `rate_hz` times a second, and between two fixes each message carries the same
/// fix's information again; an EKF that fuses every message as an independent measurement (PX4's
/// EKF2, ArduPilot's EKF3 for external navigation) takes that information in as many times over
/// and claims a sigma too small by the square root of the count. Measured with PX4's EKF2 on a
/// 2.5 Hz flight at 10 Hz (`tests/px4_ekf2.rs`): the truth lay within 3 of EKF2's claimed sigmas
/// 66 % of the time with the filter's covariance sent as it is. Each local-frame message's
/// covariance is therefore multiplied by the number of messages per fix, so that the messages of
/// one fix together weigh what the fix does.
#[derive(Debug, Clone, Copy, Default)]
pub struct FixInterval {
    last_ns: Option<u64>,
    /// Smoothed interval (s) between accepted fixes.
    mean_s: Option<f64>,
}

/// An interval longer than this is an outage, not the fix rate (s).
const FIX_INTERVAL_MAX_S: f64 = 2.0;

impl FixInterval {
    /// An accepted fix captured at `t_ns`.
    pub fn on_fix(&mut self, t_ns: u64) {
        if let Some(last) = self.last_ns.filter(|l| t_ns > *l) {
            let dt = ((t_ns - last) as f64 * 1e-9).min(FIX_INTERVAL_MAX_S);
            self.mean_s = Some(self.mean_s.map_or(dt, |m| 0.8 * m + 0.2 * dt));
        }
        self.last_ns = Some(t_ns);
    }

    /// Messages per fix at `rate_hz` (at least 1; 1 until two fixes have been seen).
    pub fn cov_scale(&self, rate_hz: f64) -> f64 {
        self.mean_s.map_or(1.0, |m| (m * rate_hz).max(1.0))
    }
}

/// Largest DOP sent: ArduPilot stores `hdop`/`vdop` x100 in 16 bits (`AP_GPS_MAV::handle_msg`).
pub(super) const MAX_DOP: f64 = 99.99;

/// The fused message of `output` for a state, as `cfg.autopilot` reads it (None: nothing to claim
/// in this mode, or nothing this autopilot would use).
pub fn fused_message(
    cfg: &MavlinkSection,
    frame: &EnuFrame,
    s: &State,
    ctx: &MessageContext,
) -> Option<MavMessage> {
    let autopilot = cfg.autopilot();
    let finite = s.sigma_h_m().is_finite() && s.sigma_v_m().is_finite();
    let good = finite && s.sigma_h_m() <= cfg.max_sigma_h_m;
    let g = frame.to_geodetic(s.position());
    let [e, n, u] = s.position();
    let [ve, vn, vu] = s.velocity();
    // GPS_INPUT carries sigmas as a receiver does; the local-frame messages the scaled covariance.
    let k = if cfg.output.is_local() {
        ctx.cov_scale.max(1.0)
    } else {
        1.0
    };
    let p_ned = enu_ned() * s.p.fixed_view::<3, 3>(0, 0) * enu_ned() * k;
    if cfg.output.is_local() && autopilot.needs_attitude() && ctx.attitude.is_none() {
        return None;
    }
    let (roll, pitch, yaw) = ctx.attitude.unwrap_or((f64::NAN, f64::NAN, f64::NAN));
    let att_var = ATTITUDE_SIGMA_RAD * ATTITUDE_SIGMA_RAD;
    match cfg.output {
        Output::GpsInput => {
            let (week, week_ms) = gps_week_ms(ctx.unix_us);
            let dop = |sigma: f64| {
                if sigma.is_finite() {
                    (sigma / cfg.uere_m).clamp(0.0, MAX_DOP) as f32
                } else {
                    MAX_DOP as f32
                }
            };
            let or_max = |v: f64| if v.is_finite() { v as f32 } else { 9999.0 };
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
                hdop: dop(s.sigma_h_m()),
                vdop: dop(s.sigma_v_m()),
                vn: vn as f32,
                ve: ve as f32,
                vd: -vu as f32,
                speed_accuracy: or_max(s.sigma_speed_mps()),
                horiz_accuracy: or_max(s.sigma_h_m()),
                vert_accuracy: or_max(s.sigma_v_m()),
                satellites_visible: if good { 10 } else { 0 },
                // 0 = no heading (AP_GPS_MAV::handle_msg).
                yaw: 0,
            }))
        }
        // The same fields in two messages: local NED about the database origin.
        Output::VisionPosition | Output::GlobalVision if good => {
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
            Some(if cfg.output == Output::VisionPosition {
                local_vision!(VISION_POSITION_ESTIMATE, VISION_POSITION_ESTIMATE_DATA)
            } else {
                local_vision!(
                    GLOBAL_VISION_POSITION_ESTIMATE,
                    GLOBAL_VISION_POSITION_ESTIMATE_DATA
                )
            })
        }
        Output::Odometry if good => {
            let frames = autopilot.odometry_frames();
            let body = ctx
                .attitude
                .map(|(r, p, y)| UnitQuaternion::from_euler_angles(r, p, y));
            let q = body
                .map(|q| [q.w as f32, q.i as f32, q.j as f32, q.k as f32])
                .unwrap_or([f32::NAN, 0.0, 0.0, 0.0]);
            let v_ned = Vector3::new(vn, ve, -vu);
            let p_v_ned = enu_ned() * s.p.fixed_view::<3, 3>(3, 3) * enu_ned() * k;
            // ArduPilot rotates the velocity by the quaternion (body FRD -> NED): send it in the
            // body frame, its covariance with it.
            let (v, p_v) = match (frames.body_velocity, body) {
                (true, Some(q)) => {
                    let r = q.to_rotation_matrix();
                    let rt = r.matrix().transpose();
                    (rt * v_ned, rt * p_v_ned * r.matrix())
                }
                (true, None) => return None,
                (false, _) => (v_ned, p_v_ned),
            };
            let mut vel_cov = covariance21(&p_v, f64::NAN);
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
                vx: v.x as f32,
                vy: v.y as f32,
                vz: v.z as f32,
                rollspeed: f32::NAN,
                pitchspeed: f32::NAN,
                yawspeed: f32::NAN,
                pose_covariance: covariance21(&p_ned, att_var),
                velocity_covariance: vel_cov,
                frame_id: frames.frame_id,
                child_frame_id: frames.child_frame_id,
                reset_counter: ctx.resets,
                estimator_type: mav::MavEstimatorType::MAV_ESTIMATOR_TYPE_VISION,
                // 1..=100 (0 is "unknown", -1 "failed"; PX4 compares it with EKF2_EV_QMIN).
                quality: (100.0 * (1.0 - s.sigma_h_m() / cfg.max_sigma_h_m)).clamp(1.0, 100.0)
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

/// HEARTBEAT with the localiser's health as `system_status` (`health.rs`).
pub(super) fn heartbeat(system_status: mav::MavState) -> MavMessage {
    MavMessage::HEARTBEAT(mav::HEARTBEAT_DATA {
        custom_mode: 0,
        mavtype: mav::MavType::MAV_TYPE_ONBOARD_CONTROLLER,
        autopilot: mav::MavAutopilot::MAV_AUTOPILOT_INVALID,
        base_mode: mav::MavModeFlag::empty(),
        system_status,
        mavlink_version: 3,
    })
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
    fn a_level_vehicle_with_a_nadir_mount_gives_a_nadir_camera() {
        let m = camera_to_body(90.0, 0.0);
        let (tilt, _) = camera_tilt_roll(0.0, 0.0, 0.7, &m);
        assert!((tilt - 90.0).abs() < 1e-6, "{tilt}");
        // Pitched 10 deg nose-up, a 60 deg mount looks 50 deg below the horizon.
        let m = camera_to_body(60.0, 0.0);
        let (tilt, roll) = camera_tilt_roll(0.0, 10f64.to_radians(), 0.0, &m);
        assert!(
            (tilt - 50.0).abs() < 1e-6 && roll.abs() < 1e-6,
            "{tilt} {roll}"
        );
    }

    #[test]
    fn gps_time_of_a_known_date() {
        // 2024-01-01T00:00:00Z = GPS week 2295, 86418 s into the week (Monday + 18 leap s).
        let (w, ms) = gps_week_ms(1_704_067_200_000_000);
        assert_eq!(w, 2295);
        assert_eq!(ms, 86_418_000);
    }

    #[test]
    fn messages_per_fix_follow_the_fix_rate_and_ignore_an_outage() {
        let mut f = FixInterval::default();
        assert_eq!(f.cov_scale(10.0), 1.0, "unknown before two fixes");
        for k in 0..30u64 {
            f.on_fix(k * 400_000_000);
        }
        assert!(
            (f.cov_scale(10.0) - 4.0).abs() < 1e-6,
            "{}",
            f.cov_scale(10.0)
        );
        // A 20 s outage counts as at most 2 s, and the rate is learned again.
        f.on_fix(29 * 400_000_000 + 20_000_000_000);
        assert!(f.cov_scale(10.0) <= 0.8 * 4.0 + 0.2 * 20.0 + 1e-9);
        // Faster fixes than messages: never below 1.
        let mut g = FixInterval::default();
        for k in 0..30u64 {
            g.on_fix(k * 20_000_000);
        }
        assert_eq!(g.cov_scale(10.0), 1.0);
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
