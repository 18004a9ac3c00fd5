//! GNSS alongside (part of the mavlink stage): while the autopilot still has a GNSS receiver, each
//! of our accepted fixes is compared with the receiver's raw track (GPS_RAW_INT, interpolated at the
//! fix's capture time) under both covariances — the fix's own, not the filter's prediction, whose
//! uncertainty between fixes would hide a slow drag. A disagreement beyond `gnss_check_sigma` held
//! for `gnss_check_s` raises a spoofing alarm; no 3D GNSS fix for `gnss_check_s` is a loss
//! (jamming). Each change is said by STATUSTEXT (with what
//! our fixes claim meanwhile) and carried in the `autopilot` service (`AutopilotMsg::gnss_state`).
//! The autopilot's own fused position (GLOBAL_POSITION_INT) is never used: it may hold our fixes.

use std::collections::VecDeque;
use std::time::Duration;

use geoloc_core::geodesy::{EnuFrame, Geodetic};
use mavlink::dialects::common::MavSeverity;

/// A GPS_RAW_INT as received.
#[derive(Debug, Clone, Copy, Default)]
pub struct GnssRaw {
    /// Monotonic time of the fix: its own UNIX time through the autopilot's SYSTEM_TIME when both
    /// are known (`timing_sigma_s` small), else the receive time.
    pub t_ns: u64,
    /// The message's `time_usec` (UNIX time of the fix, or the autopilot's boot time).
    pub time_usec: u64,
    /// 1-sigma error of `t_ns` (s).
    pub timing_sigma_s: f64,
    pub lat_deg: f64,
    pub lon_deg: f64,
    pub alt_m: f64,
    /// 0-1 no fix, 2 2D, 3+ 3D and better.
    pub fix_type: u8,
    /// 1-sigma horizontal accuracy (m): `h_acc` when the receiver gives it, else HDOP x UERE.
    pub sigma_h_m: f64,
}

/// The check's state (`GNSS_STATES` codes).
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum GnssState {
    None = 0,
    Agrees = 1,
    Disagrees = 2,
    SpoofingAlarm = 3,
    Lost = 4,
}

/// One of our accepted fixes, as the check needs it.
#[derive(Debug, Clone, Copy)]
pub struct OurFix {
    /// Capture time (monotonic).
    pub t_ns: u64,
    pub enu: [f64; 3],
    /// The fix's claimed horizontal 1-sigma (m, both axes together).
    pub sigma_h_m: f64,
    /// The vehicle's speed (m/s, from the filter): the receiver's timing error at it.
    pub speed_mps: f64,
}

/// GNSS samples kept to interpolate the receiver's track at a fix's capture time (at 10 Hz, 6 s).
const TRACK: usize = 64;

/// Settings of the check.
#[derive(Debug, Clone, Copy)]
pub struct CheckConfig {
    /// Disagreement threshold (Mahalanobis distance, 2 dof; 0 = the check is off).
    pub sigma: f64,
    /// How long a disagreement (or a loss) must last before the alarm.
    pub hold: Duration,
    /// 1-sigma timing error of a GNSS fix dated by its arrival (s; a fix dated by its own time
    /// carries its own): its error at the vehicle's speed is added to the GNSS sigma.
    pub latency_s: f64,
}

/// One compared sample (a row of `gnss.csv`).
#[derive(Debug, Clone, Copy)]
pub struct Comparison {
    pub offset_m: f64,
    pub offset_sigma: f64,
    pub state: GnssState,
}

/// The check over time.
#[derive(Debug)]
pub struct GnssCheck {
    cfg: CheckConfig,
    state: GnssState,
    disagree_since: Option<u64>,
    agree_since: Option<u64>,
    no_fix_since: Option<u64>,
    last_sample_ns: Option<u64>,
    last: Option<Comparison>,
    /// Recent 3D GNSS fixes: (time, ENU position, sigma, timing sigma).
    track: VecDeque<(u64, [f64; 3], f64, f64)>,
    /// Counters for the summary.
    pub samples: u64,
    pub compared: u64,
    pub disagreeing: u64,
    pub alarms: u64,
    pub losses: u64,
    pub first_alarm_ns: Option<u64>,
    pub first_loss_ns: Option<u64>,
}

