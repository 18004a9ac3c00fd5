//! Stage "pnp": solves each candidate's correspondences (`geoloc_core::localize::solve_candidate`:
//! RANSAC PnP, refinement, the error model, the acceptance evidence), chooses the frame's fix
//! (`choose`) and publishes it as a `PoseMsg`. With the mavlink bridge running, the autopilot's
//! attitude at the frame's capture time (through the mount) is the solve's attitude prior.

use std::collections::VecDeque;

use geoloc_core::geodesy::EnuFrame;
use geoloc_core::localize::{
    choose, solve_candidate, AttitudePrior, Correspondences, LocalizerConfig, StageTimes,
};
use geoloc_ipc_types::{AutopilotMsg, MatchesMeta, PoseMsg, ServiceNames, Stage};
use nalgebra::Matrix3;

use crate::ipc::FixedIn;
use crate::ipc::PoseOut;
use crate::payload::parse_solved;
use crate::runtime::{Ctx, Emit, Env, StageError, Transform};
use crate::stages::mavlink::{camera_tilt_roll, camera_to_body, ATTITUDE_MAX_AGE_NS};

/// Autopilot attitudes kept to find the one nearest a frame's capture time.
const ATTITUDES: usize = 64;

/// The autopilot's attitude as the bridge republishes it, turned into the camera's gravity prior.
struct AttitudeSource {
    input: FixedIn<AutopilotMsg>,
    mount: Matrix3<f64>,
    sigma_deg: f64,
    /// (receive time ns, roll, pitch, yaw).
    recent: VecDeque<(u64, f64, f64, f64)>,
}

impl AttitudeSource {
    fn poll(&mut self) -> Result<(), StageError> {
        while let Some(m) = self.input.receive()? {
            if m.attitude_ns == 0 || self.recent.back().is_some_and(|r| r.0 == m.attitude_ns) {
                continue;
            }
            if self.recent.len() >= ATTITUDES {
                self.recent.pop_front();
            }
            let f = |v: f32| f64::from(v);
            self.recent
                .push_back((m.attitude_ns, f(m.roll_rad), f(m.pitch_rad), f(m.yaw_rad)));
        }
        Ok(())
    }

    /// The prior at a capture time: the nearest attitude within `ATTITUDE_MAX_AGE_NS`.
    fn at(&self, capture_ns: u64) -> Option<AttitudePrior> {
        let a = self
            .recent
            .iter()
            .min_by_key(|a| a.0.abs_diff(capture_ns))
            .filter(|a| a.0.abs_diff(capture_ns) <= ATTITUDE_MAX_AGE_NS)?;
        let (tilt_deg, roll_deg) = camera_tilt_roll(a.1, a.2, a.3, &self.mount);
        Some(AttitudePrior {
            tilt_deg,
            roll_deg,
            sigma_deg: self.sigma_deg,
        })
    }
}

/// The acceptance settings, the database's ENU frame and the autopilot's attitude (when a
/// mavlink bridge is configured).
pub struct Pnp {
    lcfg: LocalizerConfig,
    frame: EnuFrame,
    attitude: Option<AttitudeSource>,
}

impl Pnp {
    /// The stage's state for an environment (no side inputs).
    pub fn new(env: &Env) -> Self {
        Self {
            lcfg: env.localizer_config(),
            frame: EnuFrame::new(env.db.manifest.origin),
            attitude: None,
        }
    }
}

impl Transform for Pnp {
    const STAGE: Stage = Stage::Pnp;
    type In = MatchesMeta;
    type Out = PoseMsg;
    type Port = PoseOut;

    fn open(ctx: &mut Ctx) -> Result<Self, StageError> {
        let mut s = Self::new(ctx);
        if let Some(m) = ctx
            .cfg
            .mavlink
            .as_ref()
            .filter(|m| m.attitude_prior_sigma_deg > 0.0)
        {
            s.attitude = Some(AttitudeSource {
                input: FixedIn::open(&ctx.node, &ctx.names.autopilot, &ctx.attrs)?,
                mount: camera_to_body(m.camera_pitch_deg, m.camera_yaw_deg),
                sigma_deg: m.attitude_prior_sigma_deg,
                recent: VecDeque::new(),
            });
        }
        Ok(s)
    }

    fn poll(&mut self, _env: &Env) -> Result<(), StageError> {
        match self.attitude.as_mut() {
            Some(a) => a.poll(),
            None => Ok(()),
        }
    }

    fn input(names: &ServiceNames) -> &str {
        &names.matches
    }

    fn output(ctx: &Ctx) -> Result<Self::Port, StageError> {
        Ok(PoseOut::open(&ctx.node, &ctx.names.poses, &ctx.attrs)?)
    }

    fn process<'a>(
        &'a mut self,
        ctx: &'a Env,
        meta: &MatchesMeta,
        cands: Vec<Correspondences<'a>>,
        mut msg: PoseMsg,
    ) -> Result<Emit<'a, PoseMsg>, StageError> {
        let prior = self
            .attitude
            .as_ref()
            .and_then(|a| a.at(meta.header.capture_ns));
        let mut results = Vec::with_capacity(cands.len());
        // local-match's verdict on the first candidate (solved without a prior), when it sent one.
        let mut solved = prior.is_none().then(|| parse_solved(meta)).flatten();
        for c in &cands {
            if let Some(r) = solved.take().filter(|r| r.view == c.view) {
                results.push(r);
                continue;
            }
            // A candidate whose solve fails (degenerate points) is one rejected candidate, never
            // the end of the stage.
            match solve_candidate(&ctx.db, &self.lcfg, c, prior.as_ref()) {
                Ok(r) => results.push(r),
                Err(e) => tracing::warn!(
                    stage = "pnp",
                    replica = ctx.replica,
                    "frame {}: candidate view {} not solved: {e}",
                    meta.header.sequence,
                    c.view
                ),
            }
        }
        let fix = choose(
            &ctx.db,
            &self.lcfg,
            &self.frame,
            results,
            StageTimes::default(),
        );
        if let (true, Some(p), Some(g)) = (fix.status.is_ok(), fix.pose, fix.geodetic) {
            msg.ok = 1;
            msg.lat_deg = g.lat_deg;
            msg.lon_deg = g.lon_deg;
            msg.alt_m = g.alt_m;
            msg.heading_deg = p.heading_deg;
            msg.tilt_deg = p.tilt_deg;
            msg.roll_deg = p.roll_deg;
            msg.quaternion = p.quaternion_wxyz();
            msg.enu = p.position;
            msg.sigma_h_m = fix.sigma_h_m.unwrap_or(f64::NAN);
            msg.sigma_v_m = fix.sigma_v_m.unwrap_or(f64::NAN);
            msg.candidate = fix.candidate.unwrap_or(0) as u32;
        } else {
            msg.reason = fix.status.code();
        }
        msg.inliers = fix.inliers as u32;
        Ok(Emit::meta(msg))
    }
}
