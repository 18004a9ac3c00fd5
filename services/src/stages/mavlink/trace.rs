//! What the bridge records (part of the mavlink stage): `filtered.csv` rows, `mavlink.csv` per-frame
//! latencies, the raw-vs-filtered evaluation against the source's truth, and the summary.

use std::io::Write;
use std::sync::atomic::Ordering;

use geoloc_core::filter::{FixFilter, State};
use geoloc_core::geodesy::{EnuFrame, Geodetic};

use crate::runtime::StageError;

use super::link::Link;

/// Counters of the checks before the filter.
#[derive(Debug, Default, Clone, Copy, serde::Serialize)]
pub(super) struct CheckStats {
    pub(super) fixes: u64,
    pub(super) not_ok: u64,
    pub(super) attitude_refused: u64,
    pub(super) attitude_checked: u64,
    pub(super) baro_refused: u64,
    pub(super) baro_checked: u64,
}

/// An I/O failure of the bridge as the stage reports it.
pub(super) fn io(e: impl std::fmt::Display) -> StageError {
    StageError::Io(e.to_string())
}

/// The header of `filtered.csv`. `kind` = `fix` (a fix and the filter's state at its capture time)
/// or `out` (a message sent: the state at its time, `sequence` = the newest frame fused into it);
/// `cov_scale`: the factor on the covariances the message carries (local-frame messages: see
/// `messages::MessageContext::cov_scale`; 1 elsewhere).
pub const FILTERED_HEADER: &str = "kind,sequence,image_index,t_ns,outcome,d2,raw_e,raw_n,raw_u,raw_sigma_h,e,n,u,ve,vn,vu,sigma_h,sigma_v,lat,lon,alt,message_time_us,cov_scale";

/// Per-frame latency record for `mavlink.csv`.
#[derive(Debug, Clone, Copy)]
pub(super) struct Trace {
    pub(super) sequence: u64,
    pub(super) image_index: u32,
    pub(super) capture_ns: u64,
    pub(super) received_ns: u64,
    pub(super) first_out_ns: u64,
}

#[allow(clippy::too_many_arguments)]
pub(super) fn write_row(
    w: &mut impl Write,
    frame: &EnuFrame,
    kind: &str,
    seq: u64,
    image_index: u32,
    t_ns: u64,
    outcome: &str,
    d2: f64,
    raw: Option<([f64; 3], f64)>,
    s: Option<&State>,
    msg_time_us: u64,
    cov_scale: f64,
) -> Result<(), StageError> {
    let f = |v: f64| {
        if v.is_finite() {
            format!("{v:.3}")
        } else {
            String::new()
        }
    };
    let (re, rn, ru, rs) = raw
        .map(|(p, sh)| (f(p[0]), f(p[1]), f(p[2]), f(sh)))
        .unwrap_or_default();
    let state = s
        .map(|s| {
            let g = frame.to_geodetic(s.position());
            let [e, n, u] = s.position();
            let [ve, vn, vu] = s.velocity();
            format!(
                "{},{},{},{},{},{},{},{},{:.8},{:.8},{:.3}",
                f(e),
                f(n),
                f(u),
                f(ve),
                f(vn),
                f(vu),
                f(s.sigma_h_m()),
                f(s.sigma_v_m()),
                g.lat_deg,
                g.lon_deg,
                g.alt_m
            )
        })
        .unwrap_or_else(|| ",,,,,,,,,,".into());
    writeln!(
        w,
        "{kind},{seq},{image_index},{t_ns},{outcome},{},{re},{rn},{ru},{rs},{state},{msg_time_us},{}",
        f(d2),
        f(cov_scale)
    )
    .map_err(io)
}

/// `mavlink.csv`, written as frames are carried (appended to after a restart).
pub(super) struct TraceFile(std::io::BufWriter<std::fs::File>);

/// Opens one of the stage's CSV files for appending (a restarted stage goes on where it was; the
/// launcher removes them for a fresh run), writing `header` when the file is new.
pub(super) fn append_csv(
    path: &std::path::Path,
    header: &str,
) -> Result<std::io::BufWriter<std::fs::File>, StageError> {
    let fresh = !path.exists();
    let f = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(path)
        .map_err(|e| StageError::Io(format!("{}: {e}", path.display())))?;
    let mut w = std::io::BufWriter::new(f);
    if fresh {
        writeln!(w, "{header}").map_err(io)?;
    }
    Ok(w)
}

