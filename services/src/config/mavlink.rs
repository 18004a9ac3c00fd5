//! `[mavlink]`: the flight-controller bridge's endpoint, output, rates, filter and checks.

use crate::autopilot::{Autopilot, Output};
use serde::{Deserialize, Serialize};

use super::error::Refusal;

/// `[mavlink]`: the flight-controller bridge (see launch/README.md for the autopilot parameters).
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MavlinkSection {
    /// `serial:/dev/ttyTHS0:921600`, `udpout:HOST:PORT`, `udpin:ADDR:PORT`, `tcpout:HOST:PORT` or
    /// `tcpin:ADDR:PORT` (rust-mavlink's address syntax).
    pub endpoint: String,
    /// The flight controller's firmware, `ardupilot`, `px4` or `generic` (required): each sends
    /// exactly the frames, fields and rates that autopilot's source accepts, and an output it would
    /// drop is refused (`autopilot.rs` names the rules and their sources).
    pub autopilot: Option<Autopilot>,
    /// What the autopilot receives: `gps_input` (ArduPilot, GPS1_TYPE = 14), `vision_position`
    /// (VISION_POSITION_ESTIMATE, ArduPilot or PX4 external navigation), `odometry` (ODOMETRY, PX4
    /// or ArduPilot) or `global_vision` (GLOBAL_VISION_POSITION_ESTIMATE, ArduPilot).
    #[serde(default = "default_output")]
    pub output: Output,
    /// Our MAVLink system id (the vehicle's, normally 1) and component id (197 = visual-inertial
    /// odometry).
    #[serde(default = "default_system")]
    pub system_id: u8,
    #[serde(default = "default_component")]
    pub component_id: u8,
    /// The autopilot's system id (target of SET_GPS_GLOBAL_ORIGIN).
    #[serde(default = "default_system")]
    pub target_system: u8,
    /// Output rate of the fused messages (Hz, 5..=50).
    #[serde(default = "default_out_rate")]
    pub rate_hz: f64,
    /// Horizontal 1-sigma above which no position is claimed (GPS_INPUT says no fix; the other
    /// messages are not sent).
    #[serde(default = "default_max_sigma")]
    pub max_sigma_h_m: f64,
    /// HDOP = horizontal accuracy / this (m): ArduPilot's GPS_HDOP_GOOD (1.4) then passes below
    /// 1.4 x uere_m of 1-sigma accuracy.
    #[serde(default = "default_uere")]
    pub uere_m: f64,
    /// Camera mount: optical axis pitched this far below the body's forward axis (90 = nadir,
    /// image top toward the nose), then yawed clockwise by `camera_yaw_deg`.
    #[serde(default = "default_cam_pitch")]
    pub camera_pitch_deg: f64,
    #[serde(default)]
    pub camera_yaw_deg: f64,
    /// A fix whose optical axis differs from the one the autopilot's attitude predicts by more
    /// than this is refused (0 = no check; needs ATTITUDE from the autopilot).
    #[serde(default = "default_attitude_check")]
    pub attitude_check_deg: f64,
    /// 1-sigma (deg, per axis) of the camera's gravity direction from the autopilot's ATTITUDE and
    /// the mount: the pnp stage solves with it as the attitude prior (it decides between poses the
    /// matches explain about equally well, and refuses a solve more than 3.72 sigma off); 0 = the
    /// solve ignores the autopilot's attitude.
    #[serde(default = "default_attitude_prior")]
    pub attitude_prior_sigma_deg: f64,
    /// A fix whose altitude departs from the barometric altitude by more than this, after the
    /// baro's offset (learned from accepted fixes) is removed, is refused (0 = no check).
    #[serde(default = "default_baro_check")]
    pub baro_check_m: f64,
    /// Filter: white-noise acceleration, horizontal and vertical (m/s^2, 1 sigma).
    #[serde(default = "default_accel")]
    pub accel_sigma_mps2: f64,
    #[serde(default = "default_vaccel")]
    pub vertical_accel_sigma_mps2: f64,
    /// Filter: the hardest acceleration the vehicle sustains (m/s^2): a fix that only a manoeuvre
    /// explains is followed, one that no manoeuvre up to this explains is gated.
    #[serde(default = "default_max_accel")]
    pub max_accel_mps2: f64,
    /// Filter: gate on the squared Mahalanobis distance (3 dof; 16.27 = 99.9 %).
    #[serde(default = "default_gate")]
    pub gate_chi2: f64,
    /// Filter: how late a fix may arrive and still be fused at its capture time (s).
    #[serde(default = "default_history")]
    pub history_s: f64,
    /// Filter: an extra 1-sigma error (m, per axis) added in quadrature to every fix's claimed
    /// uncertainty, which already holds the map's errors from the database's manifest (default 0).
    pub map_sigma_m: Option<f64>,
    /// Filter: smallest 1-sigma error credited to a fix (m).
    #[serde(default = "default_floor")]
    pub fix_sigma_floor_m: f64,
    /// GNSS check (spoofing and jamming alarm, with the autopilot's GPS_RAW_INT): a GNSS fix
    /// farther from ours than this many sigmas of both (Mahalanobis, 2 dof; 0 = off) ...
    #[serde(default = "default_gnss_sigma")]
    pub gnss_check_sigma: f64,
    /// ... for this long raises the alarm; no 3D GNSS fix for this long is a loss.
    #[serde(default = "default_gnss_hold")]
    pub gnss_check_s: f64,
    /// Seconds between SET_GPS_GLOBAL_ORIGIN repeats in the local-frame modes.
    #[serde(default = "default_origin_interval")]
    pub origin_interval_s: f64,
}

