//! GNSS alongside (part of the mavlink stage): while the autopilot still has a GNSS receiver, its
//! raw fixes (GPS_RAW_INT) are compared with our filtered position under both covariances. A
//! disagreement beyond `gnss_check_sigma` held for `gnss_check_s` raises a spoofing alarm; no 3D
//! GNSS fix for `gnss_check_s` is a loss (jamming). Each change is said by STATUSTEXT (with what
//! our fixes claim meanwhile) and carried in the `autopilot` service (`AutopilotMsg::gnss_state`).
//! The autopilot's own fused position (GLOBAL_POSITION_INT) is never used: it may hold our fixes.

use std::time::Duration;

use geoloc_core::filter::State;
use geoloc_core::geodesy::{EnuFrame, Geodetic};
use mavlink::dialects::common::MavSeverity;

/// A GPS_RAW_INT as received.
#[derive(Debug, Clone, Copy, Default)]
pub struct GnssRaw {
    /// Monotonic receive time.
    pub t_ns: u64,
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

/// Settings of the check.
#[derive(Debug, Clone, Copy)]
pub struct CheckConfig {
    /// Disagreement threshold (Mahalanobis distance, 2 dof; 0 = the check is off).
    pub sigma: f64,
    /// How long a disagreement (or a loss) must last before the alarm.
    pub hold: Duration,
    /// Latency between the receiver's fix and its arrival here (s): its error at the vehicle's
    /// speed is added to the GNSS sigma.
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

    /// A GNSS sample, with our filtered state at its receive time (None before our first fix).
    /// Returns the comparison and a text to say when the state changed.
    pub fn on_sample(
        &mut self,
        g: &GnssRaw,
        ours: Option<&State>,
        frame: &EnuFrame,
    ) -> (Option<Comparison>, Option<(MavSeverity, String)>) {
        self.samples += 1;
        self.last_sample_ns = Some(g.t_ns);
        if g.fix_type < 3 {
            self.no_fix_since.get_or_insert(g.t_ns);
            return (None, self.update(g.t_ns, None, ours));
        }
        self.no_fix_since = None;
        let Some(s) = ours else {
            return (None, self.update(g.t_ns, None, ours));
        };
        let p = frame.to_enu(Geodetic {
            lat_deg: g.lat_deg,
            lon_deg: g.lon_deg,
            alt_m: g.alt_m,
        });
        let [e, n, _] = s.position();
        let (de, dn) = (p[0] - e, p[1] - n);
        let [ve, vn, _] = s.velocity();
        let lag = ve.hypot(vn) * self.cfg.latency_s;
        let extra = g.sigma_h_m * g.sigma_h_m + lag * lag + s.conflict_m2[0] / 2.0;
        // Ours (E, N block) plus the receiver's, isotropic.
        let (a, b, d) = (s.p[(0, 0)] + extra, s.p[(0, 1)], s.p[(1, 1)] + extra);
        let det = a * d - b * b;
        let m2 = if det > 0.0 {
            (d * de * de - 2.0 * b * de * dn + a * dn * dn) / det
        } else {
            f64::INFINITY
        };
        self.compared += 1;
        let c = Comparison {
            offset_m: de.hypot(dn),
            offset_sigma: m2.max(0.0).sqrt(),
            state: self.state,
        };
        let text = self.update(g.t_ns, Some(c), ours);
        let c = Comparison {
            state: self.state,
            ..c
        };
        self.last = Some(c);
        (Some(c), text)
    }

    /// No sample at all for `hold` after some: the receiver is gone (jammed, unplugged).
    pub fn tick(&mut self, now_ns: u64, ours: Option<&State>) -> Option<(MavSeverity, String)> {
        let silent = self
            .last_sample_ns
            .is_some_and(|t| gap(now_ns, t) >= self.cfg.hold);
        if silent && self.state != GnssState::Lost {
            self.no_fix_since.get_or_insert(now_ns);
            return self.update(now_ns, None, ours);
        }
        None
    }

    fn ours_text(ours: Option<&State>) -> String {
        match ours {
            Some(s) => format!("vision fixes take over (sigma {:.1} m)", s.sigma_h_m()),
            None => "no vision fix either".into(),
        }
    }