fn gap(now: u64, since: u64) -> Duration {
    Duration::from_nanos(now.saturating_sub(since))
}

impl GnssCheck {
    pub fn new(cfg: CheckConfig) -> Self {
        GnssCheck {
            cfg,
            state: GnssState::None,
            disagree_since: None,
            agree_since: None,
            no_fix_since: None,
            last_sample_ns: None,
            last: None,
            track: VecDeque::new(),
            samples: 0,
            compared: 0,
            disagreeing: 0,
            alarms: 0,
            losses: 0,
            first_alarm_ns: None,
            first_loss_ns: None,
        }
    }

    pub fn state(&self) -> GnssState {
        self.state
    }

    pub fn last(&self) -> Option<Comparison> {
        self.last
    }

    /// A GNSS sample: kept for the comparison, and watched for a loss. `ours_sigma_h_m` is what
    /// our fixes claim now (for the text).
    pub fn on_sample(
        &mut self,
        g: &GnssRaw,
        frame: &EnuFrame,
        ours_sigma_h_m: Option<f64>,
    ) -> Option<(MavSeverity, String)> {
        self.samples += 1;
        self.last_sample_ns = Some(g.t_ns);
        if g.fix_type < 3 {
            self.no_fix_since.get_or_insert(g.t_ns);
            return self.update(g.t_ns, None, ours_sigma_h_m);
        }
        self.no_fix_since = None;
        let p = frame.to_enu(Geodetic {
            lat_deg: g.lat_deg,
            lon_deg: g.lon_deg,
            alt_m: g.alt_m,
        });
        if self.track.len() >= TRACK {
            self.track.pop_front();
        }
        let sigma = if g.sigma_h_m.is_finite() {
            g.sigma_h_m
        } else {
            5.0
        };
        let timing = if g.timing_sigma_s > 0.0 {
            g.timing_sigma_s
        } else {
            self.cfg.latency_s
        };
        // A sample older than the newest (a time base that moved) is not kept.
        if self.track.back().is_none_or(|b| g.t_ns > b.0) {
            self.track.push_back((g.t_ns, p, sigma, timing));
        }
        if self.state == GnssState::Lost {
            self.state = GnssState::Agrees;
            return Some((MavSeverity::MAV_SEVERITY_NOTICE, "geoloc: GNSS back".into()));
        }
        None
    }

    /// The receiver's track at `t` (linear between samples at most 1 s apart; the newest if `t`
    /// is at most 0.3 s after it, its timing error grown by the gap), its sigma and timing sigma.
    fn track_at(&self, t: u64) -> Option<([f64; 3], f64, f64)> {
        let newest = self.track.back()?;
        if t >= newest.0 {
            let late = (t - newest.0) as f64 * 1e-9;
            return (late <= 0.3).then_some((newest.1, newest.2, newest.3.hypot(late)));
        }
        let k = self.track.iter().position(|s| s.0 > t)?;
        let (a, b) = (self.track.get(k.checked_sub(1)?)?, self.track.get(k)?);
        if b.0 - a.0 > 1_000_000_000 {
            return None;
        }
        let f = (t - a.0) as f64 / (b.0 - a.0).max(1) as f64;
        Some((
            [0, 1, 2].map(|i| a.1[i] + f * (b.1[i] - a.1[i])),
            a.2.max(b.2),
            a.3.max(b.3),
        ))
    }

