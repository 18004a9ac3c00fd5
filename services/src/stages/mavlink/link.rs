//! The link to the autopilot (part of the mavlink stage): a connection that its own thread
//! (re)establishes with back-off, a bounded outbox it writes, and what it learns from the autopilot
//! (ATTITUDE, ALTITUDE, GLOBAL_POSITION_INT, SYSTEM_TIME, HEARTBEAT, GPS_RAW_INT).

use std::collections::VecDeque;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use geoloc_ipc_types::AutopilotMsg;
use mavlink::dialects::common::MavMessage;
use mavlink::{MavConnection, MavHeader, MavlinkVersion};

use crate::ipc::now_ns;

use super::messages::ATTITUDE_HISTORY;
use super::spoofing::GnssRaw;

/// GPS_RAW_INT without `h_acc`: its HDOP times this (m) is the receiver's 1-sigma.
const GNSS_UERE_M: f64 = 3.0;

pub(super) type Conn = mavlink::Connection<MavMessage>;

/// What the link thread learns from the autopilot.
#[derive(Debug, Default)]
pub(super) struct Shared {
    pub(super) msg: AutopilotMsg,
    /// (monotonic ns at receipt, roll, pitch, yaw).
    pub(super) attitudes: VecDeque<(u64, f64, f64, f64)>,
    pub(super) last_heartbeat: Option<Instant>,
    /// The newest GPS_RAW_INT and how many have arrived.
    pub(super) gnss: Option<GnssRaw>,
    pub(super) gnss_count: u64,
    pub(super) connects: u64,
    pub(super) link_errors: u64,
    pub(super) last_error: String,
}

/// Messages waiting for the link thread (a few ticks at most: never a backlog of stale states).
pub(super) const OUTBOX: usize = 8;
/// A queued message older than this when the link thread gets to it is dropped, not sent.
pub(super) const STALE: Duration = Duration::from_millis(250);

/// The link: a connection that its thread re-establishes whenever it drops. The stage only queues
/// messages (bounded, never blocking); the link thread writes them, so a peer that stops reading
/// (a full TCP window, a stuck serial port) can stall the link thread but never the stage.
pub(super) struct Link {
    pub(super) conn: Mutex<Option<Arc<Conn>>>,
    pub(super) shared: Mutex<Shared>,
    pub(super) stop: AtomicBool,
    pub(super) outbox: std::sync::mpsc::SyncSender<(Instant, MavMessage)>,
    pub(super) sent: AtomicU64,
    pub(super) send_errors: AtomicU64,
    /// Messages not sent: the outbox was full, or they went stale while the link was stalled.
    pub(super) not_sent: AtomicU64,
}

impl Link {
    pub(super) fn current(&self) -> Option<Arc<Conn>> {
        self.conn.lock().ok().and_then(|c| c.clone())
    }

    pub(super) fn drop_connection(&self, why: &str) {
        if let Ok(mut c) = self.conn.lock() {
            if c.take().is_some() {
                tracing::warn!(stage = "mavlink", "link lost ({why}); reconnecting");
                if let Ok(mut s) = self.shared.lock() {
                    s.link_errors += 1;
                    s.last_error = why.to_string();
                }
            }
        }
    }

    /// Queues a message for the link thread; `false` when there is no link or the outbox is full.
    pub(super) fn send(&self, msg: MavMessage) -> bool {
        if self.current().is_none() {
            return false;
        }
        match self.outbox.try_send((Instant::now(), msg)) {
            Ok(()) => true,
            Err(_) => {
                self.not_sent.fetch_add(1, Ordering::Relaxed);
                false
            }
        }
    }

    /// Writes one message (link thread).
    pub(super) fn write(&self, c: &Conn, header: &MavHeader, msg: &MavMessage) {
        match c.send(header, msg) {
            Ok(_) => {
                self.sent.fetch_add(1, Ordering::Relaxed);
            }
            Err(e) => {
                self.send_errors.fetch_add(1, Ordering::Relaxed);
                // UDP to a port nobody listens on yet is not a broken link.
                let refused = matches!(&e, mavlink::error::MessageWriteError::Io(io)
                    if io.kind() == std::io::ErrorKind::ConnectionRefused);
                if !refused {
                    self.drop_connection(&format!("send: {e}"));
                }
            }
        }
    }
}

