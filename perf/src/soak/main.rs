//! Soak test of the onboard pipeline: a simulated flight replayed in a loop through `geoloc launch`
//! in realtime mode while a seeded fault injector kills, stops and starves its processes, fills its
//! output disk and moves or replaces its database; then restart times, frames lost per fault, poses
//! that do not belong to their frame, memory and descriptor growth, orphans and leftover shared
//! memory are measured and written to `WORK/soak.json` and `WORK/soak.md`. This file runs the soak;
//! `setup.rs` prepares the area and finds the processes, `inject.rs` injects the faults,
//! `report.rs` judges and writes the result.
//!
//! `soak --minutes 20 --faults 120 --seed 7 --work /tmp/soak` (see perf/README.md); the exit code is
//! 1 when a hard rule is broken (a mixed-up pose, a false accept, fewer accepted fixes than
//! `--min-accepted-share` or none after the last fault, an orphan, leftover shared memory, a pipeline
//! that stopped), so a test can run a short soak.

mod inject;
mod measure;
mod report;
mod setup;

use setup::{children, mount_tmpfs, prepare, processes_of, write_config};

use std::collections::HashMap;
use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use clap::Parser;
use geoloc_ipc_types::{PoseMsg, ServiceNames, Stage};
use geoloc_services::ipc::{now_ns, pose_service, Attrs};
use nix::sys::signal::{kill, Signal};
use nix::unistd::Pid;

#[derive(Parser, Debug)]
#[command(
    about = "Soak test: a looped flight through the pipeline under seeded faults",
    long_about = "Replays a small simulated flight in a loop through `geoloc launch` (realtime mode) for --minutes while injecting --faults faults at seeded random times: SIGKILL / SIGSTOP of random stages (beyond and below their hang timeout), a stalled camera, an exiting stage, a full output disk (a small tmpfs, when this user may mount one), the database moved away or replaced, and SIGKILL / SIGSTOP of the launcher itself. Writes WORK/soak.json and WORK/soak.md; exits 1 when a pose belongs to another frame, a process is orphaned, shared memory is left behind, or the pipeline stopped."
)]
struct Args {
    /// Work folder (database, flight, outputs, logs; reused when it already holds a database).
    #[arg(long)]
    work: PathBuf,
    /// Length of the run.
    #[arg(long, default_value_t = 20.0)]
    minutes: f64,
    /// Number of faults, spread at random over the run (not in its first 20 s or last 15 s).
    #[arg(long, default_value_t = 120)]
    faults: usize,
    /// Seed of the fault schedule.
    #[arg(long, default_value_t = 7)]
    seed: u64,
    /// Frame rate of the replay.
    #[arg(long, default_value_t = 2.0)]
    rate_hz: f64,
    /// Smallest share of the frames with a pose that must be accepted fixes (faults lose frames;
    /// they must not turn the vehicle's fixes into rejections). A run of this flight without
    /// faults accepts every frame.
    #[arg(long, default_value_t = 0.9)]
    min_accepted_share: f64,
    /// Folder of `geoloc` and the stage binaries (default: this binary's folder).
    #[arg(long)]
    bin_dir: Option<PathBuf>,
    /// Folder of the ONNX models (e.g. ../shared/models): the database and the stages then use
    /// XFeat local features matched by LighterGlue (the learned-model stages) instead of SIFT.
    #[arg(long)]
    models: Option<PathBuf>,
    /// Bound on the restart time as the soak sees it: from the death it caused (a killed stage;
    /// a stage killed while the database is away, less the 1.5 s it is away) to the arrival of
    /// the first pose of a frame captured after it, less one frame period and the pipeline's
    /// median latency (capture to pose). Its 99th percentile where there are 100 samples or
    /// more, else the largest (the launcher's own "ready again" times are reported beside it).
    #[arg(long, default_value_t = 2500.0)]
    max_restart_ms: f64,
    /// Bound on the frames lost per fault, on average per kind, beyond what the fault itself
    /// silences (its outage: the hang timeout, the stop, the stall): rate x (outage + this).
    #[arg(long, default_value_t = 4.0)]
    lost_margin_s: f64,
    /// Bound on the growth of a stage's private memory (RssAnon) per minute, joined over its
    /// processes (each restart is one): after each one's warm-up (--warmup-s), the median of the
    /// last third of its samples against the first third, pooled over the processes (see
    /// measure.rs). The sink keeps every pose for its report by design (424 bytes each: 51 KB/min
    /// at 2 Hz).
    #[arg(long, default_value_t = 256.0)]
    max_growth_kb_per_min: f64,
    /// Seconds after each process's start that its memory is not judged (models, arenas and
    /// caches fill then).
    #[arg(long, default_value_t = 30.0)]
    warmup_s: f64,
    /// A stage's memory is judged when this many minutes of its processes' samples after warm-up
    /// were taken (joined over its restarts); fewer are reported as not judged.
    #[arg(long, default_value_t = 0.5)]
    min_judged_minutes: f64,
    /// Run the pipeline with glibc's own malloc thresholds. Without this the soak fixes them
    /// (`GLIBC_TUNABLES`, see [`FIXED_MALLOC`]) so that freed memory goes back to the kernel at
    /// once and a process's private memory is what it holds: glibc's adaptive threshold keeps
    /// megabytes that it returns in steps, which a short window reads as growth. A leak shows
    /// either way.
    #[arg(long)]
    native_malloc: bool,
}

