//! The supervising launcher: validates a pipeline config before anything starts, cleans stale
//! iceoryx2 resources with iceoryx2's own dead-node mechanism, starts the stage processes (the
//! capture last, once every other stage has reported ready), restarts stages that die or hang
//! (policy, back-off, limits per stage and time window), reaps children, shuts down in data-flow
//! order, and reports (`OUT/launch.json`: starts, restarts, exits and restart times of every stage).
//! (Under 600 lines: the supervisor loop and its restart policy read one state; splitting the
//! supervisor into a type with methods is open, see ARCHITECTURE.md.)
//! Stages die with the launcher (the kernel's parent-death signal), so a supervisor that is killed
//! leaves no orphans.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use geoloc_ipc_types::{ServiceNames, Stage};
use geoloc_services::config::{PipelineConfig, RestartPolicy};
use geoloc_services::ipc::{cleanup_dead_nodes, event_service};
use nix::sys::signal::{kill, Signal};
use nix::unistd::Pid;

/// A launcher failure.
#[derive(Debug, thiserror::Error)]
pub enum LaunchError {
    #[error("config: {0}")]
    Config(String),
    /// (Not `#[source]`: the message already says all, and a source would print it twice.)
    #[error("config: {0}")]
    PipelineConfig(geoloc_services::config::ConfigError),
    #[error("{0}")]
    Runtime(String),
}

impl From<geoloc_services::config::ConfigError> for LaunchError {
    fn from(e: geoloc_services::config::ConfigError) -> Self {
        LaunchError::PipelineConfig(e)
    }
}

/// The binary of a stage.
pub fn stage_binary(s: Stage) -> &'static str {
    match s {
        Stage::Capture => "geoloc-capture",
        Stage::GlobalEncode => "geoloc-global-encode",
        Stage::Retrieve => "geoloc-retrieve",
        Stage::LocalMatch => "geoloc-local-match",
        Stage::Pnp => "geoloc-pnp",
        Stage::Sink => "geoloc-sink",
        Stage::Mavlink => "geoloc-mavlink",
        Stage::View => "geoloc-view",
    }
}

/// The environment variable through which a stage learns its launcher's pid (it then dies with it).
pub const LAUNCHER_PID_ENV: &str = geoloc_services::LAUNCHER_PID_ENV;

/// What happened to one stage.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct StageReport {
    pub name: String,
    pub starts: u32,
    pub restarts: u32,
    pub hangs: u32,
    pub exits: Vec<String>,
    /// Per restart: milliseconds from the moment the stage was seen dead (or killed as hung) to the
    /// first heartbeat of its replacement (back-off included).
    pub restart_ms: Vec<f64>,
}

/// What a launch did.
#[derive(Debug, Clone)]
pub struct LaunchReport {
    pub stages: Vec<StageReport>,
    pub out: PathBuf,
    pub dead_nodes_cleaned: usize,
}

struct Running {
    stage: Stage,
    /// Which replica of its stage this process is (0 when the stage has one).
    replica: usize,
    /// The stage's name, with `#replica` when it has several.
    label: String,
    child: Option<Child>,
    /// Start of the current process, for hang detection (moved on when the launcher itself
    /// was not scheduled).
    started: Instant,
    /// When the current process was spawned (its first heartbeat after this makes it ready).
    spawned: Instant,
    /// Deaths in a row soon after a start (a crash loop): the back-off doubles with each.
    quick_deaths: u32,
    restart_at: Option<Instant>,
    /// When the stage was seen dead; cleared at the first heartbeat of its replacement.
    down_since: Option<Instant>,
    /// Restart times within the policy's window (back-off and the limit count only these).
    recent: Vec<Instant>,
    /// The stage has reported ready at least once in this launch.
    was_ready: bool,
    report: StageReport,
}

impl Running {
    /// This process's heartbeat event id.
    fn hb(&self) -> usize {
        geoloc_ipc_types::heartbeat_id(self.stage, self.replica)
    }
}

/// A stage that dies within this time of its start is in a crash loop (its back-off grows).
const QUICK_DEATH: Duration = Duration::from_secs(10);

/// What every start of a process needs: where the binaries and the config are, and the live
/// view's address when `--view` gave one.
struct Spawner<'a> {
    bin_dir: &'a Path,
    cfg_path: &'a Path,
    view: Option<String>,
}

