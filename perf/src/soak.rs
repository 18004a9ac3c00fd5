//! Soak test of the onboard pipeline: a simulated flight replayed in a loop through `geoloc launch`
//! in realtime mode while a seeded fault injector kills, stops and starves its processes, fills its
//! output disk and moves or replaces its database; then restart times, frames lost per fault, poses
//! that do not belong to their frame, memory and descriptor growth, orphans and leftover shared
//! memory are measured and written to `WORK/soak.json` and `WORK/soak.md`.
//!
//! `soak --minutes 20 --faults 120 --seed 7 --work /tmp/soak` (see perf/README.md); the exit code is
//! 1 when a hard rule is broken (a mixed-up pose, a false accept, fewer accepted fixes than
//! `--min-accepted-share` or none after the last fault, an orphan, leftover shared memory, a pipeline
//! that stopped), so a test can run a short soak.

use std::collections::{BTreeMap, HashMap};
use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use clap::Parser;
use geoloc_core::geodesy::{EnuFrame, Geodetic};
use geoloc_ipc_types::{PoseMsg, ServiceNames};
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
    /// Bound on the 99th percentile of the restart time (stage seen dead or hung -> its
    /// replacement's first heartbeat) of kill and hang faults at the first back-off delay.
    #[arg(long, default_value_t = 2500.0)]
    max_restart_p99_ms: f64,
    /// Bound on the frames lost per fault, on average per kind, beyond what the fault itself
    /// silences (its outage: the hang timeout, the stop, the stall): rate x (outage + this).
    #[arg(long, default_value_t = 4.0)]
    lost_margin_s: f64,
    /// Bound on the growth of a process's private memory (RssAnon) after a 60 s warm-up, per
    /// minute (median of the last third of its samples against the first third; processes that
    /// lived 2 minutes or more). The sink keeps every pose for its report by design (424 bytes
    /// each: 51 KB/min at 2 Hz).
    #[arg(long, default_value_t = 256.0)]
    max_growth_kb_per_min: f64,
}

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
        _ => 0.0,
    }
}

/// The soak's restart delay (`backoff_ms` of every stage).
const BACKOFF_MS: f64 = 100.0;

/// The soak's hang timeouts: every stage's, and the capture's (longer than a 5 s camera stall).
const HANG_S: f64 = 3.0;
const CAPTURE_HANG_S: f64 = 8.0;

const STAGES: &[&str] = &[
    "geoloc-capture",
    "geoloc-global-encode",
    "geoloc-retrieve",
    "geoloc-local-match",
    "geoloc-pnp",
    "geoloc-sink",
];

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