/// glibc's malloc with the mmap and trim thresholds fixed at 128 KiB (their adaptive raising
/// off): large blocks are mapped and unmapped, and the heap's top is returned past 128 KiB.
const FIXED_MALLOC: &str = "glibc.malloc.mmap_threshold=131072:glibc.malloc.trim_threshold=131072";

/// Fault kinds. The schedule is stratified: every run of `KINDS.len()` faults holds each kind
/// once, in a seeded order, so a run of at least that many faults has every kind.
const KINDS: &[&str] = &[
    "kill-stage",
    "hang-stage",
    "pause-stage",
    "stall-camera",
    "error-exit",
    "disk-full",
    "db-unreadable",
    "db-replaced",
    "kill-launcher",
    "stop-launcher",
];

/// Seconds of a fault's own outage: frames it silences by design (the hang timeout before a hung
/// stage is killed, a stop, a stalled camera, the database away while a stage restarts), beyond
/// which lost frames count against the pipeline. The hang timeouts are the soak's config's.
fn outage_s(f: &Fault) -> f64 {
    match f.kind.as_str() {
        "hang-stage" if f.target == "geoloc-capture" => CAPTURE_HANG_S,
        "hang-stage" => HANG_S,
        "pause-stage" => 1.0,
        "stall-camera" => 5.0,
        "error-exit" => 1.5,
        "stop-launcher" => 4.0,
        "kill-launcher" => f.outage_measured_s.unwrap_or(0.0),
        _ => 0.0,
    }
}

/// The soak's restart delay (`backoff_ms` of every stage).
const BACKOFF_MS: f64 = 100.0;

/// The soak's hang timeouts: every stage's, and the capture's (longer than a 5 s camera stall).
const HANG_S: f64 = 3.0;
const CAPTURE_HANG_S: f64 = 8.0;

/// How long after its hang timeout a stopped stage may take to be found hung (the launcher's
/// heartbeat check and its log line).
const HANG_SLACK_S: f64 = 3.0;

/// How long a hang fault keeps its stage stopped (inject.rs), so the window in which a hang line
/// is that fault's.
const HANG_STOP_S: f64 = 12.0;

/// A line of the launcher's log with the time it arrived.
#[derive(Clone)]
struct LogLine {
    t_ns: u64,
    text: String,
}

/// A pose as received by the soak's own subscriber, with the launch it belongs to.
#[derive(Clone, Copy)]
struct Got {
    epoch: u32,
    /// When the soak received it (ns, the capture's clock).
    recv_ns: u64,
    msg: PoseMsg,
}

#[derive(Clone, serde::Serialize)]
struct Fault {
    kind: String,
    target: String,
    t_s: f64,
    #[serde(skip)]
    t_ns: u64,
    note: String,
    /// False when the fault could not be injected (nothing to hit, no tmpfs): reported, not
    /// counted.
    injected: bool,
    /// A killed launcher's outage as the soak saw it: from the kill to the new launcher's stages
    /// all ready (the stages following it down, the relaunch, every stage's start).
    outage_measured_s: Option<f64>,
}

/// One /proc sample of a pipeline process: resident memory split as the kernel counts it
/// (private anonymous memory, where a leak shows; mapped files, the database; shared memory, the
/// iceoryx2 segments) and open descriptors.
#[derive(Clone)]
struct Sample {
    t_ns: u64,
    rss_kb: u64,
    anon_kb: u64,
    file_kb: u64,
    shmem_kb: u64,
    fds: usize,
}

struct Proc {
    name: String,
    samples: Vec<Sample>,
}