impl TraceFile {
    pub(super) fn open(path: &std::path::Path) -> Result<Self, StageError> {
        append_csv(
            path,
            "sequence,image_index,capture_ns,fix_received_ns,first_message_ns",
        )
        .map(Self)
    }

    pub(super) fn write(&mut self, t: &Trace) -> Result<(), StageError> {
        writeln!(
            self.0,
            "{},{},{},{},{}",
            t.sequence, t.image_index, t.capture_ns, t.received_ns, t.first_out_ns
        )
        .map_err(io)
    }

    pub(super) fn flush(&mut self) -> Result<(), StageError> {
        self.0.flush().map_err(io)
    }
}

/// Running raw vs filtered errors against the source's truth (when it has one).
pub(super) struct Evaluation {
    pub(super) qs: Option<geoloc_core::queryset::QuerySet>,
    pub(super) n: usize,
    pub(super) raw_sq: f64,
    pub(super) filt_sq: f64,
    pub(super) sigma_sq: f64,
    pub(super) ratio_sum: f64,
    pub(super) raw_far: usize,
    pub(super) fused_far: usize,
    pub(super) filt_far: usize,
}

impl Evaluation {
    pub(super) fn new(qs: Option<geoloc_core::queryset::QuerySet>) -> Self {
        Self {
            qs,
            n: 0,
            raw_sq: 0.0,
            filt_sq: 0.0,
            sigma_sq: 0.0,
            ratio_sum: 0.0,
            raw_far: 0,
            fused_far: 0,
            filt_far: 0,
        }
    }

    /// One fix: its raw position and the filter's state at its capture time.
    pub(super) fn add(
        &mut self,
        frame: &EnuFrame,
        index: u32,
        raw: [f64; 3],
        s: &State,
        accepted: bool,
    ) {
        let truth = self.qs.as_ref().and_then(|qs| {
            let name = qs
                .images
                .get(index as usize)?
                .file_name()?
                .to_string_lossy()
                .to_string();
            qs.truth.get(&name).copied()
        });
        let Some(t) = truth else {
            return;
        };
        let te = frame.to_enu(Geodetic {
            lat_deg: t.lat,
            lon_deg: t.lon,
            alt_m: t.alt_m,
        });
        let e = |p: [f64; 3]| ((p[0] - te[0]).powi(2) + (p[1] - te[1]).powi(2)).sqrt();
        let (er, ef, sh) = (e(raw), e(s.position()), s.sigma_h_m());
        self.n += 1;
        self.raw_sq += er * er;
        self.filt_sq += ef * ef;
        self.sigma_sq += sh * sh;
        if sh > 0.0 {
            self.ratio_sum += ef / sh;
        }
        self.raw_far += usize::from(er > 10.0);
        self.fused_far += usize::from(er > 10.0 && accepted);
        self.filt_far += usize::from(ef > 10.0);
    }

    pub(super) fn rms(&self, sum_sq: f64) -> Option<f64> {
        (self.n > 0).then(|| (sum_sq / self.n as f64).sqrt())
    }
}

/// Messages sent: count, first and last time, longest gap.
#[derive(Debug, Default)]
pub(super) struct OutputStats {
    pub(super) count: usize,
    pub(super) first_ns: u64,
    pub(super) last_ns: u64,
    pub(super) max_gap_ms: f64,
    /// Ticks at which nothing was claimed (the filter's uncertainty above `max_sigma_h_m`, e.g.
    /// while a conflicting fix is unresolved), and how many stretches of them.
    pub(super) withheld_ticks: u64,
    pub(super) withheld_stretches: u64,
    withholding: bool,
}

impl OutputStats {
    /// A tick with nothing to claim.
    pub(super) fn withhold(&mut self) {
        self.withheld_ticks += 1;
        if !self.withholding {
            self.withheld_stretches += 1;
            self.withholding = true;
        }
    }

