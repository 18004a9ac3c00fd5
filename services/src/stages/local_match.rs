//! Stage "local-match": matches each frame's features against its candidate views
//! (`geoloc_core::localize::CandidateMatcher`) and sends the 2D-3D correspondences. The features
//! are held in place from the features service until the frame's candidates arrive (encode sends
//! them before retrieve can send the candidates); the early exit stops at a candidate PnP accepts.

use std::collections::VecDeque;

use geoloc_core::localize::{solve_candidate, CandidateMatcher, Correspondences, LocalizerConfig};
use geoloc_ipc_types::{
    CandidatesMeta, ErrorCode, FeaturesMeta, MatchesMeta, ServiceNames, Stage, FEATURES_HELD,
    MAX_CANDIDATES,
};

use crate::ipc::{In, Out};
use crate::payload::{matches_len, write_matches, Message};
use crate::runtime::{Ctx, Emit, Env, SliceSample, StageError, Transform};

/// The matcher, the held features and the early exit's counts.
pub struct LocalMatch {
    lcfg: LocalizerConfig,
    matcher: CandidateMatcher,
    features: In<FeaturesMeta>,
    held: VecDeque<SliceSample<FeaturesMeta>>,
    /// The features of the frame being matched (borrowed by its correspondences until sent).
    current: Option<SliceSample<FeaturesMeta>>,
    top_n: usize,
    /// Candidates retrieve offered and candidates matched (fewer with the early exit).
    offered: usize,
    matched: usize,
}

impl LocalMatch {
    /// Moves the features messages that arrived into `held` (this replica's; the others are
    /// released unread), at most [`FEATURES_HELD`]: the oldest held goes first (a frame retrieve
    /// dropped or never sent, or a stray message, so never a frame still to come).
    fn hold(&mut self, ctx: &Env) -> Result<(), StageError> {
        // The last frame's features are sent by now: release them first (the subscriber may
        // borrow at most FEATURES_HELD + 1 samples at once).
        self.current = None;
        while let Some(f) =
            self.features
                .subscriber
                .receive()
                .map_err(|e| crate::ipc::IpcError {
                    what: "receive features".into(),
                    msg: format!("{e:?}"),
                })?
        {
            if ctx.mine(f.user_header().header.sequence) {
                if self.held.len() >= FEATURES_HELD {
                    self.held.pop_front();
                }
                self.held.push_back(f);
            }
        }
        Ok(())
    }
}

impl Transform for LocalMatch {
    const STAGE: Stage = Stage::LocalMatch;
    type In = CandidatesMeta;
    type Out = MatchesMeta;
    type Port = Out<MatchesMeta>;

    fn open(ctx: &mut Ctx) -> Result<Self, StageError> {
        let lcfg = ctx.localizer_config();
        Ok(Self {
            matcher: CandidateMatcher::new(&ctx.db, &lcfg)?,
            lcfg,
            features: In::open(&ctx.node, &ctx.names.features, &ctx.attrs)?,
            held: VecDeque::new(),
            current: None,
            top_n: ctx.cfg.pipeline.top_n.min(MAX_CANDIDATES),
            offered: 0,
            matched: 0,
        })
    }

    fn input(names: &ServiceNames) -> &str {
        &names.candidates
    }

    fn output(ctx: &Ctx) -> Result<Self::Port, StageError> {
        let top_n = ctx.cfg.pipeline.top_n.min(MAX_CANDIDATES);
        Ok(Out::open(
            &ctx.node,
            &ctx.names.matches,
            &ctx.attrs,
            top_n * 2048 * 40,
        )?)
    }

    fn poll(&mut self, ctx: &Env) -> Result<(), StageError> {
        self.hold(ctx)
    }

    fn process<'a>(
        &'a mut self,
        ctx: &'a Env,
        meta: &CandidatesMeta,
        views: Vec<usize>,
        mut out: MatchesMeta,
    ) -> Result<Emit<'a, MatchesMeta>, StageError> {
        self.hold(ctx)?;
        let seq = meta.header.sequence;
        self.current = self
            .held
            .iter()
            .position(|f| f.user_header().header.sequence == seq)
            .and_then(|k| self.held.remove(k));
        let Some(f) = self.current.as_ref() else {
            tracing::warn!(
                stage = "local-match",
                replica = ctx.replica,
                "{}: frame {seq}: its features are no longer here (overwritten while held, or sent before a restart); the frame fails",
                ctx.label()
            );
            out.header.error = ErrorCode::Internal as u32;
            return Ok(Emit::meta(out));
        };
        let Some((kp, desc, _)) = f.user_header().view(f.payload(), &ctx.db) else {
            out.header.error = ErrorCode::Internal as u32;
            return Ok(Emit::meta(out));
        };
        let mut found: Vec<Correspondences<'a>> = Vec::with_capacity(self.top_n);
        for (k, &view) in views.iter().enumerate() {
            let c = self.matcher.match_view(&ctx.db, &kp, &desc, view)?;
            out.candidates[k] = view as u32;
            out.counts[k] = c.pts2.len() as u32;
            out.match_ms[k] = c.match_ms as f32;
            // Early exit: a candidate PnP accepts with enough inliers ends the frame's matching
            // (the same check as the single process; pnp decides as always).
            let done = self.lcfg.early_accept_inliers.is_some()
                && solve_candidate(&ctx.db, &self.lcfg, &c, None)
                    .is_ok_and(|r| self.lcfg.ends_matching(&r));
            found.push(c);
            if done {
                break;
            }
        }
        out.n_candidates = found.len() as u32;
        self.offered += views.len();
        self.matched += found.len();
        let len = matches_len(&found);
        Ok(Emit::with(out, len, move |buf| write_matches(buf, &found)))
    }

    fn finish(&mut self, ctx: &Env) {
        if let Some(n) = self.lcfg.early_accept_inliers {
            tracing::info!(
                stage = "local-match",
                replica = ctx.replica,
                "{}: early exit at {n} inliers: matched {} of the {} candidates offered",
                ctx.label(),
                self.matched,
                self.offered
            );
        }
    }
}
