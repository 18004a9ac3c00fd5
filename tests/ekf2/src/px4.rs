//! What PX4 does with what the bridge sends, read in PX4's source (PX4-Autopilot main; the
//! estimator itself is ECL's, compiled here):
//! - `src/modules/mavlink/mavlink_receiver.cpp`, `handle_message_odometry`: the pose is used for
//!   `frame_id` LOCAL_NED (north-aligned) or LOCAL_FRD (a frame of unknown heading, which EKF2
//!   rotates into its own by the attitude difference: ECL's `MASK_ROTATE_EV`), only if finite; the
//!   quaternion only if finite; the velocity in LOCAL_NED or, for `child_frame_id` BODY_FRD, in
//!   the body frame; `estimator_type` VISION or VIO. `handle_message_vision_position_estimate`: a
//!   pose in LOCAL_NED with the quaternion of its Euler angles, no velocity.
//!   `timestamp_sample = _mavlink_timesync.sync_stamp(time_usec)`, which is the time of arrival
//!   until TIMESYNC has converged (`src/modules/mavlink/mavlink_timesync.cpp`, `sync_stamp`); the
//!   bridge answers no TIMESYNC, so every sample is dated by its arrival.
//! - `src/modules/ekf2/EKF2.cpp`, `UpdateExtVisionSample`: position variances
//!   `max(EKF2_EVP_NOISE^2, pose_covariance[0 | 6 | 11])`, the velocity covariance from
//!   `velocity_covariance` (or `EKF2_EVV_NOISE^2` where it is NaN), the yaw variance
//!   `max(EKF2_EVA_NOISE^2, pose_covariance[20])`; ECL then subtracts `EKF2_EV_DELAY`.
//! - `handle_message_set_gps_global_origin` -> `VEHICLE_CMD_SET_GPS_GLOBAL_ORIGIN` -> EKF2's
//!   `setEkfGlobalOrigin`.
//! - `src/drivers/gps/devices/src/ubx.cpp` (NAV-PVT): `fix_type` = `fixType` when `gnssFixOK`
//!   (flags bit 0), else 0; lat/lon 1e-7 deg, `alt` = hMSL (mm); `eph` = hAcc, `epv` = vAcc,
//!   `s_variance_m_s` = sAcc (mm -> m); velocity NED valid; satellites = numSV; HDOP/VDOP only from
//!   NAV-DOP (not sent: 0); dated at arrival. EKF2.cpp `UpdateGpsSample`: `pdop` =
//!   sqrt(hdop^2 + vdop^2), ECL subtracts `EKF2_GPS_DELAY`.

use std::io::Read;
use std::net::UdpSocket;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use mavlink::dialects::common::{MavFrame, MavMessage};
use mavlink::{MAVLinkV2MessageRaw, MavlinkVersion, Message};
use nalgebra::UnitQuaternion;

use crate::{EvSample, GpsSample};

/// PX4's defaults of the parameters the conversion reads (`src/modules/ekf2/params_*.yaml`).
pub const EVP_NOISE_M: f32 = 0.1;
pub const EVV_NOISE_MPS: f32 = 0.1;
pub const EVA_NOISE_RAD: f32 = 0.05;

/// The harness clock: CLOCK_MONOTONIC in microseconds (the pipeline's own clock).
pub fn now_us() -> u64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: a valid out-pointer; CLOCK_MONOTONIC always exists on Linux.
    unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
    ts.tv_sec as u64 * 1_000_000 + ts.tv_nsec as u64 / 1000
}

/// One message as it arrived.
#[derive(Debug, Clone)]
pub struct Received {
    pub rx_us: u64,
    pub msg: MavMessage,
}

/// What a receiver took in.
#[derive(Debug, Default)]
pub struct Inbox {
    pub messages: Vec<Received>,
    /// MAVLink 2 frames whose checksum did not match, or that did not parse.
    pub crc_errors: u64,
    /// Bytes that were not part of any frame.
    pub junk_bytes: u64,
    /// UBX frames and their arrival (class 0x01 id 0x07 NAV-PVT payloads only).
    pub nav_pvt: Vec<(u64, Vec<u8>)>,
    pub ubx_checksum_errors: u64,
}

/// A receiver on its own thread, until [`Receiver::finish`].
#[derive(Debug)]
pub struct Receiver {
    stop: Arc<AtomicBool>,
    inbox: Arc<Mutex<Inbox>>,
    thread: Option<std::thread::JoinHandle<()>>,
}

