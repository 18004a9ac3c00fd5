//! The soak's verdict: restart times, frames lost, mixed-up poses, growth, orphans and leftovers
//! judged against the bounds, written to `soak.json` and `soak.md`.

use std::collections::{BTreeMap, HashMap};
use std::path::Path;

use anyhow::Result;
use geoloc_core::geodesy::{EnuFrame, Geodetic};
use geoloc_ipc_types::PoseMsg;

use super::*;

/// The `p`-th percentile (`p` in 0..=100).
pub(super) fn percentile(v: &[f64], p: f64) -> Option<f64> {
    geoloc_core::stats::percentile(v, p / 100.0)
}

impl Soak {
    #[allow(clippy::too_many_arguments)]
    pub(super) fn report(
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
        let hang_lines: Vec<&LogLine> = log
            .iter()
            .filter(|l| l.text.contains(" hung (no heartbeat"))
            .collect();
        let hangs_detected = hang_lines.len();
        // Hangs checked: a stage stopped beyond its hang timeout must be found hung (a line naming
        // it) within its timeout + HANG_SLACK_S, judged where no other fault falls in that window
        // (another fault may restart the stage or the launcher first); and no hang is found that a
        // hang fault does not explain (a 5 s camera stall, a 1 s pause, a stopped launcher).
        let window = |f: &Fault| (outage_s(f) + HANG_SLACK_S) * 1e9;
        let (mut hangs_judged, mut hangs_missed) = (0usize, Vec::new());
        for (k, f) in faults
            .iter()
            .enumerate()
            .filter(|(_, f)| f.kind == "hang-stage")
        {
            let until = f.t_ns + window(f) as u64;
            let crowded = faults
                .iter()
                .enumerate()
                .any(|(j, g)| j != k && g.t_ns >= f.t_ns && g.t_ns <= until);
            if crowded {
                continue;
            }
            hangs_judged += 1;
            let stage = f.target.trim_start_matches("geoloc-");
            let found = hang_lines
                .iter()
                .any(|l| l.t_ns >= f.t_ns && l.t_ns <= until && l.text.contains(stage));
            if !found {
                hangs_missed.push(format!(
                    "{} stopped at {:.1} s: not found hung within {:.0} s",
                    f.target,
                    secs(f.t_ns, self.t0_ns),
                    window(f) / 1e9
                ));
            }
        }
        let hangs_unexplained: Vec<String> = hang_lines
            .iter()
            .filter(|l| {
                !faults.iter().any(|f| {
                    f.kind == "hang-stage"
                        && l.t_ns >= f.t_ns
                        && l.t_ns <= f.t_ns + (window(f) + HANG_STOP_S * 1e9) as u64
                })
            })
            .map(|l| format!("{:.1} s: {}", secs(l.t_ns, self.t0_ns), l.text.trim()))
            .collect();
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
        // Frames the camera made at its rate from the first frame with a pose to the end, against
        // the frames seen in any launch (sequence numbers within a launch, gaps included): what
        // never arrived across restarts and relaunches shows here, not in the per-launch gaps.
        // Reported, not judged (each fault silences the camera for its own outage by design).
        let first_capture_ns = poses.values().map(|m| m.header.capture_ns).min();
        let frames_at_rate = first_capture_ns
            .map(|c| (secs(end_ns, c) * self.args.rate_hz).floor().max(0.0) as usize)
            .unwrap_or(0);
        let frames_never_seen = frames_at_rate.saturating_sub(captured);
        let accepted_share_of_frames_at_rate = ok as f64 / frames_at_rate.max(1) as f64;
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
            || !hangs_missed.is_empty()
            || !hangs_unexplained.is_empty()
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
            "frames_at_rate": frames_at_rate,
            "frames_never_seen": frames_never_seen,
            "accepted_share_of_frames_at_rate": accepted_share_of_frames_at_rate,
            "hangs_judged": hangs_judged,
            "hangs_missed": hangs_missed,
            "hangs_unexplained": hangs_unexplained,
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
