//! Stage "global-encode": local features and the global descriptor of each prepared frame
//! (`geoloc_core::localize::QueryEncoder`, the database's backends), read in place from shared
//! memory and written straight into the features sample.

use geoloc_core::image::RgbView;
use geoloc_core::localize::{QueryEncoder, QueryPreparer, StageTimes};
use geoloc_ipc_types::{FeaturesMeta, FrameMeta, ServiceNames, Stage};

use crate::ipc::Out;
use crate::payload::{features_capacity, features_layout, write_features};
use crate::runtime::{Ctx, Emit, Env, StageError, Transform};
use crate::source::source_camera;

/// The encoder and the mask of the prepared frame's valid pixels.
pub struct GlobalEncode {
    encoder: QueryEncoder,
    prep: QueryPreparer,
}

impl GlobalEncode {
    /// The encoder of an environment's database (no side inputs).
    pub fn new(env: &Env) -> Result<Self, StageError> {
        let prep = QueryPreparer::new(source_camera(&env.cfg)?, env.db.manifest.camera)?;
        let encoder = QueryEncoder::new(&env.db, &env.localizer_config())?;
        Ok(Self { encoder, prep })
    }
}

impl Transform for GlobalEncode {
    const STAGE: Stage = Stage::GlobalEncode;
    type In = FrameMeta;
    type Out = FeaturesMeta;
    type Port = Out<FeaturesMeta>;

    fn open(ctx: &mut Ctx) -> Result<Self, StageError> {
        Self::new(ctx)
    }

    fn input(names: &ServiceNames) -> &str {
        &names.frames
    }

    fn output(ctx: &Ctx) -> Result<Self::Port, StageError> {
        Ok(Out::open(
            &ctx.node,
            &ctx.names.features,
            &ctx.attrs,
            features_capacity(&ctx.db),
        )?)
    }

    fn process<'a>(
        &'a mut self,
        _ctx: &'a Env,
        _meta: &FrameMeta,
        img: RgbView<'a>,
        mut out: FeaturesMeta,
    ) -> Result<Emit<'a, FeaturesMeta>, StageError> {
        let mut t = StageTimes::default();
        let (f, g) = self.encoder.encode(img, Some(self.prep.mask()), &mut t)?;
        let (n, dim, binary) = features_layout(&f);
        out.n = n;
        out.dim = dim;
        out.binary = binary;
        out.global_dim = g.len() as u32;
        let len = out.payload_len().unwrap_or(0);
        Ok(Emit::with(out, len, move |buf| write_features(buf, &f, &g)))
    }
}