struct Launch {
    child: Child,
    sub_stop: Arc<AtomicBool>,
    sub: Option<std::thread::JoinHandle<()>>,
}

impl Drop for Launch {
    /// A soak that ends early (an error) stops the pipeline it started instead of leaving it running.
    fn drop(&mut self) {
        self.sub_stop.store(true, Ordering::Relaxed);
        if let Ok(None) = self.child.try_wait() {
            let _ = kill(Pid::from_raw(self.child.id() as i32), Signal::SIGTERM);
            let t = Instant::now();
            while matches!(self.child.try_wait(), Ok(None)) && t.elapsed() < Duration::from_secs(20)
            {
                std::thread::sleep(Duration::from_millis(50));
            }
            let _ = self.child.kill();
            let _ = self.child.wait();
        }
    }
}

struct Soak {
    args: Args,
    bin: PathBuf,
    cfg: PathBuf,
    db: PathBuf,
    out: PathBuf,
    instance: String,
    tmpfs: bool,
    log: Arc<Mutex<Vec<LogLine>>>,
    got: Arc<Mutex<Vec<Got>>>,
    procs: Arc<Mutex<HashMap<i32, Proc>>>,
    orphans: Vec<String>,
    launcher_exits: Vec<String>,
    t0_ns: u64,
}

fn secs(ns: u64, t0: u64) -> f64 {
    ns.saturating_sub(t0) as f64 / 1e9
}

fn main() -> Result<()> {
    let args = Args::parse();
    if args.minutes <= 0.0 || args.rate_hz <= 0.0 {
        bail!("--minutes and --rate-hz must be positive");
    }
    if !(0.0..=1.0).contains(&args.min_accepted_share) {
        bail!("--min-accepted-share must be in 0..=1");
    }
    let span = args.minutes * 60.0 - 35.0;
    if args.faults > 0 && span < 5.0 * args.faults as f64 {
        bail!(
            "{} faults do not fit into {} minutes (at least 5 s apart after the first 20 s, none in the last 15 s)",
            args.faults,
            args.minutes
        );
    }
    let bin = match &args.bin_dir {
        Some(b) => b.clone(),
        None => std::env::current_exe()?
            .parent()
            .context("binary without a folder")?
            .to_path_buf(),
    };
    if !bin.join("geoloc").is_file() {
        bail!(
            "{} has no geoloc binary (build the workspace, or give --bin-dir)",
            bin.display()
        );
    }
    std::fs::create_dir_all(&args.work)?;
    let work = std::path::absolute(&args.work)?;
    prepare(&work, args.models.as_deref())?;
    let out = work.join("out");
    let tmpfs = mount_tmpfs(&out);
    let instance = format!("soak{}", std::process::id());
    let cfg = write_config(&work, &instance, args.rate_hz)?;
    let mut soak = Soak {
        bin,
        cfg,
        db: work.join("db"),
        out,
        instance,
        tmpfs,
        log: Arc::default(),
        got: Arc::default(),
        procs: Arc::default(),
        orphans: Vec::new(),
        launcher_exits: Vec::new(),
        t0_ns: now_ns(),
        args,
    };
    let result = soak.run(&work);
    if soak.tmpfs {
        let _ = nix::mount::umount(&soak.out);
    }
    let ok = result?;
    if !ok {
        std::process::exit(1);
    }
    Ok(())
}

impl Soak {
    fn start_launch(&mut self, epoch: u32) -> Result<Launch> {
        geoloc_services::ipc::close_on_exec_all();
        let from = self.log.lock().map(|l| l.len()).unwrap_or(0);
        let mut cmd = Command::new(self.bin.join("geoloc"));
        cmd.args(["launch", "--config"]).arg(&self.cfg);
        if !self.args.native_malloc && std::env::var_os("GLIBC_TUNABLES").is_none() {
            cmd.env("GLIBC_TUNABLES", FIXED_MALLOC);
        }
        let mut child = cmd
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .context("starting geoloc launch")?;
        let err = child.stderr.take().context("launcher stderr")?;
        let log = self.log.clone();
        let logfile = self.args.work.join(format!("launch-{epoch}.log"));
        std::thread::spawn(move || {
            let mut f = std::fs::File::create(logfile).ok();
            for line in BufReader::new(err).lines().map_while(|l| l.ok()) {
                if let Some(f) = f.as_mut() {
                    let _ = std::io::Write::write_all(f, format!("{line}\n").as_bytes());
                }
                if let Ok(mut l) = log.lock() {
                    l.push(LogLine {
                        t_ns: now_ns(),
                        text: line,
                    });
                }
            }
        });
        // Ready when the launcher started the capture.
        let t = Instant::now();
        loop {
            let ready = self.log.lock().map(|l| {
                l.iter()
                    .skip(from)
                    .any(|x| x.text.contains("all stages ready; started capture"))
            });
            if ready.unwrap_or(false) {
                break;
            }
            if let Some(st) = child.try_wait()? {
                bail!("the launcher exited at start ({st}); see launch-{epoch}.log");
            }
            if t.elapsed() > Duration::from_secs(60) {
                bail!("the pipeline did not start within 60 s; see launch-{epoch}.log");
            }
            std::thread::sleep(Duration::from_millis(50));
        }
        let (sub_stop, sub) = self.subscribe(epoch)?;
        Ok(Launch {
            child,
            sub_stop,
            sub: Some(sub),
        })
    }