    pub(super) fn add(&mut self, t: u64) {
        self.withholding = false;
        if self.count == 0 {
            self.first_ns = t;
        } else {
            self.max_gap_ms = self
                .max_gap_ms
                .max(t.saturating_sub(self.last_ns) as f64 / 1e6);
        }
        self.last_ns = t;
        self.count += 1;
    }
}

/// Raw vs filtered errors against truth, the filter's consistency and the counters.
#[derive(Debug, serde::Serialize)]
pub(super) struct Summary {
    pub(super) fixes_received: u64,
    pub(super) fixes_not_ok: u64,
    pub(super) attitude_checked: u64,
    pub(super) attitude_refused: u64,
    pub(super) baro_checked: u64,
    pub(super) baro_refused: u64,
    pub(super) fused: u64,
    pub(super) gated: u64,
    pub(super) too_late: u64,
    pub(super) invalid: u64,
    pub(super) resets: u64,
    pub(super) manoeuvres: u64,
    pub(super) out_of_order: u64,
    pub(super) messages_sent: u64,
    pub(super) send_errors: u64,
    /// Messages dropped before the wire: the outbox was full or they went stale on a stalled link.
    pub(super) not_sent: u64,
    pub(super) messages_received: u64,
    pub(super) bad_frames: u64,
    pub(super) connects: u64,
    pub(super) link_errors: u64,
    pub(super) last_link_error: String,
    pub(super) outputs: usize,
    pub(super) output_rate_hz: Option<f64>,
    pub(super) max_output_gap_ms: f64,
    pub(super) evaluated_fixes: usize,
    pub(super) raw_rmse_h_m: Option<f64>,
    pub(super) filtered_rmse_h_m: Option<f64>,
    /// Fixes more than 10 m off (horizontally), those of them the filter fused, and filtered
    /// states more than 10 m off at the fixes' capture times.
    pub(super) raw_over_10m: usize,
    pub(super) fused_over_10m: usize,
    pub(super) filtered_over_10m: usize,
    /// Mean of (horizontal error / claimed 1-sigma horizontal) of the filtered state at the
    /// fixes' capture times (0.89 for an honest Gaussian claim).
    pub(super) filtered_error_over_sigma: Option<f64>,
    /// The GNSS check (spoofing and jamming alarms).
    pub(super) gnss: GnssSummary,
    /// GPS emulation: bytes the port took, and ticks dropped because it was behind.
    pub(super) gnss_bytes_written: Option<u64>,
    pub(super) gnss_not_sent: Option<u64>,
    /// Output ticks with nothing claimed, and their stretches (`OutputStats`).
    pub(super) withheld_ticks: u64,
    pub(super) withheld_stretches: u64,
    /// The localiser's condition at shutdown (`health.rs`) and what it said.
    pub(super) health: super::health::Condition,
    pub(super) statustexts_sent: u64,
    pub(super) statustexts_dropped: u64,
    pub(super) fix_losses: u64,
    pub(super) relocalisations: u64,
    /// RMS horizontal error / RMS claimed 1-sigma (radial) of the filtered state at the fixes'
    /// capture times: 1 when the claimed accuracy is honest, < 1 when it is conservative.
    pub(super) accuracy_ratio: Option<f64>,
}