    fn update(
        &mut self,
        t: u64,
        c: Option<Comparison>,
        ours: Option<&State>,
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
    use nalgebra::{Matrix6, Vector6};

    fn ours(e: f64, n: f64, sigma: f64) -> State {
        State {
            t_ns: 0,
            x: Vector6::new(e, n, 100.0, 0.0, 5.0, 0.0),
            p: Matrix6::identity() * (sigma * sigma / 2.0),
            last_sequence: 0,
            conflict_m2: [0.0; 2],
        }
    }

    #[test]
    fn a_dragged_track_raises_the_alarm_a_true_one_does_not_and_a_loss_is_said() {
        let origin = Geodetic {
            lat_deg: 47.0,
            lon_deg: 8.0,
            alt_m: 0.0,
        };
        let frame = EnuFrame::new(origin);
        let mut check = GnssCheck::new(CheckConfig {
            sigma: 5.0,
            hold: Duration::from_secs(2),
            latency_s: 0.2,
        });
        let sample = |t_s: f64, e: f64, n: f64, fix: u8| {
            let g = frame.to_geodetic([e, n, 100.0]);
            GnssRaw {
                t_ns: (t_s * 1e9) as u64,
                lat_deg: g.lat_deg,
                lon_deg: g.lon_deg,
                alt_m: g.alt_m,
                fix_type: fix,
                sigma_h_m: 1.5,
            }
        };
        let mut texts = Vec::new();
        // 20 s truthful (within 1 m), then dragged east at 1 m/s.
        for k in 0..100 {
            let t = k as f64 * 0.2;
            let (_, txt) =
                check.on_sample(&sample(t, 0.7, -0.5, 3), Some(&ours(0.0, 0.0, 1.0)), &frame);
            texts.extend(txt);
        }
        assert_eq!(check.alarms, 0, "no false alarm on the truthful part");
        assert_eq!(check.state(), GnssState::Agrees);
        let mut alarm_at = None;
        for k in 0..100 {
            let t = 20.0 + k as f64 * 0.2;
            let drag = k as f64 * 0.2;
            check.on_sample(&sample(t, drag, 0.0, 3), Some(&ours(0.0, 0.0, 1.0)), &frame);
            if check.state() == GnssState::SpoofingAlarm && alarm_at.is_none() {
                alarm_at = Some(t - 20.0);
            }
        }
        // sqrt(0.5 + 2.25 + 0.04 + 0.5) = 1.81 m per axis: 5 sigma = 9 m, reached at 9 s, then 2 s held.
        let at = alarm_at.expect("alarm");
        assert!((10.0..=12.0).contains(&at), "{at}");
        // Jammed: no 3D fix.
        for k in 0..20 {
            let t = 40.0 + k as f64 * 0.2;
            let (_, txt) =
                check.on_sample(&sample(t, 0.0, 0.0, 1), Some(&ours(0.0, 0.0, 1.0)), &frame);
            texts.extend(txt);
        }
        assert_eq!(check.state(), GnssState::Lost);
        assert!(
            texts
                .iter()
                .any(|(_, t)| t.starts_with("geoloc: GNSS lost")),
            "{texts:?}"
        );
        assert_eq!((check.alarms, check.losses), (1, 1));
    }

    #[test]
    fn silence_after_samples_is_a_loss() {
        let mut check = GnssCheck::new(CheckConfig {
            sigma: 5.0,
            hold: Duration::from_secs(2),
            latency_s: 0.2,
        });
        let frame = EnuFrame::new(Geodetic {
            lat_deg: 0.0,
            lon_deg: 0.0,
            alt_m: 0.0,
        });
        let g = GnssRaw {
            t_ns: 1_000_000_000,
            fix_type: 3,
            sigma_h_m: 1.0,
            ..Default::default()
        };
        check.on_sample(&g, Some(&ours(0.0, 0.0, 1.0)), &frame);
        assert!(check.tick(2_000_000_000, None).is_none());
        let t = check.tick(3_100_000_000, None).expect("loss said");
        assert!(t.1.contains("no vision fix either"), "{t:?}");
        assert_eq!(check.state(), GnssState::Lost);
    }
}
