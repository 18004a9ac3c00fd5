//! Per-stage latency profiling from the frames' own timestamps: `timings.csv` (one row per frame),
//! percentiles per stage and of the queueing between stages, throughput, drops, and a
//! Chrome/Perfetto trace with one track per stage.

use std::path::Path;

use geoloc_ipc_types::{FrameHeader, PoseMsg, Stage, STAGES};
use serde::Serialize;

use crate::runtime::StageError;

/// Writes one row per frame: sequence, image index, capture time, error, then start/end per stage (ns).
pub fn write_timings<'a>(
    path: &Path,
    msgs: impl Iterator<Item = &'a PoseMsg>,
) -> Result<(), StageError> {
    let mut s = timings_header();
    for m in msgs {
        s.push_str(&timings_row(m));
    }
    let tmp = path.with_extension("tmp");
    std::fs::write(&tmp, s).map_err(|e| StageError::Io(format!("{}: {e}", tmp.display())))?;
    std::fs::rename(&tmp, path).map_err(|e| StageError::Io(format!("{}: {e}", path.display())))
}

/// The header line of `timings.csv`.
pub fn timings_header() -> String {
    let mut s = String::from("sequence,image_index,total_frames,capture_ns,error,ok");
    for st in Stage::ALL {
        s.push_str(&format!(",{0}_start_ns,{0}_end_ns", st.name()));
    }
    s.push_str(",replicas\n");
    s
}

/// One line of `timings.csv` (the sink appends these while it runs).
pub fn timings_row(m: &PoseMsg) -> String {
    let h = &m.header;
    let mut s = format!(
        "{},{},{},{},{},{}",
        h.sequence, h.image_index, h.total_frames, h.capture_ns, h.error, m.ok
    );
    for k in 0..STAGES {
        s.push_str(&format!(",{},{}", h.stage_start_ns[k], h.stage_end_ns[k]));
    }
    s.push_str(&format!(",{}\n", h.replicas));
    s
}

struct Frame {
    sequence: u64,
    total: u64,
    capture: u64,
    start: [u64; STAGES],
    end: [u64; STAGES],
    /// Which replica of each stage handled the frame ([`FrameHeader::replica`]).
    replicas: FrameHeader,
}

fn read(path: &Path) -> Result<Vec<Frame>, StageError> {
    let text = std::fs::read_to_string(path)
        .map_err(|e| StageError::Io(format!("{}: {e}", path.display())))?;
    let mut out = Vec::new();
    for line in text.lines().skip(1) {
        let v: Vec<u64> = line
            .split(',')
            .map(|x| x.trim().parse().unwrap_or(0))
            .collect();
        if v.len() < 6 + 2 * STAGES {
            continue;
        }
        let mut f = Frame {
            sequence: v[0],
            total: v[2],
            capture: v[3],
            start: [0; STAGES],
            end: [0; STAGES],
            replicas: FrameHeader {
                replicas: v.get(6 + 2 * STAGES).copied().unwrap_or(0) as u32,
                ..Default::default()
            },
        };
        for k in 0..STAGES {
            f.start[k] = v[6 + 2 * k];
            f.end[k] = v[7 + 2 * k];
        }
        out.push(f);
    }
    Ok(out)
}

/// Latency percentiles (ms).
#[derive(Debug, Clone, Serialize)]
pub struct Percentiles {
    pub p50: f64,
    pub p90: f64,
    pub p99: f64,
    pub max: f64,
}

fn pct(v: Vec<f64>) -> Option<Percentiles> {
    let [p50, p90, p99, max] = geoloc_core::stats::percentiles(&v, [0.5, 0.9, 0.99, 1.0])?;
    Some(Percentiles { p50, p90, p99, max })
}

/// The profile of a run.
#[derive(Debug, Clone, Serialize)]
pub struct Profile {
    pub frames: usize,
    pub expected: u64,
    pub dropped: u64,
    pub throughput_hz: f64,
    pub end_to_end_ms: Option<Percentiles>,
    /// Per stage (in order): its own processing time.
    pub stage_ms: Vec<(String, Option<Percentiles>)>,
    /// Waiting between the end of one stage and the start of the next.
    pub queue_ms: Vec<(String, Option<Percentiles>)>,
    /// The mavlink bridge, when the run had one (`mavlink.csv`, `filtered.csv`).
    pub mavlink: Option<MavlinkProfile>,
}

/// The bridge's part of a run: its own time, capture to the first fused message, output rate.
#[derive(Debug, Clone, Serialize)]
pub struct MavlinkProfile {
    /// Frames whose fix reached a fused message.
    pub frames: usize,
    /// From the fix's arrival at the bridge to the first message that carries it.
    pub bridge_ms: Option<Percentiles>,
    /// From the frame's capture to the first message that carries it.
    pub capture_to_message_ms: Option<Percentiles>,
    /// Messages sent and their rate; the longest gap between two.
    pub messages: usize,
    pub rate_hz: f64,
    pub max_gap_ms: f64,
}

