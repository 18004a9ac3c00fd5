//! Stage "mavlink": the bridge to an ArduPilot or PX4 flight controller. It follows the sink's
//! `fixes`, checks each fix against the autopilot's attitude and barometric altitude, fuses it in
//! the filter between fixes (`geoloc_core::filter`) at its capture time, and sends the filtered
//! state at a fixed rate as GPS_INPUT, VISION_POSITION_ESTIMATE, ODOMETRY or
//! GLOBAL_VISION_POSITION_ESTIMATE (rust-mavlink, MAVLink 2), with HEARTBEAT at 1 Hz. It reads
//! ATTITUDE, ALTITUDE, GLOBAL_POSITION_INT and SYSTEM_TIME from the autopilot and republishes them
//! on the `autopilot` service. The link is (re)connected by its own thread: a dropped or hostile
//! link never stops or blocks the stage.
//!
//! Outputs in the pipeline's `out` folder: `filtered.csv` (every fix with the filter's decision and
//! its state at the fix's capture time; every outgoing message with its state and the newest frame
//! in it), `mavlink.csv` (per frame: capture, fix arrival and first message that carries it, for
//! `geoloc profile`) and, on shutdown, `mavlink_summary.json` (counters; raw and filtered errors
//! against the source's truth when it has one).
//!
//! Files: `health.rs` (HEARTBEAT's status and STATUSTEXT), `gnss.rs` (GPS emulation: NMEA and UBX
//! on a serial port), `spoofing.rs` (the autopilot's GNSS against our fixes: spoofing and jamming
//! alarms), `messages.rs` (what is sent), `link.rs` (the connection and its thread), `trace.rs`
//! (what is recorded); this file is the stage's loop. What each autopilot accepts is
//! `services/src/autopilot.rs`, which the config's check reads too.

mod gnss;
mod health;
mod link;
mod messages;
mod spoofing;
mod trace;

use std::collections::VecDeque;
use std::io::Write;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use geoloc_core::filter::{FilterConfig, FixFilter, Measurement};
use geoloc_core::geodesy::EnuFrame;
use geoloc_ipc_types::{AutopilotMsg, PoseMsg};
use mavlink::dialects::common::MavMessage;
use mavlink::MavHeader;

use crate::ipc::FixedIn;
use crate::ipc::{now_ns, FixedOut};
use crate::runtime::{Ctx, StageError};

use crate::autopilot::Output;
use link::*;
use messages::*;
pub use messages::{
    body_attitude, camera_tilt_roll, camera_to_body, fix_axis, fused_message, gps_week_ms,
    origin_message, predicted_axis, MessageContext, ATTITUDE_MAX_AGE_NS,
};
pub use trace::FILTERED_HEADER;
use trace::*;

/// 1-sigma timing error of a GNSS fix dated by its own time through SYSTEM_TIME (the jitter of
/// SYSTEM_TIME's arrival).
const GNSS_DATED_SIGMA_S: f64 = 0.03;

/// Most frames waiting for their first message (more only while the link is down).
const PENDING: usize = 64;

fn median(v: &VecDeque<f64>) -> Option<f64> {
    geoloc_core::stats::median(&v.iter().copied().collect::<Vec<f64>>())
}

