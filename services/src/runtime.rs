//! The stage runtime, written once: the context every process has (config, database, node,
//! heartbeat, replica), its errors, the database check, frame stamps, replica selection, error
//! frames, copy counting, and the loops that run a stage. A stage is its transform: it implements
//! [`Transform`] (one message in, one out: global-encode, retrieve, local-match, pnp) or
//! [`FrameSource`] (capture), and [`run_transform`] / [`run_source`] own the loop (wait, take,
//! heartbeat, database check, stamps, error frames, send). The sink and the mavlink bridge consume
//! the fixes with [`FixedIn`] in loops of their own (timers, reordering, a link thread).

use std::path::PathBuf;
use std::time::{Duration, Instant};

use geoloc_core::db::Database;
use geoloc_core::localize::LocalizerConfig;
use geoloc_ipc_types::{FrameHeader, PoseMsg, ServiceNames, Stage};
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;

use crate::config::PipelineConfig;
use crate::ipc::{event_service, fixed_service, now_ns, Attrs, FixedOut, In, IpcError, Out, Svc};
use crate::payload::Message;

/// A stage failure.
#[derive(Debug, thiserror::Error)]
pub enum StageError {
    #[error("config: {0}")]
    Config(String),
    #[error(transparent)]
    Ipc(#[from] IpcError),
    #[error(transparent)]
    Core(#[from] geoloc_core::Error),
    #[error("I/O: {0}")]
    Io(String),
    /// A new database was installed at the configured path: the stage exits so that its restart
    /// maps the new one (the old mapping stays valid until then).
    #[error("database replaced: {0}; exiting so that the restart uses the new one")]
    DatabaseReplaced(String),
}

/// How long a stage waits for input before it beats and checks for a stop.
pub const WAIT: Duration = Duration::from_millis(100);

/// What a stage's transform sees of its process: the config, the database, the services' names
/// and attributes, which stage and replica it is. No iceoryx2: a transform can be driven by a
/// test with hand-made messages.
pub struct Env {
    pub cfg: PipelineConfig,
    pub db: Database,
    pub names: ServiceNames,
    pub attrs: Attrs,
    pub stage: Stage,
    /// Which of the stage's `replicas` processes this is (frames with sequence % replicas ==
    /// replica are its own).
    pub replica: usize,
    pub replicas: usize,
}

impl Env {
    /// Opens the database of a stage's config.
    pub fn open(cfg: PipelineConfig, stage: Stage, replica: usize) -> Result<Self, StageError> {
        let db = Database::open(&cfg.resolve(&cfg.pipeline.db))?;
        let attrs = Attrs::of_database(&db);
        let names = ServiceNames::new(&cfg.pipeline.instance);
        let replicas = cfg.stages.get(stage).replicas.max(1);
        Ok(Self {
            cfg,
            db,
            names,
            attrs,
            stage,
            replica,
            replicas,
        })
    }

    /// The localizer settings of this pipeline (as `geoloc localize` would run them).
    pub fn localizer_config(&self) -> LocalizerConfig {
        LocalizerConfig {
            top_n: self.cfg.pipeline.top_n,
            acceptance: self.cfg.pipeline.acceptance.clone(),
            rerank_pool: self.cfg.pipeline.rerank,
            retrieval: self.cfg.pipeline.retrieval.clone(),
            nprobe: self.cfg.pipeline.nprobe,
            query_max_keypoints: self.cfg.pipeline.query_keypoints,
            view_max_keypoints: self.cfg.pipeline.view_keypoints,
            early_accept_inliers: self.cfg.pipeline.early_accept,
            models_dir: self
                .cfg
                .pipeline
                .models_dir
                .as_ref()
                .map(|p| self.cfg.resolve(p)),
            threads: self.cfg.stages.get(self.stage).threads,
            ..LocalizerConfig::default()
        }
    }

    /// Whether frame `sequence` is this replica's to process.
    pub fn mine(&self, sequence: u64) -> bool {
        sequence % self.replicas as u64 == self.replica as u64
    }

    /// The name in messages: the stage's, with the replica when there are several.
    pub fn label(&self) -> String {
        match self.replicas {
            1 => self.stage.name().to_string(),
            _ => format!("{}#{}", self.stage.name(), self.replica),
        }
    }

    /// Real-time mode (latest frame wins) rather than fast mode (every frame, flow-controlled).
    pub fn realtime(&self) -> bool {
        self.cfg.pipeline.mode == "realtime"
    }

    /// The pipeline's output folder.
    pub fn out_dir(&self) -> PathBuf {
        self.cfg.resolve(&self.cfg.pipeline.out)
    }
}

/// A stage process: its [`Env`] (reached through `Deref`), its iceoryx2 node and heartbeat, the
/// database check's state and the zero-copy counters.
pub struct Ctx {
    pub env: Env,
    pub node: Node<Svc>,
    heartbeat: Notifier<Svc>,
    last_beat: Instant,
    poll: bool,
    /// The database's path has been unreadable since this was set (reported once).
    db_detached: bool,
    /// Payload bytes this process copied between shared memory and its own buffers, and the
    /// frames it handled (reported when it ends: the zero-copy measurement).
    copied: u64,
    frames: u64,
}

impl std::ops::Deref for Ctx {
    type Target = Env;
    fn deref(&self) -> &Env {
        &self.env
    }
}

impl Drop for Ctx {
    fn drop(&mut self) {
        if self.frames > 0 {
            tracing::info!(
                stage = self.stage.name(),
                replica = self.replica,
                "{}: copied {:.0} payload bytes per frame between shared memory and its own buffers ({} frames)",
                self.label(),
                self.copied as f64 / self.frames as f64,
                self.frames
            );
        }
    }
}

impl Ctx {
    /// Opens the database and the node of a stage.
    pub fn open(cfg: PipelineConfig, stage: Stage, replica: usize) -> Result<Self, StageError> {
        let env = Env::open(cfg, stage, replica)?;
        let node_name = match env.replicas {
            1 => stage.name().replace('-', "_"),
            _ => format!("{}_{replica}", stage.name().replace('-', "_")),
        };
        let node = crate::ipc::node(&env.cfg.pipeline.instance, &node_name)?;
        let heartbeat = event_service(&node, &env.names.heartbeat)?
            .notifier_builder()
            .create()
            .map_err(|e| IpcError {
                what: "heartbeat notifier".into(),
                msg: format!("{e:?}"),
            })?;
        let poll = env.cfg.pipeline.wakeup == "poll";
        Ok(Self {
            env,
            node,
            heartbeat,
            last_beat: Instant::now() - Duration::from_secs(1),
            poll,
            db_detached: false,
            copied: 0,
            frames: 0,
        })
    }

    /// Tells the launcher this stage is alive (at most every 200 ms), checking the database files
    /// each time ([`Ctx::check_db`]).
    pub fn beat(&mut self) -> Result<(), StageError> {
        if self.last_beat.elapsed() >= Duration::from_millis(200) {
            self.check_db()?;
            let _ = self.heartbeat.notify_with_custom_event_id(EventId::new(
                geoloc_ipc_types::heartbeat_id(self.stage, self.replica),
            ));
            self.last_beat = Instant::now();
        }
        Ok(())
    }

    /// Before the database is read: `Err` when a mapped file was modified in place (never read
    /// it), or when a new database was installed at the path (restart to use it); a database
    /// that was moved away or made unreadable is still mapped and is used on, with a warning.
    pub fn check_db(&mut self) -> Result<(), StageError> {
        match self.env.db.check_files()? {
            geoloc_core::db::FileCheck::Unchanged => {
                if self.db_detached {
                    tracing::warn!(stage = self.stage.name(), "database path readable again");
                    self.db_detached = false;
                }
                Ok(())
            }
            geoloc_core::db::FileCheck::Detached(why) => {
                if !self.db_detached {
                    tracing::warn!(
                        stage = self.stage.name(),
                        "database path unreadable ({why}); going on with the mapped copy (a restart would fail until it is back)"
                    );
                    self.db_detached = true;
                }
                Ok(())
            }
            geoloc_core::db::FileCheck::Replaced(why) => Err(StageError::DatabaseReplaced(why)),
        }
    }

    /// Counts a frame handled and the payload bytes copied for it.
    pub fn count(&mut self, copied: usize) {
        self.frames += 1;
        self.copied += copied as u64;
    }

    /// Whether stages busy-poll instead of waiting on events.
    pub fn poll(&self) -> bool {
        self.poll
    }
}

/// Frames a stage dropped in realtime mode (it took the newest and skipped older ones).
pub fn report_drops(ctx: &Env, dropped: u64) {
    if dropped > 0 {
        tracing::warn!(
            stage = ctx.stage.name(),
            replica = ctx.replica,
            "{}: dropped {dropped} frames to keep up (latest wins)",
            ctx.label()
        );
    }
}

/// Stamps the start of stage `s` on a frame.
pub fn stamp_start(h: &mut FrameHeader, s: Stage) {
    h.stage_start_ns[s as usize] = now_ns();
}

/// Stamps the end of stage `s` on a frame.
pub fn stamp_end(h: &mut FrameHeader, s: Stage) {
    h.stage_end_ns[s as usize] = now_ns();
}

/// A received sample of a slice service.
pub type SliceSample<H> = iceoryx2::sample::Sample<Svc, [u8], H>;

/// Receives what is waiting: everything in order (fast mode) or only the newest (realtime mode:
/// older frames are dropped and counted). Samples `mine` refuses (other replicas') are released
/// unread.
pub fn take<H: std::fmt::Debug + ZeroCopySend + Default + Copy + 'static>(
    input: &In<H>,
    latest_only: bool,
    dropped: &mut u64,
    mine: impl Fn(&H) -> bool,
) -> Result<Vec<SliceSample<H>>, StageError> {
    let mut v = Vec::new();
    while let Some(s) = input.subscriber.receive().map_err(|e| IpcError {
        what: "receive".into(),
        msg: format!("{e:?}"),
    })? {
        if !mine(s.user_header()) {
            continue;
        }
        if latest_only && !v.is_empty() {
            *dropped += v.len() as u64;
            v.clear();
        }
        v.push(s);
        if !latest_only && v.len() >= 2 {
            break; // stay within the borrowed-sample limit; the rest waits in the buffer
        }
    }
    Ok(v)
}

/// The subscriber side of a fixed-size service ([`FixedOut`]'s counterpart): poses, fixes, the
/// autopilot's state.
pub struct FixedIn<T: std::fmt::Debug + ZeroCopySend + Copy + 'static> {
    pub subscriber: Subscriber<Svc, T, ()>,
}