    /// The soak's own subscriber of the `fixes` service (what any program on the vehicle sees).
    fn subscribe(&self, epoch: u32) -> Result<(Arc<AtomicBool>, std::thread::JoinHandle<()>)> {
        let stop = Arc::new(AtomicBool::new(false));
        let db = geoloc_core::db::Database::open(&self.db)?;
        let attrs = Attrs::of_database(&db);
        let instance = self.instance.clone();
        let got = self.got.clone();
        let s2 = stop.clone();
        let (tx, rx) = std::sync::mpsc::sync_channel::<Result<(), String>>(1);
        let h = std::thread::spawn(move || {
            let setup = || -> Result<_, String> {
                let node = geoloc_services::ipc::node(&instance, "soak_observer")
                    .map_err(|e| e.to_string())?;
                let names = ServiceNames::new(&instance);
                let sub = pose_service(&node, &names.fixes, &attrs)
                    .map_err(|e| e.to_string())?
                    .subscriber_builder()
                    .create()
                    .map_err(|e| format!("{e:?}"))?;
                Ok((node, sub))
            };
            let (node, sub) = match setup() {
                Ok(x) => {
                    let _ = tx.send(Ok(()));
                    x
                }
                Err(e) => {
                    let _ = tx.send(Err(e));
                    return;
                }
            };
            while !s2.load(Ordering::Relaxed) {
                while let Ok(Some(p)) = sub.receive() {
                    if let Ok(mut g) = got.lock() {
                        g.push(Got {
                            epoch,
                            recv_ns: now_ns(),
                            msg: *p,
                        });
                    }
                }
                let _ = node.wait(Duration::from_millis(20));
            }
        });
        match rx.recv_timeout(Duration::from_secs(10)) {
            Ok(Ok(())) => Ok((stop, h)),
            Ok(Err(e)) => bail!("subscribing to the fixes: {e}"),
            Err(_) => bail!("subscribing to the fixes timed out"),
        }
    }

    fn stop_subscriber(l: &mut Launch) {
        l.sub_stop.store(true, Ordering::Relaxed);
        if let Some(h) = l.sub.take() {
            let _ = h.join();
        }
    }

    fn sampler(&self, stop: Arc<AtomicBool>) -> std::thread::JoinHandle<()> {
        let procs = self.procs.clone();
        let cfg = self.cfg.clone();
        std::thread::spawn(move || {
            while !stop.load(Ordering::Relaxed) {
                let t_ns = now_ns();
                for (pid, name) in processes_of(&cfg) {
                    let status =
                        std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap_or_default();
                    let kb = |key: &str| -> u64 {
                        status
                            .lines()
                            .find(|l| l.starts_with(key))
                            .and_then(|l| l.split_whitespace().nth(1))
                            .and_then(|v| v.parse().ok())
                            .unwrap_or(0)
                    };
                    let (rss_kb, anon_kb, file_kb, shmem_kb) = (
                        kb("VmRSS:"),
                        kb("RssAnon:"),
                        kb("RssFile:"),
                        kb("RssShmem:"),
                    );
                    let fds = std::fs::read_dir(format!("/proc/{pid}/fd"))
                        .map(|r| r.count())
                        .unwrap_or(0);
                    if let Ok(mut p) = procs.lock() {
                        p.entry(pid)
                            .or_insert_with(|| Proc {
                                name: name.clone(),
                                samples: Vec::new(),
                            })
                            .samples
                            .push(Sample {
                                t_ns,
                                rss_kb,
                                anon_kb,
                                file_kb,
                                shmem_kb,
                                fds,
                            });
                    }
                }
                std::thread::sleep(Duration::from_secs(1));
            }
        })
    }