/// The bridge's profile from `mavlink.csv` and `filtered.csv` in `dir` (None without them).
pub fn mavlink_profile(dir: &Path) -> Option<MavlinkProfile> {
    let traces = std::fs::read_to_string(dir.join("mavlink.csv")).ok()?;
    let mut bridge = Vec::new();
    let mut e2e = Vec::new();
    for l in traces.lines().skip(1) {
        let v: Vec<u64> = l.split(',').filter_map(|x| x.parse().ok()).collect();
        if let [_, _, capture, received, first] = v[..] {
            if first > 0 {
                bridge.push(first.saturating_sub(received) as f64 / 1e6);
                e2e.push(first.saturating_sub(capture) as f64 / 1e6);
            }
        }
    }
    let filtered = std::fs::read_to_string(dir.join("filtered.csv")).unwrap_or_default();
    let outs: Vec<u64> = filtered
        .lines()
        .filter(|l| l.starts_with("out,"))
        .filter_map(|l| l.split(',').nth(3)?.parse().ok())
        .collect();
    let span = outs
        .last()
        .zip(outs.first())
        .map(|(b, a)| b.saturating_sub(*a));
    let rate_hz = match span {
        Some(ns) if ns > 0 && outs.len() > 1 => (outs.len() - 1) as f64 / (ns as f64 * 1e-9),
        _ => 0.0,
    };
    let max_gap_ms = outs
        .windows(2)
        .map(|w| w[1].saturating_sub(w[0]) as f64 / 1e6)
        .fold(0.0, f64::max);
    Some(MavlinkProfile {
        frames: bridge.len(),
        bridge_ms: pct(bridge),
        capture_to_message_ms: pct(e2e),
        messages: outs.len(),
        rate_hz,
        max_gap_ms,
    })
}

/// The earliest capture stamp of a run (ns; 0 without one): the zero of its timelines.
fn first_capture(f: &[Frame]) -> u64 {
    f.iter()
        .map(|x| x.capture)
        .filter(|&c| c > 0)
        .min()
        .unwrap_or(0)
}

/// Computes the profile from `timings.csv`.
pub fn profile(timings: &Path) -> Result<Profile, StageError> {
    let f = read(timings)?;
    Ok(profile_of(&f, timings.parent()))
}

/// The profile of a run's frames (`dir`: where the bridge's files may be).
fn profile_of(f: &[Frame], dir: Option<&Path>) -> Profile {
    let expected = f.iter().map(|x| x.total).max().unwrap_or(0);
    let d = |a: u64, b: u64| (a != 0 && b >= a).then(|| (b - a) as f64 / 1e6);
    let mut stage_ms = Vec::new();
    for s in Stage::ALL {
        let k = s as usize;
        stage_ms.push((
            s.name().to_string(),
            pct(f.iter().filter_map(|x| d(x.start[k], x.end[k])).collect()),
        ));
        // A stage that ran as several replicas: each one's own row too.
        let used: std::collections::BTreeSet<usize> = f
            .iter()
            .filter(|x| x.start[k] != 0)
            .map(|x| x.replicas.replica(s))
            .collect();
        if used.len() > 1 {
            for r in used {
                stage_ms.push((
                    format!("  {}#{r}", s.name()),
                    pct(f
                        .iter()
                        .filter(|x| x.replicas.replica(s) == r)
                        .filter_map(|x| d(x.start[k], x.end[k]))
                        .collect()),
                ));
            }
        }
    }
    let queue_ms = Stage::ALL
        .windows(2)
        .map(|w| {
            let (a, b) = (w[0] as usize, w[1] as usize);
            (
                format!("{} -> {}", w[0].name(), w[1].name()),
                pct(f.iter().filter_map(|x| d(x.end[a], x.start[b])).collect()),
            )
        })
        .collect();
    let e2e = pct(f
        .iter()
        .filter_map(|x| d(x.capture, x.end[Stage::Pnp as usize]))
        .collect());
    let first = first_capture(f);
    let last = f
        .iter()
        .map(|x| x.end[Stage::Pnp as usize])
        .max()
        .unwrap_or(0);
    let throughput_hz = if last > first && f.len() > 1 {
        (f.len() - 1) as f64 / ((last - first) as f64 / 1e9)
    } else {
        0.0
    };
    let seen: std::collections::BTreeSet<u64> = f.iter().map(|x| x.sequence).collect();
    let dropped = (1..=expected).filter(|s| !seen.contains(s)).count() as u64;
    Profile {
        frames: f.len(),
        expected,
        dropped,
        throughput_hz,
        end_to_end_ms: e2e,
        stage_ms,
        queue_ms,
        mavlink: dir.and_then(mavlink_profile),
    }
}