/// The largest MAVLink 2 frame (signed, 255 bytes of payload).
const FRAME_MAX: usize = 283;

/// Splits a datagram into MAVLink 2 frames, checking each checksum as PX4's parser does.
fn take_mavlink(buf: &[u8], rx_us: u64, inbox: &mut Inbox) {
    let mut i = 0;
    while i < buf.len() {
        if buf[i] != mavlink::MAV_STX_V2 {
            inbox.junk_bytes += 1;
            i += 1;
            continue;
        }
        if i + 10 > buf.len() {
            inbox.crc_errors += 1;
            return;
        }
        let len = buf[i + 1] as usize;
        let signed = buf[i + 2] & 0x01 != 0;
        let total = 12 + len + if signed { 13 } else { 0 };
        if i + total > buf.len() || total > FRAME_MAX {
            inbox.crc_errors += 1;
            return;
        }
        let mut bytes = [0u8; FRAME_MAX];
        bytes[..total].copy_from_slice(&buf[i..i + total]);
        let raw = MAVLinkV2MessageRaw::from_bytes_unparsed(bytes);
        if raw.has_valid_crc::<MavMessage>() {
            match MavMessage::parse(MavlinkVersion::V2, raw.message_id(), raw.payload()) {
                Ok(msg) => inbox.messages.push(Received { rx_us, msg }),
                Err(_) => inbox.crc_errors += 1,
            }
        } else {
            inbox.crc_errors += 1;
        }
        i += total;
    }
}

/// UBX frames from a byte stream (`pending` keeps an incomplete tail).
fn take_ubx(pending: &mut Vec<u8>, rx_us: u64, inbox: &mut Inbox) {
    loop {
        let Some(start) = pending.windows(2).position(|w| w == [0xB5, 0x62]) else {
            let keep = usize::from(pending.last() == Some(&0xB5));
            inbox.junk_bytes += (pending.len() - keep) as u64;
            pending.drain(..pending.len() - keep);
            return;
        };
        inbox.junk_bytes += start as u64;
        pending.drain(..start);
        if pending.len() < 8 {
            return;
        }
        let len = u16::from_le_bytes([pending[4], pending[5]]) as usize;
        if pending.len() < 8 + len {
            return;
        }
        let (mut a, mut b) = (0u8, 0u8);
        for &x in &pending[2..6 + len] {
            a = a.wrapping_add(x);
            b = b.wrapping_add(a);
        }
        if a == pending[6 + len] && b == pending[7 + len] {
            if pending[2] == 0x01 && pending[3] == 0x07 {
                inbox.nav_pvt.push((rx_us, pending[6..6 + len].to_vec()));
            }
            pending.drain(..8 + len);
        } else {
            inbox.ubx_checksum_errors += 1;
            pending.drain(..2);
        }
    }
}

impl Receiver {
    /// Listens on `socket` (bound by the caller before the bridge starts) for MAVLink 2.
    pub fn udp(socket: UdpSocket) -> std::io::Result<Receiver> {
        socket.set_read_timeout(Some(Duration::from_millis(50)))?;
        let stop = Arc::new(AtomicBool::new(false));
        let inbox = Arc::new(Mutex::new(Inbox::default()));
        let (s, ib) = (stop.clone(), inbox.clone());
        let thread = std::thread::spawn(move || {
            let mut buf = [0u8; 2048];
            while !s.load(Ordering::Relaxed) {
                if let Ok(n) = socket.recv(&mut buf) {
                    let t = now_us();
                    if let Ok(mut i) = ib.lock() {
                        take_mavlink(&buf[..n], t, &mut i);
                    }
                }
            }
        });
        Ok(Receiver {
            stop,
            inbox,
            thread: Some(thread),
        })
    }

    /// Reads UBX from a serial device (a pty end) until it closes or [`Receiver::finish`].
    pub fn ubx(mut port: std::fs::File) -> Receiver {
        let stop = Arc::new(AtomicBool::new(false));
        let inbox = Arc::new(Mutex::new(Inbox::default()));
        let (s, ib) = (stop.clone(), inbox.clone());
        let thread = std::thread::spawn(move || {
            let mut buf = [0u8; 1024];
            let mut pending = Vec::new();
            while !s.load(Ordering::Relaxed) {
                match port.read(&mut buf) {
                    Ok(0) | Err(_) => break,
                    Ok(n) => {
                        let t = now_us();
                        pending.extend_from_slice(&buf[..n]);
                        if let Ok(mut i) = ib.lock() {
                            take_ubx(&mut pending, t, &mut i);
                        }
                    }
                }
            }
        });
        Receiver {
            stop,
            inbox,
            thread: Some(thread),
        }
    }