/// Runs the bridge until shutdown.
pub fn mavlink_stage(mut ctx: Ctx) -> Result<(), StageError> {
    let Some(mcfg) = ctx.cfg.mavlink.clone() else {
        return Err(StageError::Config(
            "the mavlink stage needs a [mavlink] section".into(),
        ));
    };
    let frame = EnuFrame::new(ctx.db.manifest.origin);
    let fcfg = FilterConfig {
        accel_sigma_mps2: mcfg.accel_sigma_mps2,
        vertical_accel_sigma_mps2: mcfg.vertical_accel_sigma_mps2,
        gate_chi2: mcfg.gate_chi2,
        max_accel_mps2: mcfg.max_accel_mps2,
        history_s: mcfg.history_s,
        fix_sigma_floor_m: mcfg.fix_sigma_floor_m,
        // The fixes' covariance already holds the map's errors (core's error model); this is only
        // an integrator's extra term.
        map_sigma_m: mcfg.map_sigma_m.unwrap_or(0.0),
        ..FilterConfig::default()
    };
    let mut filter = FixFilter::new(fcfg);
    let mount = camera_to_body(mcfg.camera_pitch_deg, mcfg.camera_yaw_deg);
    let fixes: FixedIn<PoseMsg> = FixedIn::open(&ctx.node, &ctx.names.fixes, &ctx.attrs)?;
    let wake = crate::ipc::wake_listener(&ctx.node, &ctx.names.fixes)?;
    let autopilot_out: FixedOut<AutopilotMsg> =
        FixedOut::open(&ctx.node, &ctx.names.autopilot, &ctx.attrs)?;
    let out = ctx.out_dir();
    std::fs::create_dir_all(&out).map_err(io)?;
    let mut filtered = append_csv(&out.join("filtered.csv"), FILTERED_HEADER)?;

    let (outbox, outbox_rx) = std::sync::mpsc::sync_channel(OUTBOX);
    let link = Arc::new(Link {
        conn: Mutex::new(None),
        shared: Mutex::new(Shared::default()),
        stop: AtomicBool::new(false),
        outbox,
        sent: AtomicU64::new(0),
        send_errors: AtomicU64::new(0),
        not_sent: AtomicU64::new(0),
    });
    let header = MavHeader {
        system_id: u32::from(mcfg.system_id),
        component_id: mcfg.component_id,
        sequence: 0,
    };
    // GPS emulation speaks no MAVLink: its port replaces the link (which then sends nothing).
    let gnss_port = if mcfg.output.is_gnss() {
        Some(gnss::GnssPort::open(&mcfg.endpoint)?)
    } else {
        None
    };
    let link_thread = match gnss_port {
        Some(_) => None,
        None => {
            let (l, ep) = (link.clone(), mcfg.endpoint.clone());
            Some(
                std::thread::Builder::new()
                    .name("mavlink-link".into())
                    .spawn(move || run_link(l, ep, header, outbox_rx))
                    .map_err(io)?,
            )
        }
    };
    // Our monotonic clock -> UNIX time (system clock, replaced by the autopilot's SYSTEM_TIME).
    let sys_offset_ns = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_nanos() as i128)
        .unwrap_or(0)
        - now_ns() as i128;
    let period = Duration::from_secs_f64(1.0 / mcfg.rate_hz);
    let mut next_out = Instant::now();
    let mut next_beat = Instant::now();
    let mut next_origin = Instant::now();
    let mut origins_queued = 0u32;
    let local_mode = mcfg.output.is_local();
    let mut attitude: Option<(f64, f64, f64)> = None;
    let mut fix_interval = FixInterval::default();
    let mut local_base: Option<Option<i128>> = None;
    let mut baro_offsets: VecDeque<f64> = VecDeque::new();
    let mut checks = CheckStats::default();
    // Bounded state only: the frames waiting for their first message, the newest frames' image
    // indices, running sums for the evaluation and the output statistics.
    let mut pending: VecDeque<Trace> = VecDeque::new();
    let mut recent: VecDeque<(u64, u32)> = VecDeque::new();
    let mut traces = TraceFile::open(&out.join("mavlink.csv"))?;
    let mut eval = Evaluation::new(crate::source::source_set(&ctx.cfg).ok());
    let mut outputs = OutputStats::default();
    let mut gnss_check = spoofing::GnssCheck::new(spoofing::CheckConfig {
        sigma: mcfg.gnss_check_sigma,
        hold: Duration::from_secs_f64(mcfg.gnss_check_s),
        latency_s: 0.2,
    });
    let mut gnss_seen = 0u64;
    let mut gnss_rows = GnssFile::open(&out.join("gnss.csv"))?;
    let mut health = health::Health::new(
        Instant::now(),
        &format!(
            "{} {} {} Hz, db {}",
            mcfg.autopilot().name(),
            mcfg.output.name(),
            mcfg.rate_hz,
            ctx.db.manifest.db_id
        ),
    );
    while ctx.next_turn(&wake, next_out.saturating_duration_since(Instant::now()))? {
        let (ap, unix_offset_ns, boot_offset, gnss_new) = {
            let s = link.shared.lock().map_err(|_| io("link state poisoned"))?;
            let gnss_new = s.gnss.filter(|_| s.gnss_count > gnss_seen);
            gnss_seen = s.gnss_count;
            let mut m = s.msg;
            m.link_up = u32::from(s.last_heartbeat.is_some_and(|t| t.elapsed() < LINK_TIMEOUT));
            let unix = (m.time_unix_us > 0)
                .then(|| m.time_unix_us as i128 * 1000 - m.system_time_ns as i128);
            let boot = (m.system_time_ns > 0)
                .then(|| m.time_boot_ms as i128 * 1_000_000 - m.system_time_ns as i128);
            (m, unix.unwrap_or(sys_offset_ns), boot, gnss_new)
        };
        if mcfg.gnss_check_sigma > 0.0 {
            let now = now_ns();
            let ours = filter.predict(now).map(|s| s.sigma_h_m());
            if let Some(mut g) = gnss_new {
                // Dated by its own UNIX time through SYSTEM_TIME when the autopilot gives both
                // (and they agree with the arrival within 2 s): a few ms instead of a latency.
                if ap.time_unix_us > 0 && g.time_usec > 1_000_000_000_000_000 {
                    let t = g.time_usec as i128 * 1000 - unix_offset_ns;
                    if t > 0 && (t as u64).abs_diff(g.t_ns) < 2_000_000_000 {
                        g.t_ns = t as u64;
                        g.timing_sigma_s = GNSS_DATED_SIGMA_S;
                    }
                }
                if let Some((sev, t)) = gnss_check.on_sample(&g, &frame, ours) {
                    health.say(sev, t);
                }
            }
            if let Some((sev, t)) = gnss_check.tick(now, ours) {
                health.say(sev, t);
            }
        }
        while let Some(p) = fixes.receive()? {
            let received = now_ns();
            checks.fixes += 1;
            let h = p.header;
            if p.ok != 1 {
                checks.not_ok += 1;
                health.on_pose(Instant::now(), false);
                continue;
            }
            let mut refused: Option<&str> = None;
            // Attitude check against the autopilot's attitude nearest the capture time.
            if mcfg.attitude_check_deg > 0.0 {
                let near = link.shared.lock().ok().and_then(|s| {
                    s.attitudes
                        .iter()
                        .min_by_key(|a| a.0.abs_diff(h.capture_ns))
                        .copied()
                });
                if let Some((_, r, pi, y)) =
                    near.filter(|a| a.0.abs_diff(h.capture_ns) <= ATTITUDE_MAX_AGE_NS)
                {
                    checks.attitude_checked += 1;
                    let angle = predicted_axis(r, pi, y, &mount)
                        .angle(&fix_axis(p.quaternion))
                        .to_degrees();
                    if angle > mcfg.attitude_check_deg {
                        checks.attitude_refused += 1;
                        refused = Some("attitude_mismatch");
                    }
                }
            }
            // Barometric check: the fix's altitude minus the baro's, against the usual offset.
            let baro_fresh =
                ap.altitude_ns > 0 && h.capture_ns.abs_diff(ap.altitude_ns) < 1_000_000_000;
            let offset = p.alt_m - ap.altitude_amsl_m;
            if refused.is_none() && mcfg.baro_check_m > 0.0 && baro_fresh {
                if let Some(med) = median(&baro_offsets).filter(|_| baro_offsets.len() >= 3) {
                    checks.baro_checked += 1;
                    if (offset - med).abs() > mcfg.baro_check_m {
                        checks.baro_refused += 1;
                        refused = Some("baro_mismatch");
                    }
                }
            }
            let m = Measurement {
                t_ns: h.capture_ns,
                sequence: h.sequence,
                position: p.enu,
                sigma_h_m: p.sigma_h_m,
                sigma_v_m: p.sigma_v_m,
            };
            let resets_before = filter.stats.resets;
            // The head's prediction (no replay): enough for the size of a relocalisation jump.
            let predicted = filter.predict(h.capture_ns).map(|s| s.position());
            let fused = match refused {
                None => Some(filter.fuse(m)),
                Some(_) => None,
            };
            if filter.stats.resets > resets_before {
                let jump = predicted.map_or(0.0, |q| {
                    let d = [p.enu[0] - q[0], p.enu[1] - q[1], p.enu[2] - q[2]];
                    (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt()
                });
                health.on_relocalised(jump);
            }
            let accepted = fused.is_some_and(|o| o.is_accepted());
            health.on_pose(Instant::now(), accepted);
            let (outcome, d2) = match fused {
                Some(o) => (o.name(), o.d2().unwrap_or(f64::NAN)),
                None => (refused.unwrap_or("refused"), f64::NAN),
            };
            if accepted && baro_fresh {
                if baro_offsets.len() >= BARO_OFFSETS {
                    baro_offsets.pop_front();
                }
                baro_offsets.push_back(offset);
            }
            if accepted {
                fix_interval.on_fix(h.capture_ns);
                let b = body_attitude(p.quaternion, &mount);
                attitude = Some(b);
                if pending.len() >= PENDING {
                    if let Some(old) = pending.pop_front() {
                        traces.write(&old)?; // never carried (no link)
                    }
                }
                pending.push_back(Trace {
                    sequence: h.sequence,
                    image_index: h.image_index,
                    capture_ns: h.capture_ns,
                    received_ns: received,
                    first_out_ns: 0,
                });
                if recent.len() >= PENDING {
                    recent.pop_front();
                }
                recent.push_back((h.sequence, h.image_index));
            }
            let st = filter.state_at(h.capture_ns);
            if accepted && mcfg.gnss_check_sigma > 0.0 {
                let fix = spoofing::OurFix {
                    t_ns: h.capture_ns,
                    enu: p.enu,
                    sigma_h_m: p.sigma_h_m,
                    speed_mps: st.as_ref().map_or(0.0, |s| {
                        let [ve, vn, _] = s.velocity();
                        ve.hypot(vn)
                    }),
                };
                let (cmp, text) = gnss_check.on_fix(&fix);
                if let Some(c) = cmp {
                    gnss_rows.write(&frame, &fix, &c)?;
                }
                if let Some((sev, t)) = text {
                    health.say(sev, t);
                }
            }
            if let Some(s) = &st {
                eval.add(&frame, h.image_index, p.enu, s, accepted);
            }
            write_row(
                &mut filtered,
                &frame,
                "fix",
                h.sequence,
                h.image_index,
                h.capture_ns,
                outcome,
                d2,
                Some((p.enu, p.sigma_h_m)),
                st.as_ref(),
                0,
                1.0,
            )?;
        }
        let now = Instant::now();
        health.tick(now);
        if now >= next_beat {
            link.send(heartbeat(health.system_status()));
            next_beat = now + Duration::from_secs(1);
        }
        // Texts wait until the autopilot is heard (a datagram sent before it listens is lost).
        if ap.link_up == 1 {
            health.next_text(now, |m| link.send(m));
        }
        if now < next_out {
            continue;
        }
        next_out += period;
        if next_out < now {
            next_out = now + period; // fell behind (a stall): no burst of catch-up messages
        }
        let t = now_ns();
        let unix_us = ((t as i128 + unix_offset_ns) / 1000).max(0) as u64;
        // The local-frame messages' time base is latched at the first message: the autopilot's
        // boot time if its SYSTEM_TIME has arrived, else our monotonic clock, and kept (a time
        // field that jumps reads as a sample out of order or far in the future).
        let local_us = local_base
            .get_or_insert(boot_offset)
            .map(|b| ((t as i128 + b) / 1000).max(0) as u64)
            .unwrap_or(t / 1000);
        // The first origins 1 s apart (a lost datagram at the link's start, e.g. a UDP peer not
        // listening yet, must not leave the EKF without an origin for a whole interval), then
        // every origin_interval_s.
        if local_mode && now >= next_origin && filter.is_initialised() {
            if link.send(origin_message(
                mcfg.target_system,
                ctx.db.manifest.origin,
                unix_us,
            )) {
                origins_queued += 1;
            }
            let every = if origins_queued < 3 {
                1.0_f64.min(mcfg.origin_interval_s)
            } else {
                mcfg.origin_interval_s
            };
            next_origin = now + Duration::from_secs_f64(every);
        }
        let mut snapshot = ap;
        snapshot.stamp_ns = t;
        snapshot.gnss_state = gnss_check.state() as u32;
        if let Some(c) = gnss_check.last() {
            snapshot.gnss_offset_m = c.offset_m as f32;
            snapshot.gnss_offset_sigma = c.offset_sigma as f32;
        }
        snapshot.health = health.code();
        if let Some(st) = filter.predict(t) {
            snapshot.filter_ok = 1;
            snapshot.filtered_enu = st.position();
            snapshot.filtered_sigma_h_m = st.sigma_h_m();
        }
        autopilot_out.send(snapshot)?;
        if let Some(port) = &gnss_port {
            let st = filter.predict(t);
            let fix = gnss::GnssFix::of_state(
                st.as_ref(),
                &frame,
                mcfg.max_sigma_h_m,
                mcfg.uere_m,
                unix_us,
            );
            let bytes = match mcfg.output {
                Output::Ubx => gnss::ubx_nav_pvt(&fix),
                _ => gnss::nmea_sentences(&fix).into_bytes(),
            };
            if port.send(bytes) {
                for mut tr in pending.drain(..) {
                    tr.first_out_ns = t;
                    traces.write(&tr)?;
                }
                outputs.add(t);
            }
            if let Some(s) = &st {
                let seq = s.last_sequence;
                let index = recent.iter().find(|r| r.0 == seq).map_or(0, |r| r.1);
                write_row(
                    &mut filtered,
                    &frame,
                    "out",
                    seq,
                    index,
                    t,
                    "sent",
                    f64::NAN,
                    None,
                    Some(s),
                    unix_us,
                    1.0,
                )?;
            }
            continue;
        }
        let Some(s) = filter.predict(t) else {
            continue;
        };
        let mctx = MessageContext {
            unix_us,
            local_us,
            attitude,
            resets: (filter.stats.resets % 256) as u8,
            cov_scale: if local_mode {
                fix_interval.cov_scale(mcfg.rate_hz)
            } else {
                1.0
            },
        };
        let Some(msg) = fused_message(&mcfg, &frame, &s, &mctx) else {
            outputs.withhold();
            continue;
        };
        let msg_time = match &msg {
            MavMessage::GPS_INPUT(g) => g.time_usec,
            _ => local_us,
        };
        if link.send(msg) {
            for mut tr in pending.drain(..) {
                tr.first_out_ns = t;
                traces.write(&tr)?;
            }
            outputs.add(t);
        }
        write_row(
            &mut filtered,
            &frame,
            "out",
            s.last_sequence,
            recent
                .iter()
                .find(|r| r.0 == s.last_sequence)
                .map(|r| r.1)
                .unwrap_or(0),
            t,
            "sent",
            f64::NAN,
            None,
            Some(&s),
            msg_time,
            mctx.cov_scale,
        )?;
    }
    link.stop.store(true, Ordering::Relaxed);
    filtered.flush().map_err(io)?;
    for tr in pending.drain(..) {
        traces.write(&tr)?;
    }
    traces.flush()?;
    gnss_rows.flush()?;
    let mut summary = summarize(&filter, &checks, &link, &eval, &outputs, &health);
    summary.gnss = GnssSummary::of(&gnss_check);
    if let Some(port) = &gnss_port {
        summary.gnss_bytes_written = Some(port.written.load(Ordering::Relaxed));
        summary.gnss_not_sent = Some(port.not_sent.load(Ordering::Relaxed));
    }
    std::fs::write(
        out.join("mavlink_summary.json"),
        serde_json::to_string_pretty(&summary).map_err(io)?,
    )
    .map_err(io)?;
    // The link thread may be blocked in a connect or accept; it ends with the process.
    drop(link_thread);
    drop(gnss_port);
    Ok(())
}