    /// One of our accepted fixes against the receiver's track at its capture time. Returns the
    /// comparison (None without GNSS around that time) and a text when the state changed.
    pub fn on_fix(&mut self, f: &OurFix) -> (Option<Comparison>, Option<(MavSeverity, String)>) {
        let Some((p, sigma_gnss, timing)) = self.track_at(f.t_ns) else {
            return (None, None);
        };
        let (de, dn) = (p[0] - f.enu[0], p[1] - f.enu[1]);
        let lag = f.speed_mps * timing;
        // Per axis: half our horizontal variance, the receiver's (taken per axis: conservative),
        // and its timing error at speed.
        let var = f.sigma_h_m * f.sigma_h_m / 2.0 + sigma_gnss * sigma_gnss + lag * lag;
        self.compared += 1;
        let c = Comparison {
            offset_m: de.hypot(dn),
            offset_sigma: ((de * de + dn * dn) / var.max(1e-6)).sqrt(),
            state: self.state,
        };
        let text = self.update(f.t_ns, Some(c), Some(f.sigma_h_m));
        let c = Comparison {
            state: self.state,
            ..c
        };
        self.last = Some(c);
        (Some(c), text)
    }

    /// No sample at all for `hold` after some: the receiver is gone (jammed, unplugged).
    pub fn tick(
        &mut self,
        now_ns: u64,
        ours_sigma_h_m: Option<f64>,
    ) -> Option<(MavSeverity, String)> {
        let silent = self
            .last_sample_ns
            .is_some_and(|t| gap(now_ns, t) >= self.cfg.hold);
        if silent && self.state != GnssState::Lost {
            self.no_fix_since.get_or_insert(now_ns);
            return self.update(now_ns, None, ours_sigma_h_m);
        }
        None
    }

    fn ours_text(ours_sigma_h_m: Option<f64>) -> String {
        match ours_sigma_h_m {
            Some(s) => format!("vision fixes take over (sigma {s:.1} m)"),
            None => "no vision fix either".into(),
        }
    }