impl Spawner<'_> {
    fn spawn(&self, s: Stage, replica: usize) -> Result<Child, LaunchError> {
        let bin = self.bin_dir.join(stage_binary(s));
        // The launcher's own iceoryx2 files (its node's liveness lock among them) must not live on
        // in the stages.
        geoloc_services::ipc::close_on_exec_all();
        let mut cmd = Command::new(&bin);
        cmd.arg("--config")
            .arg(self.cfg_path)
            .env(LAUNCHER_PID_ENV, std::process::id().to_string())
            .env(geoloc_ipc_types::REPLICA_ENV, replica.to_string())
            .stdin(Stdio::null());
        if let (Stage::View, Some(addr)) = (s, &self.view) {
            cmd.env(geoloc_services::stages::view::LISTEN_ENV, addr);
        }
        cmd.spawn()
            .map_err(|e| LaunchError::Runtime(format!("starting {}: {e}", bin.display())))
    }
}

/// How a launch differs from its config.
#[derive(Debug, Clone, Default)]
pub struct LaunchOptions {
    /// Serve the live view on this address (`geoloc launch --view`), over the config's `[view]`.
    pub view: Option<std::net::SocketAddr>,
}

fn signal(child: &Child, sig: Signal) {
    let _ = kill(Pid::from_raw(child.id() as i32), sig);
}

/// Runs a pipeline until its capture has delivered every frame (or until SIGINT/SIGTERM), then stops
/// it. `bin_dir` holds the stage binaries; `log` receives state changes.
pub fn launch(
    cfg_path: &Path,
    bin_dir: &Path,
    log: impl FnMut(&str),
) -> Result<LaunchReport, LaunchError> {
    launch_with(cfg_path, bin_dir, &LaunchOptions::default(), log)
}

