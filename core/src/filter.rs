//! The filter between image fixes: a constant-velocity Kalman filter in the database's ENU frame
//! that fuses each fix at its capture time (fixes arrive late and out of order: a short history
//! of fixes is kept and replayed), gates outliers by Mahalanobis distance, re-initialises after a
//! run of rejected fixes that agree with each other, and predicts the state at any later time with
//! a covariance that grows between fixes.

use std::collections::VecDeque;

use nalgebra::{Matrix3, Matrix6, SMatrix, Vector3, Vector6};

/// Filter settings (the `[mavlink]` section of the pipeline config carries them).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FilterConfig {
    /// White-noise acceleration (1 sigma, m/s^2) of the horizontal motion model (3 = 0.3 g, a
    /// multirotor manoeuvring; lower it for a fixed-wing cruise).
    pub accel_sigma_mps2: f64,
    /// The same for the vertical axis.
    pub vertical_accel_sigma_mps2: f64,
    /// Gate on the squared Mahalanobis distance of a fix's position innovation (3 degrees of
    /// freedom; 16.27 = 99.9 %), against the prediction widened by a manoeuvre at `max_accel_mps2`:
    /// a fix is an outlier only if no plausible manoeuvre explains it.
    pub gate_chi2: f64,
    /// A fix farther than this (squared Mahalanobis distance, 7.81 = 95 %) from the nominal
    /// prediction is a manoeuvre: the prediction is widened before the fix is fused, so the filter
    /// follows the vehicle instead of averaging the turn away.
    pub manoeuvre_chi2: f64,
    /// The hardest acceleration the vehicle can sustain between fixes (m/s^2; 10 = 1 g).
    pub max_accel_mps2: f64,
    /// How late a fix may arrive (seconds after its capture) and still be fused at its time.
    pub history_s: f64,
    /// Gated fixes in a row that agree with each other re-initialise the filter (the filter was
    /// wrong, not they).
    pub reset_after: usize,
    /// Fastest plausible speed (m/s), used to decide whether gated fixes agree with each other.
    pub max_speed_mps: f64,
    /// Smallest 1-sigma error credited to a fix (m), so that a degenerate covariance from PnP
    /// never makes the filter ignore its motion model.
    pub fix_sigma_floor_m: f64,
    /// 1-sigma error (m, per axis) of the map a fix was matched against (its georeferencing and
    /// ground resolution), which PnP's covariance does not see: added in quadrature to every fix's.
    pub map_sigma_m: f64,
    /// 1-sigma of the velocity before the first two fixes (m/s).
    pub initial_velocity_sigma_mps: f64,
}

impl Default for FilterConfig {
    fn default() -> Self {
        Self {
            accel_sigma_mps2: 3.0,
            vertical_accel_sigma_mps2: 1.0,
            gate_chi2: 16.27,
            manoeuvre_chi2: 7.81,
            max_accel_mps2: 10.0,
            history_s: 3.0,
            reset_after: 3,
            max_speed_mps: 40.0,
            fix_sigma_floor_m: 0.1,
            map_sigma_m: 0.0,
            initial_velocity_sigma_mps: 10.0,
        }
    }
}

/// One image fix as the filter sees it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Measurement {
    /// Capture time (monotonic ns).
    pub t_ns: u64,
    /// Frame sequence number (for tracing outputs to frames).
    pub sequence: u64,
    /// ENU position (m).
    pub position: [f64; 3],
    /// 1-sigma horizontal (radial: sqrt(var_e + var_n)) and vertical errors (m).
    pub sigma_h_m: f64,
    pub sigma_v_m: f64,
}

