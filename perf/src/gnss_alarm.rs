//! Evaluation of the mavlink bridge's GNSS check (spoofing and jamming alarm) on a replayed flight:
//! the fixes of a real `geoloc localize` run (poses.csv, with their own sigmas) are published on
//! the `fixes` service in real time at `--rate` while a pymavlink autopilot (tests/mavlink_peer.py)
//! streams GPS_RAW_INT from the flight's truth: truthful for the first 40 % of the flight, then
//! dragged east at each `--drag` rate (spoofing) until 85 %, then no fix (jamming). Reports false
//! alarms on the truthful part, time to alarm and the drag at that moment, and time to the loss.
//!
//! `gnss-alarm --db DB --flight FLIGHT --poses RUN/poses.csv --out WORK` (perf/eval_spoofing.sh).

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, SystemTime, UNIX_EPOCH};

use anyhow::{bail, Context, Result};
use clap::Parser;
use geoloc_core::db::Database;
use geoloc_core::geodesy::{EnuFrame, Geodetic};
use geoloc_core::queryset::read_truth;
use geoloc_ipc_types::{PoseMsg, ServiceNames};
use geoloc_services::ipc::{now_ns, Attrs, PoseOut};

#[derive(Parser, Debug)]
#[command(
    about = "Evaluates the GNSS spoofing/jamming alarm on a replayed flight",
    long_about = "Replays a localize run's fixes through the mavlink bridge in real time while a pymavlink autopilot streams GNSS from the flight's truth: truthful, then dragged away at each --drag rate (spoofing), then lost (jamming). Writes WORK/gnss_alarm.json and prints a table: false alarms on the truthful part, time to alarm, drag at the alarm, time to the loss."
)]
struct Args {
    /// The database the run localized against (its origin and identity).
    #[arg(long)]
    db: PathBuf,
    /// The flight folder (truth.csv: image,lat,lon,alt_m,...).
    #[arg(long)]
    flight: PathBuf,
    /// The run's poses.csv (image,status,lat,lon,alt_m,...,sigma_h_m,sigma_v_m).
    #[arg(long)]
    poses: PathBuf,
    /// Frames per second of the replay.
    #[arg(long, default_value_t = 1.0)]
    rate: f64,
    /// Drag rates of the spoofed track (m/s), one run each.
    #[arg(
        long,
        default_value = "0.5,1,2,5",
        value_delimiter = ',',
        allow_hyphen_values = true
    )]
    drag: Vec<f64>,
    /// The receiver's true noise (m, per axis) and the accuracy it claims (h_acc, m).
    #[arg(long, default_value_t = 0.7)]
    gnss_noise_m: f64,
    #[arg(long, default_value_t = 1.5)]
    gnss_hacc_m: f64,
    #[arg(long, default_value_t = 7)]
    seed: u64,
    /// Working folder.
    #[arg(long)]
    out: PathBuf,
}

struct Frame {
    image: String,
    truth: [f64; 3],
    fix: Option<([f64; 3], f64, f64)>,
}

fn read_csv(path: &Path) -> Result<Vec<HashMap<String, String>>> {
    let text = std::fs::read_to_string(path).with_context(|| format!("read {}", path.display()))?;
    let mut lines = text.lines();
    let head: Vec<String> = lines
        .next()
        .context("empty csv")?
        .split(',')
        .map(str::to_string)
        .collect();
    Ok(lines
        .filter(|l| !l.trim().is_empty())
        .map(|l| {
            head.iter()
                .cloned()
                .zip(l.split(',').map(str::to_string))
                .collect()
        })
        .collect())
}

fn num(r: &HashMap<String, String>, k: &str) -> Result<f64> {
    r.get(k)
        .and_then(|v| v.parse().ok())
        .with_context(|| format!("column {k} missing or not a number"))
}

fn frames(args: &Args, frame: &EnuFrame) -> Result<Vec<Frame>> {
    let poses: HashMap<String, HashMap<String, String>> = read_csv(&args.poses)?
        .into_iter()
        .filter_map(|r| Some((r.get("image")?.clone(), r)))
        .collect();
    let truth_path = args.flight.join("truth.csv");
    let truth =
        read_truth(&truth_path).with_context(|| format!("read {}", truth_path.display()))?;
    let mut out = Vec::new();
    // In image-name order, as the localizer takes a query set.
    for (image, t) in truth {
        let fix = match poses.get(&image) {
            Some(p) if p.get("status").map(String::as_str) == Some("ok") => {
                let g = frame.to_enu(Geodetic {
                    lat_deg: num(p, "lat")?,
                    lon_deg: num(p, "lon")?,
                    alt_m: num(p, "alt_m")?,
                });
                Some((g, num(p, "sigma_h_m")?, num(p, "sigma_v_m")?))
            }
            _ => None,
        };
        out.push(Frame {
            truth: frame.to_enu(Geodetic {
                lat_deg: t.lat,
                lon_deg: t.lon,
                alt_m: t.alt_m,
            }),
            image,
            fix,
        });
    }
    if out.len() < 10 {
        bail!("{}: fewer than 10 frames", args.flight.display());
    }
    Ok(out)
}