/// [`launch`] with options (the live view).
pub fn launch_with(
    cfg_path: &Path,
    bin_dir: &Path,
    opts: &LaunchOptions,
    mut log: impl FnMut(&str),
) -> Result<LaunchReport, LaunchError> {
    let cfg = PipelineConfig::from_file(cfg_path)?;
    let cfg_path = std::path::absolute(cfg_path).unwrap_or_else(|_| cfg_path.to_path_buf());
    let view = match (opts.view, &cfg.view) {
        (Some(a), _) => Some(a),
        (None, Some(v)) => Some(v.addr().map_err(|e| LaunchError::Config(e.to_string()))?),
        (None, None) => None,
    };
    if let Some(a) = view {
        // Said now, not after the stages have started: the address must be free and ours to use.
        std::net::TcpListener::bind(a)
            .map_err(|e| LaunchError::Config(format!("the live view cannot listen on {a}: {e}")))?;
        if !a.ip().is_loopback() {
            log(&format!(
                "warning: the live view listens on {a}, not loopback: anyone who reaches this address sees where the vehicle is"
            ));
        }
    }
    let spawner = Spawner {
        bin_dir,
        cfg_path: &cfg_path,
        view: view.map(|a| a.to_string()),
    };
    // The frame stages, then the flight-controller bridge and the live view when asked for.
    let stages: Vec<Stage> = Stage::ALL
        .into_iter()
        .chain(cfg.mavlink.as_ref().map(|_| Stage::Mavlink))
        .chain(view.map(|_| Stage::View))
        .collect();
    // Every process: a stage with replicas is several.
    let processes: Vec<(Stage, usize)> = stages
        .iter()
        .flat_map(|&s| (0..cfg.stages.get(s).replicas.max(1)).map(move |k| (s, k)))
        .collect();
    for &s in &stages {
        let b = bin_dir.join(stage_binary(s));
        if !b.is_file() {
            return Err(LaunchError::Config(format!(
                "stage binary {} is missing (build the workspace)",
                b.display()
            )));
        }
    }
    geoloc_core::db::Database::open(&cfg.resolve(&cfg.pipeline.db))
        .map_err(|e| LaunchError::Config(e.to_string()))?;
    geoloc_services::source::source_set(&cfg).map_err(|e| LaunchError::Config(e.to_string()))?;
    if cfg.pipeline.source_kind == geoloc_services::config::SourceKind::Video
        && !cfg.resolve(&cfg.pipeline.source).is_file()
    {
        return Err(LaunchError::Config(format!(
            "video {} does not exist",
            cfg.resolve(&cfg.pipeline.source).display()
        )));
    }
    let instance = cfg.pipeline.instance.clone();
    let cleaned = cleanup_dead_nodes(&instance).map_err(|e| LaunchError::Runtime(e.to_string()))?;
    if cleaned > 0 {
        log(&format!(
            "cleaned {cleaned} dead iceoryx2 nodes of instance '{instance}'"
        ));
    }
    let alive = geoloc_services::ipc::alive_node_names(&instance)
        .map_err(|e| LaunchError::Runtime(e.to_string()))?;
    if !alive.is_empty() {
        return Err(LaunchError::Config(format!(
            "{} processes of pipeline instance '{instance}' are already running: {}",
            alive.len(),
            alive.join(", ")
        )));
    }
    let out = cfg.resolve(&cfg.pipeline.out);
    std::fs::create_dir_all(&out)
        .map_err(|e| LaunchError::Runtime(format!("{}: {e}", out.display())))?;
    let _ = std::fs::remove_file(out.join("capture.progress"));
    let _ = std::fs::remove_file(out.join("timings.csv"));
    let _ = std::fs::remove_file(out.join("sink.state"));
    for f in ["filtered.csv", "mavlink.csv", "mavlink_summary.json"] {
        let _ = std::fs::remove_file(out.join(f));
    }

    let node = geoloc_services::ipc::node(&instance, "launcher")
        .map_err(|e| LaunchError::Runtime(e.to_string()))?;
    let names = ServiceNames::new(&instance);
    let listener = event_service(&node, &names.heartbeat)
        .map_err(|e| LaunchError::Runtime(e.to_string()))?
        .listener_builder()
        .create()
        .map_err(|e| LaunchError::Runtime(format!("heartbeat listener: {e:?}")))?;
    let mut beats: HashMap<usize, Instant> = HashMap::new();
    let mut run: Vec<Running> = processes
        .iter()
        .map(|&(s, k)| Running {
            stage: s,
            replica: k,
            label: match cfg.stages.get(s).replicas {
                0 | 1 => s.name().to_string(),
                _ => format!("{}#{k}", s.name()),
            },
            child: None,
            started: Instant::now(),
            spawned: Instant::now(),
            quick_deaths: 0,
            restart_at: None,
            down_since: None,
            recent: Vec::new(),
            was_ready: false,
            report: StageReport {
                name: match cfg.stages.get(s).replicas {
                    0 | 1 => s.name().to_string(),
                    _ => format!("{}#{k}", s.name()),
                },
                ..Default::default()
            },
        })
        .collect();
    // Downstream first; the capture once everything else reported ready.
    for r in run.iter_mut().rev().filter(|r| r.stage != Stage::Capture) {
        r.child = Some(spawner.spawn(r.stage, r.replica)?);
        r.started = Instant::now();
        r.spawned = r.started;
        r.report.starts += 1;
        log(&format!(
            "started {} (pid {})",
            r.label,
            r.child.as_ref().map(|c| c.id()).unwrap_or(0)
        ));
    }
    let ready_deadline = Instant::now() + Duration::from_secs(120);
    let mut capture_started = false;
    let mut failure: Option<String> = None;
    let mut refused = false;
    let mut finished = false;
    let mut last_turn = Instant::now();
    while !finished {
        if geoloc_services::ipc::stop_requested(&node, Duration::ZERO) {
            log("termination requested");
            break;
        }
        let _ = listener.timed_wait(
            |e| {
                beats.insert(e.id.as_value(), Instant::now());
            },
            Duration::from_millis(20),
        );
        // The launcher itself was not running for a while (stopped, starved; checked after the
        // wait, where a stop usually lands): the stages' silence in that time is ours, not theirs,
        // so nobody is declared hung for it.
        if last_turn.elapsed() > Duration::from_secs(1) {
            log(&format!(
                "the launcher was not scheduled for {:.1} s; heartbeat clocks restarted",
                last_turn.elapsed().as_secs_f64()
            ));
            let now = Instant::now();
            for b in beats.values_mut() {
                *b = now;
            }
            for r in run.iter_mut() {
                r.started = r.started.max(now - Duration::from_millis(1));
            }
        }
        for r in run.iter_mut() {
            // Ready: a heartbeat that came after this process was spawned.
            let beat = beats.get(&r.hb()).copied();
            if r.child.is_some() && beat.is_some_and(|b| b >= r.spawned) {
                r.was_ready = true;
                if let Some(t) = r.down_since.take() {
                    let ms = t.elapsed().as_secs_f64() * 1e3;
                    r.report.restart_ms.push(ms);
                    log(&format!(
                        "{} ready again {ms:.0} ms after it stopped",
                        r.label
                    ));
                }
            }
        }
        if !capture_started {
            let ready = run
                .iter()
                .filter(|r| r.stage != Stage::Capture)
                .all(|r| beats.contains_key(&r.hb()));
            if ready {
                let r = &mut run[0];
                r.child = Some(spawner.spawn(Stage::Capture, 0)?);
                r.started = Instant::now();
                r.spawned = r.started;
                r.report.starts += 1;
                capture_started = true;
                log(&format!(
                    "all stages ready; started capture (pid {})",
                    r.child.as_ref().map(|c| c.id()).unwrap_or(0)
                ));
            } else if Instant::now() > ready_deadline {
                failure = Some("stages did not become ready within 120 s".into());
                break;
            }
        }
        for r in run.iter_mut() {
            let st = cfg.stages.get(r.stage);
            // Restart when due.
            if let Some(at) = r.restart_at {
                if Instant::now() >= at {
                    match cleanup_dead_nodes(&instance) {
                        Ok(n) if n > 0 => log(&format!(
                            "cleaned {n} dead iceoryx2 nodes before restarting {}",
                            r.label
                        )),
                        Ok(_) => {}
                        Err(e) => log(&format!("dead-node cleanup failed: {e}")),
                    }
                    r.child = Some(spawner.spawn(r.stage, r.replica)?);
                    r.started = Instant::now();
                    r.spawned = r.started;
                    r.restart_at = None;
                    r.report.starts += 1;
                    r.report.restarts += 1;
                    beats.remove(&r.hb());
                    log(&format!(
                        "restarted {} (pid {}, restart {})",
                        r.label,
                        r.child.as_ref().map(|c| c.id()).unwrap_or(0),
                        r.report.restarts
                    ));
                }
                continue;
            }
            let hb = r.hb();
            let Some(child) = r.child.as_mut() else {
                continue;
            };
            // Hang detection: no heartbeat for hang_timeout_s.
            let last = beats.get(&hb).copied().unwrap_or(r.started);
            if last.max(r.started).elapsed().as_secs_f64() > st.hang_timeout_s {
                log(&format!(
                    "{} hung (no heartbeat for {:.0} s): killing it",
                    r.label, st.hang_timeout_s
                ));
                signal(child, Signal::SIGKILL);
                r.report.hangs += 1;
                r.down_since = Some(Instant::now());
                beats.remove(&hb);
                r.started = Instant::now();
            }
            let Ok(Some(status)) = child.try_wait() else {
                continue;
            };
            r.child = None;
            r.down_since.get_or_insert_with(Instant::now);
            beats.remove(&r.hb());
            let desc = match (
                status.code(),
                std::os::unix::process::ExitStatusExt::signal(&status),
            ) {
                (Some(c), _) => format!("exit code {c}"),
                (None, Some(sig)) => format!("signal {sig}"),
                _ => "unknown".into(),
            };
            r.report.exits.push(desc.clone());
            if r.stage == Stage::Capture && status.success() {
                log("capture delivered every frame");
                finished = true;
                continue;
            }
            let restart = match st.restart {
                RestartPolicy::Never => false,
                RestartPolicy::OnFailure => !status.success(),
                RestartPolicy::Always => true,
            };
            let window = Duration::from_secs_f64(st.restart_window_s.max(0.0));
            r.recent.retain(|t| t.elapsed() < window);
            if status.code() == Some(2) && !r.was_ready {
                // Refused at its first start: the config, database or model is wrong, and a
                // restart would not change that. (A stage that ran before and now refuses, e.g.
                // because its database is being replaced, is restarted like any other failure.)
                failure = Some(format!(
                    "{} refused to run (bad config, database, model or execution provider): see its error above",
                    r.label
                ));
                refused = true;
            } else if restart && (r.recent.len() as u32) < st.max_restarts {
                // A stage that ran for a while and died restarts after the first delay; one that
                // keeps dying right after its start waits twice as long each time (up to 5 s).
                if r.spawned.elapsed() < QUICK_DEATH {
                    r.quick_deaths += 1;
                } else {
                    r.quick_deaths = 0;
                }
                let backoff = Duration::from_millis(
                    st.backoff_ms
                        .saturating_mul(1 << r.quick_deaths.saturating_sub(1).min(5)),
                )
                .min(Duration::from_secs(5));
                log(&format!(
                    "{} died ({desc}); restarting in {} ms",
                    r.label,
                    backoff.as_millis()
                ));
                r.recent.push(Instant::now());
                r.restart_at = Some(Instant::now() + backoff);
            } else {
                failure = Some(format!(
                    "{} stopped ({desc}) and is not restarted (policy {:?}, {} restarts within {:.0} s)",
                    r.label,
                    st.restart,
                    r.recent.len(),
                    st.restart_window_s
                ));
            }
        }
        if failure.is_some() {
            break;
        }
        last_turn = Instant::now();
    }
    // A stage still starting up has not installed iceoryx2's signal handling yet: a SIGTERM then would
    // kill it half-way through creating its node. Let starting stages reach their first heartbeat
    // (or exit) first, for at most 5 s.
    let wait_ready = Instant::now();
    while wait_ready.elapsed() < Duration::from_secs(5) {
        let starting = run.iter_mut().any(|r| {
            let alive = r
                .child
                .as_mut()
                .is_some_and(|c| matches!(c.try_wait(), Ok(None)));
            alive && !beats.contains_key(&r.hb())
        });
        if !starting {
            break;
        }
        let _ = listener.timed_wait(
            |e| {
                beats.insert(e.id.as_value(), Instant::now());
            },
            Duration::from_millis(20),
        );
    }
    // Orderly shutdown in data-flow order; the sink last so that it writes everything it received.
    for r in run.iter_mut() {
        let Some(child) = r.child.as_mut() else {
            continue;
        };
        if r.stage == Stage::Sink {
            std::thread::sleep(Duration::from_millis(300));
        }
        signal(child, Signal::SIGTERM);
        let t = Instant::now();
        loop {
            if let Ok(Some(status)) = child.try_wait() {
                r.report.exits.push(format!(
                    "stopped ({})",
                    status
                        .code()
                        .map(|c| format!("exit code {c}"))
                        .unwrap_or_else(|| "signal".into())
                ));
                break;
            }
            if t.elapsed() > Duration::from_secs(10) {
                signal(child, Signal::SIGKILL);
                let _ = child.wait();
                r.report.exits.push("killed at shutdown".into());
                break;
            }
            std::thread::sleep(Duration::from_millis(10));
        }
        r.child = None;
    }
    drop(listener);
    drop(node);
    // Dead nodes can take a moment to be recognised as dead (and a cleanup can be interrupted by a
    // signal): clean until no node and no file of the instance is left, for up to 3 s.
    let mut cleaned_end = 0;
    for _ in 0..60 {
        let n = cleanup_dead_nodes(&instance).unwrap_or(0);
        cleaned_end += n;
        if n == 0
            && geoloc_services::ipc::alive_nodes(&instance).unwrap_or(0) == 0
            && geoloc_services::ipc::leftover_files(&instance).is_empty()
        {
            break;
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    let shm_left = geoloc_services::ipc::leftover_files(&instance);
    let services_left = geoloc_services::ipc::leftover_services(&instance);
    if !shm_left.is_empty() {
        log(&format!(
            "iceoryx2 resources of instance '{instance}' left after the stop: {} files ({}); services: {}",
            shm_left.len(),
            shm_left.join(", "),
            if services_left.is_empty() {
                "none listed".to_string()
            } else {
                services_left.join("; ")
            }
        ));
    }
    let report = LaunchReport {
        stages: run.into_iter().map(|r| r.report).collect(),
        out,
        dead_nodes_cleaned: cleaned + cleaned_end,
    };
    let json = serde_json::json!({
        "stages": report.stages,
        "dead_nodes_cleaned": report.dead_nodes_cleaned,
        "shm_left": shm_left,
        "services_left": services_left,
        "failure": failure.clone(),
    });
    let path = report.out.join("launch.json");
    if let Err(e) = std::fs::write(&path, format!("{json:#}\n")) {
        log(&format!("could not write {}: {e}", path.display()));
    }
    match failure {
        Some(f) if refused => Err(LaunchError::Config(f)),
        Some(f) => Err(LaunchError::Runtime(f)),
        None => Ok(report),
    }
}