    /// Stops the thread and returns what arrived.
    pub fn finish(mut self) -> Inbox {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
        std::mem::take(&mut *self.inbox.lock().unwrap_or_else(|e| e.into_inner()))
    }
}

/// How PX4 dates and reads the external vision samples (its parameters).
#[derive(Debug, Clone, Copy)]
pub struct EvRules {
    pub evp_noise_m: f32,
    pub evv_noise_mps: f32,
    pub eva_noise_rad: f32,
}

impl Default for EvRules {
    fn default() -> EvRules {
        EvRules {
            evp_noise_m: EVP_NOISE_M,
            evv_noise_mps: EVV_NOISE_MPS,
            eva_noise_rad: EVA_NOISE_RAD,
        }
    }
}

/// How the vision sample's pose frame reads.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PoseFrame {
    /// North-aligned (LOCAL_NED).
    Ned,
    /// Forward-right-down of unknown heading (LOCAL_FRD): EKF2 must rotate it into its frame.
    Frd,
}

fn finite3(v: [f32; 3]) -> bool {
    v.iter().all(|x| x.is_finite())
}

/// ODOMETRY or VISION_POSITION_ESTIMATE as EKF2 receives it (None: PX4 drops it), with the pose
/// frame; dated at arrival.
pub fn ev_sample(r: &Received, rules: &EvRules) -> Option<(EvSample, PoseFrame)> {
    let var = |c: f32, floor: f32| {
        if c.is_finite() {
            c.max(floor * floor)
        } else {
            floor * floor
        }
    };
    match &r.msg {
        MavMessage::ODOMETRY(o) => {
            let frame = match o.frame_id {
                MavFrame::MAV_FRAME_LOCAL_NED => PoseFrame::Ned,
                MavFrame::MAV_FRAME_LOCAL_FRD => PoseFrame::Frd,
                _ => return None,
            };
            use mavlink::dialects::common::MavEstimatorType as E;
            if !matches!(
                o.estimator_type,
                E::MAV_ESTIMATOR_TYPE_VISION
                    | E::MAV_ESTIMATOR_TYPE_VIO
                    | E::MAV_ESTIMATOR_TYPE_UNKNOWN
            ) {
                return None;
            }
            let pos = [o.x, o.y, o.z];
            if !finite3(pos) {
                return None;
            }
            let c = &o.pose_covariance;
            let vc = &o.velocity_covariance;
            let vel = [o.vx, o.vy, o.vz];
            let vel_ok = finite3(vel)
                && matches!(
                    o.child_frame_id,
                    MavFrame::MAV_FRAME_LOCAL_NED
                        | MavFrame::MAV_FRAME_BODY_FRD
                        | MavFrame::MAV_FRAME_LOCAL_FRD
                );
            let fl = rules.evv_noise_mps * rules.evv_noise_mps;
            let vel_cov = if vel_ok && vc[0].is_finite() {
                [
                    vc[0], vc[1], vc[2], vc[1], vc[6], vc[7], vc[2], vc[7], vc[11],
                ]
            } else {
                [fl, 0.0, 0.0, 0.0, fl, 0.0, 0.0, 0.0, fl]
            };
            let q = if o.q.iter().all(|x| x.is_finite()) {
                o.q
            } else {
                [f32::NAN; 4]
            };
            Some((
                EvSample {
                    time_us: r.rx_us,
                    pos,
                    vel: if vel_ok { vel } else { [f32::NAN; 3] },
                    quat: q,
                    pos_var: [
                        var(c[0], rules.evp_noise_m),
                        var(c[6], rules.evp_noise_m),
                        var(c[11], rules.evp_noise_m),
                    ],
                    vel_cov,
                    ang_var: var(c[20], rules.eva_noise_rad),
                    vel_body: o.child_frame_id == MavFrame::MAV_FRAME_BODY_FRD,
                },
                frame,
            ))
        }
        MavMessage::VISION_POSITION_ESTIMATE(v) => {
            let pos = [v.x, v.y, v.z];
            if !finite3(pos) {
                return None;
            }
            let c = &v.covariance;
            let q = if [v.roll, v.pitch, v.yaw].iter().all(|x| x.is_finite()) {
                let q =
                    UnitQuaternion::from_euler_angles(v.roll as f64, v.pitch as f64, v.yaw as f64);
                [q.w as f32, q.i as f32, q.j as f32, q.k as f32]
            } else {
                [f32::NAN; 4]
            };
            Some((
                EvSample {
                    time_us: r.rx_us,
                    pos,
                    vel: [f32::NAN; 3],
                    quat: q,
                    pos_var: [
                        var(c[0], rules.evp_noise_m),
                        var(c[6], rules.evp_noise_m),
                        var(c[11], rules.evp_noise_m),
                    ],
                    vel_cov: [0.0; 9],
                    ang_var: var(c[20], rules.eva_noise_rad),
                    vel_body: false,
                },
                PoseFrame::Ned,
            ))
        }
        _ => None,
    }
}