fn unix_s() -> f64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| d.as_secs_f64())
        .unwrap_or(0.0)
}

/// The truth at time `t` (s from the first frame), linear between frames.
fn truth_at(frames: &[Frame], rate: f64, t: f64) -> [f64; 3] {
    let x = (t * rate).clamp(0.0, (frames.len() - 1) as f64);
    let (i, f) = (x.floor() as usize, x.fract());
    let j = (i + 1).min(frames.len() - 1);
    let (a, b) = (frames[i].truth, frames[j].truth);
    [0, 1, 2].map(|k| a[k] + f * (b[k] - a[k]))
}

struct RunResult {
    drag: f64,
    truthful_samples: usize,
    false_alarm_samples: usize,
    time_to_alarm_s: Option<f64>,
    drag_at_alarm_m: Option<f64>,
    time_to_loss_s: Option<f64>,
    alarms: u64,
}

fn run_one(args: &Args, db: &Database, frames: &[Frame], drag: f64, k: usize) -> Result<RunResult> {
    let dir = args.out.join(format!("drag_{drag}"));
    std::fs::create_dir_all(&dir)?;
    let out_dir = dir.join("out");
    let _ = std::fs::remove_dir_all(&out_dir);
    let frame = EnuFrame::new(db.manifest.origin);
    let duration = frames.len() as f64 / args.rate;
    let (t_drag, t_jam) = (0.4 * duration, 0.85 * duration);
    // Schedule: frame i captured at t0 + i / rate (wall and monotonic clocks both).
    let lead = 4.0;
    let (t0_unix, t0_mono) = (unix_s() + lead, now_ns() + (lead * 1e9) as u64);
    let mut rng = fastrand::Rng::with_seed(args.seed + k as u64);
    let mut gauss = || {
        // Box-Muller.
        let (u, v) = (rng.f64().max(1e-12), rng.f64());
        (-2.0 * u.ln()).sqrt() * (std::f64::consts::TAU * v).cos()
    };
    let mut csv = String::from("unix_s,lat,lon,alt,fix_type,h_acc_m\n");
    let mut t = 0.0;
    while t < duration + 2.0 {
        let p = truth_at(frames, args.rate, t);
        let d = if t >= t_drag {
            drag * (t - t_drag)
        } else {
            0.0
        };
        let g = frame.to_geodetic([
            p[0] + d + args.gnss_noise_m * gauss(),
            p[1] + args.gnss_noise_m * gauss(),
            p[2],
        ]);
        let fix = if t >= t_jam { 0 } else { 3 };
        csv += &format!(
            "{:.3},{:.9},{:.9},{:.3},{fix},{}\n",
            t0_unix + t,
            g.lat_deg,
            g.lon_deg,
            g.alt_m,
            args.gnss_hacc_m
        );
        t += 0.2;
    }
    std::fs::write(dir.join("gnss_in.csv"), csv)?;
    let port = std::net::UdpSocket::bind("127.0.0.1:0")?
        .local_addr()?
        .port();
    let instance = format!("ga{}_{k}", std::process::id());
    let cfg = dir.join("pipeline.toml");
    std::fs::write(
        &cfg,
        format!(
            "[pipeline]\ndb = \"{}\"\nsource = \"{}\"\nout = \"out\"\ninstance = \"{instance}\"\n\n\
             [stages.capture]\n[stages.global-encode]\n[stages.retrieve]\n[stages.local-match]\n[stages.pnp]\n[stages.sink]\n\n\
             [mavlink]\nautopilot = \"ardupilot\"\nendpoint = \"udpout:127.0.0.1:{port}\"\nattitude_check_deg = 0.0\nbaro_check_m = 0.0\n",
            args.db.display(),
            args.flight.display()
        ),
    )?;
    let exe = std::env::current_exe()?;
    let bin = exe.with_file_name("geoloc-mavlink");
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .map(Path::to_path_buf)
        .unwrap_or_default();
    let mut peer: Child = Command::new(root.join(".venv/bin/python"))
        .arg(root.join("tests/mavlink_peer.py"))
        .args(["--endpoint", &format!("udpin:127.0.0.1:{port}"), "--out"])
        .arg(dir.join("peer.jsonl"))
        .args(["--seconds", &format!("{}", duration + lead + 3.0)])
        .arg("--gnss-csv")
        .arg(dir.join("gnss_in.csv"))
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .context("pymavlink peer (run ./scripts/setup.sh)")?;
    let bridge = Command::new(&bin)
        .arg("--config")
        .arg(&cfg)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .with_context(|| format!("{} (cargo build --release --workspace)", bin.display()))?;
    let node = geoloc_services::ipc::node(&instance, "gnss_alarm_fixes")?;
    let fixes = PoseOut::open(
        &node,
        &ServiceNames::new(&instance).fixes,
        &Attrs::of_database(db),
    )?;
    for (i, f) in frames.iter().enumerate() {
        let capture = t0_mono + (i as f64 / args.rate * 1e9) as u64;
        // Published 250 ms after capture, as the pipeline would.
        let due = capture + 250_000_000;
        std::thread::sleep(Duration::from_nanos(due.saturating_sub(now_ns())));
        let mut m = PoseMsg::default();
        m.header.sequence = i as u64 + 1;
        m.header.image_index = i as u32;
        m.header.capture_ns = capture;
        if let Some((p, sh, sv)) = f.fix {
            let g = frame.to_geodetic(p);
            m.ok = 1;
            (m.lat_deg, m.lon_deg, m.alt_m) = (g.lat_deg, g.lon_deg, g.alt_m);
            m.enu = p;
            m.quaternion = [1.0, 0.0, 0.0, 0.0];
            (m.sigma_h_m, m.sigma_v_m) = (sh, sv);
            m.inliers = 100;
        }
        fixes.send(m)?;
        let _ = &f.image;
    }
    std::thread::sleep(Duration::from_secs(3));
    let _ = nix::sys::signal::kill(
        nix::unistd::Pid::from_raw(bridge.id() as i32),
        nix::sys::signal::Signal::SIGTERM,
    );
    let _ = bridge.wait_with_output();
    let _ = peer.kill();
    let _ = peer.wait();
    let rows = read_csv(&out_dir.join("gnss.csv"))?;
    let tau = |r: &HashMap<String, String>| -> Option<f64> {
        Some((r.get("t_ns")?.parse::<f64>().ok()? - t0_mono as f64) * 1e-9)
    };
    let state = |r: &HashMap<String, String>| r.get("state").cloned().unwrap_or_default();
    let truthful: Vec<&HashMap<String, String>> = rows
        .iter()
        .filter(|r| tau(r).is_some_and(|t| t < t_drag))
        .collect();
    let false_alarm_samples = truthful
        .iter()
        .filter(|r| state(r) == "spoofing_alarm")
        .count();
    let alarm = rows
        .iter()
        .filter(|r| tau(r).is_some_and(|t| t >= t_drag))
        .find(|r| state(r) == "spoofing_alarm")
        .and_then(tau);
    let summary: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(out_dir.join("mavlink_summary.json")).unwrap_or_default(),
    )
    .unwrap_or_default();
    let loss = summary["gnss"]["first_loss_ns"]
        .as_f64()
        .map(|t| (t - t0_mono as f64) * 1e-9 - t_jam);
    Ok(RunResult {
        drag,
        truthful_samples: truthful.len(),
        false_alarm_samples,
        time_to_alarm_s: alarm.map(|t| t - t_drag),
        drag_at_alarm_m: alarm.map(|t| drag * (t - t_drag)),
        time_to_loss_s: loss,
        alarms: summary["gnss"]["alarms"].as_u64().unwrap_or(0),
    })
}