/// A filter state: position and velocity (ENU) with their covariance, at a time.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct State {
    pub t_ns: u64,
    /// e, n, u, ve, vn, vu.
    pub x: Vector6<f64>,
    pub p: Matrix6<f64>,
    /// The newest fix this state has fused.
    pub last_sequence: u64,
    /// Squared horizontal and vertical distance (m^2) from this state to a gated fix that no
    /// fused fix has resolved since. A gated fix may be the right one (the vehicle moved more
    /// than the model allows), so the claimed accuracy ([`State::sigma_h_m`],
    /// [`State::sigma_v_m`]) covers it; the gate uses `p` alone, so this never lets a fix in.
    pub conflict_m2: [f64; 2],
}

impl State {
    /// ENU position.
    pub fn position(&self) -> [f64; 3] {
        [self.x[0], self.x[1], self.x[2]]
    }

    /// ENU velocity.
    pub fn velocity(&self) -> [f64; 3] {
        [self.x[3], self.x[4], self.x[5]]
    }

    /// 1-sigma horizontal position error (radial).
    pub fn sigma_h_m(&self) -> f64 {
        (self.p[(0, 0)] + self.p[(1, 1)] + self.conflict_m2[0])
            .max(0.0)
            .sqrt()
    }

    /// 1-sigma vertical position error.
    pub fn sigma_v_m(&self) -> f64 {
        (self.p[(2, 2)] + self.conflict_m2[1]).max(0.0).sqrt()
    }

    /// 1-sigma horizontal speed error (radial).
    pub fn sigma_speed_mps(&self) -> f64 {
        (self.p[(3, 3)] + self.p[(4, 4)]).max(0.0).sqrt()
    }

    /// The state predicted to `t_ns` (constant velocity; white-noise acceleration). A time before
    /// the state's own returns it unchanged.
    pub fn predict(&self, t_ns: u64, cfg: &FilterConfig) -> State {
        if t_ns <= self.t_ns {
            return *self;
        }
        let dt = (t_ns - self.t_ns) as f64 * 1e-9;
        let mut f = Matrix6::<f64>::identity();
        let mut q = Matrix6::<f64>::zeros();
        for k in 0..3 {
            f[(k, k + 3)] = dt;
            let a = if k == 2 {
                cfg.vertical_accel_sigma_mps2
            } else {
                cfg.accel_sigma_mps2
            };
            let qa = a * a;
            q[(k, k)] = qa * dt.powi(3) / 3.0;
            q[(k, k + 3)] = qa * dt.powi(2) / 2.0;
            q[(k + 3, k)] = qa * dt.powi(2) / 2.0;
            q[(k + 3, k + 3)] = qa * dt;
        }
        State {
            t_ns,
            x: f * self.x,
            p: f * self.p * f.transpose() + q,
            last_sequence: self.last_sequence,
            conflict_m2: self.conflict_m2,
        }
    }
}

/// What happened to a fix.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Outcome {
    /// The first fix (or the first after a reset): the filter starts from it.
    Initialised,
    /// Fused; `d2` is its squared Mahalanobis distance from the nominal prediction.
    Fused { d2: f64 },
    /// Fused as a manoeuvre (beyond the nominal model, inside the widened gate); `d2` against the
    /// widened prediction.
    Manoeuvre { d2: f64 },
    /// Rejected by the gate.
    Gated { d2: f64 },
    /// Captured before the oldest time the filter can still replay.
    TooLate,
    /// Not a usable fix (non-finite position or sigma).
    Invalid,
    /// This gated fix completed a run of agreeing gated fixes: the filter re-started from them.
    Reset,
}

impl Outcome {
    /// Whether the fix is in the filter's track now.
    pub fn is_accepted(&self) -> bool {
        matches!(
            self,
            Outcome::Initialised
                | Outcome::Fused { .. }
                | Outcome::Manoeuvre { .. }
                | Outcome::Reset
        )
    }

