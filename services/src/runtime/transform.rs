//! The transform stages' loop (part of the stage runtime): [`Transform`], one frame through it
//! ([`handle`]), and [`run_transform`].

use geoloc_ipc_types::{FrameHeader, PoseMsg, ServiceNames, Stage};
use iceoryx2::prelude::*;

use crate::ipc::{FixedOut, In, Out};
use crate::payload::Message;

use super::{report_drops, stamp_end, stamp_start, take, Ctx, Env, StageError, WAIT};

/// Writes a payload straight into a loaned sample.
pub type Fill<'a> = Box<dyn FnOnce(&mut [u8]) + 'a>;

/// Where a transform sends its messages: a slice service (header + payload written in place) or
/// a fixed-size one (the message is the header).
pub trait Port<M> {
    /// Sends `meta` with a payload of `len` bytes written by `fill` straight into the sample.
    fn send_filled(&self, meta: M, len: usize, fill: Fill<'_>) -> Result<(), StageError>;
}

impl<H: std::fmt::Debug + ZeroCopySend + Default + Copy + 'static> Port<H> for Out<H> {
    fn send_filled(&self, meta: H, len: usize, fill: Fill<'_>) -> Result<(), StageError> {
        if len == 0 {
            return Ok(self.send(meta, &[])?);
        }
        Ok(self.send_with(meta, len, fill)?)
    }
}

impl Port<PoseMsg> for FixedOut<PoseMsg> {
    fn send_filled(&self, meta: PoseMsg, _len: usize, _fill: Fill<'_>) -> Result<(), StageError> {
        Ok(self.send(meta)?)
    }
}

/// What a transform made of one frame: the output header (its frame header already carries the
/// input's, with this stage's start stamp and replica) and, for a payload, its length and the
/// function that writes it into the loaned sample.
pub struct Emit<'a, M> {
    pub meta: M,
    pub len: usize,
    pub fill: Option<Fill<'a>>,
}

impl<'a, M> Emit<'a, M> {
    /// A message without payload.
    pub fn meta(meta: M) -> Self {
        Self {
            meta,
            len: 0,
            fill: None,
        }
    }

    /// A message with a payload of `len` bytes written by `fill`.
    pub fn with(meta: M, len: usize, fill: impl FnOnce(&mut [u8]) + 'a) -> Self {
        Self {
            meta,
            len,
            fill: Some(Box::new(fill)),
        }
    }
}

/// A stage that turns each frame's message into the next one. The runtime receives, checks the
/// database, stamps, picks this replica's frames, reads the payload ([`Message::view`]), turns
/// frames that arrive failed or malformed into error frames, counts copies and sends.
pub trait Transform: Sized {
    /// The stage this is (its stamps, its replica in the frame header).
    const STAGE: Stage;
    /// Whether the stage's replicas split the frames (sequence % replicas); a stage without
    /// replicas takes every frame.
    const REPLICATED: bool = true;
    type In: Message;
    type Out: Message;
    type Port: Port<Self::Out>;

    /// Set-up: models, side inputs (their subscribers on `ctx.node`). The input service is the
    /// runtime's.
    fn open(ctx: &mut Ctx) -> Result<Self, StageError>;
    /// The input service's name.
    fn input(names: &ServiceNames) -> &str;
    /// The output port.
    fn output(ctx: &Ctx) -> Result<Self::Port, StageError>;
    /// Once per wake-up, before the frames: read side inputs (the tracking prior, held features).
    fn poll(&mut self, _env: &Env) -> Result<(), StageError> {
        Ok(())
    }
    /// One well-formed frame. `out` is the output header prepared by the runtime; a frame this
    /// stage cannot process sets its `error` code and returns it without payload.
    fn process<'a>(
        &'a mut self,
        env: &'a Env,
        meta: &Self::In,
        input: <Self::In as Message>::View<'a>,
        out: Self::Out,
    ) -> Result<Emit<'a, Self::Out>, StageError>;
    /// A failed or malformed frame's output message (the error code is already set).
    fn error_frame(out: Self::Out) -> Self::Out {
        out
    }
    /// When the stage ends (summaries in the log).
    fn finish(&mut self, _env: &Env) {}
}

/// The output header of a frame: the input's frame header, this stage's start stamp and replica.
pub fn prepared<T: Transform>(env: &Env, h: &FrameHeader) -> T::Out {
    let mut out = T::Out::default();
    *out.header_mut() = *h;
    stamp_start(out.header_mut(), T::STAGE);
    if T::REPLICATED {
        out.header_mut().set_replica(T::STAGE, env.replica);
    }
    out
}

/// One frame through a transform: the output header prepared from the input's, the payload read
/// as the typed view, an error frame for a frame that arrived failed or does not read, else the
/// transform's output; the end stamp set. Returns the message to send and the payload bytes the
/// view had to copy (`None` for an error frame). No iceoryx2: tests drive a stage through this.
pub fn handle<'a, T: Transform>(
    stage: &'a mut T,
    env: &'a Env,
    meta: &T::In,
    payload: &'a [u8],
) -> Result<(Emit<'a, T::Out>, Option<usize>), StageError> {
    let mut out = prepared::<T>(env, meta.header());
    let view = if meta.header().error == 0 {
        meta.view(payload, &env.db)
    } else {
        None
    };
    let Some(view) = view else {
        if out.header().error == 0 {
            out.header_mut().error = <T::In as Message>::malformed() as u32;
        }
        let mut out = T::error_frame(out);
        stamp_end(out.header_mut(), T::STAGE);
        return Ok((Emit::meta(out), None));
    };
    let copied = <T::In as Message>::copied(&view);
    let mut emit = stage.process(env, meta, view, out)?;
    stamp_end(emit.meta.header_mut(), T::STAGE);
    Ok((emit, Some(copied)))
}

/// Runs a transform stage until a termination request.
pub fn run_transform<T: Transform>(mut ctx: Ctx) -> Result<(), StageError> {
    let mut stage = T::open(&mut ctx)?;
    let input: In<T::In> = In::open(&ctx.node, T::input(&ctx.names), &ctx.attrs)?;
    let port = T::output(&ctx)?;
    let mut dropped = 0;
    while input.wait(&ctx.node, WAIT, ctx.poll) {
        ctx.beat()?;
        stage.poll(&ctx.env)?;
        let mine = |h: &T::In| !T::REPLICATED || ctx.env.mine(h.header().sequence);
        for s in take(&input, ctx.env.realtime(), &mut dropped, mine)? {
            ctx.check_db()?;
            let meta = *s.user_header();
            let copied = {
                let (emit, copied) = handle(&mut stage, &ctx.env, &meta, s.payload())?;
                let Emit { meta, len, fill } = emit;
                match fill {
                    Some(fill) if len > 0 => port.send_filled(meta, len, fill)?,
                    _ => port.send_filled(meta, 0, Box::new(|_| {}))?,
                }
                copied
            };
            drop(s);
            if let Some(c) = copied {
                ctx.count(c);
            }
        }
    }
    stage.finish(&ctx.env);
    report_drops(&ctx.env, dropped);
    Ok(())
}