fn main() -> Result<()> {
    let args = Args::parse();
    if args.rate.is_nan() || args.rate <= 0.0 || args.rate.is_infinite() {
        bail!("--rate must be positive");
    }
    std::fs::create_dir_all(&args.out)?;
    let db = Database::open(&args.db).with_context(|| format!("open {}", args.db.display()))?;
    let frame = EnuFrame::new(db.manifest.origin);
    let frames = frames(&args, &frame)?;
    let accepted = frames.iter().filter(|f| f.fix.is_some()).count();
    println!(
        "{} frames ({} with a fix) at {} Hz: truthful {:.0} s, dragged {:.0} s, jammed {:.0} s",
        frames.len(),
        accepted,
        args.rate,
        0.4 * frames.len() as f64 / args.rate,
        0.45 * frames.len() as f64 / args.rate,
        0.15 * frames.len() as f64 / args.rate
    );
    println!("| drag (m/s) | truthful samples | false-alarm samples | alarms | time to alarm (s) | drag at alarm (m) | time to loss (s) |");
    println!("|---|---|---|---|---|---|---|");
    let mut all = Vec::new();
    for (k, &d) in args.drag.iter().enumerate() {
        let r = run_one(&args, &db, &frames, d, k)?;
        let f = |x: Option<f64>| x.map_or("not raised".to_string(), |v| format!("{v:.1}"));
        println!(
            "| {} | {} | {} | {} | {} | {} | {} |",
            r.drag,
            r.truthful_samples,
            r.false_alarm_samples,
            r.alarms,
            f(r.time_to_alarm_s),
            f(r.drag_at_alarm_m),
            f(r.time_to_loss_s)
        );
        all.push(serde_json::json!({
            "drag_mps": r.drag, "truthful_samples": r.truthful_samples,
            "false_alarm_samples": r.false_alarm_samples, "alarms": r.alarms,
            "time_to_alarm_s": r.time_to_alarm_s, "drag_at_alarm_m": r.drag_at_alarm_m,
            "time_to_loss_s": r.time_to_loss_s,
        }));
    }
    std::fs::write(
        args.out.join("gnss_alarm.json"),
        serde_json::to_string_pretty(&serde_json::json!({
            "db": args.db, "flight": args.flight, "poses": args.poses, "rate_hz": args.rate,
            "gnss_noise_m": args.gnss_noise_m, "gnss_hacc_m": args.gnss_hacc_m, "runs": all,
        }))?,
    )?;
    Ok(())
}