    /// The outcome's name (as `filtered.csv` writes it).
    pub fn name(&self) -> &'static str {
        match self {
            Outcome::Initialised => "initialised",
            Outcome::Fused { .. } => "fused",
            Outcome::Manoeuvre { .. } => "manoeuvre",
            Outcome::Gated { .. } => "gated",
            Outcome::TooLate => "too_late",
            Outcome::Invalid => "invalid",
            Outcome::Reset => "reset",
        }
    }

    /// The squared Mahalanobis distance, where one was computed.
    pub fn d2(&self) -> Option<f64> {
        match self {
            Outcome::Fused { d2 } | Outcome::Manoeuvre { d2 } | Outcome::Gated { d2 } => Some(*d2),
            _ => None,
        }
    }
}

/// Counters of the filter's decisions.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct FilterStats {
    pub fused: u64,
    pub gated: u64,
    pub too_late: u64,
    pub invalid: u64,
    pub resets: u64,
    /// Fixes fused as manoeuvres.
    pub manoeuvres: u64,
    /// Fixes that arrived after a fix captured later than them (fused by replay).
    pub out_of_order: u64,
}

/// How a fix in the window is replayed.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Decision {
    /// Gated: not fused, but the filter's covariance is scaled by `inflate` (>= 1) at its time,
    /// so that the conflict shows in the claimed accuracy and a next fix that agrees with this one
    /// can pass the gate.
    Rejected {
        inflate: f64,
    },
    Nominal,
    Manoeuvre,
}

/// Most a gated fix inflates the covariance (10x the sigmas).
const MAX_INFLATE: f64 = 100.0;

/// Most fixes kept for replay.
const MAX_WINDOW: usize = 64;

/// The filter. Fixes are fused at their capture time; [`FixFilter::predict`] gives the state at
/// any later time.
#[derive(Debug, Clone)]
pub struct FixFilter {
    cfg: FilterConfig,
    /// The state before every fix still in the window (None until the first fix).
    anchor: Option<State>,
    /// Fixes newer than the anchor, in capture order, with how each was taken.
    window: VecDeque<(Measurement, Decision)>,
    /// The posterior after the newest accepted fix.
    head: Option<State>,
    /// Gated fixes in a row.
    rejected_run: Vec<Measurement>,
    pub stats: FilterStats,
}

fn measurement_noise(m: &Measurement, cfg: &FilterConfig) -> Matrix3<f64> {
    let sh = m.sigma_h_m.max(cfg.fix_sigma_floor_m);
    let sv = m.sigma_v_m.max(cfg.fix_sigma_floor_m);
    let map = cfg.map_sigma_m * cfg.map_sigma_m;
    Matrix3::from_diagonal(&Vector3::new(
        sh * sh / 2.0 + map,
        sh * sh / 2.0 + map,
        sv * sv + map,
    ))
}

fn h() -> SMatrix<f64, 3, 6> {
    let mut h = SMatrix::<f64, 3, 6>::zeros();
    for k in 0..3 {
        h[(k, k)] = 1.0;
    }
    h
}

/// Innovation and its squared Mahalanobis distance for a fix against a state at the fix's time.
fn innovation(s: &State, m: &Measurement, cfg: &FilterConfig) -> (Vector3<f64>, Matrix3<f64>, f64) {
    let y = Vector3::from(m.position) - h() * s.x;
    let sm = h() * s.p * h().transpose() + measurement_noise(m, cfg);
    let d2 = sm
        .try_inverse()
        .map(|si| (y.transpose() * si * y)[(0, 0)])
        .unwrap_or(f64::INFINITY);
    (y, sm, d2)
}

fn update(s: &State, m: &Measurement, cfg: &FilterConfig) -> State {
    let (y, sm, _) = innovation(s, m, cfg);
    let Some(si) = sm.try_inverse() else {
        return *s;
    };
    let k = s.p * h().transpose() * si;
    let i_kh = Matrix6::<f64>::identity() - k * h();
    // Joseph form: stays symmetric and positive definite.
    let p = i_kh * s.p * i_kh.transpose() + k * measurement_noise(m, cfg) * k.transpose();
    State {
        t_ns: s.t_ns,
        x: s.x + k * y,
        p,
        last_sequence: s.last_sequence.max(m.sequence),
        // A fused fix agrees with the state: whatever a gated one said is resolved.
        conflict_m2: [0.0; 2],
    }
}

