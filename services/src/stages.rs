//! The stage loops. Each stage is `open` (set-up: database, models, services) then a loop of
//! wait -> receive -> process -> publish, until a termination request. The processing is the shared
//! library's (`geoloc_core::localize`); these loops only move data between processes.

use std::borrow::Cow;
use std::collections::{BTreeMap, VecDeque};
use std::path::PathBuf;
use std::time::{Duration, Instant};

use geoloc_core::db::Database;
use geoloc_core::features::{Descriptors, LocalFeatures};
use geoloc_core::image::RgbView;
use geoloc_core::localize::{
    choose, retrieve_candidates, solve_candidate, views_near, CandidateMatcher, Correspondences,
    LocalizerConfig, QueryEncoder, QueryPreparer, StageTimes,
};
use geoloc_ipc_types::{
    reject_code, ErrorCode, FeaturesMeta, FrameMeta, MatchesMeta, PoseMsg, ServiceNames, Stage,
    FEATURES_HELD, MAX_CANDIDATES, MAX_KEYPOINTS,
};
use iceoryx2::port::notifier::Notifier;
use iceoryx2::prelude::*;

use crate::config::PipelineConfig;
use crate::ipc::{event_service, now_ns, pose_service, Attrs, In, IpcError, Out, Svc};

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

const WAIT: Duration = Duration::from_millis(100);

