//! The stage runtime, written once: the context every process has (config, database, node,
//! heartbeat, replica), its errors, the database check, frame stamps, replica selection, copy
//! counting and the typed subscribers; the loops that run a stage are in `transform.rs`
//! ([`Transform`], [`run_transform`]: one message in, one out: global-encode, retrieve,
//! local-match, pnp) and `source.rs` ([`FrameSource`], [`run_source`]: capture). A stage is its
//! transform; the runtime owns the loop (wait, take, heartbeat, database check, stamps, error
//! frames, send). The sink and the mavlink bridge consume the fixes with [`crate::ipc::FixedIn`] in loops of
//! their own (timers, reordering, a link thread).

mod source;
pub mod test_faults;
mod transform;

pub use source::{run_source, FrameSource};
pub use transform::{handle, prepared, run_transform, Emit, Fill, Port, Transform};

use std::path::PathBuf;
use std::time::{Duration, Instant};

use geoloc_core::db::Database;
use geoloc_core::localize::LocalizerConfig;
use geoloc_ipc_types::{FrameHeader, PoseMsg, ServiceNames, Stage};
use iceoryx2::port::notifier::Notifier;
use iceoryx2::prelude::*;

use crate::config::PipelineConfig;
use crate::ipc::{event_service, now_ns, Attrs, FixedIn, In, IpcError, Svc};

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
        let l = &self.cfg.localize;
        let st = self.cfg.stages.get(self.stage);
        LocalizerConfig {
            models_dir: l.models_dir.as_ref().map(|p| self.cfg.resolve(p)),
            threads: st.threads.or(l.threads),
            // Where this stage's models run: its own section, its replica's GPU.
            execution: geoloc_core::onnx::Execution {
                provider: st.execution_provider,
                trt_cache: st.trt_cache_dir.as_ref().map(|p| self.cfg.resolve(p)),
                trt_fp16: st.trt_fp16,
                gpu: self.cfg.replica_gpu(self.stage, self.replica),
            },
            ..l.clone()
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
        self.cfg.pipeline.mode == crate::config::Mode::Realtime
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
    /// A deliberate leak for the soak's tests ([`test_faults`]); `None` in flight.
    leak: Option<test_faults::Leak>,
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
        let poll = env.cfg.pipeline.wakeup == crate::config::Wakeup::Poll;
        test_faults::slow_start(stage.name(), || {
            let _ = heartbeat.notify_with_custom_event_id(EventId::new(
                geoloc_ipc_types::heartbeat_id(stage, env.replica),
            ));
        });
        Ok(Self {
            leak: test_faults::Leak::from_env(stage.name()),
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

    /// One turn of a consumer's receive loop (the sink, the bridge, the view): waits for a wake-up
    /// on `wake` for at most `timeout` (a wait cut short by a signal, EINTR after SIGSTOP/SIGCONT,
    /// is a spurious wake-up), then `Ok(false)` on a termination request, else heartbeats
    /// ([`Ctx::beat`]) and `Ok(true)`: the caller drains its inputs.
    pub fn next_turn(
        &mut self,
        wake: &iceoryx2::port::listener::Listener<Svc>,
        timeout: Duration,
    ) -> Result<bool, StageError> {
        // (A zero timeout would block: wait at least 1 ms.)
        let _ = wake.timed_wait(|_| {}, timeout.max(Duration::from_millis(1)));
        if crate::ipc::stop_requested(&self.node, Duration::ZERO) {
            return Ok(false);
        }
        self.beat()?;
        Ok(true)
    }

    /// Tells the launcher this stage is alive (at most every 200 ms), checking the database files
    /// each time ([`Ctx::check_db`]).
    pub fn beat(&mut self) -> Result<(), StageError> {
        if self.last_beat.elapsed() >= Duration::from_millis(200) {
            self.check_db()?;
            if let Some(l) = self.leak.as_mut() {
                l.tick();
            }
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

/// The fixes' subscriber of the pose service.
pub type PoseIn = FixedIn<PoseMsg>;