    fn run(&mut self, work: &Path) -> Result<bool> {
        let total = Duration::from_secs_f64(self.args.minutes * 60.0);
        let mut rng = fastrand::Rng::with_seed(self.args.seed);
        // The schedule: faults at least 5 s apart between 20 s and the last 15 s.
        let span = total.as_secs_f64() - 35.0;
        let mut times: Vec<f64> = Vec::new();
        if self.args.faults > 0 {
            let slot = span / self.args.faults as f64;
            for k in 0..self.args.faults {
                times.push(20.0 + k as f64 * slot + rng.f64() * (slot - 4.0).max(0.0));
            }
        }
        // Stratified: each block of KINDS.len() faults is a seeded permutation of the kinds.
        let mut schedule: Vec<&str> = Vec::new();
        while schedule.len() < times.len() {
            let mut block = KINDS.to_vec();
            rng.shuffle(&mut block);
            schedule.extend(block);
        }
        let stop_sampler = Arc::new(AtomicBool::new(false));
        let sampler = self.sampler(stop_sampler.clone());
        self.t0_ns = now_ns();
        let start = Instant::now();
        let mut epoch = 0;
        let mut launch = self.start_launch(epoch)?;
        let mut faults: Vec<Fault> = Vec::new();
        let mut failure: Option<String> = None;
        for (&at, &kind) in times.iter().zip(&schedule) {
            while start.elapsed().as_secs_f64() < at {
                if let Some(st) = launch.child.try_wait()? {
                    failure = Some(format!("the launcher exited by itself ({st})"));
                    break;
                }
                std::thread::sleep(Duration::from_millis(50));
            }
            if failure.is_some() {
                break;
            }
            let f = self.inject(kind, &mut rng, &mut launch, &mut epoch, work)?;
            eprintln!(
                "soak: {:>7.1} s  fault {:>3}  {:<14} {} {}",
                f.t_s,
                faults.len() + 1,
                f.kind,
                f.target,
                f.note
            );
            faults.push(f);
        }
        while failure.is_none() && start.elapsed() < total {
            if let Some(st) = launch.child.try_wait()? {
                failure = Some(format!("the launcher exited by itself ({st})"));
            }
            std::thread::sleep(Duration::from_millis(100));
        }
        let end_ns = now_ns();
        // Orderly stop.
        Self::stop_subscriber(&mut launch);
        let _ = kill(Pid::from_raw(launch.child.id() as i32), Signal::SIGTERM);
        let t = Instant::now();
        let status = loop {
            if let Some(st) = launch.child.try_wait()? {
                break Some(st);
            }
            if t.elapsed() > Duration::from_secs(30) {
                let _ = launch.child.kill();
                let _ = launch.child.wait();
                break None;
            }
            std::thread::sleep(Duration::from_millis(50));
        };
        self.launcher_exits.push(format!("final: {status:?}"));
        stop_sampler.store(true, Ordering::Relaxed);
        let _ = sampler.join();
        std::thread::sleep(Duration::from_millis(500));
        let left_processes = processes_of(&self.cfg);
        // The launcher cleans up after its stages before it exits; give a slow machine a moment.
        let mut leftovers = geoloc_services::ipc::leftover_files(&self.instance);
        let t = Instant::now();
        while !leftovers.is_empty() && t.elapsed() < Duration::from_secs(5) {
            std::thread::sleep(Duration::from_millis(100));
            leftovers = geoloc_services::ipc::leftover_files(&self.instance);
        }
        if !leftovers.is_empty() {
            // What they belong to, for the report (a file name alone does not say).
            for s in geoloc_services::ipc::leftover_services(&self.instance) {
                leftovers.push(format!("service {s}"));
            }
        }
        self.report(
            work,
            &faults,
            end_ns,
            failure,
            status.map(|s| s.success()).unwrap_or(false),
            left_processes,
            leftovers,
        )
    }

    fn stage_pid(
        &self,
        launch: &Launch,
        rng: &mut fastrand::Rng,
        only: Option<&str>,
    ) -> Option<(i32, String)> {
        let kids = children(launch.child.id() as i32);
        let want: Vec<&(i32, String)> = kids
            .iter()
            .filter(|(_, n)| {
                only.is_none_or(|o| n == o)
                    && Stage::ALL
                        .iter()
                        .any(|s| n.strip_prefix("geoloc-") == Some(s.name()))
            })
            .collect();
        if want.is_empty() {
            return None;
        }
        let k = rng.usize(0..want.len());
        Some(want[k].clone())
    }
}
