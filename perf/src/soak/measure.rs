//! What the soak measures from outside the pipeline, across restarts and relaunches: the frames the
//! camera made that never got a pose (its frame clock and the sequence numbers), each stage's
//! private memory and descriptors joined over all of its processes, and how long after a death the
//! soak caused the first frame gets through again.

/// A pose the soak's own subscriber received: its launch, sequence number, the capture's stamp and
/// when it arrived (ns, one clock).
#[derive(Clone, Copy, Debug)]
pub(super) struct Seen {
    pub epoch: u32,
    pub seq: u64,
    pub capture_ns: u64,
    pub recv_ns: u64,
}

/// The capture times of the frames the camera made at `rate_hz` that got no pose, from the first
/// pose to the last, across restarts and relaunches. Between two poses next in capture time the
/// frames missing are the larger of the sequence gap (same launch: a capture that skips frames)
/// and the frame-clock gap (round(dt x rate) - 1: a capture that was down makes no frames, a
/// relaunch starts its numbers over); each is placed in time between the two.
pub(super) fn missing_frames(seen: &[Seen], rate_hz: f64) -> Vec<u64> {
    let mut s: Vec<&Seen> = seen.iter().collect();
    s.sort_by_key(|x| (x.capture_ns, x.epoch, x.seq));
    let mut out = Vec::new();
    // Frames the clock counted beyond the sequence in the pair before (same launch): a capture
    // that wakes up behind may send one frame and then number the ones it missed, which the
    // clock gap before that frame has already counted.
    let mut clock_ahead = 0u64;
    for w in s.windows(2) {
        let (a, b) = (w[0], w[1]);
        let dt = b.capture_ns.saturating_sub(a.capture_ns) as f64 / 1e9;
        let by_clock = ((dt * rate_hz).round() as i64 - 1).max(0) as u64;
        let same_launch = a.epoch == b.epoch;
        let by_seq = if same_launch {
            b.seq.saturating_sub(a.seq + 1)
        } else {
            0
        };
        let counted_before = by_seq.saturating_sub(by_clock).min(clock_ahead);
        let n = by_clock.max(by_seq) - counted_before;
        clock_ahead = if same_launch {
            by_clock.saturating_sub(by_seq)
        } else {
            0
        };
        for k in 1..=n {
            out.push(a.capture_ns + (b.capture_ns - a.capture_ns) * k / (n + 1));
        }
    }
    out
}

/// The first pose of a frame captured after `after_ns` (every such frame passed through the
/// processes started after a death at `after_ns`): when it arrived.
pub(super) fn first_through(seen: &[Seen], after_ns: u64) -> Option<u64> {
    seen.iter()
        .filter(|x| x.capture_ns > after_ns)
        .map(|x| x.recv_ns)
        .min()
}

/// One /proc sample of a process: when, private memory (RssAnon, KB), open descriptors.
#[derive(Clone, Copy, Debug)]
pub(super) struct MemSample {
    pub t_ns: u64,
    pub anon_kb: u64,
    pub fds: usize,
}

/// A stage's growth joined over its processes (each restart is a new one).
#[derive(Clone, Copy, Debug, Default, serde::Serialize)]
pub(super) struct StageGrowth {
    /// Sustained private memory growth after each process's warm-up (KB per minute), pooled over
    /// the processes. Each window is cut in quarters and each quarter's floor (its lowest sample)
    /// taken: a leak raises the floor in every quarter, while a passing peak (a burst of large
    /// frames) raises none and the few hundred KB an allocator keeps after one raise one. So a
    /// process's growth is the smallest of its three quarter-to-quarter rises (0 if any fell),
    /// and the stage's is their sum over the sum of the quarters' lengths.
    pub kb_per_min: f64,
    /// Minutes of samples judged (after warm-up, in windows long enough), over all processes.
    pub minutes_judged: f64,
    /// Processes that contributed a window, and processes seen.
    pub processes_judged: usize,
    pub processes: usize,
    /// The largest sustained descriptor growth of one process over its window (3 x its smallest
    /// quarter-to-quarter rise of the floor, as for memory).
    pub fds: i64,
}