/// Growth of one process from 60 s after its start to its end (KB, descriptors).
#[derive(Clone, Copy, serde::Serialize)]
struct Growth {
    rss_kb: i64,
    anon_kb: i64,
    /// Median of the last third minus median of the first third of the window.
    anon_kb_late: i64,
    anon_kb_per_min: f64,
    file_kb: i64,
    shmem_kb: i64,
    fds: i64,
    lived_s: f64,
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

/// Builds the small synthetic database and the flight once (again when the area changed: the
/// features asked for are another database).
fn prepare(work: &Path, models: Option<&Path>) -> Result<()> {
    let features = match models {
        Some(m) => format!(
            "local = \"xfeat\"\nglobal = \"vlad\"\nmodels_dir = {:?}\n",
            std::path::absolute(m)?
        ),
        None => "local = \"sift\"\n".to_string(),
    };
    let text = AREA.replace("@FEATURES@", &features);
    let area = work.join("area.toml");
    if work.join("db/manifest.json").is_file()
        && work.join("flight/truth.csv").is_file()
        && std::fs::read_to_string(&area).ok().as_deref() == Some(text.as_str())
    {
        return Ok(());
    }
    let cfg = geoloc_db_builder::AreaConfig::from_str(&text, work)?;
    eprintln!(
        "soak: building the database and the flight in {}",
        work.display()
    );
    let _ = std::fs::remove_dir_all(work.join("db"));
    geoloc_db_builder::build(
        &cfg,
        &geoloc_db_builder::BuildOptions {
            out: work.join("db"),
            ..Default::default()
        },
    )?;
    let _ = std::fs::remove_dir_all(work.join("flight"));
    geoloc_db_builder::simulate::simulate_flight(
        &cfg,
        &work.join("flight"),
        &geoloc_db_builder::simulate::FlightOptions {
            frames: 16,
            ..Default::default()
        },
    )?;
    std::fs::write(&area, &text)?;
    Ok(())
}

/// The soak's small synthetic area (`@FEATURES@`: the `[features]` lines).
const AREA: &str = r#"
[map]
synthetic = { seed = 3, size_m = 400.0, origin = [47.3769, 8.5417] }
[camera]
width = 320
height = 240
hfov_deg = 80.0
[grid]
area = { min_lat = 47.37662, min_lon = 8.54129, max_lat = 47.37718, max_lon = 8.54211 }
altitudes_agl_m = [60.0]
tilts_deg = [50.0]
heading_step_deg = 90.0
spacing_m = 30.0
[features]
@FEATURES@
[render]
max_range_m = 300.0
"#;

/// A 2 MiB tmpfs as the output folder, so that "disk full" is a real ENOSPC (needs root).
fn mount_tmpfs(out: &Path) -> bool {
    let _ = nix::mount::umount(out);
    let _ = std::fs::remove_dir_all(out);
    if std::fs::create_dir_all(out).is_err() {
        return false;
    }
    let r = nix::mount::mount(
        Some("tmpfs"),
        out,
        Some("tmpfs"),
        nix::mount::MsFlags::empty(),
        Some("size=2m,mode=0700"),
    );
    if let Err(e) = &r {
        eprintln!("soak: no tmpfs for the output ({e}); the disk-full fault is skipped");
    }
    r.is_ok()
}

fn write_config(work: &Path, instance: &str, rate: f64) -> Result<PathBuf> {
    let mut s = format!(
        "[pipeline]\ndb = \"db\"\nsource = \"flight\"\nout = \"out\"\ninstance = \"{instance}\"\nmode = \"realtime\"\nrate_hz = {rate}\nrepeat = true\n"
    );
    for st in [
        "capture",
        "global-encode",
        "retrieve",
        "local-match",
        "pnp",
        "sink",
    ] {
        // Hung after 3 s of silence; the capture after 8 s, so a 5 s camera stall is not a hang.
        let hang = if st == "capture" {
            CAPTURE_HANG_S
        } else {
            HANG_S
        };
        s.push_str(&format!(
            "[stages.{st}]\nbackoff_ms = {BACKOFF_MS}\nmax_restarts = 20\nrestart_window_s = 60\nhang_timeout_s = {hang}\n"
        ));
    }
    let p = work.join("soak-pipeline.toml");
    std::fs::write(&p, s)?;
    Ok(p)
}

/// Pids of the living children of `parent` whose name starts with `geoloc-`, with their names.
fn children(parent: i32) -> Vec<(i32, String)> {
    let mut v = Vec::new();
    let Ok(rd) = std::fs::read_dir("/proc") else {
        return v;
    };
    for e in rd.flatten() {
        let Ok(pid) = e.file_name().to_string_lossy().parse::<i32>() else {
            continue;
        };
        let Ok(stat) = std::fs::read_to_string(format!("/proc/{pid}/stat")) else {
            continue;
        };
        // pid (comm) state ppid ...
        let Some(close) = stat.rfind(')') else {
            continue;
        };
        let comm = stat[stat.find('(').map(|i| i + 1).unwrap_or(0)..close].to_string();
        let rest: Vec<&str> = stat[close + 1..].split_whitespace().collect();
        let state = rest.first().copied().unwrap_or("");
        let ppid: i32 = rest.get(1).and_then(|p| p.parse().ok()).unwrap_or(0);
        if ppid == parent && comm.starts_with("geoloc-") && state != "Z" {
            // comm is cut at 15 characters (geoloc-global-e): the name is argv[0]'s file name.
            let name = std::fs::read(format!("/proc/{pid}/cmdline"))
                .ok()
                .and_then(|c| {
                    let argv0 = c.split(|&b| b == 0).next()?.to_vec();
                    let s = String::from_utf8_lossy(&argv0).to_string();
                    Some(s.rsplit('/').next().unwrap_or(&s).to_string())
                })
                .filter(|n| n.starts_with("geoloc-"))
                .unwrap_or(comm);
            v.push((pid, name));
        }
    }
    v
}

/// Living processes anywhere whose command line names `cfg` (stages of this soak's pipeline).
fn processes_of(cfg: &Path) -> Vec<(i32, String)> {
    let mut v = Vec::new();
    let needle = cfg.to_string_lossy().to_string();
    let Ok(rd) = std::fs::read_dir("/proc") else {
        return v;
    };
    for e in rd.flatten() {
        let Ok(pid) = e.file_name().to_string_lossy().parse::<i32>() else {
            continue;
        };
        let Ok(cmd) = std::fs::read(format!("/proc/{pid}/cmdline")) else {
            continue;
        };
        let cmd = String::from_utf8_lossy(&cmd).replace('\0', " ");
        let zombie = std::fs::read_to_string(format!("/proc/{pid}/stat"))
            .map(|s| {
                s.rsplit(')')
                    .next()
                    .unwrap_or("")
                    .trim_start()
                    .starts_with('Z')
            })
            .unwrap_or(true);
        if cmd.contains(&needle) && !zombie {
            let comm = std::fs::read_to_string(format!("/proc/{pid}/comm")).unwrap_or_default();
            v.push((pid, comm.trim().to_string()));
        }
    }
    v
}

fn percentile(v: &[f64], p: f64) -> Option<f64> {
    if v.is_empty() {
        return None;
    }
    let mut s = v.to_vec();
    s.sort_by(|a, b| a.total_cmp(b));
    let i = ((p / 100.0) * (s.len() - 1) as f64).round() as usize;
    s.get(i).copied()
}

impl Soak {
    fn start_launch(&mut self, epoch: u32) -> Result<Launch> {
        geoloc_services::ipc::close_on_exec_all();
        let from = self.log.lock().map(|l| l.len()).unwrap_or(0);
        let mut child = Command::new(self.bin.join("geoloc"))
            .args(["launch", "--config"])
            .arg(&self.cfg)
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
                        g.push(Got { epoch, msg: *p });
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
                std::thread::sleep(Duration::from_secs(2));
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
            .filter(|(_, n)| only.is_none_or(|o| n == o) && STAGES.contains(&n.as_str()))
            .collect();
        if want.is_empty() {
            return None;
        }
        let k = rng.usize(0..want.len());
        Some(want[k].clone())
    }