impl<T: std::fmt::Debug + ZeroCopySend + Copy + 'static> FixedIn<T> {
    /// Subscribes to service `name`.
    pub fn open(node: &Node<Svc>, name: &str, attrs: &Attrs) -> Result<Self, StageError> {
        let subscriber = fixed_service::<T>(node, name, attrs)?
            .subscriber_builder()
            .create()
            .map_err(|e| IpcError {
                what: format!("subscriber of {name}"),
                msg: format!("{e:?}"),
            })?;
        Ok(Self { subscriber })
    }

    /// The next message waiting, if any.
    pub fn receive(&self) -> Result<Option<T>, StageError> {
        match self.subscriber.receive() {
            Ok(s) => Ok(s.map(|s| *s)),
            Err(e) => Err(IpcError {
                what: "receive".into(),
                msg: format!("{e:?}"),
            }
            .into()),
        }
    }
}

/// The fixes' subscriber of the pose service.
pub type PoseIn = FixedIn<PoseMsg>;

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

/// A stage that produces the frames (capture): the runtime paces it (the frame clock in realtime
/// mode, at most `max_in_flight` frames without a pose in fast mode), numbers the frames, keeps the
/// resume point and waits for the last poses.
pub trait FrameSource: Sized {
    fn open(ctx: &mut Ctx) -> Result<Self, StageError>;
    /// Images the source has (`None` for a stream).
    fn total(&self) -> Option<usize>;
    /// Moves to image `index` (after a restart).
    fn seek(&mut self, index: usize) -> Result<(), StageError>;
    /// Reads image `index` and sends it as frame `header`; `false` when the source has ended.
    fn produce(&mut self, env: &Env, index: usize, header: FrameHeader)
        -> Result<bool, StageError>;
}

