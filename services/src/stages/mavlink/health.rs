//! What the autopilot and the pilot see of the localiser (part of the mavlink stage): HEARTBEAT's
//! `system_status` follows the flow of fixes, and STATUSTEXT says, rate-limited, when the bridge
//! starts, when fixes stop and come back, when frames stop arriving at all, and when the filter
//! relocalises (a jump, with the messages' `reset_counter` bumped).

use std::collections::VecDeque;
use std::time::{Duration, Instant};

use mavlink::dialects::common::{self as mav, MavMessage, MavSeverity, MavState};

/// No accepted fix for this long (after one): fixes are lost.
pub const LOST_AFTER: Duration = Duration::from_secs(3);
/// No pose message at all for this long: the camera pipeline has stopped.
pub const NO_FRAMES_AFTER: Duration = Duration::from_secs(3);
/// At most one STATUSTEXT per this long (a ground station shows each; MAVLink links are slow).
pub const TEXT_INTERVAL: Duration = Duration::from_millis(1000);
/// Texts waiting for the link (older ones are dropped first: the newest state matters).
const TEXT_QUEUE: usize = 8;

/// The localiser's state as the autopilot sees it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Condition {
    /// No fix yet (HEARTBEAT `MAV_STATE_STANDBY`).
    Starting,
    /// Fixes flow (`MAV_STATE_ACTIVE`).
    Active,
    /// Frames arrive but none is accepted (`MAV_STATE_CRITICAL`).
    Lost,
    /// No frames arrive at all (`MAV_STATE_CRITICAL`).
    NoFrames,
}

/// Health state and the STATUSTEXT queue.
#[derive(Debug)]
pub struct Health {
    started: Instant,
    condition: Condition,
    last_pose: Option<Instant>,
    last_fix: Option<Instant>,
    lost_since: Option<Instant>,
    texts: VecDeque<(MavSeverity, String)>,
    last_text: Option<Instant>,
    /// Counters for the summary.
    pub texts_sent: u64,
    pub texts_dropped: u64,
    pub relocalisations: u64,
    pub losses: u64,
}

impl Health {
    /// Starts in `Starting`, with a text saying what runs.
    pub fn new(now: Instant, what: &str) -> Self {
        let mut h = Health {
            started: now,
            condition: Condition::Starting,
            last_pose: None,
            last_fix: None,
            lost_since: None,
            texts: VecDeque::new(),
            last_text: None,
            texts_sent: 0,
            texts_dropped: 0,
            relocalisations: 0,
            losses: 0,
        };
        h.say(
            MavSeverity::MAV_SEVERITY_INFO,
            format!("geoloc: started, {what}"),
        );
        h
    }

    pub fn condition(&self) -> Condition {
        self.condition
    }

    /// A pose message arrived (accepted or not).
    pub fn on_pose(&mut self, now: Instant, accepted: bool) {
        self.last_pose = Some(now);
        if accepted {
            self.last_fix = Some(now);
        }
    }

    /// The filter was reset onto a fix `jump_m` from its prediction.
    pub fn on_relocalised(&mut self, jump_m: f64) {
        self.relocalisations += 1;
        self.say(
            MavSeverity::MAV_SEVERITY_WARNING,
            format!("geoloc: relocalised, jumped {jump_m:.0} m"),
        );
    }

    /// Re-evaluates the condition; a change is said once.
    pub fn tick(&mut self, now: Instant) {
        let since = |t: Option<Instant>| now.saturating_duration_since(t.unwrap_or(self.started));
        let next = if since(self.last_pose) >= NO_FRAMES_AFTER {
            Condition::NoFrames
        } else if self.last_fix.is_none() {
            Condition::Starting
        } else if since(self.last_fix) >= LOST_AFTER {
            Condition::Lost
        } else {
            Condition::Active
        };
        if next == self.condition {
            return;
        }
        let was = self.condition;
        self.condition = next;
        match next {
            Condition::Active => {
                let gap = self
                    .lost_since
                    .take()
                    .map(|t| {
                        format!(
                            " after {:.0} s",
                            now.saturating_duration_since(t).as_secs_f64()
                        )
                    })
                    .unwrap_or_default();
                self.say(
                    MavSeverity::MAV_SEVERITY_NOTICE,
                    if was == Condition::Starting {
                        "geoloc: first fix".to_string()
                    } else {
                        format!("geoloc: fixes back{gap}")
                    },
                );
            }
            Condition::Lost => {
                self.losses += 1;
                self.lost_since.get_or_insert(now - LOST_AFTER);
                self.say(
                    MavSeverity::MAV_SEVERITY_WARNING,
                    format!("geoloc: no fix for {} s", LOST_AFTER.as_secs()),
                );
            }
            Condition::NoFrames => {
                if self.last_fix.is_some() {
                    self.losses += 1;
                    self.lost_since
                        .get_or_insert(self.last_fix.unwrap_or(now).min(now));
                }
                self.say(
                    MavSeverity::MAV_SEVERITY_CRITICAL,
                    format!(
                        "geoloc: no frames for {} s (camera or pipeline)",
                        NO_FRAMES_AFTER.as_secs()
                    ),
                );
            }
            Condition::Starting => {}
        }
    }