    fn inject(
        &mut self,
        kind: &str,
        rng: &mut fastrand::Rng,
        launch: &mut Launch,
        epoch: &mut u32,
        work: &Path,
    ) -> Result<Fault> {
        let t_ns = now_ns();
        let mut f = Fault {
            kind: kind.into(),
            target: String::new(),
            t_s: secs(t_ns, self.t0_ns),
            t_ns,
            note: String::new(),
            injected: false,
        };
        let sig = |pid: i32, s: Signal| {
            let _ = kill(Pid::from_raw(pid), s);
        };
        if kind == "disk-full" && !self.tmpfs {
            f.note = "no tmpfs for the output (not root): not injected".into();
            return Ok(f);
        }
        f.injected = true;
        match kind {
            "kill-stage" | "hang-stage" | "pause-stage" => {
                let Some((pid, name)) = self.stage_pid(launch, rng, None) else {
                    f.note = "no stage running: not injected".into();
                    f.injected = false;
                    return Ok(f);
                };
                f.target = name;
                match kind {
                    "kill-stage" => sig(pid, Signal::SIGKILL),
                    "hang-stage" => {
                        // Stopped beyond its hang timeout: the launcher must kill and restart it.
                        sig(pid, Signal::SIGSTOP);
                        std::thread::spawn(move || {
                            std::thread::sleep(Duration::from_secs(12));
                            let _ = kill(Pid::from_raw(pid), Signal::SIGCONT);
                        });
                    }
                    _ => {
                        // Stopped for 1 s, below its hang timeout: must not be restarted.
                        sig(pid, Signal::SIGSTOP);
                        std::thread::sleep(Duration::from_secs(1));
                        sig(pid, Signal::SIGCONT);
                    }
                }
            }
            "stall-camera" => {
                let Some((pid, name)) = self.stage_pid(launch, rng, Some("geoloc-capture")) else {
                    f.note = "no capture running: not injected".into();
                    f.injected = false;
                    return Ok(f);
                };
                f.target = name;
                f.note = "no frames for 5 s".into();
                sig(pid, Signal::SIGSTOP);
                std::thread::sleep(Duration::from_secs(5));
                sig(pid, Signal::SIGCONT);
            }
            "error-exit" => {
                // The database is gone while a stage restarts: its restarts exit with an error
                // until the database is back.
                let Some((pid, name)) = self.stage_pid(launch, rng, None) else {
                    f.note = "no stage running: not injected".into();
                    f.injected = false;
                    return Ok(f);
                };
                f.target = name;
                let away = work.join("db.away");
                std::fs::rename(&self.db, &away)?;
                sig(pid, Signal::SIGKILL);
                std::thread::sleep(Duration::from_millis(1500));
                std::fs::rename(&away, &self.db)?;
                f.note = "database moved away for 1.5 s".into();
            }
            "disk-full" => {
                let filler = self.out.join("filler");
                let mut written = 0usize;
                if let Ok(mut file) = std::fs::File::create(&filler) {
                    let block = vec![0u8; 64 * 1024];
                    while std::io::Write::write_all(&mut file, &block).is_ok() {
                        written += block.len();
                    }
                }
                f.target = "output tmpfs".into();
                f.note = format!("full for 5 s ({} KiB filler)", written / 1024);
                std::thread::sleep(Duration::from_secs(5));
                let _ = std::fs::remove_file(&filler);
            }
            "db-unreadable" => {
                let away = work.join("db.away");
                std::fs::rename(&self.db, &away)?;
                f.target = "database".into();
                f.note = "moved away for 4 s".into();
                std::thread::sleep(Duration::from_secs(4));
                std::fs::rename(&away, &self.db)?;
            }
            "db-replaced" => {
                // A new copy installed by rename, as an operator would: every stage must notice and
                // restart onto it.
                let new = work.join("db.new");
                let old = work.join("db.old");
                let _ = std::fs::remove_dir_all(&new);
                std::fs::create_dir_all(&new)?;
                for e in std::fs::read_dir(&self.db)? {
                    let e = e?;
                    std::fs::copy(e.path(), new.join(e.file_name()))?;
                }
                std::fs::rename(&self.db, &old)?;
                std::fs::rename(&new, &self.db)?;
                std::fs::remove_dir_all(&old)?;
                f.target = "database".into();
                f.note = "replaced by rename".into();
            }
            "stop-launcher" => {
                let pid = launch.child.id() as i32;
                f.target = "launcher".into();
                f.note = "stopped for 4 s".into();
                sig(pid, Signal::SIGSTOP);
                std::thread::sleep(Duration::from_secs(4));
                sig(pid, Signal::SIGCONT);
            }
            "kill-launcher" => {
                // As systemd would: the supervisor dies, its stages must follow, and it is started
                // again (a fresh run: sequence numbers start over, hence a new epoch).
                Self::stop_subscriber(launch);
                let kids = children(launch.child.id() as i32);
                let _ = launch.child.kill();
                let _ = launch.child.wait();
                let t = Instant::now();
                let mut alive: Vec<String> = Vec::new();
                while t.elapsed() < Duration::from_secs(15) {
                    alive = kids
                        .iter()
                        .filter(|(pid, _)| {
                            std::fs::read_to_string(format!("/proc/{pid}/stat"))
                                .map(|s| {
                                    !s.rsplit(')')
                                        .next()
                                        .unwrap_or("")
                                        .trim_start()
                                        .starts_with('Z')
                                })
                                .unwrap_or(false)
                        })
                        .map(|(p, n)| format!("{n} ({p})"))
                        .collect();
                    if alive.is_empty() {
                        break;
                    }
                    std::thread::sleep(Duration::from_millis(20));
                }
                f.target = "launcher".into();
                f.note = format!(
                    "{} stages followed it in {:.2} s",
                    kids.len() - alive.len(),
                    t.elapsed().as_secs_f64()
                );
                if !alive.is_empty() {
                    self.orphans.extend(alive.iter().cloned());
                    for (pid, _) in &kids {
                        sig(*pid, Signal::SIGKILL);
                    }
                }
                self.launcher_exits
                    .push(format!("killed at {:.1} s", f.t_s));
                *epoch += 1;
                *launch = self.start_launch(*epoch)?;
            }
            other => bail!("unknown fault {other}"),
        }
        Ok(f)
    }

