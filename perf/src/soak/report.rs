//! The soak's verdict: restart times, frames lost, mixed-up poses, growth, orphans and leftovers
//! judged against the bounds, written to `soak.json` and `soak.md`.

use std::collections::{BTreeMap, HashMap};
use std::path::Path;

use anyhow::Result;
use geoloc_core::geodesy::{EnuFrame, Geodetic};
use geoloc_ipc_types::PoseMsg;

use super::measure::{first_through, missing_frames, stage_growth, MemSample, Seen, StageGrowth};
use super::*;

/// The shortest window of a process's samples after its warm-up that is judged (s).
const MIN_WINDOW_S: f64 = 10.0;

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
        // One pose per (launch, sequence), with when it arrived.
        let mut arrived: BTreeMap<(u32, u64), u64> = BTreeMap::new();
        let mut poses: BTreeMap<(u32, u64), PoseMsg> = BTreeMap::new();
        for g in &got {
            poses
                .entry((g.epoch, g.msg.header.sequence))
                .or_insert(g.msg);
            arrived
                .entry((g.epoch, g.msg.header.sequence))
                .or_insert(g.recv_ns);
        }
        let seen: Vec<Seen> = poses
            .iter()
            .map(|(&(epoch, seq), m)| Seen {
                epoch,
                seq,
                capture_ns: m.header.capture_ns,
                recv_ns: arrived.get(&(epoch, seq)).copied().unwrap_or(0),
            })
            .collect();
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
        // Frames lost: frames the camera made (its clock, and the sequence numbers within a
        // launch) without a pose, from the first pose to the last, across restarts and relaunches
        // (measure.rs), attributed to the fault before their (interpolated) capture time.
        let missing = missing_frames(&seen, self.args.rate_hz);
        let fault_of: Vec<Option<usize>> = missing
            .iter()
            .map(|&c| faults.iter().rposition(|f| f.t_ns <= c))
            .collect();
        let mut lost_by_fault = vec![0usize; faults.len()];
        let mut lost_before_faults = 0usize;
        for f in &fault_of {
            match f {
                Some(k) => lost_by_fault[*k] += 1,
                None => lost_before_faults += 1,
            }
        }
        let frames_made = seen.len() + missing.len();
        // Every frame the camera made, in capture order: a pose (when it arrived, accepted or
        // not) or a frame lost (with the fault it is counted against), for a look at the losses.
        let mut frames: Vec<(u64, String)> = poses
            .iter()
            .map(|(&(epoch, seq), m)| {
                let recv = arrived.get(&(epoch, seq)).copied().unwrap_or(0);
                (
                    m.header.capture_ns,
                    format!(
                        "{:.3},pose,{epoch},{seq},{:.3},{}",
                        secs(m.header.capture_ns, self.t0_ns),
                        secs(recv, self.t0_ns),
                        m.ok
                    ),
                )
            })
            .collect();
        for (&c, f) in missing.iter().zip(&fault_of) {
            let fault = f
                .map(|k| format!("{} {}", k + 1, faults[k].kind))
                .unwrap_or_default();
            frames.push((c, format!("{:.3},lost,,,,{fault}", secs(c, self.t0_ns))));
        }
        frames.sort_by_key(|f| f.0);
        let mut csv = String::from("capture_s,what,launch,seq,arrived_s,ok_or_fault\n");
        for (_, l) in &frames {
            csv.push_str(l);
            csv.push('\n');
        }
        std::fs::write(work.join("frames.csv"), csv)?;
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
        // Growth per stage, joined over its processes (each restart is one), after a warm-up
        // after each start (measure.rs). Judged on private memory (RssAnon): mapped database pages
        // (RssFile) and iceoryx2 segments (RssShmem) are bounded by the files' sizes.
        let procs = self.procs.lock().map(|p| {
            p.iter()
                .map(|(pid, pr)| (*pid, pr.name.clone(), pr.samples.clone()))
                .collect::<Vec<_>>()
        });
        let procs = procs.unwrap_or_default();
        let mut by_stage: BTreeMap<String, Vec<Vec<MemSample>>> = BTreeMap::new();
        for (_, name, s) in &procs {
            by_stage.entry(name.clone()).or_default().push(
                s.iter()
                    .map(|x| MemSample {
                        t_ns: x.t_ns,
                        anon_kb: x.anon_kb,
                        fds: x.fds,
                    })
                    .collect(),
            );
        }
        let growth: BTreeMap<String, StageGrowth> = by_stage
            .iter()
            .map(|(k, v)| (k.clone(), stage_growth(v, self.args.warmup_s, MIN_WINDOW_S)))
            .collect();
        let judged = |g: &StageGrowth| g.minutes_judged >= self.args.min_judged_minutes;
        let stage_minutes_judged: f64 = growth
            .values()
            .filter(|g| judged(g))
            .map(|g| g.minutes_judged)
            .sum();
        let stages_not_judged: Vec<String> = growth
            .iter()
            .filter(|(_, g)| !judged(g))
            .map(|(k, g)| format!("{k}: {:.1} min after warm-up", g.minutes_judged))
            .collect();
        let growth_over: Vec<String> = growth
            .iter()
            .filter(|(_, g)| {
                (judged(g) && g.kb_per_min > self.args.max_growth_kb_per_min) || g.fds > 2
            })
            .map(|(k, g)| {
                format!(
                    "{k}: private memory {:+.0} KB/min after warm-up over {:.1} min of {} processes, descriptors {:+}",
                    g.kb_per_min, g.minutes_judged, g.processes_judged, g.fds
                )
            })
            .collect();
        // Every sample, for a look at what the verdict rests on.
        let mut csv = String::from("stage,pid,t_s,rss_kb,anon_kb,file_kb,shmem_kb,fds\n");
        for (pid, name, s) in &procs {
            for x in s {
                csv.push_str(&format!(
                    "{name},{pid},{:.1},{},{},{},{},{}\n",
                    secs(x.t_ns, self.t0_ns),
                    x.rss_kb,
                    x.anon_kb,
                    x.file_kb,
                    x.shmem_kb,
                    x.fds
                ));
            }
        }
        std::fs::write(work.join("memory.csv"), csv)?;
        let accepted_share_of_frames_made = ok as f64 / frames_made.max(1) as f64;
        // Restarts as the soak sees them: from a death it caused to the first pose of a frame
        // captured after it (such a frame passed through the new process), less one frame period
        // and the pipeline's median latency; judged where no other fault comes first.
        let latencies: Vec<f64> = seen
            .iter()
            .filter(|x| x.recv_ns > 0)
            .map(|x| x.recv_ns.saturating_sub(x.capture_ns) as f64 / 1e6)
            .collect();
        let latency_p50_ms = percentile(&latencies, 50.0).unwrap_or(0.0);
        let period_ms = 1000.0 / self.args.rate_hz;
        let mut restart_seen_ms: Vec<f64> = Vec::new();
        let mut restart_seen: Vec<String> = Vec::new();
        for (k, f) in faults.iter().enumerate() {
            let designed_ms = match f.kind.as_str() {
                "kill-stage" => 0.0,
                "error-exit" => outage_s(f) * 1e3,
                _ => continue,
            };
            let Some(r) = first_through(&seen, f.t_ns) else {
                continue;
            };
            if faults.get(k + 1).is_some_and(|g| g.t_ns <= r) {
                continue;
            }
            let ms = (r - f.t_ns) as f64 / 1e6 - designed_ms - period_ms - latency_p50_ms;
            restart_seen_ms.push(ms);
            restart_seen.push(format!(
                "{} {} at {:.1} s: {ms:.0} ms",
                f.kind, f.target, f.t_s
            ));
        }
        // A 99th percentile needs about 100 samples to mean one; below that the largest is judged.
        let restart_judged_ms = if restart_seen_ms.len() >= 100 {
            percentile(&restart_seen_ms, 99.0)
        } else {
            percentile(&restart_seen_ms, 100.0)
        };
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
        let restart_over = restart_judged_ms.is_some_and(|v| v > self.args.max_restart_ms);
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
            "frames_made": frames_made,
            "frames_lost": missing.len(),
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
            "growth_per_stage": growth.iter().map(|(k, g)| (k.clone(), serde_json::json!(g))).collect::<serde_json::Map<_, _>>(),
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
            "max_restart_ms": self.args.max_restart_ms,
            "restart_seen_ms_p99": (restart_seen_ms.len() >= 100).then(|| percentile(&restart_seen_ms, 99.0)).flatten(),
            "restart_seen_ms_max": percentile(&restart_seen_ms, 100.0),
            "restart_seen_ms_judged": restart_judged_ms,
            "restarts_seen": restart_seen,
            "latency_ms_p50": latency_p50_ms,
            "restart_over_bound": restart_over,
            "max_growth_kb_per_min": self.args.max_growth_kb_per_min,
            "growth_over_bound": growth_over,
            "stage_minutes_judged": stage_minutes_judged,
            "stages_not_judged": stages_not_judged,
            "accepted_share_of_frames_made": accepted_share_of_frames_made,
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
        md.push_str("\n| stage | private memory per min (pooled) | minutes judged | processes judged / seen | descriptors |\n|---|---|---|---|---|\n");
        for (k, g) in &growth {
            md.push_str(&format!(
                "| {k} | {:+.1} KB | {:.1}{} | {} / {} | {:+} |\n",
                g.kb_per_min,
                g.minutes_judged,
                if judged(g) { "" } else { " (not judged)" },
                g.processes_judged,
                g.processes,
                g.fds
            ));
        }
        md.push_str(&format!("\n{json:#}\n"));
        std::fs::write(work.join("soak.md"), md)?;
        println!("{json:#}");
        Ok(!broken)
    }
}
