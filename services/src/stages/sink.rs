//! Stage "sink": collects the poses, writes `poses.csv` (the localization issue's format),
//! `timings.csv` (every frame's per-stage stamps) and, on shutdown, `summary.json`, `report.html`, the plots and a
//! Chrome/Perfetto `trace.json`. Frames that never arrived are written as `dropped`.

use std::collections::BTreeMap;
use std::time::Duration;

use geoloc_core::camera::Pose;
use geoloc_core::eval::{write_outputs, Row};
use geoloc_core::geodesy::{EnuFrame, Geodetic};
use geoloc_core::localize::{Fix, StageTimes, Status};
use geoloc_core::queryset::QuerySet;
use geoloc_ipc_types::{PoseMsg, Stage};

use crate::ipc::now_ns;
use crate::profile::write_timings;
use crate::runtime::{Ctx, PoseIn, StageError};

fn ms(h: &geoloc_ipc_types::FrameHeader, s: Stage) -> f64 {
    h.stage_ns(s).map(|n| n as f64 / 1e6).unwrap_or(0.0)
}

/// The evaluation row of a pose message.
fn row(ctx: &Ctx, frame: &EnuFrame, qs: &QuerySet, index: usize, m: Option<&PoseMsg>) -> Row {
    let name = crate::source::frame_name(qs, index);
    let truth_enu = qs.truth.get(&name).map(|t| {
        frame.to_enu(Geodetic {
            lat_deg: t.lat,
            lon_deg: t.lon,
            alt_m: t.alt_m,
        })
    });
    let Some(m) = m else {
        return Row {
            image: name,
            fix: None,
            status: "dropped".into(),
            latency_ms: 0.0,
            truth_enu,
            err_3d_m: None,
            err_2d_m: None,
            truth_rank: None,
        };
    };
    let h = &m.header;
    let status = crate::payload::pose_status(m).to_string();
    let times = StageTimes {
        prepare_ms: ms(h, Stage::Capture),
        local_ms: ms(h, Stage::GlobalEncode),
        global_ms: 0.0,
        retrieve_ms: ms(h, Stage::Retrieve),
        match_ms: ms(h, Stage::LocalMatch),
        pnp_ms: ms(h, Stage::Pnp),
    };
    let latency_ms = h.stage_end_ns[Stage::Pnp as usize].saturating_sub(h.capture_ns) as f64 / 1e6;
    let ok = status == "ok";
    let pose = ok.then_some(Pose {
        position: m.enu,
        heading_deg: m.heading_deg,
        tilt_deg: m.tilt_deg,
        roll_deg: m.roll_deg,
    });
    let fix = Fix {
        // A failed frame (ok is false) never counts as accepted.
        status: match crate::payload::pose_verdict(m) {
            Status::Ok if !ok => Status::Rejected,
            s => s,
        },
        pose,
        geodetic: ok.then_some(Geodetic {
            lat_deg: m.lat_deg,
            lon_deg: m.lon_deg,
            alt_m: m.alt_m,
        }),
        inliers: m.inliers as usize,
        candidate: ok.then_some(m.candidate as usize),
        candidate_pose: (ok && (m.candidate as usize) < ctx.db.len())
            .then(|| ctx.db.pose(m.candidate as usize)),
        sigma_h_m: ok.then_some(m.sigma_h_m),
        sigma_v_m: ok.then_some(m.sigma_v_m),
        times,
        candidates: Vec::new(),
    };
    let (e3, e2) = geoloc_core::eval::position_errors(pose, truth_enu);
    Row {
        image: name,
        fix: Some(fix),
        status,
        latency_ms,
        truth_enu,
        err_3d_m: e3,
        err_2d_m: e2,
        truth_rank: None,
    }
}

/// The sink's append-only files: `sink.state` (every pose, read back by a restarted sink) and
/// `timings.csv` (one row per pose; rewritten in sequence order at shutdown).
struct Records {
    state: Appender,
    timings: Appender,
    /// Poses that could not be written (disk full or failing).
    lost: u64,
}