    #[allow(clippy::too_many_arguments)]
    fn report(
        &self,
        work: &Path,
        scheduled: &[Fault],
        end_ns: u64,
        failure: Option<String>,
        clean_exit: bool,
        left_processes: Vec<(i32, String)>,
        leftovers: Vec<String>,
    ) -> Result<bool> {
        // Faults that could not be injected are reported, never counted or blamed for losses.
        let injected: Vec<Fault> = scheduled.iter().filter(|f| f.injected).cloned().collect();
        let faults = &injected[..];
        let not_injected: Vec<&Fault> = scheduled.iter().filter(|f| !f.injected).collect();
        let kinds_not_injected: Vec<&str> = KINDS
            .iter()
            .copied()
            .filter(|k| !faults.iter().any(|f| f.kind == *k))
            .collect();
        let qs = geoloc_core::queryset::QuerySet::open(&work.join("flight"))?;
        let db = geoloc_core::db::Database::open(&self.db)?;
        let frame = EnuFrame::new(db.manifest.origin);
        let n = qs.images.len();
        let truth: Vec<Option<[f64; 3]>> = qs
            .images
            .iter()
            .map(|p| {
                let name = p.file_name().map(|s| s.to_string_lossy().to_string())?;
                let t = qs.truth.get(&name)?;
                Some(frame.to_enu(Geodetic {
                    lat_deg: t.lat,
                    lon_deg: t.lon,
                    alt_m: t.alt_m,
                }))
            })
            .collect();
        let got = self.got.lock().map(|g| g.clone()).unwrap_or_default();
        // One pose per (launch, sequence).
        let mut poses: BTreeMap<(u32, u64), PoseMsg> = BTreeMap::new();
        for g in &got {
            poses
                .entry((g.epoch, g.msg.header.sequence))
                .or_insert(g.msg);
        }
        let dist = |a: [f64; 3], b: [f64; 3]| {
            ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
        };
        let (
            mut ok,
            mut correct,
            mut false_accepts,
            mut wrong_index,
            mut other_frame,
            mut rejected,
        ) = (0, 0, 0, 0, 0, 0);
        for ((_, seq), m) in &poses {
            let idx = m.header.image_index as usize;
            if n == 0 || idx != ((*seq as usize).saturating_sub(1)) % n {
                wrong_index += 1;
                continue;
            }
            if m.ok != 1 {
                rejected += 1;
                continue;
            }
            ok += 1;
            let Some(t) = truth.get(idx).copied().flatten() else {
                continue;
            };
            let e = dist(m.enu, t);
            if e <= 10.0 {
                correct += 1;
            } else {
                false_accepts += 1;
                let nearer = truth
                    .iter()
                    .enumerate()
                    .filter(|(k, _)| *k != idx)
                    .filter_map(|(_, t)| t.map(|t| dist(m.enu, t)))
                    .any(|d| d < e * 0.5);
                if nearer {
                    other_frame += 1;
                }
            }
        }
        // Frames lost: sequence numbers without a pose, within each launch, attributed to the fault
        // before their (interpolated) capture time.
        let mut lost_by_fault = vec![0usize; faults.len()];
        let mut lost_before_faults = 0usize;
        let mut captured = 0usize;
        let mut by_epoch: BTreeMap<u32, Vec<(u64, u64)>> = BTreeMap::new();
        for ((e, s), m) in &poses {
            by_epoch
                .entry(*e)
                .or_default()
                .push((*s, m.header.capture_ns));
        }
        for seqs in by_epoch.values() {
            for w in seqs.windows(2) {
                let ((s0, c0), (s1, c1)) = (w[0], w[1]);
                captured += 1;
                for s in s0 + 1..s1 {
                    let c = c0 + (c1.saturating_sub(c0)) * (s - s0) / (s1 - s0);
                    match faults.iter().rposition(|f| f.t_ns <= c) {
                        Some(k) => lost_by_fault[k] += 1,
                        None => lost_before_faults += 1,
                    }
                }
            }
            captured += 1;
        }
        // Restart times from the launcher's log, labelled with the fault before them.
        let log = self.log.lock().map(|l| l.clone()).unwrap_or_default();
        let mut restarts: BTreeMap<String, Vec<f64>> = BTreeMap::new();
        let mut all_restarts = Vec::new();
        // Restarts after the first delay only: the stage had run for 10 s or more before it died
        // (a stage dying again sooner waits the crash-loop back-off, which grows).
        let mut first_delay_restarts = Vec::new();
        let mut last_delay: HashMap<String, f64> = HashMap::new();
        for l in &log {
            if let (Some(d), Some(r)) = (l.text.find(" died ("), l.text.find("restarting in ")) {
                let stage = l.text["launch: ".len().min(d)..d].to_string();
                let ms: f64 = l.text[r + 14..]
                    .split_whitespace()
                    .next()
                    .and_then(|v| v.parse().ok())
                    .unwrap_or(f64::NAN);
                last_delay.insert(stage, ms);
                continue;
            }
            let Some(i) = l.text.find(" ready again ") else {
                continue;
            };
            let stage = l.text["launch: ".len().min(i)..i].to_string();
            let ms: f64 = l.text[i + 13..]
                .split_whitespace()
                .next()
                .and_then(|v| v.parse().ok())
                .unwrap_or(f64::NAN);
            let kind = faults
                .iter()
                .rev()
                .find(|f| f.t_ns <= l.t_ns)
                .map(|f| f.kind.clone())
                .unwrap_or_else(|| "none".into());
            restarts.entry(kind.clone()).or_default().push(ms);
            if kind == "kill-stage" || kind == "hang-stage" {
                all_restarts.push(ms);
                if last_delay.get(&stage).copied() == Some(BACKOFF_MS) {
                    first_delay_restarts.push(ms);
                }
            }
        }
        let hangs_detected = log
            .iter()
            .filter(|l| l.text.contains(" hung (no heartbeat"))
            .count();
        let paused_restarts: usize = faults
            .iter()
            .enumerate()
            .filter(|(_, f)| f.kind == "pause-stage" || f.kind == "stop-launcher")
            .map(|(k, f)| {
                let next = faults.get(k + 1).map(|g| g.t_ns).unwrap_or(end_ns);
                log.iter()
                    .filter(|l| l.t_ns >= f.t_ns && l.t_ns < next && l.text.contains(" died ("))
                    .count()
            })
            .sum();
        // Growth per process that lived at least 2 minutes, after a 60 s warm-up: from the median
        // of the window's first third to the median of its last third (medians: the allocator
        // keeps and returns memory in steps of arenas, single samples move both ways), per minute.
        // Judged on private memory (RssAnon): mapped database pages (RssFile) and iceoryx2
        // segments (RssShmem) are bounded by the files' sizes and reported apart. Per process
        // name, the longest-lived instance (the best estimate); descriptors the most of any.
        let procs = self.procs.lock().map(|p| {
            p.iter()
                .map(|(pid, pr)| (*pid, pr.name.clone(), pr.samples.clone()))
                .collect::<Vec<_>>()
        });
        let median = |v: &mut Vec<u64>| -> i64 {
            v.sort_unstable();
            v.get(v.len() / 2).copied().unwrap_or(0) as i64
        };
        let mut growth: BTreeMap<String, Growth> = BTreeMap::new();
        for (_, name, s) in procs.unwrap_or_default() {
            let (Some(first), Some(last)) = (s.first(), s.last()) else {
                continue;
            };
            if last.t_ns.saturating_sub(first.t_ns) < 120_000_000_000 {
                continue;
            }
            let Some(base) = s.iter().find(|x| x.t_ns >= first.t_ns + 60_000_000_000) else {
                continue;
            };
            let w: Vec<&Sample> = s.iter().filter(|x| x.t_ns >= base.t_ns).collect();
            let third = (w.len() / 3).max(1);
            let (early, late) = (&w[..third], &w[w.len() - third..]);
            let med = |part: &[&Sample], f: fn(&Sample) -> u64| {
                median(&mut part.iter().map(|x| f(x)).collect())
            };
            let centre = |part: &[&Sample]| part[part.len() / 2].t_ns;
            let d = |a: u64, b: u64| a as i64 - b as i64;
            let late_kb = med(late, |x| x.anon_kb) - med(early, |x| x.anon_kb);
            let g = Growth {
                rss_kb: d(last.rss_kb, base.rss_kb),
                anon_kb: d(last.anon_kb, base.anon_kb),
                anon_kb_late: late_kb,
                anon_kb_per_min: late_kb as f64
                    / (secs(centre(late), centre(early)) / 60.0).max(1e-3),
                file_kb: d(last.file_kb, base.file_kb),
                shmem_kb: d(last.shmem_kb, base.shmem_kb),
                fds: d(last.fds as u64, base.fds as u64),
                lived_s: secs(last.t_ns, first.t_ns),
            };
            let e = growth.entry(name).or_insert(g);
            let fds = e.fds.max(g.fds);
            if g.lived_s > e.lived_s {
                *e = g;
            }
            e.fds = fds;
        }
        let growth_over: Vec<String> = growth
            .iter()
            .filter(|(_, g)| g.anon_kb_per_min > self.args.max_growth_kb_per_min || g.fds > 2)
            .map(|(k, g)| {
                format!(
                    "{k}: private memory {:+.0} KB/min after warm-up, descriptors {:+}",
                    g.anon_kb_per_min, g.fds
                )
            })
            .collect();
        let last_fault_ns = faults.last().map(|f| f.t_ns).unwrap_or(self.t0_ns);
        let poses_after_last_fault = poses
            .values()
            .filter(|m| m.header.capture_ns > last_fault_ns)
            .count();
        // Accepted fixes after the last fault: the vehicle flies on these, not on rejections.
        let accepted_after_last_fault = poses
            .values()
            .filter(|m| m.header.capture_ns > last_fault_ns && m.ok == 1)
            .count();
        let accepted_share = ok as f64 / poses.len().max(1) as f64;
        let mut by_kind: BTreeMap<String, (usize, usize)> = BTreeMap::new();
        // Bound: frames lost per fault within rate x (the fault's outage + margin), per kind on
        // average (the sum of the bounds of its faults).
        let mut bound_by_kind: BTreeMap<String, f64> = BTreeMap::new();
        for (k, f) in faults.iter().enumerate() {
            let e = by_kind.entry(f.kind.clone()).or_default();
            e.0 += 1;
            e.1 += lost_by_fault[k];
            *bound_by_kind.entry(f.kind.clone()).or_default() +=
                self.args.rate_hz * (outage_s(f) + self.args.lost_margin_s);
        }
        let lost_bound = |k: &str| {
            bound_by_kind.get(k).copied().unwrap_or(0.0)
                / by_kind.get(k).map(|e| e.0).unwrap_or(1).max(1) as f64
        };
        let lost_over: Vec<String> = by_kind
            .iter()
            .filter(|(k, (n, lost))| *lost as f64 / (*n).max(1) as f64 > lost_bound(k))
            .map(|(k, (n, lost))| {
                format!(
                    "{k}: {:.1} frames lost per fault (bound {:.1})",
                    *lost as f64 / (*n).max(1) as f64,
                    lost_bound(k)
                )
            })
            .collect();
        let restart_p99 = percentile(&first_delay_restarts, 99.0);
        let restart_over = restart_p99.is_some_and(|v| v > self.args.max_restart_p99_ms);
        let broken = wrong_index > 0
            || other_frame > 0
            || !self.orphans.is_empty()
            || !left_processes.is_empty()
            || !leftovers.is_empty()
            || failure.is_some()
            || poses_after_last_fault == 0
            || accepted_after_last_fault == 0
            || accepted_share < self.args.min_accepted_share
            || false_accepts > 0
            || !lost_over.is_empty()
            || restart_over
            || !growth_over.is_empty()
            || !clean_exit;
        let json = serde_json::json!({
            "minutes": self.args.minutes,
            "seed": self.args.seed,
            "rate_hz": self.args.rate_hz,
            "faults": faults.len(),
            "faults_by_kind": by_kind.iter().map(|(k, (n, lost))| (k.clone(), serde_json::json!({"count": n, "frames_lost": lost, "frames_lost_per_fault": *lost as f64 / (*n).max(1) as f64}))).collect::<serde_json::Map<_, _>>(),
            "fault_log": scheduled,
            "launches": self.launcher_exits.len(),
            "launcher_exits": self.launcher_exits,
            "frames_with_pose": poses.len(),
            "frames_seen": captured,
            "frames_lost_without_fault": lost_before_faults,
            "accepted": ok,
            "accepted_share": accepted_share,
            "min_accepted_share": self.args.min_accepted_share,
            "accepted_after_last_fault": accepted_after_last_fault,
            "correct_within_10m": correct,
            "false_accepts": false_accepts,
            "rejected": rejected,
            "wrong_image_index": wrong_index,
            "pose_of_another_frame": other_frame,
            "restart_ms_p50": percentile(&all_restarts, 50.0),
            "restart_ms_p99": percentile(&all_restarts, 99.0),
            "restart_ms_max": percentile(&all_restarts, 100.0),
            "restarts": all_restarts.len(),
            "restarts_after_first_delay": first_delay_restarts.len(),
            "restart_ms_after_first_delay_p50": percentile(&first_delay_restarts, 50.0),
            "restart_ms_after_first_delay_p99": percentile(&first_delay_restarts, 99.0),
            "restart_ms_by_fault": restarts.iter().map(|(k, v)| (k.clone(), serde_json::json!({"n": v.len(), "p50": percentile(v, 50.0), "p99": percentile(v, 99.0), "max": percentile(v, 100.0)}))).collect::<serde_json::Map<_, _>>(),
            "hangs_detected": hangs_detected,
            "restarts_after_short_pauses": paused_restarts,
            "growth_per_process": growth.iter().map(|(k, g)| (k.clone(), serde_json::json!(g))).collect::<serde_json::Map<_, _>>(),
            "orphans": self.orphans,
            "processes_left": left_processes.iter().map(|(p, n)| format!("{n} ({p})")).collect::<Vec<_>>(),
            "shm_left": leftovers,
            "poses_after_last_fault": poses_after_last_fault,
            "failure": failure,
            "clean_exit": clean_exit,
            "tmpfs_output": self.tmpfs,
            "passed": !broken,
        });
        // The bounds and their verdicts (a second object: one json! of all would be too deep).
        let bounds = serde_json::json!({
            "faults_scheduled": scheduled.len(),
            "faults_not_injected": not_injected,
            "kinds_not_injected": kinds_not_injected,
            "features": if self.args.models.is_some() { "xfeat + lighterglue" } else { "sift" },
            "frames_lost_bound_per_kind": by_kind.keys().map(|k| (k.clone(), serde_json::json!(lost_bound(k)))).collect::<serde_json::Map<_, _>>(),
            "frames_lost_over_bound": lost_over,
            "max_restart_p99_ms": self.args.max_restart_p99_ms,
            "restart_over_bound": restart_over,
            "max_growth_kb_per_min": self.args.max_growth_kb_per_min,
            "growth_over_bound": growth_over,
        });
        let mut json = json;
        if let (Some(o), Some(b)) = (json.as_object_mut(), bounds.as_object()) {
            o.extend(b.clone());
        }
        std::fs::write(work.join("soak.json"), format!("{json:#}\n"))?;
        let mut md = format!(
            "# Soak: {:.1} min, {} faults, seed {}, {} Hz\n\n",
            self.args.minutes,
            faults.len(),
            self.args.seed,
            self.args.rate_hz
        );
        md.push_str("| fault | count | frames lost | lost per fault | restart ms p50 / p99 / max |\n|---|---|---|---|---|\n");
        for (k, (cnt, lost)) in &by_kind {
            let r = restarts.get(k).cloned().unwrap_or_default();
            let f = |x: Option<f64>| x.map(|v| format!("{v:.0}")).unwrap_or_else(|| "-".into());
            md.push_str(&format!(
                "| {k} | {cnt} | {lost} | {:.1} | {} / {} / {} |\n",
                *lost as f64 / (*cnt).max(1) as f64,
                f(percentile(&r, 50.0)),
                f(percentile(&r, 99.0)),
                f(percentile(&r, 100.0))
            ));
        }
        if !not_injected.is_empty() {
            md.push_str(&format!(
                "\nNot injected (not counted): {}\n",
                not_injected
                    .iter()
                    .map(|f| format!("{} at {:.0} s ({})", f.kind, f.t_s, f.note))
                    .collect::<Vec<_>>()
                    .join("; ")
            ));
        }
        md.push_str("\n| process (longest-lived) | RSS | private (RssAnon) | private, last third vs first (medians) | per min | mapped files | shared memory | descriptors | lived |\n|---|---|---|---|---|---|---|---|---|\n");
        for (k, g) in &growth {
            md.push_str(&format!(
                "| {k} | {:+} KB | {:+} KB | {:+} KB | {:+.1} KB | {:+} KB | {:+} KB | {:+} | {:.0} s |\n",
                g.rss_kb,
                g.anon_kb,
                g.anon_kb_late,
                g.anon_kb_per_min,
                g.file_kb,
                g.shmem_kb,
                g.fds,
                g.lived_s
            ));
        }
        md.push_str(&format!("\n{json:#}\n"));
        std::fs::write(work.join("soak.md"), md)?;
        println!("{json:#}");
        Ok(!broken)
    }
}