/// The prediction `s` (made `dt_s` after the state it came from) widened by a manoeuvre at the
/// vehicle's hardest acceleration: position by a dt^2/2, velocity by a dt, per axis.
fn widened(s: &State, dt_s: f64, cfg: &FilterConfig) -> State {
    let mut w = *s;
    let dp = cfg.max_accel_mps2 * dt_s * dt_s / 2.0;
    let dv = cfg.max_accel_mps2 * dt_s;
    for k in 0..3 {
        w.p[(k, k)] += dp * dp;
        w.p[(k + 3, k + 3)] += dv * dv;
    }
    w
}

/// `s` advanced to the fix and updated with it as decided.
fn apply(s: &State, m: &Measurement, d: Decision, cfg: &FilterConfig) -> State {
    let pred = s.predict(m.t_ns, cfg);
    match d {
        Decision::Rejected { inflate } => {
            let y = Vector3::from(m.position) - h() * pred.x;
            let (yh, yv) = (y[0] * y[0] + y[1] * y[1], y[2] * y[2]);
            State {
                p: pred.p * inflate,
                conflict_m2: [pred.conflict_m2[0].max(yh), pred.conflict_m2[1].max(yv)],
                ..pred
            }
        }
        Decision::Nominal => update(&pred, m, cfg),
        Decision::Manoeuvre => {
            let dt = m.t_ns.saturating_sub(s.t_ns) as f64 * 1e-9;
            update(&widened(&pred, dt, cfg), m, cfg)
        }
    }
}

fn initial(m: &Measurement, cfg: &FilterConfig) -> State {
    let r = measurement_noise(m, cfg);
    let mut p = Matrix6::<f64>::zeros();
    for k in 0..3 {
        p[(k, k)] = r[(k, k)];
        p[(k + 3, k + 3)] = cfg.initial_velocity_sigma_mps.powi(2);
    }
    let [e, n, u] = m.position;
    State {
        t_ns: m.t_ns,
        x: Vector6::new(e, n, u, 0.0, 0.0, 0.0),
        p,
        last_sequence: m.sequence,
        conflict_m2: [0.0; 2],
    }
}

impl FixFilter {
    /// An empty filter.
    pub fn new(cfg: FilterConfig) -> Self {
        Self {
            cfg,
            anchor: None,
            window: VecDeque::new(),
            head: None,
            rejected_run: Vec::new(),
            stats: FilterStats::default(),
        }
    }

    /// The settings.
    pub fn config(&self) -> &FilterConfig {
        &self.cfg
    }

    /// Whether a fix has been fused.
    pub fn is_initialised(&self) -> bool {
        self.head.is_some()
    }

    /// The state after the newest fix (at that fix's capture time).
    pub fn head(&self) -> Option<&State> {
        self.head.as_ref()
    }

    /// The state at `t_ns` (later than the newest fix: predicted; covariance grows with time).
    pub fn predict(&self, t_ns: u64) -> Option<State> {
        self.head.map(|s| s.predict(t_ns, &self.cfg))
    }

    /// The state at `t_ns` from the fixes captured up to then (for evaluating the track at a
    /// fix's own capture time). Before the oldest replayable time: the oldest state kept.
    pub fn state_at(&self, t_ns: u64) -> Option<State> {
        let s = self.replay(Some(t_ns.saturating_add(1)))?;
        Some(s.predict(t_ns, &self.cfg))
    }

    /// Replays the window from the anchor up to (not including) time `until` (all when None).
    fn replay(&self, until: Option<u64>) -> Option<State> {
        let mut s = self.anchor?;
        for (m, d) in &self.window {
            if until.is_some_and(|u| m.t_ns >= u) {
                break;
            }
            s = apply(&s, m, *d, &self.cfg);
        }
        Some(s)
    }

