//! What each autopilot accepts (the mavlink stage's rules and the config's check): per `[mavlink] autopilot`, the
//! messages, frames, NaN conventions and rates that its own source takes, each rule with the file
//! and function it was read in, and the config check that refuses an output the autopilot would
//! drop without a word. `tests/mavlink_peer.py --profile` enforces the same rules as the peer.
//!
//! Read in the autopilots' sources (ArduPilot master, PX4 main, 2026):
//! - ArduPilot `libraries/GCS_MAVLink/GCS_Common.cpp`, `GCS_MAVLINK::handle_odometry`: an ODOMETRY
//!   whose `frame_id` is not `MAV_FRAME_LOCAL_FRD` or whose `child_frame_id` is not
//!   `MAV_FRAME_BODY_FRD` is dropped (a bare `return`). The position is taken as north-east-down
//!   as it stands; the velocity is rotated by the message's quaternion (`vel = q * vel`), so it must
//!   be in the body frame and the quaternion must be finite. `posErr = sqrt(c[0]+c[6]+c[11])`,
//!   `angErr = sqrt(c[15]+c[18]+c[20])` unless `c[0]` is NaN.
//! - The same file, `handle_common_vision_position_estimate_data` (VISION_POSITION_ESTIMATE,
//!   GLOBAL_VISION_POSITION_ESTIMATE): the same covariance reading, Euler angles to a quaternion.
//! - ArduPilot `libraries/AP_NavEKF3/AP_NavEKF3_Measurements.cpp`, `writeExtNavData`: a NaN position
//!   or NaN `posErr` is dropped; a sample less than `extNavIntervalMin_ms` (20 ms,
//!   `AP_NavEKF3.h`) after the previous one is dropped; the yaw is used only if the quaternion and
//!   `angErr` are not NaN.
//! - ArduPilot `libraries/AP_GPS/AP_GPS_MAV.cpp`, `AP_GPS_MAV::handle_msg`: `ignore_flags` decide
//!   which fields are read; `hdop`/`vdop` are stored x100 in 16 bits; `yaw` 0 means none; the
//!   timestamp is used only with `fix_type >= 3` and `time_week > 0`. `AP_GPS.h`:
//!   `GPS_MAX_DELTA_MS` = 245 ms between reports for a healthy GPS.
//! - PX4 `src/modules/mavlink/mavlink_receiver.cpp`, `MavlinkReceiver::handle_message_odometry`:
//!   the pose is used only for `frame_id` LOCAL_NED, LOCAL_ENU, LOCAL_FRD or LOCAL_FLU and only if
//!   finite; the quaternion only if finite; the velocity only for a known `child_frame_id` and only
//!   if finite; `estimator_type` must be UNKNOWN, NAIVE, VISION, VIO or MOCAP, anything else is
//!   dropped; NAIVE discards the covariances. PX4 has no handler for GPS_INPUT or
//!   GLOBAL_VISION_POSITION_ESTIMATE (none in its receiver).
//! - PX4 `src/modules/ekf2/EKF/aid_sources/external_vision/ev_control.cpp`: fusion starts only
//!   while consecutive samples are less than `EV_MAX_INTERVAL` (200 ms, `common.h`) apart and
//!   stops after 2 x that without a sample.
//! - ODOMETRY (id 331) has no MAVLink 1 encoding: the bridge speaks MAVLink 2 only.

use mavlink::dialects::common::MavFrame;
use serde::{Deserialize, Serialize};

/// An output this autopilot would drop, or a rate its estimator would not fuse: the message names
/// the rule and the file of the autopilot's source it was read in.
#[derive(Debug, thiserror::Error)]
#[error("{0}")]
pub struct Unsupported(String);

impl From<String> for Unsupported {
    fn from(why: String) -> Self {
        Unsupported(why)
    }
}