/// What every stage has: config, database, services' names and attributes, node, heartbeat.
pub struct Ctx {
    pub cfg: PipelineConfig,
    pub db: Database,
    pub names: ServiceNames,
    pub attrs: Attrs,
    pub node: Node<Svc>,
    pub stage: Stage,
    /// Which of the stage's `replicas` processes this is (frames with sequence % replicas ==
    /// replica are its own).
    pub replica: usize,
    pub replicas: usize,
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

impl Drop for Ctx {
    fn drop(&mut self) {
        if self.frames > 0 {
            eprintln!(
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
        let db = Database::open(&cfg.resolve(&cfg.pipeline.db))?;
        let attrs = Attrs::of_database(&db);
        let names = ServiceNames::new(&cfg.pipeline.instance);
        let replicas = cfg.stages.get(stage).replicas.max(1);
        let node_name = match replicas {
            1 => stage.name().replace('-', "_"),
            _ => format!("{}_{replica}", stage.name().replace('-', "_")),
        };
        let node = crate::ipc::node(&cfg.pipeline.instance, &node_name)?;
        let heartbeat = event_service(&node, &names.heartbeat)?
            .notifier_builder()
            .create()
            .map_err(|e| IpcError {
                what: "heartbeat notifier".into(),
                msg: format!("{e:?}"),
            })?;
        let poll = cfg.pipeline.wakeup == "poll";
        Ok(Self {
            cfg,
            db,
            names,
            attrs,
            node,
            stage,
            replica,
            replicas,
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
        match self.db.check_files()? {
            geoloc_core::db::FileCheck::Unchanged => {
                if self.db_detached {
                    eprintln!("{}: database path readable again", self.stage.name());
                    self.db_detached = false;
                }
                Ok(())
            }
            geoloc_core::db::FileCheck::Detached(why) => {
                if !self.db_detached {
                    eprintln!(
                        "{}: warning: database path unreadable ({why}); going on with the mapped copy (a restart would fail until it is back)",
                        self.stage.name()
                    );
                    self.db_detached = true;
                }
                Ok(())
            }
            geoloc_core::db::FileCheck::Replaced(why) => Err(StageError::DatabaseReplaced(why)),
        }
    }

    fn localizer_config(&self) -> LocalizerConfig {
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

    /// Counts a frame handled and the payload bytes copied for it.
    fn count(&mut self, copied: usize) {
        self.frames += 1;
        self.copied += copied as u64;
    }

    /// Whether frame `sequence` is this replica's to process.
    fn mine(&self, sequence: u64) -> bool {
        sequence % self.replicas as u64 == self.replica as u64
    }

    /// The name in messages: the stage's, with the replica when there are several.
    pub fn label(&self) -> String {
        match self.replicas {
            1 => self.stage.name().to_string(),
            _ => format!("{}#{}", self.stage.name(), self.replica),
        }
    }

    fn realtime(&self) -> bool {
        self.cfg.pipeline.mode == "realtime"
    }

    pub(crate) fn out_dir(&self) -> PathBuf {
        self.cfg.resolve(&self.cfg.pipeline.out)
    }
}

/// Frames a stage dropped in realtime mode (it took the newest and skipped older ones).
fn report_drops(stage: &str, dropped: u64) {
    if dropped > 0 {
        eprintln!("{stage}: dropped {dropped} frames to keep up (latest wins)");
    }
}

/// Runs a stage until shutdown.
pub fn run(ctx: Ctx) -> Result<(), StageError> {
    match ctx.stage {
        Stage::Capture => capture(ctx),
        Stage::GlobalEncode => encode(ctx),
        Stage::Retrieve => retrieve_stage(ctx),
        Stage::LocalMatch => local_match(ctx),
        Stage::Pnp => pnp(ctx),
        Stage::Sink => crate::sink::sink(ctx),
        Stage::Mavlink => crate::mavlink::mavlink_stage(ctx),
    }
}

fn stamp_start(h: &mut geoloc_ipc_types::FrameHeader, s: Stage) {
    h.stage_start_ns[s as usize] = now_ns();
}

fn stamp_end(h: &mut geoloc_ipc_types::FrameHeader, s: Stage) {
    h.stage_end_ns[s as usize] = now_ns();
}

/// Receives what is waiting: everything in order (fast mode) or only the newest (realtime mode:
/// older frames are dropped and counted).
/// Samples of other replicas (`mine` false) are released unread.
fn take<H: std::fmt::Debug + ZeroCopySend + Default + Copy + 'static>(
    input: &In<H>,
    latest_only: bool,
    dropped: &mut u64,
    mine: impl Fn(&H) -> bool,
) -> Result<Vec<iceoryx2::sample::Sample<Svc, [u8], H>>, StageError> {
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

fn capture(mut ctx: Ctx) -> Result<(), StageError> {
    let cam = ctx.db.manifest.camera;
    let prep = QueryPreparer::for_database(
        crate::source::source_camera(&ctx.cfg)?,
        &ctx.db.manifest,
        ctx.localizer_config().match_resolution,
    )?;
    let mut src = crate::source::Source::open(&ctx.cfg)?;
    let (w, h) = (cam.width as usize, cam.height as usize);
    let out: Out<FrameMeta> = Out::open(&ctx.node, &ctx.names.frames, &ctx.attrs, w * h * 3)?;
    let poses = pose_service(&ctx.node, &ctx.names.poses, &ctx.attrs)?
        .subscriber_builder()
        .create()
        .map_err(|e| IpcError {
            what: "pose subscriber".into(),
            msg: format!("{e:?}"),
        })?;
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
    let mut in_flight: BTreeMap<u64, Instant> = BTreeMap::new();
    let t0 = Instant::now();
    let period = Duration::from_secs_f64(1.0 / ctx.cfg.pipeline.rate_hz);
    // In realtime mode a capture that fell behind the clock by more than this (stopped, starved)
    // skips the frames it missed, as a camera would, instead of sending a burst of stale ones.
    let max_behind = Duration::from_secs(1).max(period * 2);
    let drain = |in_flight: &mut BTreeMap<u64, Instant>| -> Result<(), StageError> {
        while let Some(p) = poses.receive().map_err(|e| IpcError {
            what: "receive pose".into(),
            msg: format!("{e:?}"),
        })? {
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
                eprintln!(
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
        let mut meta = FrameMeta {
            width: w as u32,
            height: h as u32,
            ..Default::default()
        };
        let hd = &mut meta.header;
        hd.sequence = i as u64 + 1;
        hd.capture_ns = now_ns();
        hd.image_index = index as u32;
        hd.total_frames = images.unwrap_or(0) as u32;
        stamp_start(hd, Stage::Capture);
        let Some(frame) = src.read(index) else { break };
        // The prepared frame is written once, straight into the loaned sample (no copy after
        // the decode).
        let sent = match frame {
            Ok(img) => out.try_send_with(prep.prepared_len(), |buf| {
                prep.prepare_into(&img, buf)
                    .map_err(|_| ErrorCode::WrongSize)?;
                let mut m = meta;
                stamp_end(&mut m.header, Stage::Capture);
                Ok(m)
            })?,
            Err(_) => Err(ErrorCode::Unreadable),
        };
        ctx.count(0);
        if let Err(code) = sent {
            stamp_end(&mut meta.header, Stage::Capture);
            meta.header.error = code as u32;
            out.send(meta, &[])?
        }
        in_flight.insert(i as u64 + 1, Instant::now());
        // The progress file lets a restarted capture resume; a full or failing disk must not stop
        // the frames (a restart would then replay from the last recorded frame).
        match std::fs::write(&progress, (i + 1).to_string()) {
            Ok(()) if progress_failing => {
                eprintln!("capture: {} writable again", progress.display());
                progress_failing = false;
            }
            Err(e) if !progress_failing => {
                eprintln!(
                    "capture: warning: {}: {e} (frames go on; a restart would resume from the last recorded frame)",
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

/// Keypoints sent, descriptor width and whether descriptors are bits, as `FeaturesMeta` holds them.
fn features_layout(f: &LocalFeatures) -> (u32, u32, u32) {
    let n = f.keypoints.len().min(MAX_KEYPOINTS);
    match &f.descriptors {
        Descriptors::Float { dim, .. } => (n as u32, *dim as u32, 0),
        Descriptors::Binary { bytes, .. } => (n as u32, *bytes as u32, 1),
    }
}

/// Writes a features payload (keypoints, descriptors, global descriptor) into `buf`, which has
/// the length `FeaturesMeta::payload_len` gives for [`features_layout`].
fn write_features(buf: &mut [u8], f: &LocalFeatures, g: &[f32]) {
    let n = f.keypoints.len().min(MAX_KEYPOINTS);
    let parts: [&[u8]; 3] = [
        bytemuck::cast_slice(&f.keypoints[..n]),
        match &f.descriptors {
            Descriptors::Float { dim, data } => bytemuck::cast_slice(&data[..n * dim]),
            Descriptors::Binary { bytes, data } => &data[..n * bytes],
        },
        bytemuck::cast_slice(g),
    ];
    let mut at = 0;
    for p in parts {
        if let Some(dst) = buf.get_mut(at..at + p.len()) {
            dst.copy_from_slice(p);
        }
        at += p.len();
    }
}

/// Query keypoints, descriptors and global descriptor of a features message, borrowed in place
/// from the message (the services' payloads are 8-byte aligned), copied only where a payload is
/// not aligned for them (see [`features_copied`]).
pub type QueryFeatures<'a> = (Cow<'a, [[f32; 2]]>, Descriptors<'a>, Cow<'a, [f32]>);

/// Bytes of `f` that [`parse_features`] had to copy out of the message (0 for an aligned one).
pub fn features_copied(f: &QueryFeatures<'_>) -> usize {
    let d = match &f.1 {
        Descriptors::Float { data, .. } => owned_bytes(data),
        Descriptors::Binary { data, .. } => owned_bytes(data),
    };
    owned_bytes(&f.0) + d + owned_bytes(&f.2)
}

/// The bytes of `c` when it had to be copied ([`pod_slice`] of an unaligned payload), else 0.
// The variant is the point, so it takes the `Cow` itself, not the slice clippy suggests.
#[allow(clippy::ptr_arg)]
fn owned_bytes<T: Clone>(c: &Cow<'_, [T]>) -> usize {
    match c {
        Cow::Owned(v) => std::mem::size_of_val(v.as_slice()),
        Cow::Borrowed(_) => 0,
    }
}

/// `p` as a slice of `T` in place, or copied where it is not aligned for `T`.
fn pod_slice<T: bytemuck::Pod>(p: &[u8]) -> Cow<'_, [T]> {
    match bytemuck::try_cast_slice(p) {
        Ok(v) => Cow::Borrowed(v),
        Err(_) => Cow::Owned(bytemuck::pod_collect_to_vec(p)),
    }
}

/// Reads a features message (`FeaturesMeta` + payload) in the database's layout. `None` for
/// anything a correct encoder never sends: a payload of another length than the header says, more
/// keypoints than `MAX_KEYPOINTS`, another descriptor layout than the database's, non-finite
/// coordinates or values. The receiving stage turns `None` into an error frame, never a crash.
pub fn parse_features<'a>(
    m: &FeaturesMeta,
    p: &'a [u8],
    db: &Database,
) -> Option<QueryFeatures<'a>> {
    let f = &db.manifest.features;
    let binary = u32::from(f.desc_encoding == geoloc_core::features::DescEncoding::Bits);
    if m.binary != binary
        || m.dim as usize != f.desc_dim
        || m.global_dim as usize != f.global_dim
        || m.n as usize > MAX_KEYPOINTS
        || Some(p.len()) != m.payload_len()
    {
        return None;
    }
    let n = m.n as usize;
    let kp: Cow<'a, [[f32; 2]]> = pod_slice(&p[..n * 8]);
    let db = m.desc_bytes();
    let d = &p[n * 8..n * 8 + n * db];
    let desc = if m.binary == 1 {
        Descriptors::Binary {
            bytes: m.dim as usize,
            data: Cow::Borrowed(d),
        }
    } else {
        let v: Cow<'a, [f32]> = pod_slice(d);
        if !v.iter().all(|x| x.is_finite()) {
            return None;
        }
        Descriptors::Float {
            dim: m.dim as usize,
            data: v,
        }
    };
    let g: Cow<'a, [f32]> = pod_slice(&p[n * 8 + n * db..]);
    if !kp.iter().flatten().chain(g.iter()).all(|x| x.is_finite()) {
        return None;
    }
    Some((kp, desc, g))
}

/// The candidates' correspondences of a matches message (`MatchesMeta` + per candidate its
/// `counts[j]` pixels (u, v) then as many points (x, y, z), f64), read in place (copied only from
/// a payload that is not 8-byte aligned; see [`matches_copied`]). `None` for a message a correct
/// matcher never sends: more candidates than `MAX_CANDIDATES`, a view id outside the database
/// (`views`), counts that do not add up to the payload, or non-finite values.
pub fn parse_matches<'a>(
    mm: &MatchesMeta,
    payload: &'a [u8],
    views: usize,
) -> Option<Vec<Correspondences<'a>>> {
    let k = mm.n_candidates as usize;
    if k > MAX_CANDIDATES {
        return None;
    }
    let total: usize = mm.counts[..k].iter().map(|&c| c as usize).sum();
    if total.checked_mul(40) != Some(payload.len()) {
        return None;
    }
    let mut at = 0;
    let mut out = Vec::with_capacity(k);
    for j in 0..k {
        let cnt = mm.counts[j] as usize;
        let view = mm.candidates[j] as usize;
        if view >= views {
            return None;
        }
        let pts2: Cow<'a, [[f64; 2]]> = pod_slice(&payload[at..at + 16 * cnt]);
        let pts3: Cow<'a, [[f64; 3]]> = pod_slice(&payload[at + 16 * cnt..at + 40 * cnt]);
        at += 40 * cnt;
        if !pts2
            .iter()
            .flatten()
            .chain(pts3.iter().flatten())
            .all(|x| x.is_finite())
        {
            return None;
        }
        out.push(Correspondences {
            view,
            pts2,
            pts3,
            match_ms: mm.match_ms[j] as f64,
        });
    }
    Some(out)
}

/// Bytes of `c` that [`parse_matches`] had to copy out of the message (0 for an aligned one).
pub fn matches_copied(c: &[Correspondences<'_>]) -> usize {
    c.iter()
        .map(|c| owned_bytes(&c.pts2) + owned_bytes(&c.pts3))
        .sum()
}

/// The candidate view ids of a candidates message, `None` when one lies outside the database or
/// there are more than `MAX_CANDIDATES`.
pub fn parse_candidates(m: &FeaturesMeta, views: usize) -> Option<Vec<usize>> {
    let k = m.n_candidates as usize;
    if k > MAX_CANDIDATES {
        return None;
    }
    let v: Vec<usize> = m.candidates[..k].iter().map(|&c| c as usize).collect();
    v.iter().all(|&c| c < views).then_some(v)
}

fn features_capacity(db: &Database) -> usize {
    let f = &db.manifest.features;
    MAX_KEYPOINTS * (8 + f.desc_dim * 4) + f.global_dim * 4
}

fn encode(mut ctx: Ctx) -> Result<(), StageError> {
    let cam = ctx.db.manifest.camera;
    let prep = QueryPreparer::new(crate::source::source_camera(&ctx.cfg)?, cam)?;
    let mut encoder = QueryEncoder::new(&ctx.db, &ctx.localizer_config())?;
    let input: In<FrameMeta> = In::open(&ctx.node, &ctx.names.frames, &ctx.attrs)?;
    let out: Out<FeaturesMeta> = Out::open(
        &ctx.node,
        &ctx.names.features,
        &ctx.attrs,
        features_capacity(&ctx.db),
    )?;
    let mut dropped = 0;
    while input.wait(&ctx.node, WAIT, ctx.poll) {
        ctx.beat()?;
        for s in take(&input, ctx.realtime(), &mut dropped, |h: &FrameMeta| {
            ctx.mine(h.header.sequence)
        })? {
            let fm = *s.user_header();
            let mut meta = FeaturesMeta {
                header: fm.header,
                ..Default::default()
            };
            stamp_start(&mut meta.header, Stage::GlobalEncode);
            meta.header.set_replica(Stage::GlobalEncode, ctx.replica);
            if fm.header.error != 0
                || (fm.width, fm.height) != (cam.width, cam.height)
                || s.payload().len() != fm.width as usize * fm.height as usize * 3
            {
                if meta.header.error == 0 {
                    meta.header.error = ErrorCode::WrongSize as u32;
                }
                stamp_end(&mut meta.header, Stage::GlobalEncode);
                out.send(meta, &[])?;
                continue;
            }
            // The frame is read in place in shared memory (the sample is held while it is used).
            let img = RgbView::new(fm.width as usize, fm.height as usize, s.payload())?;
            let mut t = StageTimes::default();
            let (f, g) = encoder.encode(img, Some(prep.mask()), &mut t)?;
            drop(s);
            ctx.count(0);
            let (n, dim, binary) = features_layout(&f);
            meta.n = n;
            meta.dim = dim;
            meta.binary = binary;
            meta.global_dim = g.len() as u32;
            stamp_end(&mut meta.header, Stage::GlobalEncode);
            let len = meta.payload_len().unwrap_or(0);
            out.send_with(meta, len, |buf| write_features(buf, &f, &g))?;
        }
    }
    report_drops(&ctx.label(), dropped);
    Ok(())
}

fn retrieve_stage(mut ctx: Ctx) -> Result<(), StageError> {
    let input: In<FeaturesMeta> = In::open(&ctx.node, &ctx.names.features, &ctx.attrs)?;
    // The candidates go without the features: local-match reads those in place from the
    // features service (no forwarding copy).
    let out: Out<FeaturesMeta> = Out::open(&ctx.node, &ctx.names.candidates, &ctx.attrs, 8)?;
    let poses = pose_service(&ctx.node, &ctx.names.poses, &ctx.attrs)?
        .subscriber_builder()
        .create()
        .map_err(|e| IpcError {
            what: "pose subscriber".into(),
            msg: format!("{e:?}"),
        })?;
    let lcfg = ctx.localizer_config();
    let top_n = ctx.cfg.pipeline.top_n.min(MAX_CANDIDATES);
    let mut prior: Option<(u64, [f64; 3])> = None;
    let mut dropped = 0;
    while input.wait(&ctx.node, WAIT, ctx.poll) {
        ctx.beat()?;
        // The newest fix is the tracking prior; a failed frame clears it (bootstrap again).
        while let Some(p) = poses.receive().map_err(|e| IpcError {
            what: "receive pose".into(),
            msg: format!("{e:?}"),
        })? {
            if prior.is_none_or(|(seq, _)| p.header.sequence > seq) {
                prior = (p.ok == 1).then_some((p.header.sequence, p.enu));
            }
        }
        for s in take(&input, ctx.realtime(), &mut dropped, |_| true)? {
            ctx.check_db()?;
            let mut meta = *s.user_header();
            stamp_start(&mut meta.header, Stage::Retrieve);
            if meta.header.error == 0 {
                let Some(features) = parse_features(&meta, s.payload(), &ctx.db) else {
                    meta.header.error = ErrorCode::Internal as u32;
                    stamp_end(&mut meta.header, Stage::Retrieve);
                    out.send(meta, &[])?;
                    continue;
                };
                // Read in place (re-ranking).
                ctx.count(features_copied(&features));
                let (kp, desc, g) = &features;
                let near = prior
                    .filter(|_| ctx.cfg.pipeline.tracking)
                    .map(|(_, p)| views_near(&ctx.db, p, lcfg.prior_radius_m));
                let mut cands = match near.as_deref() {
                    Some(v) if !v.is_empty() => {
                        retrieve_candidates(&ctx.db, &lcfg, kp, desc, g, top_n, Some(v))?
                    }
                    _ => Vec::new(),
                };
                meta.from_prior = u32::from(!cands.is_empty());
                if cands.is_empty() {
                    cands = retrieve_candidates(&ctx.db, &lcfg, kp, desc, g, top_n, None)?;
                }
                meta.n_candidates = cands.len() as u32;
                for (k, (v, _)) in cands.iter().enumerate() {
                    meta.candidates[k] = *v as u32;
                }
            }
            stamp_end(&mut meta.header, Stage::Retrieve);
            out.send(meta, &[])?;
        }
    }
    report_drops("retrieve", dropped);
    Ok(())
}

/// Moves the features messages that arrived into `held` (those `mine` accepts; the others are
/// released unread), at most [`FEATURES_HELD`]: the oldest held goes first (a frame retrieve
/// dropped or never sent, or a stray message, so never a frame still to come).
fn hold_features(
    input: &In<FeaturesMeta>,
    held: &mut VecDeque<iceoryx2::sample::Sample<Svc, [u8], FeaturesMeta>>,
    mine: impl Fn(&FeaturesMeta) -> bool,
) -> Result<(), StageError> {
    while let Some(f) = input.subscriber.receive().map_err(|e| IpcError {
        what: "receive features".into(),
        msg: format!("{e:?}"),
    })? {
        if mine(f.user_header()) {
            if held.len() >= FEATURES_HELD {
                held.pop_front();
            }
            held.push_back(f);
        }
    }
    Ok(())
}

fn local_match(mut ctx: Ctx) -> Result<(), StageError> {
    let input: In<FeaturesMeta> = In::open(&ctx.node, &ctx.names.candidates, &ctx.attrs)?;
    // The features of this replica's frames, held in place until their candidates arrive
    // (encode sends them before retrieve can send the candidates, so they are here by then).
    let features: In<FeaturesMeta> = In::open(&ctx.node, &ctx.names.features, &ctx.attrs)?;
    let mut held: VecDeque<iceoryx2::sample::Sample<Svc, [u8], FeaturesMeta>> = VecDeque::new();
    let top_n = ctx.cfg.pipeline.top_n.min(MAX_CANDIDATES);
    let out: Out<MatchesMeta> =
        Out::open(&ctx.node, &ctx.names.matches, &ctx.attrs, top_n * 2048 * 40)?;
    let lcfg = ctx.localizer_config();
    let mut matcher = CandidateMatcher::new(&ctx.db, &lcfg)?;
    let mut dropped = 0;
    // Candidates retrieve offered and candidates matched (fewer with the early exit).
    let (mut offered, mut matched) = (0usize, 0usize);
    while input.wait(&ctx.node, WAIT, ctx.poll) {
        ctx.beat()?;
        hold_features(&features, &mut held, |h| ctx.mine(h.header.sequence))?;
        for s in take(&input, ctx.realtime(), &mut dropped, |h| {
            ctx.mine(h.header.sequence)
        })? {
            ctx.check_db()?;
            hold_features(&features, &mut held, |h| ctx.mine(h.header.sequence))?;
            let fm = *s.user_header();
            let f = held
                .iter()
                .position(|f| f.user_header().header.sequence == fm.header.sequence)
                .and_then(|k| held.remove(k));
            if f.is_none() && fm.header.error == 0 {
                eprintln!(
                    "{}: frame {}: its features are no longer here (overwritten while held, or sent before a restart); the frame fails",
                    ctx.label(),
                    fm.header.sequence
                );
            }
            let mut meta = MatchesMeta {
                header: fm.header,
                ..Default::default()
            };
            stamp_start(&mut meta.header, Stage::LocalMatch);
            meta.header.set_replica(Stage::LocalMatch, ctx.replica);
            let mut found: Vec<Correspondences> = Vec::new();
            if fm.header.error == 0 {
                let parsed = f
                    .as_ref()
                    .and_then(|f| parse_features(f.user_header(), f.payload(), &ctx.db))
                    .zip(parse_candidates(&fm, ctx.db.len()));
                ctx.count(parsed.as_ref().map_or(0, |(f, _)| features_copied(f)));
                if let Some(((kp, desc, _), views)) = parsed {
                    for (k, &view) in views.iter().enumerate() {
                        let c = matcher.match_view(&ctx.db, &kp, &desc, view)?;
                        meta.candidates[k] = view as u32;
                        meta.counts[k] = c.pts2.len() as u32;
                        meta.match_ms[k] = c.match_ms as f32;
                        // Early exit: a candidate PnP accepts with enough inliers ends the frame's
                        // matching (the same check as the single process; pnp decides as always).
                        let done = lcfg.early_accept_inliers.is_some()
                            && solve_candidate(&ctx.db, &lcfg, &c, None)
                                .is_ok_and(|r| lcfg.ends_matching(&r));
                        found.push(c);
                        if done {
                            break;
                        }
                    }
                    meta.n_candidates = found.len() as u32;
                    offered += views.len();
                    matched += found.len();
                } else {
                    meta.header.error = ErrorCode::Internal as u32;
                }
            }
            drop(s);
            drop(f);
            stamp_end(&mut meta.header, Stage::LocalMatch);
            // Per candidate its pixels (u, v) then its points (x, y, z), written straight into the
            // loaned sample, so that pnp reads both as slices in place.
            let len = found.iter().map(|c| c.pts2.len() * 40).sum();
            out.send_with(meta, len, |buf| {
                let mut at = 0;
                for c in &found {
                    for bytes in [
                        bytemuck::cast_slice::<_, u8>(&c.pts2[..]),
                        bytemuck::cast_slice(&c.pts3[..]),
                    ] {
                        buf[at..at + bytes.len()].copy_from_slice(bytes);
                        at += bytes.len();
                    }
                }
            })?;
        }
    }
    if let Some(n) = lcfg.early_accept_inliers {
        eprintln!(
            "{}: early exit at {n} inliers: matched {matched} of the {offered} candidates offered",
            ctx.label()
        );
    }
    report_drops(&ctx.label(), dropped);
    Ok(())
}

fn pnp(mut ctx: Ctx) -> Result<(), StageError> {
    let input: In<MatchesMeta> = In::open(&ctx.node, &ctx.names.matches, &ctx.attrs)?;
    let poses = crate::ipc::PoseOut::open(&ctx.node, &ctx.names.poses, &ctx.attrs)?;
    let lcfg = ctx.localizer_config();
    let frame = geoloc_core::geodesy::EnuFrame::new(ctx.db.manifest.origin);
    let mut dropped = 0;
    while input.wait(&ctx.node, WAIT, ctx.poll) {
        ctx.beat()?;
        for s in take(&input, ctx.realtime(), &mut dropped, |h| {
            ctx.mine(h.header.sequence)
        })? {
            ctx.check_db()?;
            let mm = *s.user_header();
            let mut msg = PoseMsg {
                header: mm.header,
                ..Default::default()
            };
            stamp_start(&mut msg.header, Stage::Pnp);
            msg.header.set_replica(Stage::Pnp, ctx.replica);
            if mm.header.error == 0 {
                let parsed = parse_matches(&mm, s.payload(), ctx.db.len());
                ctx.count(parsed.as_deref().map_or(0, matches_copied));
                let Some(cands) = parsed else {
                    msg.header.error = ErrorCode::Internal as u32;
                    drop(s);
                    stamp_end(&mut msg.header, Stage::Pnp);
                    poses.send(msg)?;
                    continue;
                };
                let mut results = Vec::new();
                for c in &cands {
                    // A candidate whose solve fails (degenerate points) is one rejected
                    // candidate, never the end of the stage.
                    match solve_candidate(&ctx.db, &lcfg, c, None) {
                        Ok(r) => results.push(r),
                        Err(e) => eprintln!(
                            "pnp: frame {}: candidate view {} not solved: {e}",
                            mm.header.sequence, c.view
                        ),
                    }
                }
                let fix = choose(&ctx.db, &lcfg, &frame, results, StageTimes::default());
                if let (true, Some(p), Some(g)) = (fix.status == "ok", fix.pose, fix.geodetic) {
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
                    msg.reason = reject_code(&fix.status);
                }
                msg.inliers = fix.inliers as u32;
            }
            drop(s);
            stamp_end(&mut msg.header, Stage::Pnp);
            poses.send(msg)?;
        }
    }
    report_drops(&ctx.label(), dropped);
    Ok(())
}