    fn update(
        &mut self,
        t: u64,
        c: Option<Comparison>,
        ours: Option<f64>,
    ) -> Option<(MavSeverity, String)> {
        let was = self.state;
        if let Some(since) = self.no_fix_since {
            if gap(t, since) >= self.cfg.hold
                || self
                    .last_sample_ns
                    .is_some_and(|l| gap(t, l) >= self.cfg.hold)
            {
                self.state = GnssState::Lost;
            }
        } else if let Some(c) = c {
            if c.offset_sigma > self.cfg.sigma {
                self.disagreeing += 1;
                self.agree_since = None;
                let since = *self.disagree_since.get_or_insert(t);
                self.state =
                    if gap(t, since) >= self.cfg.hold || self.state == GnssState::SpoofingAlarm {
                        GnssState::SpoofingAlarm
                    } else {
                        GnssState::Disagrees
                    };
            } else {
                self.disagree_since = None;
                let since = *self.agree_since.get_or_insert(t);
                // An alarm clears only after agreeing for as long as it took to raise it.
                if self.state != GnssState::SpoofingAlarm || gap(t, since) >= self.cfg.hold {
                    self.state = GnssState::Agrees;
                }
            }
        }
        if self.state == was {
            return None;
        }
        match self.state {
            GnssState::SpoofingAlarm => {
                self.alarms += 1;
                self.first_alarm_ns.get_or_insert(t);
                let (m, k) = c.map_or((f64::NAN, f64::NAN), |c| (c.offset_m, c.offset_sigma));
                Some((
                    MavSeverity::MAV_SEVERITY_CRITICAL,
                    format!(
                        "geoloc: GNSS {m:.0} m off ({k:.0} sigma) {:.0} s: spoofed? {}",
                        self.cfg.hold.as_secs_f64(),
                        Self::ours_text(ours)
                    ),
                ))
            }
            GnssState::Lost => {
                self.losses += 1;
                self.first_loss_ns.get_or_insert(t);
                Some((
                    MavSeverity::MAV_SEVERITY_CRITICAL,
                    format!("geoloc: GNSS lost (jammed?): {}", Self::ours_text(ours)),
                ))
            }
            GnssState::Agrees if matches!(was, GnssState::SpoofingAlarm | GnssState::Lost) => {
                Some((
                    MavSeverity::MAV_SEVERITY_NOTICE,
                    "geoloc: GNSS agrees with vision again".into(),
                ))
            }
            _ => None,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn check() -> GnssCheck {
        GnssCheck::new(CheckConfig {
            sigma: 5.0,
            hold: Duration::from_secs(2),
            latency_s: 0.2,
        })
    }

    #[test]
    fn a_dragged_track_raises_the_alarm_a_true_one_does_not_and_a_loss_is_said() {
        let frame = EnuFrame::new(Geodetic {
            lat_deg: 47.0,
            lon_deg: 8.0,
            alt_m: 0.0,
        });
        let mut check = check();
        let sample = |t_s: f64, e: f64, n: f64, fix: u8| {
            let g = frame.to_geodetic([e, n, 100.0]);
            GnssRaw {
                t_ns: (t_s * 1e9) as u64,
                time_usec: 0,
                timing_sigma_s: 0.0,
                lat_deg: g.lat_deg,
                lon_deg: g.lon_deg,
                alt_m: g.alt_m,
                fix_type: fix,
                sigma_h_m: 1.5,
            }
        };
        // The vehicle flies east at 5 m/s; GNSS at 5 Hz, our fixes at 2 Hz (captured 0.3 s before
        // they are compared).
        let fix = |t_s: f64| OurFix {
            t_ns: (t_s * 1e9) as u64,
            enu: [5.0 * t_s, 0.0, 100.0],
            sigma_h_m: 1.0,
            speed_mps: 5.0,
        };
        let mut texts = Vec::new();
        let mut alarm_at = None;
        for k in 0..250 {
            let t = k as f64 * 0.2;
            // Truthful (0.5 m off) for 20 s, dragged east at 1 m/s from 20 s, no fix from 45 s.
            let drag = if t >= 20.0 { t - 20.0 } else { 0.0 };
            let fix_type = if t >= 45.0 { 1 } else { 3 };
            texts.extend(check.on_sample(
                &sample(t, 5.0 * t + 0.5 + drag, -0.3, fix_type),
                &frame,
                Some(1.0),
            ));
            if k % 5 == 2 {
                let (_, txt) = check.on_fix(&fix(t - 0.3));
                texts.extend(txt);
            }
            if t < 20.0 {
                assert_eq!(check.alarms, 0, "false alarm at {t}");
            }
            if check.state() == GnssState::SpoofingAlarm && alarm_at.is_none() {
                alarm_at = Some(t - 20.0);
            }
        }
        // Per axis sqrt(0.5 + 2.25 + 1) = 1.94 m: 5 sigma = 9.7 m, reached at about 9.7 s, held 2 s.
        let at = alarm_at.expect("alarm");
        assert!((10.0..=13.5).contains(&at), "{at}");
        assert_eq!(check.state(), GnssState::Lost);
        assert!(
            texts
                .iter()
                .any(|(_, t)| t.starts_with("geoloc: GNSS lost")),
            "{texts:?}"
        );
        assert!(
            texts.iter().any(|(_, t)| t.contains("spoofed?")),
            "{texts:?}"
        );
        assert_eq!((check.alarms, check.losses), (1, 1));
    }

    #[test]
    fn silence_after_samples_is_a_loss_and_no_gnss_is_no_comparison() {
        let mut check = check();
        let frame = EnuFrame::new(Geodetic {
            lat_deg: 0.0,
            lon_deg: 0.0,
            alt_m: 0.0,
        });
        let f = OurFix {
            t_ns: 1_000_000_000,
            enu: [0.0; 3],
            sigma_h_m: 1.0,
            speed_mps: 0.0,
        };
        assert!(check.on_fix(&f).0.is_none(), "nothing to compare with");
        let g = GnssRaw {
            t_ns: 1_000_000_000,
            fix_type: 3,
            sigma_h_m: 1.0,
            ..Default::default()
        };
        check.on_sample(&g, &frame, None);
        assert!(check.tick(2_000_000_000, None).is_none());
        let t = check.tick(3_100_000_000, None).expect("loss said");
        assert!(t.1.contains("no vision fix either"), "{t:?}");
        assert_eq!(check.state(), GnssState::Lost);
    }
}