/// The flight controller's firmware: decides what the bridge sends and what the config refuses.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Autopilot {
    /// ArduPilot (Copter, Plane, Rover 4.5 and later).
    Ardupilot,
    /// PX4 (1.14 and later).
    Px4,
    /// Any other MAVLink consumer: the message definitions only (frames as the common dialect
    /// describes them, NaN where a field allows it).
    Generic,
}

/// `[mavlink] output`: the message that carries the fix.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Output {
    /// GPS_INPUT: the autopilot flies on it as on a GPS.
    GpsInput,
    /// VISION_POSITION_ESTIMATE: local NED about the database origin.
    VisionPosition,
    /// ODOMETRY: position, attitude and velocity with covariances.
    Odometry,
    /// GLOBAL_VISION_POSITION_ESTIMATE: the same fields as VISION_POSITION_ESTIMATE.
    GlobalVision,
    /// GPS emulation, NMEA 0183 (GGA, GSA, GST, RMC, VTG) on a serial port: no MAVLink at all.
    Nmea,
    /// GPS emulation, u-blox UBX NAV-PVT on a serial port: no MAVLink at all.
    Ubx,
}

impl Output {
    /// True for the messages in a local frame about the database origin (SET_GPS_GLOBAL_ORIGIN is
    /// sent with them).
    pub fn is_local(self) -> bool {
        matches!(
            self,
            Output::VisionPosition | Output::Odometry | Output::GlobalVision
        )
    }

    /// True for the GPS emulations (a serial port that speaks as a GNSS receiver).
    pub fn is_gnss(self) -> bool {
        matches!(self, Output::Nmea | Output::Ubx)
    }

    /// Bytes per output tick (GPS emulation: the sentences of one fix, at most).
    pub fn bytes_per_fix(self) -> usize {
        match self {
            Output::Nmea => 5 * 82, // NMEA's longest sentence is 82 characters
            Output::Ubx => 100,
            _ => 0,
        }
    }

    /// The config's name of the output.
    pub fn name(self) -> &'static str {
        match self {
            Output::GpsInput => "gps_input",
            Output::VisionPosition => "vision_position",
            Output::Odometry => "odometry",
            Output::GlobalVision => "global_vision",
            Output::Nmea => "nmea",
            Output::Ubx => "ubx",
        }
    }
}

