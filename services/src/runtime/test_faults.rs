//! Faults a stage can be told to have, for tests only, so that the soak's bounds can be shown to
//! fail: a memory leak, a slow start and a capture that loses frames when it resumes, each read
//! from an environment variable when the stage starts. Unset (as on any vehicle), they do nothing.

use std::time::{Duration, Instant};

/// Leak this many KB of private memory per minute (written, so it is resident).
pub const LEAK_ENV: &str = "GEOLOC_TEST_LEAK_KB_PER_MIN";
/// Handle no frame for this many seconds after the stage opened (heartbeats go on).
pub const SLOW_START_ENV: &str = "GEOLOC_TEST_SLOW_START_S";

/// A capture resuming after a restart skips this many frames (frames lost over a restart).
pub const SKIP_ON_RESUME_ENV: &str = "GEOLOC_TEST_SKIP_ON_RESUME";

/// The frames a resuming capture skips as the environment asks (0 without it), with a warning.
pub fn skip_on_resume() -> usize {
    match positive(SKIP_ON_RESUME_ENV) {
        Some(n) => {
            tracing::warn!(
                stage = "capture",
                "{SKIP_ON_RESUME_ENV}={n}: skipping {n} frames on resume on purpose (a test)"
            );
            n as usize
        }
        None => 0,
    }
}

fn positive(var: &str) -> Option<f64> {
    std::env::var(var)
        .ok()
        .and_then(|v| v.trim().parse::<f64>().ok())
        .filter(|v| v.is_finite() && *v > 0.0)
}

/// A deliberate leak: memory held for ever, growing at the set rate.
pub struct Leak {
    kb_per_min: f64,
    since: Instant,
    held: Vec<Vec<u8>>,
    held_kb: f64,
}

impl Leak {
    /// The leak the environment asks for, if any (with a warning in the log: never in flight).
    pub fn from_env(stage: &str) -> Option<Self> {
        let kb_per_min = positive(LEAK_ENV)?;
        tracing::warn!(
            stage,
            "{LEAK_ENV}={kb_per_min}: leaking memory on purpose (a test)"
        );
        Some(Self {
            kb_per_min,
            since: Instant::now(),
            held: Vec::new(),
            held_kb: 0.0,
        })
    }

    /// Leaks what the time since the start calls for.
    pub fn tick(&mut self) {
        const BLOCK: usize = 64 * 1024;
        let due = self.since.elapsed().as_secs_f64() / 60.0 * self.kb_per_min;
        while self.held_kb + (BLOCK / 1024) as f64 <= due {
            let mut b = vec![0u8; BLOCK];
            for x in b.iter_mut().step_by(4096) {
                *x = 1;
            }
            self.held.push(b);
            self.held_kb += (BLOCK / 1024) as f64;
        }
    }
}

/// Waits as the environment asks (a stage slow to become ready: loading, warming up), calling
/// `beat` every 100 ms meanwhile, so the launcher sees a live stage that handles no frame yet.
pub fn slow_start(stage: &str, mut beat: impl FnMut()) {
    if let Some(s) = positive(SLOW_START_ENV) {
        tracing::warn!(
            stage,
            "{SLOW_START_ENV}={s}: handling no frame for {s} s after the start on purpose (a test)"
        );
        let t = Instant::now();
        while t.elapsed().as_secs_f64() < s.min(60.0) {
            beat();
            std::thread::sleep(Duration::from_millis(100));
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_leak_holds_what_its_rate_calls_for() {
        let mut l = Leak {
            kb_per_min: 6000.0,
            since: Instant::now() - Duration::from_secs(30),
            held: Vec::new(),
            held_kb: 0.0,
        };
        l.tick();
        // 30 s at 6000 KB/min: 3000 KB, in 64 KB blocks.
        assert!((l.held_kb - 2944.0).abs() < 65.0, "{}", l.held_kb);
        assert_eq!(l.held.len() as f64 * 64.0, l.held_kb);
    }
}