    fn restart_from(&mut self, first: &Measurement) {
        self.window.clear();
        let s = initial(first, &self.cfg);
        self.anchor = Some(s);
        self.head = Some(s);
    }

    /// Fuses one fix (at its capture time) and says what happened to it.
    pub fn fuse(&mut self, m: Measurement) -> Outcome {
        let finite = m.position.iter().all(|v| v.is_finite())
            && m.sigma_h_m.is_finite()
            && m.sigma_v_m.is_finite()
            && m.sigma_h_m >= 0.0
            && m.sigma_v_m >= 0.0;
        if !finite {
            self.stats.invalid += 1;
            return Outcome::Invalid;
        }
        let Some(anchor) = self.anchor else {
            self.restart_from(&m);
            self.stats.fused += 1;
            return Outcome::Initialised;
        };
        if m.t_ns <= anchor.t_ns {
            self.stats.too_late += 1;
            return Outcome::TooLate;
        }
        if self.window.back().is_some_and(|(b, _)| b.t_ns > m.t_ns) {
            self.stats.out_of_order += 1;
        }
        // Gate against the state at the fix's own time, from the fixes captured before it.
        let base = self.replay(Some(m.t_ns)).unwrap_or(anchor);
        let prior = base.predict(m.t_ns, &self.cfg);
        let (_, _, d2) = innovation(&prior, &m, &self.cfg);
        let dt = m.t_ns.saturating_sub(base.t_ns) as f64 * 1e-9;
        let (_, _, d2w) = innovation(&widened(&prior, dt, &self.cfg), &m, &self.cfg);
        let decision = if d2.is_finite() && d2 <= self.cfg.manoeuvre_chi2 {
            Decision::Nominal
        } else if d2w.is_finite() && d2w <= self.cfg.gate_chi2 {
            Decision::Manoeuvre
        } else {
            let inflate = if d2w.is_finite() {
                (d2w / self.cfg.gate_chi2).clamp(1.0, MAX_INFLATE)
            } else {
                MAX_INFLATE
            };
            Decision::Rejected { inflate }
        };
        let at = self
            .window
            .iter()
            .position(|(w, _)| w.t_ns > m.t_ns)
            .unwrap_or(self.window.len());
        self.window.insert(at, (m, decision));
        let outcome = if !matches!(decision, Decision::Rejected { .. }) {
            self.rejected_run.clear();
            self.stats.fused += 1;
            if decision == Decision::Manoeuvre {
                self.stats.manoeuvres += 1;
                Outcome::Manoeuvre { d2: d2w }
            } else {
                Outcome::Fused { d2 }
            }
        } else {
            self.stats.gated += 1;
            self.rejected_run.push(m);
            if self.rejected_run.len() > self.cfg.reset_after.max(2) {
                self.rejected_run.remove(0);
            }
            if self.rejected_run.len() >= self.cfg.reset_after.max(1) && self.run_agrees() {
                let mut run = std::mem::take(&mut self.rejected_run);
                let keep = self.cfg.reset_after.max(2);
                run.drain(..run.len().saturating_sub(keep));
                self.restart_from(&run[0]);
                for r in &run[1..] {
                    let s = self.head.unwrap_or_else(|| initial(r, &self.cfg));
                    let s = apply(&s, r, Decision::Nominal, &self.cfg);
                    self.window.push_back((*r, Decision::Nominal));
                    self.head = Some(s);
                }
                // The window now starts at the run's first fix, which the anchor already holds.
                self.stats.resets += 1;
                return Outcome::Reset;
            }
            Outcome::Gated { d2: d2w }
        };
        self.head = self.replay(None);
        self.trim();
        outcome
    }