    /// The condition's code in the autopilot service ([`geoloc_ipc_types::HEALTH_STATES`]).
    pub fn code(&self) -> u32 {
        match self.condition {
            Condition::Starting => 0,
            Condition::Active => 1,
            Condition::Lost => 2,
            Condition::NoFrames => 3,
        }
    }

    /// HEARTBEAT `system_status` of the current condition.
    pub fn system_status(&self) -> MavState {
        match self.condition {
            Condition::Starting => MavState::MAV_STATE_STANDBY,
            Condition::Active => MavState::MAV_STATE_ACTIVE,
            Condition::Lost | Condition::NoFrames => MavState::MAV_STATE_CRITICAL,
        }
    }

    /// Queues a text (said at most once a second, the newest kept).
    pub fn say(&mut self, severity: MavSeverity, text: String) {
        tracing::info!(stage = "mavlink", "{text}");
        if self.texts.len() >= TEXT_QUEUE {
            self.texts.pop_front();
            self.texts_dropped += 1;
        }
        self.texts.push_back((severity, text));
    }

    /// The next STATUSTEXT when the rate limit allows one; `sent` reports whether the link took it
    /// (a text not taken stays queued).
    pub fn next_text(&mut self, now: Instant, send: impl FnOnce(MavMessage) -> bool) {
        if self
            .last_text
            .is_some_and(|t| now.saturating_duration_since(t) < TEXT_INTERVAL)
        {
            return;
        }
        let Some((severity, text)) = self.texts.front().cloned() else {
            return;
        };
        let msg = MavMessage::STATUSTEXT(mav::STATUSTEXT_DATA {
            severity,
            text: text.as_str().into(),
            id: 0,
            chunk_seq: 0,
        });
        if send(msg) {
            self.texts.pop_front();
            self.texts_sent += 1;
            self.last_text = Some(now);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_condition_follows_the_fixes_and_each_change_is_said_once() {
        let t0 = Instant::now();
        let mut h = Health::new(t0, "test");
        assert_eq!(h.system_status(), MavState::MAV_STATE_STANDBY);
        let at = |s: f64| t0 + Duration::from_secs_f64(s);
        // Frames and fixes at 4 Hz for 2 s.
        for k in 0..8 {
            h.on_pose(at(k as f64 * 0.25), true);
            h.tick(at(k as f64 * 0.25));
        }
        assert_eq!(h.condition(), Condition::Active);
        // Frames keep coming, none accepted: lost after 3 s.
        for k in 8..40 {
            h.on_pose(at(k as f64 * 0.25), false);
            h.tick(at(k as f64 * 0.25));
        }
        assert_eq!(h.condition(), Condition::Lost);
        assert_eq!(h.system_status(), MavState::MAV_STATE_CRITICAL);
        h.on_pose(at(10.0), true);
        h.tick(at(10.0));
        assert_eq!(h.condition(), Condition::Active);
        // Nothing at all for 3 s.
        h.tick(at(13.5));
        assert_eq!(h.condition(), Condition::NoFrames);
        assert_eq!(
            geoloc_ipc_types::HEALTH_STATES[h.code() as usize],
            "no_frames"
        );
        h.on_relocalised(42.4);
        let mut texts = Vec::new();
        for k in 0..20 {
            h.next_text(at(14.0 + k as f64 * 0.5), |m| {
                if let MavMessage::STATUSTEXT(s) = m {
                    texts.push(s.text.to_str().unwrap_or("").to_string());
                }
                true
            });
        }
        assert_eq!(
            texts,
            [
                "geoloc: started, test",
                "geoloc: first fix",
                "geoloc: no fix for 3 s",
                "geoloc: fixes back after 8 s",
                "geoloc: no frames for 3 s (camera or pipeline)",
                "geoloc: relocalised, jumped 42 m",
            ]
        );
        assert_eq!((h.losses, h.relocalisations, h.texts_sent), (2, 1, 6));
    }

    #[test]
    fn texts_are_rate_limited_and_kept_until_the_link_takes_them() {
        let t0 = Instant::now();
        let mut h = Health::new(t0, "x");
        let mut n = 0;
        // The link is down: nothing taken, nothing lost.
        h.next_text(t0, |_| false);
        assert_eq!(h.texts_sent, 0);
        for _ in 0..5 {
            h.next_text(t0, |_| {
                n += 1;
                true
            });
        }
        assert_eq!((n, h.texts_sent), (1, 1), "one per second");
        for k in 0..20 {
            h.on_relocalised(k as f64);
        }
        assert_eq!(h.texts_dropped, 12, "a bounded queue keeps the newest 8");
    }
}
