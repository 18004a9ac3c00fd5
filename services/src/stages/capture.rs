//! Stage "capture": reads the camera (a folder of images or a video/stream source), prepares each
//! frame for the database camera (anti-alias, undistort, resample, blur to the renders' resolution:
//! `geoloc_core::localize::QueryPreparer`) straight into the loaned sample, and publishes it. The
//! runtime ([`crate::runtime::run_source`]) paces the frames.

use geoloc_core::localize::QueryPreparer;
use geoloc_ipc_types::{ErrorCode, FrameHeader, FrameMeta, Stage};

use crate::ipc::Out;
use crate::runtime::{stamp_end, Ctx, Env, FrameSource, StageError};
use crate::source::{source_camera, Source};

/// The capture stage: the source, the preparation and the frames' output.
pub struct Capture {
    src: Source,
    prep: QueryPreparer,
    out: Out<FrameMeta>,
    size: (u32, u32),
}

impl FrameSource for Capture {
    fn open(ctx: &mut Ctx) -> Result<Self, StageError> {
        let cam = ctx.db.manifest.camera;
        let prep = QueryPreparer::for_database(
            source_camera(&ctx.cfg)?,
            &ctx.db.manifest,
            ctx.localizer_config().resolution_match,
        )?;
        let src = Source::open(&ctx.cfg)?;
        let (w, h) = (cam.width as usize, cam.height as usize);
        let out = Out::open(&ctx.node, &ctx.names.frames, &ctx.attrs, w * h * 3)?;
        Ok(Self {
            src,
            prep,
            out,
            size: (cam.width, cam.height),
        })
    }

    fn total(&self) -> Option<usize> {
        self.src.total()
    }

    fn seek(&mut self, index: usize) -> Result<(), StageError> {
        self.src.seek(index)
    }

    fn produce(
        &mut self,
        _ctx: &Env,
        index: usize,
        header: FrameHeader,
    ) -> Result<bool, StageError> {
        let mut meta = FrameMeta {
            header,
            width: self.size.0,
            height: self.size.1,
        };
        let Some(frame) = self.src.read(index) else {
            return Ok(false);
        };
        // The prepared frame is written once, straight into the loaned sample (no copy after the
        // decode).
        let prep = &self.prep;
        let sent = match frame {
            Ok(img) => self.out.try_send_with(prep.prepared_len(), |buf| {
                prep.prepare_into(&img, buf)
                    .map_err(|_| ErrorCode::WrongSize)?;
                let mut m = meta;
                stamp_end(&mut m.header, Stage::Capture);
                Ok(m)
            })?,
            Err(_) => Err(ErrorCode::Unreadable),
        };
        if let Err(code) = sent {
            stamp_end(&mut meta.header, Stage::Capture);
            meta.header.error = code as u32;
            self.out.send(meta, &[])?
        }
        Ok(true)
    }
}