/// The growth of one stage from the samples of each of its processes (one `Vec` per process),
/// skipping `warmup_s` after each one's first sample and windows shorter than `min_window_s`.
pub(super) fn stage_growth(
    procs: &[Vec<MemSample>],
    warmup_s: f64,
    min_window_s: f64,
) -> StageGrowth {
    // The smallest quarter-to-quarter rise of the quarters' floors (0 if any fell).
    let rise = |q: &[&[&MemSample]], of: fn(&MemSample) -> i64| -> i64 {
        let floor = |p: &[&MemSample]| p.iter().map(|x| of(x)).min().unwrap_or(0);
        (1..4)
            .map(|k| floor(q[k]) - floor(q[k - 1]))
            .min()
            .unwrap_or(0)
            .max(0)
    };
    let start = |p: &[&MemSample]| p.first().map(|x| x.t_ns).unwrap_or(0) as f64 / 1e9;
    let mut g = StageGrowth {
        processes: procs.len(),
        ..Default::default()
    };
    let (mut kb, mut min) = (0.0, 0.0);
    for s in procs {
        let Some(first) = s.first() else { continue };
        let from = first.t_ns + (warmup_s * 1e9) as u64;
        let w: Vec<&MemSample> = s.iter().filter(|x| x.t_ns >= from).collect();
        let (Some(a), Some(b)) = (w.first(), w.last()) else {
            continue;
        };
        let span_s = b.t_ns.saturating_sub(a.t_ns) as f64 / 1e9;
        if span_s < min_window_s || w.len() < 8 {
            continue;
        }
        let q: Vec<&[&MemSample]> = (0..4)
            .map(|k| &w[k * w.len() / 4..(k + 1) * w.len() / 4])
            .collect();
        kb += rise(&q, |x| x.anon_kb as i64) as f64;
        min += (start(q[3]) - start(q[0])) / 3.0 / 60.0;
        g.minutes_judged += span_s / 60.0;
        g.processes_judged += 1;
        // Descriptors the same way: a peer's restart opens its new segments before the old ones
        // close (+3 for a while), a descriptor leak raises the floor in every quarter.
        g.fds = g.fds.max(3 * rise(&q, |x| x.fds as i64));
    }
    g.kb_per_min = if min > 0.0 { kb / min } else { 0.0 };
    g
}

#[cfg(test)]
mod tests {
    use super::*;

    fn seen(epoch: u32, seq: u64, t_s: f64) -> Seen {
        let ns = (t_s * 1e9) as u64;
        Seen {
            epoch,
            seq,
            capture_ns: ns,
            recv_ns: ns + 300_000_000,
        }
    }

    #[test]
    fn frames_missing_by_the_clock_and_by_the_sequence_across_relaunches() {
        // 2 Hz: frames 1-4, then the capture down for 3 s (resumes at seq 5 on a fresh clock),
        // then a seq gap of 2 in the clock's rhythm, then a relaunch (epoch 1, seq from 1) 2 s on.
        let mut v: Vec<Seen> = (1..=4).map(|k| seen(0, k, 0.5 * k as f64)).collect();
        v.push(seen(0, 5, 5.0)); // 3 s after frame 4 at 2.0 s: 5 frames missing by the clock
        v.push(seen(0, 8, 6.5)); // seq 6, 7 missing (and the clock agrees)
        v.push(seen(1, 1, 8.5)); // relaunch: 3 missing by the clock
        v.push(seen(1, 2, 9.0));
        let m = missing_frames(&v, 2.0);
        assert_eq!(m.len(), 5 + 2 + 3, "{m:?}");
        assert!(m.iter().all(|&t| t > 2_000_000_000 && t < 8_500_000_000));
        // A capture stopped for 5 s sends one frame when it wakes and then numbers the 9 it
        // missed: 9 lost (the clock's), not 18.
        let mut woke: Vec<Seen> = (1..=4).map(|k| seen(0, k, 0.5 * k as f64)).collect();
        woke.push(seen(0, 5, 7.0));
        woke.extend((15..=18).map(|k| seen(0, k, 7.0 + 0.5 * (k - 14) as f64 - 0.499)));
        assert_eq!(missing_frames(&woke, 2.0).len(), 9, "{woke:?}");
        // Numbers skipped later, away from the clock's gap, still count.
        let mut later = woke.clone();
        later.extend((30..=33).map(|k| seen(0, k, 9.5 + 0.5 * (k - 29) as f64)));
        assert_eq!(missing_frames(&later, 2.0).len(), 9 + 11, "{later:?}");
        // Nothing missing in a steady stream, whatever the order of arrival.
        let mut steady: Vec<Seen> = (1..=20).map(|k| seen(0, k, 0.5 * k as f64)).collect();
        steady.reverse();
        assert!(missing_frames(&steady, 2.0).is_empty());
    }