/// A readable table of a profile.
pub fn format_profile(p: &Profile) -> String {
    let row = |name: &str, q: &Option<Percentiles>| match q {
        Some(q) => format!(
            "  {name:<28} {:>9.2} {:>9.2} {:>9.2} {:>9.2}\n",
            q.p50, q.p90, q.p99, q.max
        ),
        None => format!("  {name:<28} {:>9} {:>9} {:>9} {:>9}\n", "-", "-", "-", "-"),
    };
    let mut s = format!(
        "frames {} of {} ({} dropped), throughput {:.2} Hz\n  {:<28} {:>9} {:>9} {:>9} {:>9}\n",
        p.frames, p.expected, p.dropped, p.throughput_hz, "ms", "p50", "p90", "p99", "max"
    );
    for (n, q) in &p.stage_ms {
        s.push_str(&row(n, q));
    }
    for (n, q) in &p.queue_ms {
        s.push_str(&row(&format!("queue {n}"), q));
    }
    s.push_str(&row("end to end (capture->pnp)", &p.end_to_end_ms));
    if let Some(m) = &p.mavlink {
        s.push_str(&row("mavlink (fix->message)", &m.bridge_ms));
        s.push_str(&row("capture->mavlink message", &m.capture_to_message_ms));
        s.push_str(&format!(
            "  mavlink: {} frames fused, {} messages at {:.1} Hz, longest gap {:.0} ms\n",
            m.frames, m.messages, m.rate_hz, m.max_gap_ms
        ));
    }
    s
}

/// How many replicas of stage `s` handled frames.
fn tracks_of(f: &[Frame], s: Stage) -> usize {
    f.iter()
        .filter(|x| x.start[s as usize] != 0)
        .map(|x| x.replicas.replica(s))
        .collect::<std::collections::BTreeSet<_>>()
        .len()
}

/// Writes a Chrome/Perfetto trace (`chrome://tracing`, ui.perfetto.dev) with one track per stage.
pub fn write_trace(timings: &Path, out: &Path) -> Result<(), StageError> {
    let f = read(timings)?;
    let t0 = first_capture(&f);
    let mut ev = Vec::new();
    // One track per process: stage x replica.
    let mut tracks = std::collections::BTreeSet::new();
    for x in &f {
        for s in Stage::ALL {
            let (a, b) = (x.start[s as usize], x.end[s as usize]);
            if a != 0 && b >= a && a >= t0 {
                let r = x.replicas.replica(s);
                let tid = geoloc_ipc_types::heartbeat_id(s, r);
                tracks.insert((tid, s as usize, r));
                ev.push(serde_json::json!({
                    "name": format!("frame {}", x.sequence), "ph": "X", "pid": 1, "tid": tid,
                    "ts": (a - t0) as f64 / 1e3, "dur": ((b - a) as f64 / 1e3).max(0.001),
                }));
            }
        }
    }
    for (tid, k, r) in tracks {
        let s = Stage::ALL[k];
        let name = if tracks_of(&f, s) > 1 {
            format!("{}#{r}", s.name())
        } else {
            s.name().to_string()
        };
        ev.push(serde_json::json!({"name": "thread_name", "ph": "M", "pid": 1, "tid": tid, "args": {"name": name}}));
    }
    let text = serde_json::json!({"traceEvents": ev, "displayTimeUnit": "ms"}).to_string();
    std::fs::write(out, text).map_err(|e| StageError::Io(format!("{}: {e}", out.display())))
}

/// The report's latency part of a pipeline run (`core::report`): the stages' percentiles and capture
/// to pose, and each frame's stage spans from the first capture, from `timings.csv`.
pub fn report_extras(
    timings: &Path,
    title: &str,
) -> Result<geoloc_core::report::ReportExtras, StageError> {
    let f = read(timings)?;
    let p = profile_of(&f, timings.parent());
    let mut stages: Vec<geoloc_core::report::StageLatency> = p
        .stage_ms
        .iter()
        .chain(std::iter::once(&(
            "capture to pose".to_string(),
            p.end_to_end_ms,
        )))
        .filter_map(|(name, q)| {
            let q = q.as_ref()?;
            Some(geoloc_core::report::StageLatency {
                stage: name.clone(),
                p50_ms: q.p50,
                p90_ms: q.p90,
                p99_ms: q.p99,
                max_ms: q.max,
            })
        })
        .collect();
    stages.retain(|s| !s.stage.starts_with(' '));
    let t0 = first_capture(&f);
    let ms = |ns: u64| ns.saturating_sub(t0) as f64 / 1e6;
    let timeline = f
        .iter()
        .map(|x| geoloc_core::report::FrameSpans {
            frame: x.sequence as usize,
            spans: Stage::ALL
                .iter()
                .filter(|s| {
                    x.start[**s as usize] != 0 && x.end[**s as usize] >= x.start[**s as usize]
                })
                .map(|s| {
                    let k = *s as usize;
                    (
                        s.name().to_string(),
                        ms(x.start[k]),
                        ms(x.end[k]) - ms(x.start[k]),
                    )
                })
                .collect(),
        })
        .collect();
    Ok(geoloc_core::report::ReportExtras {
        title: title.to_string(),
        stages,
        timeline,
        notes: vec![format!(
            "{} frames of {}, {} dropped, {:.2} frames/s",
            p.frames, p.expected, p.dropped, p.throughput_hz
        )],
    })
}