    /// Whether the gated fixes in a row are consistent with one plausible motion: each middle fix
    /// of three lies on the chord of its neighbours (constant velocity, whatever the speed) within
    /// their errors and a manoeuvre at `max_accel_mps2`; two fixes need a speed below
    /// `max_speed_mps`.
    fn run_agrees(&self) -> bool {
        let sig = |m: &Measurement| {
            m.sigma_h_m.max(self.cfg.fix_sigma_floor_m).powi(2) + 2.0 * self.cfg.map_sigma_m.powi(2)
        };
        let dist =
            |a: [f64; 2], b: [f64; 2]| ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt();
        let xy = |m: &Measurement| [m.position[0], m.position[1]];
        // The newest `reset_after` of the run: an old fix that never agreed must not block a reset.
        let n = self.cfg.reset_after.max(2);
        let run = &self.rejected_run[self.rejected_run.len().saturating_sub(n)..];
        if run.len() == 2 {
            let (a, b) = (&run[0], &run[1]);
            let dt = b.t_ns.abs_diff(a.t_ns) as f64 * 1e-9;
            return dist(xy(a), xy(b))
                <= self.cfg.max_speed_mps * dt + 3.0 * (sig(a) + sig(b)).sqrt();
        }
        run.windows(3).all(|w| {
            let (a, b, c) = (&w[0], &w[1], &w[2]);
            let (t1, t2) = (
                b.t_ns.saturating_sub(a.t_ns) as f64 * 1e-9,
                c.t_ns.saturating_sub(b.t_ns) as f64 * 1e-9,
            );
            if t1 + t2 <= 0.0 {
                return false;
            }
            let f = t1 / (t1 + t2);
            let chord = [
                a.position[0] + (c.position[0] - a.position[0]) * f,
                a.position[1] + (c.position[1] - a.position[1]) * f,
            ];
            let allowance = self.cfg.max_accel_mps2 * t1 * t2 / 2.0;
            dist(xy(b), chord) <= 3.0 * (sig(a) + sig(b) + sig(c)).sqrt() + allowance
        })
    }