pub(super) fn summarize(
    filter: &FixFilter,
    checks: &CheckStats,
    link: &Link,
    eval: &Evaluation,
    outputs: &OutputStats,
    health: &super::health::Health,
) -> Summary {
    let (shared_msgs, bad, connects, errors, last) = link
        .shared
        .lock()
        .map(|s| {
            (
                s.msg.messages,
                s.msg.bad_frames,
                s.connects,
                s.link_errors,
                s.last_error.clone(),
            )
        })
        .unwrap_or_default();
    let span = outputs.last_ns.saturating_sub(outputs.first_ns) as f64 * 1e-9;
    let rate = (outputs.count > 1 && span > 0.0).then(|| (outputs.count - 1) as f64 / span);
    Summary {
        fixes_received: checks.fixes,
        fixes_not_ok: checks.not_ok,
        attitude_checked: checks.attitude_checked,
        attitude_refused: checks.attitude_refused,
        baro_checked: checks.baro_checked,
        baro_refused: checks.baro_refused,
        fused: filter.stats.fused,
        gated: filter.stats.gated,
        too_late: filter.stats.too_late,
        invalid: filter.stats.invalid,
        resets: filter.stats.resets,
        manoeuvres: filter.stats.manoeuvres,
        out_of_order: filter.stats.out_of_order,
        messages_sent: link.sent.load(Ordering::Relaxed),
        send_errors: link.send_errors.load(Ordering::Relaxed),
        not_sent: link.not_sent.load(Ordering::Relaxed),
        messages_received: shared_msgs,
        bad_frames: bad,
        connects,
        link_errors: errors,
        last_link_error: last,
        outputs: outputs.count,
        output_rate_hz: rate,
        max_output_gap_ms: outputs.max_gap_ms,
        evaluated_fixes: eval.n,
        raw_rmse_h_m: eval.rms(eval.raw_sq),
        filtered_rmse_h_m: eval.rms(eval.filt_sq),
        raw_over_10m: eval.raw_far,
        fused_over_10m: eval.fused_far,
        filtered_over_10m: eval.filt_far,
        accuracy_ratio: eval
            .rms(eval.filt_sq)
            .zip(eval.rms(eval.sigma_sq))
            .map(|(e, s)| e / s),
        filtered_error_over_sigma: (eval.n > 0).then(|| eval.ratio_sum / eval.n as f64),
        gnss: GnssSummary::default(),
        gnss_bytes_written: None,
        gnss_not_sent: None,
        withheld_ticks: outputs.withheld_ticks,
        withheld_stretches: outputs.withheld_stretches,
        health: health.condition(),
        statustexts_sent: health.texts_sent,
        statustexts_dropped: health.texts_dropped,
        fix_losses: health.losses,
        relocalisations: health.relocalisations,
    }
}

/// The GNSS check's counters (`spoofing.rs`).
#[derive(Debug, Default, serde::Serialize)]
pub(super) struct GnssSummary {
    pub(super) samples: u64,
    pub(super) compared: u64,
    pub(super) disagreeing: u64,
    pub(super) alarms: u64,
    pub(super) losses: u64,
    pub(super) first_alarm_ns: Option<u64>,
    pub(super) first_loss_ns: Option<u64>,
    pub(super) state: Option<super::spoofing::GnssState>,
}

impl GnssSummary {
    pub(super) fn of(c: &super::spoofing::GnssCheck) -> Self {
        GnssSummary {
            samples: c.samples,
            compared: c.compared,
            disagreeing: c.disagreeing,
            alarms: c.alarms,
            losses: c.losses,
            first_alarm_ns: c.first_alarm_ns,
            first_loss_ns: c.first_loss_ns,
            state: Some(c.state()),
        }
    }
}

/// `gnss.csv`: each of our accepted fixes compared with the GNSS track (appended to after a restart).
pub(super) struct GnssFile(std::io::BufWriter<std::fs::File>);

/// The columns of `gnss.csv`.
pub const GNSS_HEADER: &str = "t_ns,lat,lon,sigma_h,offset_m,offset_sigma,state";

impl GnssFile {
    pub(super) fn open(path: &std::path::Path) -> Result<Self, StageError> {
        append_csv(path, GNSS_HEADER).map(GnssFile)
    }

    /// A row: the fix's capture time, position and sigma, its offset from the GNSS track.
    pub(super) fn write(
        &mut self,
        frame: &EnuFrame,
        f: &super::spoofing::OurFix,
        c: &super::spoofing::Comparison,
    ) -> Result<(), StageError> {
        let g = frame.to_geodetic(f.enu);
        writeln!(
            self.0,
            "{},{:.8},{:.8},{:.3},{:.3},{:.3},{}",
            f.t_ns,
            g.lat_deg,
            g.lon_deg,
            f.sigma_h_m,
            c.offset_m,
            c.offset_sigma,
            geoloc_ipc_types::GNSS_STATES[c.state as usize]
        )
        .map_err(io)
    }

    pub(super) fn flush(&mut self) -> Result<(), StageError> {
        self.0.flush().map_err(io)
    }
}