    #[test]
    fn the_first_frame_through_after_a_death_is_one_captured_after_it() {
        let v = vec![seen(0, 1, 1.0), seen(0, 2, 3.0), seen(0, 3, 3.5)];
        // A pose of a frame captured before the death (1.0 s) arrives at 1.3 s: not through.
        assert_eq!(first_through(&v, 2_000_000_000), Some(3_300_000_000));
        assert_eq!(first_through(&v, 4_000_000_000), None);
    }

    fn proc(t0_s: f64, secs: usize, kb_per_min: f64, step_kb: u64) -> Vec<MemSample> {
        (0..=secs / 2)
            .map(|k| {
                let t = 2.0 * k as f64;
                MemSample {
                    t_ns: ((t0_s + t) * 1e9) as u64,
                    // A start-up step in the first 10 s, then the leak's slope.
                    anon_kb: 50_000
                        + if t >= 10.0 { step_kb } else { 0 }
                        + (kb_per_min * t / 60.0) as u64,
                    fds: 12,
                }
            })
            .collect()
    }

    #[test]
    fn growth_is_pooled_over_restarts_after_each_warm_up() {
        // Three short processes of one stage (60, 50, 70 s), each with a 20 MB start-up step that
        // the warm-up skips, leaking 1 MB/min.
        let leak = vec![
            proc(0.0, 60, 1024.0, 20_000),
            proc(70.0, 50, 1024.0, 20_000),
            proc(130.0, 70, 1024.0, 20_000),
        ];
        let g = stage_growth(&leak, 20.0, 20.0);
        assert_eq!(g.processes_judged, 3);
        assert!((g.kb_per_min - 1024.0).abs() < 60.0, "{g:?}");
        assert!(g.minutes_judged > 1.5, "{g:?}");
        let flat = vec![proc(0.0, 60, 0.0, 20_000), proc(70.0, 50, 0.0, 20_000)];
        let g = stage_growth(&flat, 20.0, 20.0);
        assert!(g.kb_per_min.abs() < 1.0, "{g:?}");
        // A passing peak at the end of a window (a burst of large frames) is no growth.
        let mut peak = proc(0.0, 60, 0.0, 20_000);
        for (k, x) in peak.iter_mut().rev().take(5).enumerate() {
            x.anon_kb += 2_000 * (5 - k as u64);
        }
        assert!(stage_growth(&[peak], 20.0, 20.0).kb_per_min.abs() < 1.0);
        // Nor are the few hundred KB an allocator keeps after one (a single step).
        let mut step = proc(0.0, 80, 0.0, 20_000);
        for x in step.iter_mut().filter(|x| x.t_ns > 50_000_000_000) {
            x.anon_kb += 400;
        }
        assert!(stage_growth(&[step], 20.0, 20.0).kb_per_min.abs() < 1.0);
        // Descriptors: a peer's restart (+3 for a while) is no growth, one more in every quarter is.
        let mut peer = proc(0.0, 80, 0.0, 0);
        for x in peer.iter_mut().filter(|x| x.t_ns > 60_000_000_000) {
            x.fds += 3;
        }
        assert_eq!(stage_growth(&[peer], 20.0, 20.0).fds, 0);
        let mut leak_fd = proc(0.0, 80, 0.0, 0);
        for x in leak_fd.iter_mut() {
            x.fds += (x.t_ns / 5_000_000_000) as usize;
        }
        assert!(stage_growth(&[leak_fd], 20.0, 20.0).fds > 2);
        // Windows too short are not judged.
        assert_eq!(
            stage_growth(&[proc(0.0, 30, 0.0, 0)], 20.0, 20.0).processes_judged,
            0
        );
    }
}