    /// Folds fixes older than the history (or beyond the window's size) into the anchor.
    fn trim(&mut self) {
        let Some(newest) = self.window.back().map(|(m, _)| m.t_ns) else {
            return;
        };
        let horizon = (self.cfg.history_s * 1e9) as u64;
        while self.window.len() > 1
            && (self.window.len() > MAX_WINDOW
                || self
                    .window
                    .front()
                    .is_some_and(|(m, _)| newest.saturating_sub(m.t_ns) > horizon))
        {
            let Some((m, d)) = self.window.pop_front() else {
                break;
            };
            if let Some(a) = self.anchor {
                self.anchor = Some(apply(&a, &m, d, &self.cfg));
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const S: u64 = 1_000_000_000;

    fn fix(t_s: f64, pos: [f64; 3], seq: u64) -> Measurement {
        Measurement {
            t_ns: (t_s * 1e9) as u64 + 10 * S,
            sequence: seq,
            position: pos,
            sigma_h_m: 1.0,
            sigma_v_m: 1.0,
        }
    }

    /// A straight flight at 10 m/s east with noisy fixes (deterministic noise).
    fn noisy(i: usize) -> [f64; 3] {
        let t = i as f64 * 0.5;
        // splitmix64: white, deterministic noise of +-0.7 m per axis.
        let n = |k: u64| {
            let mut z = (i as u64 * 3 + k)
                .wrapping_add(1)
                .wrapping_mul(0x9E37_79B9_7F4A_7C15);
            z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
            z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
            z ^= z >> 31;
            ((z % 1000) as f64 / 1000.0 - 0.5) * 1.4
        };
        [10.0 * t + n(1), 5.0 + n(2), 100.0 + n(3)]
    }

    #[test]
    fn smooths_a_straight_flight_and_estimates_velocity() {
        let mut f = FixFilter::new(FilterConfig::default());
        let (mut raw, mut filt, mut count) = (0.0, 0.0, 0);
        for i in 0..60 {
            let m = fix(i as f64 * 0.5, noisy(i), i as u64);
            let out = f.fuse(m);
            assert!(
                matches!(out, Outcome::Fused { .. } | Outcome::Initialised),
                "{i}: {out:?}"
            );
            if i >= 10 {
                let s = f.head().expect("state");
                let truth = [10.0 * i as f64 * 0.5, 5.0, 100.0];
                let e = |p: [f64; 3]| (p[0] - truth[0]).powi(2) + (p[1] - truth[1]).powi(2);
                raw += e(m.position);
                filt += e(s.position());
                count += 1;
            }
        }
        let (raw, filt) = ((raw / count as f64).sqrt(), (filt / count as f64).sqrt());
        assert!(filt < 0.9 * raw, "filtered {filt} vs raw {raw}");
        let v = f.head().expect("state").velocity();
        assert!((v[0] - 10.0).abs() < 1.0 && v[1].abs() < 1.0, "{v:?}");
    }

    #[test]
    fn covariance_grows_between_fixes() {
        let mut f = FixFilter::new(FilterConfig::default());
        for i in 0..10 {
            f.fuse(fix(i as f64 * 0.5, noisy(i), i as u64));
        }
        let h = *f.head().expect("state");
        let a = f.predict(h.t_ns + S / 10).expect("state");
        let b = f.predict(h.t_ns + S).expect("state");
        assert!(h.sigma_h_m() < a.sigma_h_m() && a.sigma_h_m() < b.sigma_h_m());
        // The prediction moves with the estimated velocity.
        assert!((b.position()[0] - h.position()[0] - 10.0).abs() < 2.0);
    }

    #[test]
    fn a_fix_50_m_off_is_gated_and_counted() {
        let mut f = FixFilter::new(FilterConfig::default());
        for i in 0..10 {
            f.fuse(fix(i as f64 * 0.5, noisy(i), i as u64));
        }
        let mut bad = noisy(10);
        bad[1] += 50.0;
        let out = f.fuse(fix(5.0, bad, 10));
        assert!(
            matches!(out, Outcome::Gated { d2 } if d2 > 100.0),
            "{out:?}"
        );
        assert_eq!(f.stats.gated, 1);
        // The track is unaffected.
        assert!((f.head().expect("state").position()[1] - 5.0).abs() < 2.0);
        assert!(matches!(
            f.fuse(fix(5.5, noisy(11), 11)),
            Outcome::Fused { .. }
        ));
    }

    #[test]
    fn a_gated_fix_widens_the_claimed_accuracy_until_a_fused_fix_resolves_it() {
        let mut f = FixFilter::new(FilterConfig::default());
        for i in 0..10 {
            f.fuse(fix(i as f64 * 0.5, noisy(i), i as u64));
        }
        let before = f.predict(15 * S).expect("state").sigma_h_m();
        let mut off = noisy(10);
        off[1] += 40.0;
        assert!(matches!(f.fuse(fix(5.0, off, 10)), Outcome::Gated { .. }));
        // Not fused: the track stays, but it no longer claims metre accuracy, since the gated
        // fix may be the right one.
        let s = f.state_at(15 * S).expect("state");
        assert!((s.position()[1] - 5.0).abs() < 2.0, "{:?}", s.position());
        assert!(before < 5.0, "{before}");
        assert!(s.sigma_h_m() >= 38.0, "{}", s.sigma_h_m());
        let later = f.predict(15 * S + S / 2 - 1).expect("state");
        assert!(later.sigma_h_m() >= s.sigma_h_m());
        // A fix that agrees with the track resolves it.
        assert!(matches!(
            f.fuse(fix(5.5, noisy(11), 11)),
            Outcome::Fused { .. }
        ));
        let h = f.head().expect("state");
        assert!(h.sigma_h_m() < 5.0, "{}", h.sigma_h_m());
    }

    #[test]
    fn a_sharp_turn_is_followed_as_a_manoeuvre_not_gated() {
        let mut f = FixFilter::new(FilterConfig::default());
        // East at 8 m/s for 5 s, then north at 8 m/s.
        let pos = |t: f64| {
            if t <= 5.0 {
                [8.0 * t, 0.0, 50.0]
            } else {
                [40.0, 8.0 * (t - 5.0), 50.0]
            }
        };
        let mut outs = Vec::new();
        for i in 0..20 {
            let t = i as f64 * 0.5;
            outs.push(f.fuse(fix(t, pos(t), i as u64)));
        }
        assert_eq!(f.stats.gated, 0, "{outs:?}");
        assert!(f.stats.manoeuvres >= 1, "{outs:?}");
        let s = f.head().expect("state");
        assert!((s.position()[1] - 36.0).abs() < 1.5, "{:?}", s.position());
        assert!((s.velocity()[1] - 8.0).abs() < 2.0, "{:?}", s.velocity());
    }

    #[test]
    fn a_turn_harder_than_the_model_restarts_the_filter_instead_of_coasting() {
        let mut f = FixFilter::new(FilterConfig::default());
        // 60 m/s east, then instantly 60 m/s north (far beyond 1 g): the fixes after the turn are
        // gated, agree with each other on a line, and the filter restarts from them.
        let pos = |t: f64| {
            if t <= 3.0 {
                [60.0 * t, 0.0, 50.0]
            } else {
                [180.0, 60.0 * (t - 3.0), 50.0]
            }
        };
        for i in 0..14 {
            let t = i as f64 * 0.5;
            f.fuse(fix(t, pos(t), i as u64));
        }
        assert!(f.stats.resets >= 1, "{:?}", f.stats);
        let s = f.head().expect("state");
        let want = pos(6.5);
        assert!(
            (s.position()[1] - want[1]).abs() < 3.0,
            "{:?}",
            s.position()
        );
    }

    #[test]
    fn late_fixes_are_fused_at_their_capture_time() {
        // In order vs the same fixes delivered with every second one late: the same result.
        let mut a = FixFilter::new(FilterConfig::default());
        let mut b = FixFilter::new(FilterConfig::default());
        let ms: Vec<Measurement> = (0..20)
            .map(|i| fix(i as f64 * 0.5, noisy(i), i as u64))
            .collect();
        for m in &ms {
            a.fuse(*m);
        }
        b.fuse(ms[0]);
        for pair in ms[1..].chunks(2) {
            for m in pair.iter().rev() {
                b.fuse(*m);
            }
        }
        assert!(b.stats.out_of_order > 0);
        let (sa, sb) = (a.head().expect("a"), b.head().expect("b"));
        for k in 0..6 {
            assert!(
                (sa.x[k] - sb.x[k]).abs() < 1e-6,
                "{k}: {} {}",
                sa.x[k],
                sb.x[k]
            );
        }
        // Older than the history: too late.
        let mut late = ms[0];
        late.sequence = 99;
        assert_eq!(b.fuse(late), Outcome::TooLate);
    }

    #[test]
    fn agreeing_gated_fixes_reset_a_wrong_start_and_nonsense_is_refused() {
        let mut f = FixFilter::new(FilterConfig::default());
        // Start from a wrong fix 200 m away, then the real track.
        f.fuse(fix(0.0, [200.0, 200.0, 100.0], 0));
        let mut outs = Vec::new();
        for i in 1..6 {
            outs.push(f.fuse(fix(i as f64 * 0.5, noisy(i), i as u64)));
        }
        assert!(outs.contains(&Outcome::Reset), "{outs:?}");
        assert_eq!(f.stats.resets, 1);
        let s = f.head().expect("state");
        assert!((s.position()[1] - 5.0).abs() < 3.0, "{:?}", s.position());
        let mut nan = fix(3.5, noisy(7), 7);
        nan.position[0] = f64::NAN;
        assert_eq!(f.fuse(nan), Outcome::Invalid);
    }
}