/// SET_GPS_GLOBAL_ORIGIN's (lat deg, lon deg, alt m).
pub fn origin(r: &Received) -> Option<(f64, f64, f32)> {
    #[allow(deprecated)]
    match &r.msg {
        MavMessage::SET_GPS_GLOBAL_ORIGIN(o) => Some((
            o.latitude as f64 * 1e-7,
            o.longitude as f64 * 1e-7,
            o.altitude as f32 * 1e-3,
        )),
        _ => None,
    }
}

/// A NAV-PVT payload as PX4's u-blox driver fills its GPS report, dated at arrival.
pub fn gps_sample(rx_us: u64, p: &[u8]) -> Option<GpsSample> {
    if p.len() < 92 {
        return None;
    }
    let i32_at = |o: usize| i32::from_le_bytes([p[o], p[o + 1], p[o + 2], p[o + 3]]);
    let u32_at = |o: usize| u32::from_le_bytes([p[o], p[o + 1], p[o + 2], p[o + 3]]);
    let fix_ok = p[21] & 0x01 != 0;
    Some(GpsSample {
        time_us: rx_us,
        lat_e7: i32_at(28),
        lon_e7: i32_at(24),
        alt_mm: i32_at(36),
        fix_type: if fix_ok { p[20] } else { 0 },
        eph: u32_at(40) as f32 * 1e-3,
        epv: u32_at(44) as f32 * 1e-3,
        sacc: u32_at(68) as f32 * 1e-3,
        vel_ned: [
            i32_at(48) as f32 * 1e-3,
            i32_at(52) as f32 * 1e-3,
            i32_at(56) as f32 * 1e-3,
        ],
        vel_valid: true,
        nsats: p[23],
        // HDOP and VDOP come from NAV-DOP, which the emulation does not send.
        pdop: 0.0,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_damaged_mavlink_frame_is_counted_and_a_good_one_parsed() {
        let mut raw = MAVLinkV2MessageRaw::new();
        let hb = MavMessage::HEARTBEAT(mavlink::dialects::common::HEARTBEAT_DATA::default());
        raw.serialize_message(mavlink::MavHeader::default(), &hb);
        let good = raw.raw_bytes().to_vec();
        let mut bad = good.clone();
        let k = bad.len() - 3;
        bad[k] ^= 0x55;
        let mut inbox = Inbox::default();
        take_mavlink(&good, 1, &mut inbox);
        take_mavlink(&bad, 2, &mut inbox);
        assert_eq!(inbox.messages.len(), 1);
        assert_eq!(inbox.crc_errors, 1);
    }

    #[test]
    fn ubx_frames_split_across_reads_are_joined_and_checked() {
        let payload = vec![7u8; 92];
        let mut f = vec![0xB5, 0x62, 0x01, 0x07, 92, 0];
        f.extend_from_slice(&payload);
        let (mut a, mut b) = (0u8, 0u8);
        for &x in &f[2..] {
            a = a.wrapping_add(x);
            b = b.wrapping_add(a);
        }
        f.extend_from_slice(&[a, b]);
        let mut inbox = Inbox::default();
        let mut pending = f[..40].to_vec();
        take_ubx(&mut pending, 1, &mut inbox);
        assert!(inbox.nav_pvt.is_empty());
        pending.extend_from_slice(&f[40..]);
        let mut broken = f.clone();
        broken[50] ^= 1;
        pending.extend_from_slice(&broken);
        take_ubx(&mut pending, 2, &mut inbox);
        assert_eq!(inbox.nav_pvt.len(), 1);
        assert_eq!(inbox.ubx_checksum_errors, 1);
    }
}