pub(super) fn on_message(shared: &mut Shared, msg: &MavMessage, t: u64) {
    shared.msg.messages += 1;
    match msg {
        MavMessage::HEARTBEAT(_) => shared.last_heartbeat = Some(Instant::now()),
        MavMessage::ATTITUDE(a) => {
            shared.msg.attitude_ns = t;
            shared.msg.roll_rad = a.roll;
            shared.msg.pitch_rad = a.pitch;
            shared.msg.yaw_rad = a.yaw;
            if shared.attitudes.len() >= ATTITUDE_HISTORY {
                shared.attitudes.pop_front();
            }
            shared
                .attitudes
                .push_back((t, a.roll as f64, a.pitch as f64, a.yaw as f64));
        }
        MavMessage::ALTITUDE(a) if a.altitude_amsl.is_finite() => {
            shared.msg.altitude_ns = t;
            shared.msg.altitude_amsl_m = a.altitude_amsl as f64;
        }
        // GLOBAL_POSITION_INT's altitude is used only when no ALTITUDE message arrives.
        MavMessage::GLOBAL_POSITION_INT(g)
            if shared.msg.altitude_ns == 0
                || t.saturating_sub(shared.msg.altitude_ns) > 2_000_000_000 =>
        {
            shared.msg.altitude_ns = t;
            shared.msg.altitude_amsl_m = g.alt as f64 / 1000.0;
        }
        MavMessage::GPS_RAW_INT(g) => {
            let sigma = if g.h_acc > 0 {
                g.h_acc as f64 / 1000.0
            } else if g.eph != u16::MAX {
                g.eph as f64 / 100.0 * GNSS_UERE_M
            } else {
                f64::NAN
            };
            shared.gnss = Some(GnssRaw {
                t_ns: t,
                time_usec: g.time_usec,
                timing_sigma_s: 0.0,
                lat_deg: g.lat as f64 * 1e-7,
                lon_deg: g.lon as f64 * 1e-7,
                alt_m: g.alt as f64 / 1000.0,
                fix_type: g.fix_type as u8,
                sigma_h_m: sigma,
            });
            shared.gnss_count += 1;
            shared.msg.gnss_ns = t;
            shared.msg.gnss_fix_type = g.fix_type as u32;
        }
        MavMessage::SYSTEM_TIME(s) => {
            shared.msg.system_time_ns = t;
            shared.msg.time_unix_us = s.time_unix_usec;
            shared.msg.time_boot_ms = s.time_boot_ms;
        }
        _ => {}
    }
}

/// The link thread: connect (with back-off), write the queued messages, receive, reconnect on any
/// I/O error.
pub(super) fn run_link(
    link: Arc<Link>,
    endpoint: String,
    header: MavHeader,
    outbox: std::sync::mpsc::Receiver<(Instant, MavMessage)>,
) {
    let mut backoff = Duration::from_millis(100);
    while !link.stop.load(Ordering::Relaxed) {
        if let Some(c) = link.current() {
            while let Ok((queued, msg)) = outbox.try_recv() {
                if queued.elapsed() > STALE {
                    link.not_sent.fetch_add(1, Ordering::Relaxed);
                } else {
                    link.write(&c, &header, &msg);
                }
            }
        }
        let conn = match link.current() {
            Some(c) => c,
            None => match mavlink::connect::<MavMessage>(&endpoint) {
                Ok(mut c) => {
                    c.set_protocol_version(MavlinkVersion::V2);
                    c.set_allow_recv_any_version(true);
                    let c = Arc::new(c);
                    if let Ok(mut g) = link.conn.lock() {
                        *g = Some(c.clone());
                    }
                    if let Ok(mut s) = link.shared.lock() {
                        s.connects += 1;
                        tracing::info!(
                            stage = "mavlink",
                            "connected to {endpoint} (connection {})",
                            s.connects
                        );
                    }
                    backoff = Duration::from_millis(100);
                    c
                }
                Err(e) => {
                    if let Ok(mut s) = link.shared.lock() {
                        s.link_errors += 1;
                        let msg = format!("connect {endpoint}: {e}");
                        // Said once per distinct error, not at every retry.
                        if msg != s.last_error {
                            tracing::warn!(stage = "mavlink", "{msg}; retrying");
                        }
                        s.last_error = msg;
                    }
                    std::thread::sleep(backoff);
                    backoff = (backoff * 2).min(Duration::from_secs(2));
                    continue;
                }
            },
        };
        match conn.try_recv() {
            Ok((_, msg)) => {
                if let Ok(mut s) = link.shared.lock() {
                    on_message(&mut s, &msg, now_ns());
                }
            }
            Err(mavlink::error::MessageReadError::Io(e)) => match e.kind() {
                std::io::ErrorKind::WouldBlock
                | std::io::ErrorKind::TimedOut
                | std::io::ErrorKind::Interrupted => std::thread::sleep(Duration::from_millis(2)),
                // UDP: an ICMP "port unreachable" from a peer not listening yet.
                std::io::ErrorKind::ConnectionRefused if endpoint.starts_with("udp") => {
                    std::thread::sleep(Duration::from_millis(20))
                }
                _ => {
                    link.drop_connection(&format!("receive: {e}"));
                    std::thread::sleep(backoff);
                }
            },
            // A frame that does not parse (unknown id, bad enum, oversized payload): skipped.
            Err(_) => {
                if let Ok(mut s) = link.shared.lock() {
                    s.msg.bad_frames += 1;
                }
            }
        }
    }
}