impl Autopilot {
    /// The config's name of the autopilot.
    pub fn name(self) -> &'static str {
        match self {
            Autopilot::Ardupilot => "ardupilot",
            Autopilot::Px4 => "px4",
            Autopilot::Generic => "generic",
        }
    }

    /// Refuses an output this autopilot would drop, or a rate its estimator would not fuse,
    /// naming the rule.
    pub fn check(self, output: Output, rate_hz: f64) -> Result<(), Unsupported> {
        let period_ms = 1000.0 / rate_hz;
        match self {
            Autopilot::Px4 if matches!(output, Output::GpsInput | Output::GlobalVision) => {
                Err(format!(
                    "[mavlink] output = \"{}\" is not read by PX4 (src/modules/mavlink/mavlink_receiver.cpp has no \
                     handler for it): use \"odometry\" or \"vision_position\" with autopilot = \"px4\"",
                    output.name()
                ).into())
            }
            // Jitter of a few ms on a loaded companion computer must never bring two samples
            // closer than 20 ms (writeExtNavData drops the second): at most 40 Hz.
            Autopilot::Ardupilot if output.is_local() && period_ms < 25.0 => Err(format!(
                "[mavlink] rate_hz = {rate_hz} is too fast for ArduPilot's external navigation: \
                 AP_NavEKF3_Measurements.cpp writeExtNavData drops a sample less than 20 ms \
                 (extNavIntervalMin_ms) after the previous one; use rate_hz <= 40"
            ).into()),
            // The same jitter must never stretch an interval to 200 ms (ev_control.cpp stops
            // starting fusion): at least 10 Hz.
            Autopilot::Px4 if period_ms > 100.0 => Err(format!(
                "[mavlink] rate_hz = {rate_hz} is too slow for PX4's EKF2: ev_control.cpp starts \
                 external vision fusion only while samples are less than 200 ms (EV_MAX_INTERVAL) \
                 apart; use rate_hz >= 10"
            ).into()),
            _ => Ok(()),
        }
    }

    /// The ODOMETRY frames this autopilot reads, and whether its velocity is in the body frame.
    pub fn odometry_frames(self) -> OdometryFrames {
        match self {
            // handle_odometry: LOCAL_FRD (used as NED about the EKF origin) and BODY_FRD, the
            // velocity rotated by the quaternion.
            Autopilot::Ardupilot => OdometryFrames {
                frame_id: MavFrame::MAV_FRAME_LOCAL_FRD,
                child_frame_id: MavFrame::MAV_FRAME_BODY_FRD,
                body_velocity: true,
            },
            // handle_message_odometry: LOCAL_NED is north-aligned (POSE_FRAME_NED; LOCAL_FRD would
            // be taken as a frame of unknown heading), velocity in LOCAL_NED.
            Autopilot::Px4 | Autopilot::Generic => OdometryFrames {
                frame_id: MavFrame::MAV_FRAME_LOCAL_NED,
                child_frame_id: MavFrame::MAV_FRAME_LOCAL_NED,
                body_velocity: false,
            },
        }
    }

    /// True when a local-frame message must carry a finite attitude (ArduPilot rotates the
    /// ODOMETRY velocity and the camera offset by it: a NaN there reaches the EKF as a NaN
    /// position, which it drops).
    pub fn needs_attitude(self) -> bool {
        self == Autopilot::Ardupilot
    }
}

/// The frames of an ODOMETRY message.
#[derive(Debug, Clone, Copy)]
pub struct OdometryFrames {
    pub frame_id: MavFrame,
    pub child_frame_id: MavFrame,
    /// Velocity in the body frame (forward-right-down) instead of north-east-down.
    pub body_velocity: bool,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn each_autopilot_refuses_what_it_would_drop() {
        let e = Autopilot::Px4
            .check(Output::GpsInput, 10.0)
            .expect_err("px4 gps_input");
        assert!(e.to_string().contains("mavlink_receiver.cpp"), "{e}");
        assert!(Autopilot::Px4.check(Output::GlobalVision, 10.0).is_err());
        assert!(Autopilot::Px4.check(Output::Odometry, 10.0).is_ok());
        let e = Autopilot::Px4
            .check(Output::Odometry, 5.0)
            .expect_err("px4 at 5 Hz");
        assert!(e.to_string().contains("EV_MAX_INTERVAL"), "{e}");
        let e = Autopilot::Ardupilot
            .check(Output::Odometry, 50.0)
            .expect_err("ardupilot at 50 Hz");
        assert!(e.to_string().contains("extNavIntervalMin_ms"), "{e}");
        // GPS_INPUT goes through AP_GPS, not the external-navigation rate limit.
        assert!(Autopilot::Ardupilot.check(Output::GpsInput, 50.0).is_ok());
        for o in [
            Output::GpsInput,
            Output::VisionPosition,
            Output::Odometry,
            Output::GlobalVision,
        ] {
            assert!(Autopilot::Generic.check(o, 50.0).is_ok());
            assert!(Autopilot::Ardupilot.check(o, 10.0).is_ok());
        }
    }

    #[test]
    fn ardupilot_odometry_is_local_frd_with_body_velocity() {
        let f = Autopilot::Ardupilot.odometry_frames();
        assert_eq!(f.frame_id as u32, 20);
        assert_eq!(f.child_frame_id as u32, 12);
        assert!(f.body_velocity);
        let f = Autopilot::Px4.odometry_frames();
        assert_eq!(f.frame_id as u32, 1);
        assert!(!f.body_velocity);
    }
}