/// Runs the frame source until it ends (and its frames' poses arrived or timed out) or a
/// termination request.
pub fn run_source<S: FrameSource>(mut ctx: Ctx) -> Result<(), StageError> {
    let mut src = S::open(&mut ctx)?;
    let poses = PoseIn::open(&ctx.node, &ctx.names.poses, &ctx.attrs)?;
    // Resume after a restart from the progress file (the launcher removes it for a fresh run).
    let outdir = ctx.out_dir();
    std::fs::create_dir_all(&outdir).map_err(|e| StageError::Io(e.to_string()))?;
    let progress = outdir.join("capture.progress");
    let start: usize = std::fs::read_to_string(&progress)
        .ok()
        .and_then(|s| s.trim().parse().ok())
        .unwrap_or(0);
    src.seek(start)?;
    let images = src.total();
    let repeat = ctx.cfg.pipeline.repeat && images.is_some_and(|n| n > 0);
    let total = if repeat { None } else { images };
    let timeout = Duration::from_secs_f64(ctx.cfg.pipeline.frame_timeout_s);
    let mut in_flight: std::collections::BTreeMap<u64, Instant> = Default::default();
    let t0 = Instant::now();
    let period = Duration::from_secs_f64(1.0 / ctx.cfg.pipeline.rate_hz);
    // In realtime mode a capture that fell behind the clock by more than this (stopped, starved)
    // skips the frames it missed, as a camera would, instead of sending a burst of stale ones.
    let max_behind = Duration::from_secs(1).max(period * 2);
    let drain =
        |in_flight: &mut std::collections::BTreeMap<u64, Instant>| -> Result<(), StageError> {
            while let Some(p) = poses.receive()? {
                in_flight.remove(&p.header.sequence);
            }
            in_flight.retain(|_, t| t.elapsed() < timeout);
            Ok(())
        };
    let mut progress_failing = false;
    let mut i = start;
    loop {
        if total.is_some_and(|t| i >= t) || crate::ipc::stop_requested(&ctx.node, Duration::ZERO) {
            break;
        }
        if ctx.realtime() {
            let due = t0 + period.mul_f64((i - start) as f64);
            let now = Instant::now();
            if now > due + max_behind {
                let at =
                    start + (now.duration_since(t0).as_secs_f64() / period.as_secs_f64()) as usize;
                let missed = at.saturating_sub(i);
                tracing::warn!(
                    stage = ctx.stage.name(),
                    "capture: {:.1} s behind the frame clock; skipped {missed} frames",
                    now.duration_since(due).as_secs_f64()
                );
                i = at;
                if total.is_some_and(|t| i >= t) {
                    break;
                }
            }
            let due = t0 + period.mul_f64((i - start) as f64);
            while Instant::now() < due {
                if crate::ipc::stop_requested(&ctx.node, Duration::from_millis(2)) {
                    return Ok(());
                }
                ctx.beat()?;
            }
        } else {
            loop {
                drain(&mut in_flight)?;
                if in_flight.len() < ctx.cfg.pipeline.max_in_flight {
                    break;
                }
                ctx.beat()?;
                if crate::ipc::stop_requested(&ctx.node, Duration::from_millis(1)) {
                    return Ok(());
                }
            }
        }
        let index = match images {
            Some(n) if repeat => i % n,
            _ => i,
        };
        let mut hd = FrameHeader {
            sequence: i as u64 + 1,
            capture_ns: now_ns(),
            image_index: index as u32,
            total_frames: images.unwrap_or(0) as u32,
            ..Default::default()
        };
        stamp_start(&mut hd, Stage::Capture);
        if !src.produce(&ctx.env, index, hd)? {
            break;
        }
        ctx.count(0);
        in_flight.insert(i as u64 + 1, Instant::now());
        // The progress file lets a restarted capture resume; a full or failing disk must not stop
        // the frames (a restart would then replay from the last recorded frame).
        match std::fs::write(&progress, (i + 1).to_string()) {
            Ok(()) if progress_failing => {
                tracing::warn!(stage = "capture", "{} writable again", progress.display());
                progress_failing = false;
            }
            Err(e) if !progress_failing => {
                tracing::warn!(
                    stage = "capture",
                    "{}: {e} (frames go on; a restart would resume from the last recorded frame)",
                    progress.display()
                );
                progress_failing = true;
            }
            _ => {}
        }
        ctx.beat()?;
        i += 1;
    }
    // Wait for the frames still in the pipeline (or their timeout), then finish.
    while !in_flight.is_empty() {
        drain(&mut in_flight)?;
        ctx.beat()?;
        if crate::ipc::stop_requested(&ctx.node, Duration::from_millis(5)) {
            break;
        }
    }
    Ok(())
}
