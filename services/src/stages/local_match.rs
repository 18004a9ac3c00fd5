//! Stage "local-match": matches each frame's features against its candidate views
//! (`geoloc_core::localize::CandidateMatcher`) and sends the 2D-3D correspondences. The features
//! are held in place from the features service until the frame's candidates arrive (encode sends
//! them before retrieve can send the candidates); the matching cascade (`match_cascade`) decides how
//! many candidates the learned matcher sees, and the early exit stops at a candidate PnP accepts.

use std::collections::VecDeque;

use geoloc_core::localize::{
    match_cascade, solve_candidate, CandidateMatcher, CascadeExit, Correspondences,
    LocalizerConfig, Retrieved,
};
use geoloc_ipc_types::{
    CandidatesMeta, ErrorCode, FeaturesMeta, MatchesMeta, ServiceNames, Stage, FEATURES_HELD,
    MAX_CANDIDATES,
};

use crate::ipc::{In, Out};
use crate::payload::{matches_len, solved_of, write_matches, Message};
use crate::runtime::{Ctx, Emit, Env, SliceSample, StageError, Transform};

/// The matcher, the held features and the early exit's counts.
pub struct LocalMatch {
    lcfg: LocalizerConfig,
    matcher: CandidateMatcher,
    features: In<FeaturesMeta>,
    held: VecDeque<SliceSample<FeaturesMeta>>,
    /// The features of the frame being matched (borrowed by its correspondences until sent).
    current: Option<SliceSample<FeaturesMeta>>,
    /// Candidates retrieve offered and candidates matched (fewer with the early exit), frames,
    /// and frames the cascade's first match decided.
    offered: usize,
    matched: usize,
    frames: usize,
    corroborated: usize,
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
            offered: 0,
            matched: 0,
            frames: 0,
            corroborated: 0,
        })
    }

    fn input(names: &ServiceNames) -> &str {
        &names.candidates
    }

    fn output(ctx: &Ctx) -> Result<Self::Port, StageError> {
        let top_n = ctx.cfg.localize.top_n.min(MAX_CANDIDATES);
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
        retrieved: Retrieved,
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
        let (db, lcfg, matcher) = (&ctx.db, &self.lcfg, &mut self.matcher);
        // The cascade's first match and the early exit ask PnP's verdict (without the attitude:
        // pnp decides as always, with it).
        let (found, exit) = match_cascade(lcfg, &retrieved, kp.len(), |view, k, solve| {
            let c = matcher.match_view(db, &kp[..k], &desc.head(k), view)?;
            let r = if solve {
                Some(solve_candidate(db, lcfg, &c, None)?)
            } else {
                None
            };
            Ok::<_, StageError>((c, r))
        })?;
        // The verdict that decided the frame goes along: pnp need not solve it again.
        if let (CascadeExit::Corroborated, Some((_, Some(r)))) = (exit, found.first()) {
            out.solved = 1;
            out.first = solved_of(r);
        }
        let found: Vec<Correspondences<'a>> = found.into_iter().map(|(c, _)| c).collect();
        for (k, c) in found.iter().enumerate() {
            out.candidates[k] = c.view as u32;
            out.counts[k] = c.pts2.len() as u32;
            out.match_ms[k] = c.match_ms as f32;
        }
        out.n_candidates = found.len() as u32;
        self.offered += retrieved.candidates.len();
        self.matched += found.len();
        self.frames += 1;
        self.corroborated += usize::from(exit == CascadeExit::Corroborated);
        let len = matches_len(&found);
        Ok(Emit::with(out, len, move |buf| write_matches(buf, &found)))
    }

    fn finish(&mut self, ctx: &Env) {
        tracing::info!(
            stage = "local-match",
            replica = ctx.replica,
            "{}: matched {} of the {} candidates offered; the cascade's first match decided {} of {} frames",
            ctx.label(),
            self.matched,
            self.offered,
            self.corroborated,
            self.frames
        );
    }
}