/// An append-only file that reopens itself after a failure and reports state changes once.
/// A write cut short (disk full) is cut back to the last whole record when the file is reopened:
/// `record` bytes for a binary file, a line for a text file.
struct Appender {
    path: std::path::PathBuf,
    file: Option<std::fs::File>,
    failing: bool,
    record: Option<u64>,
}

/// The length of the whole records at the start of `f` (`len` bytes).
fn whole_records(f: &std::fs::File, len: u64, record: Option<u64>) -> std::io::Result<u64> {
    use std::io::{Read, Seek, SeekFrom};
    if let Some(r) = record {
        return Ok(len - len % r);
    }
    let tail = len.min(4096);
    let mut buf = vec![0u8; tail as usize];
    let mut f = f;
    f.seek(SeekFrom::Start(len - tail))?;
    f.read_exact(&mut buf)?;
    Ok(match buf.iter().rposition(|&b| b == b'\n') {
        Some(p) => len - tail + p as u64 + 1,
        None if tail == len => 0,
        None => len, // a line longer than 4 KiB: not ours, leave it
    })
}

impl Appender {
    fn new(path: &std::path::Path, record: Option<u64>) -> Self {
        Self {
            path: path.to_path_buf(),
            file: None,
            failing: false,
            record,
        }
    }

    /// Appends `bytes` (and `header` first when the file is new or empty).
    fn write(&mut self, header: &[u8], bytes: &[u8]) -> bool {
        use std::io::Write;
        let r = (|| -> std::io::Result<()> {
            if self.file.is_none() {
                let f = std::fs::OpenOptions::new()
                    .create(true)
                    .read(true)
                    .append(true)
                    .open(&self.path)?;
                let len = f.metadata()?.len();
                let keep = whole_records(&f, len, self.record)?;
                if keep < len {
                    f.set_len(keep)?;
                }
                if keep == 0 {
                    (&f).write_all(header)?;
                }
                self.file = Some(f);
            }
            match self.file.as_mut() {
                Some(f) => f.write_all(bytes),
                None => Ok(()),
            }
        })();
        match r {
            Ok(()) => {
                if self.failing {
                    tracing::warn!(stage = "sink", "{} writable again", self.path.display());
                    self.failing = false;
                }
                true
            }
            Err(e) => {
                if !self.failing {
                    tracing::warn!(
                        stage = "sink",
                        "{}: {e} (fixes are still published; records are lost until it is writable)",
                        self.path.display()
                    );
                    self.failing = true;
                }
                // A partial write may have left half a record: start a clean file handle later.
                self.file = None;
                false
            }
        }
    }
}

impl Records {
    fn open(state: &std::path::Path, timings: &std::path::Path) -> Self {
        Self {
            state: Appender::new(state, Some(std::mem::size_of::<PoseMsg>() as u64)),
            timings: Appender::new(timings, None),
            lost: 0,
        }
    }

    fn append(&mut self, m: &PoseMsg) {
        let a = self.state.write(&[], bytemuck::bytes_of(m));
        let b = self.timings.write(
            crate::profile::timings_header().as_bytes(),
            crate::profile::timings_row(m).as_bytes(),
        );
        if !(a && b) {
            self.lost += 1;
        }
    }
}

/// Fixes in sequence order when frames pass different replicas. Frame `s` takes replica
/// `s % replicas` of every stage, so frames of one lane (`s % lanes`, `lanes` the least common
/// multiple of the replica counts) pass the same processes and arrive in order; a missing frame is
/// given up once its lane has delivered a later one (it was dropped or lost with a replica that
/// died), or after `window`. A pose waits only for older frames still in flight; at most `cap` wait.
struct Reorder {
    lanes: u64,
    window: std::time::Duration,
    cap: usize,
    /// Highest sequence published.
    published: u64,
    /// Highest sequence seen per lane.
    seen: Vec<u64>,
    held: BTreeMap<u64, (std::time::Instant, PoseMsg)>,
    /// Poses that came after a later one was already published (published at once).
    late: u64,
}