fn default_output() -> Output {
    Output::GpsInput
}
fn default_system() -> u8 {
    1
}
fn default_component() -> u8 {
    197
}
fn default_out_rate() -> f64 {
    10.0
}
fn default_max_sigma() -> f64 {
    50.0
}
fn default_uere() -> f64 {
    3.0
}
fn default_cam_pitch() -> f64 {
    90.0
}
fn default_attitude_prior() -> f64 {
    2.0
}
fn default_attitude_check() -> f64 {
    15.0
}
fn default_baro_check() -> f64 {
    20.0
}
fn default_accel() -> f64 {
    geoloc_core::filter::FilterConfig::default().accel_sigma_mps2
}
fn default_vaccel() -> f64 {
    geoloc_core::filter::FilterConfig::default().vertical_accel_sigma_mps2
}
fn default_max_accel() -> f64 {
    geoloc_core::filter::FilterConfig::default().max_accel_mps2
}
fn default_gate() -> f64 {
    geoloc_core::filter::FilterConfig::default().gate_chi2
}
fn default_history() -> f64 {
    geoloc_core::filter::FilterConfig::default().history_s
}
fn default_floor() -> f64 {
    geoloc_core::filter::FilterConfig::default().fix_sigma_floor_m
}
fn default_gnss_sigma() -> f64 {
    5.0
}
fn default_gnss_hold() -> f64 {
    2.0
}
fn default_origin_interval() -> f64 {
    10.0
}

impl MavlinkSection {
    /// The autopilot (always set once the config is validated).
    pub fn autopilot(&self) -> Autopilot {
        self.autopilot.unwrap_or(Autopilot::Generic)
    }

    pub(super) fn validate(&self) -> Result<(), Refusal> {
        let kinds = [
            "serial:",
            "udpout:",
            "udpin:",
            "udpbcast:",
            "tcpout:",
            "tcpin:",
        ];
        if !kinds.iter().any(|k| self.endpoint.starts_with(k)) {
            return Err(format!(
                "[mavlink] endpoint '{}' must start with one of {}",
                self.endpoint,
                kinds.join(" ")
            )
            .into());
        }
        if !(5.0..=50.0).contains(&self.rate_hz) {
            return Err("[mavlink] rate_hz must be in 5..=50".into());
        }
        let positive = [
            ("max_sigma_h_m", self.max_sigma_h_m),
            ("uere_m", self.uere_m),
            ("accel_sigma_mps2", self.accel_sigma_mps2),
            ("vertical_accel_sigma_mps2", self.vertical_accel_sigma_mps2),
            ("gate_chi2", self.gate_chi2),
            ("max_accel_mps2", self.max_accel_mps2),
            ("history_s", self.history_s),
            ("origin_interval_s", self.origin_interval_s),
            ("gnss_check_s", self.gnss_check_s),
        ];
        for (k, v) in positive {
            if !(v.is_finite() && v > 0.0) {
                return Err(format!("[mavlink] {k} must be a positive number").into());
            }
        }
        for (k, v) in [
            ("attitude_check_deg", self.attitude_check_deg),
            ("attitude_prior_sigma_deg", self.attitude_prior_sigma_deg),
            ("baro_check_m", self.baro_check_m),
            ("fix_sigma_floor_m", self.fix_sigma_floor_m),
            ("map_sigma_m", self.map_sigma_m.unwrap_or(0.0)),
            ("gnss_check_sigma", self.gnss_check_sigma),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(format!("[mavlink] {k} must be >= 0").into());
            }
        }
        if !(0.0..=90.0).contains(&self.camera_pitch_deg) {
            return Err("[mavlink] camera_pitch_deg must be in 0..=90".into());
        }
        let Some(autopilot) = self.autopilot else {
            return Err(
                "[mavlink] autopilot is required: \"ardupilot\", \"px4\" or \"generic\" (the frames, \
                 fields and rates each accepts differ; see launch/README.md)"
                    .into(),
            );
        };
        autopilot.check(self.output, self.rate_hz)?;
        if self.output.is_gnss() {
            let baud = self
                .endpoint
                .strip_prefix("serial:")
                .and_then(|r| r.rsplit_once(':'))
                .and_then(|(_, b)| b.parse::<f64>().ok())
                .ok_or_else(|| {
                    format!(
                        "[mavlink] output = \"{}\" (GPS emulation) needs endpoint = \"serial:PATH:BAUD\", not '{}'",
                        self.output.name(),
                        self.endpoint
                    )
                })?;
            // 10 bits a byte (8N1), at most 80 % of the line.
            let need = self.output.bytes_per_fix() as f64 * self.rate_hz * 10.0;
            if need > 0.8 * baud {
                return Err(format!(
                    "[mavlink] {} at rate_hz = {} needs about {need:.0} baud; the port runs at {baud}: \
                     raise the baud rate (and the flight controller's) or lower rate_hz",
                    self.output.name(),
                    self.rate_hz
                ).into());
            }
        }
        Ok(())
    }
}
