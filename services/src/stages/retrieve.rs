//! Stage "retrieve": the candidate views of each frame (`geoloc_core::localize::retrieve_candidates`:
//! global retrieval, re-ranking), near the newest fix first (tracking), then over the whole database.
//! Sends the view ids and the re-ranking's evidence (the cascade's corroboration): local-match reads
//! the frame's features in place from the features service.

use geoloc_core::localize::{retrieve_candidates, views_near, LocalizerConfig, Retrieved};
use geoloc_ipc_types::{CandidatesMeta, FeaturesMeta, ServiceNames, Stage, MAX_CANDIDATES};

use crate::ipc::Out;
use crate::payload::{write_candidates, QueryFeatures};
use crate::runtime::{Ctx, Emit, Env, PoseIn, StageError, Transform};

/// Retrieval settings and the tracking prior (the newest fix, from the poses service).
pub struct Retrieve {
    lcfg: LocalizerConfig,
    top_n: usize,
    poses: PoseIn,
    prior: Option<(u64, [f64; 3])>,
}

impl Transform for Retrieve {
    const STAGE: Stage = Stage::Retrieve;
    const REPLICATED: bool = false;
    type In = FeaturesMeta;
    type Out = CandidatesMeta;
    type Port = Out<CandidatesMeta>;

    fn open(ctx: &mut Ctx) -> Result<Self, StageError> {
        Ok(Self {
            lcfg: ctx.localizer_config(),
            top_n: ctx.cfg.localize.top_n.min(MAX_CANDIDATES),
            poses: PoseIn::open(&ctx.node, &ctx.names.poses, &ctx.attrs)?,
            prior: None,
        })
    }

    fn input(names: &ServiceNames) -> &str {
        &names.features
    }

    fn output(ctx: &Ctx) -> Result<Self::Port, StageError> {
        Ok(Out::open(&ctx.node, &ctx.names.candidates, &ctx.attrs, 8)?)
    }

    /// The newest fix is the tracking prior; a failed frame clears it (bootstrap again).
    fn poll(&mut self, _ctx: &Env) -> Result<(), StageError> {
        while let Some(p) = self.poses.receive()? {
            if self.prior.is_none_or(|(seq, _)| p.header.sequence > seq) {
                self.prior = (p.ok == 1).then_some((p.header.sequence, p.enu));
            }
        }
        Ok(())
    }

    fn process<'a>(
        &'a mut self,
        ctx: &'a Env,
        _meta: &FeaturesMeta,
        (kp, desc, g): QueryFeatures<'a>,
        mut out: CandidatesMeta,
    ) -> Result<Emit<'a, CandidatesMeta>, StageError> {
        let (db, lcfg) = (&ctx.db, &self.lcfg);
        let near = self
            .prior
            .filter(|_| ctx.cfg.pipeline.tracking)
            .map(|(_, p)| views_near(db, p, lcfg.prior_radius_m));
        let mut cands = match near.as_deref() {
            Some(v) if !v.is_empty() => {
                retrieve_candidates(db, lcfg, &kp, &desc, &g, self.top_n, Some(v))?
            }
            _ => Retrieved::default(),
        };
        out.from_prior = u32::from(!cands.candidates.is_empty());
        if cands.candidates.is_empty() {
            cands = retrieve_candidates(db, lcfg, &kp, &desc, &g, self.top_n, None)?;
        }
        write_candidates(&mut out, &cands);
        Ok(Emit::meta(out))
    }
}