fn gcd(a: u64, b: u64) -> u64 {
    if b == 0 {
        a
    } else {
        gcd(b, a % b)
    }
}

impl Reorder {
    fn new(cfg: &crate::config::PipelineConfig) -> Self {
        let lanes = [Stage::GlobalEncode, Stage::LocalMatch, Stage::Pnp]
            .iter()
            .map(|&s| cfg.stages.get(s).replicas.max(1) as u64)
            .fold(1, |a, b| a / gcd(a, b) * b);
        Self {
            lanes,
            window: std::time::Duration::from_millis(cfg.pipeline.reorder_ms),
            cap: 4 * lanes as usize,
            published: 0,
            seen: vec![0; lanes as usize],
            held: BTreeMap::new(),
            late: 0,
        }
    }

    /// Takes a pose; returns what may be published now, in order.
    fn push(&mut self, m: PoseMsg, now: std::time::Instant) -> Vec<PoseMsg> {
        let q = m.header.sequence;
        let lane = (q % self.lanes) as usize;
        self.seen[lane] = self.seen[lane].max(q);
        if self.lanes == 1 || self.window.is_zero() {
            self.published = self.published.max(q);
            return vec![m];
        }
        if q <= self.published {
            self.late += 1;
            return vec![m];
        }
        self.held.insert(q, (now, m));
        self.release(now)
    }

    /// What may be published now (also called when nothing arrived, for the window).
    fn release(&mut self, now: std::time::Instant) -> Vec<PoseMsg> {
        let mut out = Vec::new();
        while let Some((&q, &(t, m))) = self.held.iter().next() {
            let settled = (self.published + 1..q).all(|g| self.seen[(g % self.lanes) as usize] > g);
            if settled || now.duration_since(t) >= self.window || self.held.len() > self.cap {
                self.held.remove(&q);
                self.published = q;
                out.push(m);
            } else {
                break;
            }
        }
        out
    }
}

/// Runs the sink until shutdown, then writes the final outputs.
pub fn sink(mut ctx: Ctx) -> Result<(), StageError> {
    let qs = crate::source::source_set(&ctx.cfg)?;
    let sub = PoseIn::open(&ctx.node, &ctx.names.poses, &ctx.attrs)?;
    let listener = crate::ipc::wake_listener(&ctx.node, &ctx.names.poses)?;
    // Every fix is republished on the sink's own service for other programs.
    let fixes = crate::ipc::PoseOut::open(&ctx.node, &ctx.names.fixes, &ctx.attrs)?;
    let out = ctx.out_dir();
    std::fs::create_dir_all(&out).map_err(|e| StageError::Io(e.to_string()))?;
    // Poses survive a restart of the sink: each one is appended to sink.state (removed by the
    // launcher for a fresh run) and read back here.
    let state = out.join("sink.state");
    let mut got: BTreeMap<u64, PoseMsg> = BTreeMap::new();
    if let Ok(b) = std::fs::read(&state) {
        for c in b.chunks_exact(std::mem::size_of::<PoseMsg>()) {
            let m: PoseMsg = bytemuck::pod_read_unaligned(c);
            got.insert(m.header.sequence, m);
        }
    }
    // What the sink writes while it runs goes to disk as it comes; a disk that is full or failing
    // never stops the fixes (they are republished first), it only costs records, which are
    // counted and reported.
    let mut records = Records::open(&state, &out.join("timings.csv"));
    let mut order = Reorder::new(&ctx.cfg);
    while ctx.next_turn(&listener, Duration::from_millis(100))? {
        while let Some(mut m) = sub.receive()? {
            m.header.stage_start_ns[Stage::Sink as usize] = now_ns();
            m.header.stage_end_ns[Stage::Sink as usize] = now_ns();
            if let std::collections::btree_map::Entry::Vacant(v) = got.entry(m.header.sequence) {
                v.insert(m);
                records.append(&m);
                for r in order.push(m, std::time::Instant::now()) {
                    fixes.send(r)?;
                }
            }
        }
        for r in order.release(std::time::Instant::now()) {
            fixes.send(r)?;
        }
    }
    for (_, (_, m)) in std::mem::take(&mut order.held) {
        fixes.send(m)?;
    }
    if order.late > 0 {
        tracing::warn!(
            stage = "sink",
            "{} fixes arrived after a later one had been published (published late)",
            order.late
        );
    }
    if records.lost > 0 {
        tracing::warn!(
            stage = "sink",
            "{} poses could not be recorded on disk (they were published)",
            records.lost
        );
    }
    let frame = EnuFrame::new(ctx.db.manifest.origin);
    let by_index: BTreeMap<usize, &PoseMsg> = got
        .values()
        .map(|m| (m.header.image_index as usize, m))
        .collect();
    // A folder has a known frame count; a stream as many frames as it delivered.
    let n = if qs.images.is_empty() {
        got.values()
            .map(|m| m.header.total_frames.max(m.header.image_index + 1) as usize)
            .max()
            .unwrap_or(0)
    } else {
        qs.images.len()
    };
    let rows: Vec<Row> = (0..n)
        .map(|i| row(&ctx, &frame, &qs, i, by_index.get(&i).copied()))
        .collect();
    write_timings(&out.join("timings.csv"), got.values())?;
    write_outputs(&ctx.db, &qs, &out, &[ctx.cfg.localize.top_n], &[rows])?;
    crate::profile::write_trace(&out.join("timings.csv"), &out.join("trace.json"))?;
    // The report a person opens: the fixes on the map, the frames, the stages' latency.
    let extras = crate::profile::report_extras(
        &out.join("timings.csv"),
        &format!("geoloc pipeline: {}", out.display()),
    )?;
    geoloc_core::report::write_report(
        &out.join("report.html"),
        &ctx.db,
        &geoloc_core::export::read_poses(&out.join("poses.csv"))?,
        &qs.truth,
        &extras,
    )?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::time::{Duration, Instant};

    fn pose(seq: u64) -> PoseMsg {
        let mut m = PoseMsg::default();
        m.header.sequence = seq;
        m
    }

    fn reorder(lanes: u64, window_ms: u64) -> Reorder {
        Reorder {
            lanes,
            window: Duration::from_millis(window_ms),
            cap: 4 * lanes as usize,
            published: 0,
            seen: vec![0; lanes as usize],
            held: BTreeMap::new(),
            late: 0,
        }
    }

    fn seqs(v: Vec<PoseMsg>) -> Vec<u64> {
        v.iter().map(|m| m.header.sequence).collect()
    }

    #[test]
    fn fixes_of_two_replicas_come_out_in_order() {
        let t = Instant::now();
        let mut r = reorder(2, 10_000);
        assert_eq!(seqs(r.push(pose(2), t)), Vec::<u64>::new(), "waits for 1");
        assert_eq!(seqs(r.push(pose(1), t)), vec![1, 2]);
        assert_eq!(seqs(r.push(pose(4), t)), Vec::<u64>::new());
        // Frame 3 (lane 1) was dropped: lane 1 delivering 5 settles it.
        assert_eq!(seqs(r.push(pose(5), t)), vec![4, 5]);
        // A frame lost for good is given up after the window.
        let mut r = reorder(2, 100);
        assert_eq!(seqs(r.push(pose(2), t)), Vec::<u64>::new());
        assert_eq!(
            seqs(r.release(t + Duration::from_millis(50))),
            Vec::<u64>::new()
        );
        assert_eq!(seqs(r.release(t + Duration::from_millis(150))), vec![2]);
        // ... and if it turns up later it is published at once, counted as late.
        assert_eq!(seqs(r.push(pose(1), t)), vec![1]);
        assert_eq!(r.late, 1);
        // One process per stage: nothing waits.
        let mut r = reorder(1, 1000);
        assert_eq!(seqs(r.push(pose(3), t)), vec![3]);
        // Bounded: never more than `cap` waiting.
        let mut r = reorder(2, 10_000);
        for q in (2..40).step_by(2) {
            r.push(pose(q), t);
            assert!(r.held.len() <= r.cap);
        }
    }
}
