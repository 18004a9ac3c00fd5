//! GPS emulation (part of the mavlink stage): the filtered fix as a GNSS receiver would send it on
//! a serial port, NMEA 0183 (GGA, GSA, GST, RMC, VTG) or u-blox UBX (NAV-PVT), so that a flight
//! controller that takes a GPS but no MAVLink (INAV, Betaflight, or ArduPilot/PX4 on a GPS port)
//! flies on our fixes. DOPs and accuracies come from the fix's covariance; with no fix it says so
//! (GGA quality 0, RMC status V, NAV-PVT fixType 0). A writer thread owns the port: a port that
//! stops taking bytes never blocks the stage.

use std::io::Write;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc::{Receiver, SyncSender, TrySendError};
use std::sync::Arc;
use std::time::Duration;

use crate::runtime::StageError;
use chrono::{DateTime, Datelike, Timelike, Utc};
use geoloc_core::filter::State;
use geoloc_core::geodesy::EnuFrame;

use super::messages::{gps_week_ms, MAX_DOP};

/// What a GNSS receiver reports, from the filter's state at one instant.
#[derive(Debug, Clone, Copy)]
pub struct GnssFix {
    /// UTC time of the solution (UNIX us).
    pub unix_us: u64,
    /// Latitude, longitude (deg) and altitude (m, the database's vertical datum); None = no fix.
    pub position: Option<(f64, f64, f64)>,
    /// 1-sigma horizontal (per axis, m), vertical (m) and speed (m/s) errors.
    pub sigma_n_m: f64,
    pub sigma_e_m: f64,
    pub sigma_v_m: f64,
    pub sigma_speed_mps: f64,
    /// Velocity north, east, down (m/s).
    pub vel_ned: [f64; 3],
    /// HDOP and VDOP (accuracy / UERE, capped at 99.99).
    pub hdop: f64,
    pub vdop: f64,
    /// Satellites claimed with a fix (receivers' consumers want a count; ours is nominal).
    pub satellites: u8,
}

impl GnssFix {
    fn has_fix(&self) -> bool {
        self.position.is_some()
    }

    /// The fix of a filter state (no fix without a state, or above `max_sigma_h_m`); DOP =
    /// accuracy / `uere_m`, as GPS_INPUT's.
    pub fn of_state(
        s: Option<&State>,
        frame: &EnuFrame,
        max_sigma_h_m: f64,
        uere_m: f64,
        unix_us: u64,
    ) -> Self {
        let none = GnssFix {
            unix_us,
            position: None,
            sigma_n_m: f64::NAN,
            sigma_e_m: f64::NAN,
            sigma_v_m: f64::NAN,
            sigma_speed_mps: f64::NAN,
            vel_ned: [0.0; 3],
            hdop: MAX_DOP,
            vdop: MAX_DOP,
            satellites: 0,
        };
        let Some(s) = s else { return none };
        let (h, v) = (s.sigma_h_m(), s.sigma_v_m());
        if !(h.is_finite() && v.is_finite() && h <= max_sigma_h_m) {
            return none;
        }
        let g = frame.to_geodetic(s.position());
        let [ve, vn, vu] = s.velocity();
        let half_conflict = s.conflict_m2[0] / 2.0;
        let dop = |x: f64| (x / uere_m).clamp(0.0, MAX_DOP);
        GnssFix {
            position: Some((g.lat_deg, g.lon_deg, g.alt_m)),
            sigma_n_m: (s.p[(1, 1)] + half_conflict).max(0.0).sqrt(),
            sigma_e_m: (s.p[(0, 0)] + half_conflict).max(0.0).sqrt(),
            sigma_v_m: v,
            sigma_speed_mps: s.sigma_speed_mps(),
            vel_ned: [vn, ve, -vu],
            hdop: dop(h),
            vdop: dop(v),
            satellites: 10,
            ..none
        }
    }
}

/// The NMEA checksum: XOR of the bytes between `$` and `*`.
pub fn nmea_checksum(body: &str) -> u8 {
    body.bytes().fold(0, |a, b| a ^ b)
}

fn sentence(body: String) -> String {
    format!("${body}*{:02X}\r\n", nmea_checksum(&body))
}

/// `ddmm.mmmmmm,N` / `dddmm.mmmmmm,E` (minutes rounded before splitting, so 59.9999999' carries).
fn nmea_angle(deg: f64, width: usize, pos: char, neg: char) -> String {
    let micro_min = (deg.abs() * 60.0 * 1e6).round() as u64;
    let (d, m) = (micro_min / 60_000_000, micro_min % 60_000_000);
    format!(
        "{d:0width$}{:02}.{:06},{}",
        m / 1_000_000,
        m % 1_000_000,
        if deg < 0.0 { neg } else { pos }
    )
}

fn utc(unix_us: u64) -> DateTime<Utc> {
    DateTime::from_timestamp_micros(unix_us as i64).unwrap_or_default()
}

/// The NMEA sentences of one fix: GGA, GSA, GST, RMC, VTG ("GP" talker).
pub fn nmea_sentences(f: &GnssFix) -> String {
    let t = utc(f.unix_us);
    let hms = format!(
        "{:02}{:02}{:02}.{:02}",
        t.hour(),
        t.minute(),
        t.second(),
        t.timestamp_subsec_millis() / 10
    );
    let date = format!("{:02}{:02}{:02}", t.day(), t.month(), t.year() % 100);
    let (lat, lon, alt) = match f.position {
        Some((la, lo, al)) => (
            nmea_angle(la, 2, 'N', 'S'),
            nmea_angle(lo, 3, 'E', 'W'),
            format!("{al:.2},M"),
        ),
        None => (",".into(), ",".into(), ",M".into()),
    };
    let fix = f.has_fix();
    let sats = if fix { f.satellites } else { 0 };
    let [vn, ve, _] = f.vel_ned;
    let speed = (vn * vn + ve * ve).sqrt();
    let course = ve.atan2(vn).to_degrees().rem_euclid(360.0);
    let knots = speed * 3600.0 / 1852.0;
    let pdop = (f.hdop * f.hdop + f.vdop * f.vdop).sqrt().min(MAX_DOP);
    let mut out = String::new();
    out += &sentence(format!(
        "GPGGA,{hms},{lat},{lon},{},{sats:02},{:.2},{alt},,M,,",
        u8::from(fix),
        f.hdop
    ));
    out += &sentence(format!(
        "GPGSA,A,{},,,,,,,,,,,,,{pdop:.2},{:.2},{:.2}",
        if fix { 3 } else { 1 },
        f.hdop,
        f.vdop
    ));
    if fix {
        let rms = (f.sigma_n_m.hypot(f.sigma_e_m) / std::f64::consts::SQRT_2).min(9999.0);
        out += &sentence(format!(
            "GPGST,{hms},{rms:.2},{:.2},{:.2},0.0,{:.2},{:.2},{:.2}",
            f.sigma_n_m.max(f.sigma_e_m).min(9999.0),
            f.sigma_n_m.min(f.sigma_e_m).min(9999.0),
            f.sigma_n_m.min(9999.0),
            f.sigma_e_m.min(9999.0),
            f.sigma_v_m.min(9999.0)
        ));
    }
    let (status, mode) = if fix { ('A', 'A') } else { ('V', 'N') };
    let (kn, crs) = if fix {
        (format!("{knots:.3}"), format!("{course:.2}"))
    } else {
        (String::new(), String::new())
    };
    out += &sentence(format!(
        "GPRMC,{hms},{status},{lat},{lon},{kn},{crs},{date},,,{mode}"
    ));
    let kmh = if fix {
        format!("{:.3}", speed * 3.6)
    } else {
        String::new()
    };
    out += &sentence(format!("GPVTG,{crs},T,,M,{kn},N,{kmh},K,{mode}"));
    out
}

/// A UBX frame: sync, class, id, length, payload, Fletcher checksum.
pub fn ubx_frame(class: u8, id: u8, payload: &[u8]) -> Vec<u8> {
    let mut f = vec![0xB5, 0x62, class, id];
    f.extend_from_slice(&(payload.len() as u16).to_le_bytes());
    f.extend_from_slice(payload);
    let (mut a, mut b) = (0u8, 0u8);
    for &x in &f[2..] {
        a = a.wrapping_add(x);
        b = b.wrapping_add(a);
    }
    f.push(a);
    f.push(b);
    f
}

/// UBX NAV-PVT (class 0x01, id 0x07, 92 bytes) of one fix.
pub fn ubx_nav_pvt(f: &GnssFix) -> Vec<u8> {
    let t = utc(f.unix_us);
    let (_, itow) = gps_week_ms(f.unix_us);
    let mut p = Vec::with_capacity(92);
    let mm = |m: f64| (m * 1000.0).round().clamp(0.0, u32::MAX as f64) as u32;
    let smm = |m: f64| (m * 1000.0).round().clamp(i32::MIN as f64, i32::MAX as f64) as i32;
    p.extend_from_slice(&itow.to_le_bytes());
    p.extend_from_slice(&(t.year() as u16).to_le_bytes());
    p.extend_from_slice(&[
        t.month() as u8,
        t.day() as u8,
        t.hour() as u8,
        t.minute() as u8,
        t.second() as u8,
        0x07, // validDate | validTime | fullyResolved
    ]);
    p.extend_from_slice(&1_000_000u32.to_le_bytes()); // tAcc: 1 ms (the clock's, not GNSS)
    p.extend_from_slice(&(t.timestamp_subsec_nanos() as i32).to_le_bytes());
    let fix = f.has_fix();
    p.extend_from_slice(&[
        if fix { 3 } else { 0 }, // fixType
        u8::from(fix),           // flags: gnssFixOK
        0,                       // flags2
        if fix { f.satellites } else { 0 },
    ]);
    let (lat, lon, alt) = f.position.unwrap_or((0.0, 0.0, 0.0));
    p.extend_from_slice(&((lon * 1e7).round() as i32).to_le_bytes());
    p.extend_from_slice(&((lat * 1e7).round() as i32).to_le_bytes());
    // height (ellipsoid) and hMSL: both the database's altitude (no geoid model is applied).
    p.extend_from_slice(&smm(alt).to_le_bytes());
    p.extend_from_slice(&smm(alt).to_le_bytes());
    let h_acc = if fix {
        f.sigma_n_m.hypot(f.sigma_e_m)
    } else {
        1e6
    };
    p.extend_from_slice(&mm(h_acc).to_le_bytes());
    p.extend_from_slice(&mm(if fix { f.sigma_v_m } else { 1e6 }).to_le_bytes());
    let [vn, ve, vd] = if fix { f.vel_ned } else { [0.0; 3] };
    for v in [vn, ve, vd] {
        p.extend_from_slice(&smm(v).to_le_bytes());
    }
    p.extend_from_slice(&smm(vn.hypot(ve)).to_le_bytes());
    let head = (ve.atan2(vn).to_degrees().rem_euclid(360.0) * 1e5).round() as i32;
    p.extend_from_slice(&head.to_le_bytes());
    p.extend_from_slice(&mm(if fix { f.sigma_speed_mps } else { 1e3 }).to_le_bytes());
    p.extend_from_slice(&(180u32 * 100_000).to_le_bytes()); // headAcc: unknown (180 deg)
    let pdop = (f.hdop * f.hdop + f.vdop * f.vdop).sqrt().min(MAX_DOP);
    p.extend_from_slice(&((pdop * 100.0).round() as u16).to_le_bytes());
    p.extend_from_slice(&[0u8; 6]); // flags3, reserved
    p.extend_from_slice(&0i32.to_le_bytes()); // headVeh
    p.extend_from_slice(&0i16.to_le_bytes()); // magDec
    p.extend_from_slice(&0u16.to_le_bytes()); // magAcc
    ubx_frame(0x01, 0x07, &p)
}

/// Bytes waiting for the port (a few ticks: never a backlog of stale fixes).
const QUEUE: usize = 4;

/// The serial port as a GPS receiver's, written by its own thread.
pub struct GnssPort {
    tx: SyncSender<Vec<u8>>,
    stop: Arc<AtomicBool>,
    pub written: Arc<AtomicU64>,
    pub not_sent: AtomicU64,
}

impl GnssPort {
    /// Opens `serial:PATH:BAUD` (reopened with back-off whenever it fails).
    pub fn open(endpoint: &str) -> Result<Self, StageError> {
        let rest = endpoint.strip_prefix("serial:").ok_or_else(|| {
            StageError::Config(format!(
                "GPS emulation needs a serial:PATH:BAUD endpoint, not {endpoint}"
            ))
        })?;
        let (path, baud) = rest
            .rsplit_once(':')
            .and_then(|(p, b)| Some((p.to_string(), b.parse::<u32>().ok()?)))
            .ok_or_else(|| StageError::Config(format!("{endpoint}: expected serial:PATH:BAUD")))?;
        let (tx, rx) = std::sync::mpsc::sync_channel(QUEUE);
        let stop = Arc::new(AtomicBool::new(false));
        let written = Arc::new(AtomicU64::new(0));
        let (s, w) = (stop.clone(), written.clone());
        std::thread::Builder::new()
            .name("gnss-port".into())
            .spawn(move || write_port(&path, baud, rx, &s, &w))
            .map_err(|e| StageError::Io(format!("the GPS port's writer thread: {e}")))?;
        Ok(GnssPort {
            tx,
            stop,
            written,
            not_sent: AtomicU64::new(0),
        })
    }

    /// Queues bytes; `false` when the port is behind (they are dropped, not queued).
    pub fn send(&self, bytes: Vec<u8>) -> bool {
        match self.tx.try_send(bytes) {
            Ok(()) => true,
            Err(TrySendError::Full(_)) | Err(TrySendError::Disconnected(_)) => {
                self.not_sent.fetch_add(1, Ordering::Relaxed);
                false
            }
        }
    }
}

impl Drop for GnssPort {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
    }
}

fn write_port(
    path: &str,
    baud: u32,
    rx: Receiver<Vec<u8>>,
    stop: &AtomicBool,
    written: &AtomicU64,
) {
    let mut port: Option<Box<dyn serialport::SerialPort>> = None;
    let mut backoff = Duration::from_millis(100);
    let mut last_error = String::new();
    while !stop.load(Ordering::Relaxed) {
        let Ok(bytes) = rx.recv_timeout(Duration::from_millis(100)) else {
            continue;
        };
        if port.is_none() {
            match serialport::new(path, baud)
                .timeout(Duration::from_millis(200))
                .open()
            {
                Ok(p) => {
                    tracing::info!(stage = "mavlink", "GPS emulation on {path} at {baud} baud");
                    port = Some(p);
                    backoff = Duration::from_millis(100);
                }
                Err(e) => {
                    let msg = format!("open {path}: {e}");
                    if msg != last_error {
                        tracing::warn!(stage = "mavlink", "{msg}; retrying");
                    }
                    last_error = msg;
                    std::thread::sleep(backoff);
                    backoff = (backoff * 2).min(Duration::from_secs(2));
                    continue;
                }
            }
        }
        if let Some(p) = port.as_mut() {
            match p.write_all(&bytes).and_then(|_| p.flush()) {
                Ok(()) => {
                    written.fetch_add(bytes.len() as u64, Ordering::Relaxed);
                }
                Err(e) => {
                    tracing::warn!(stage = "mavlink", "write {path}: {e}; reopening");
                    port = None;
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn fix() -> GnssFix {
        GnssFix {
            // 2024-01-01T12:34:56.78Z
            unix_us: 1_704_112_496_780_000,
            position: Some((47.376_927, -8.541_673, 432.1)),
            sigma_n_m: 0.6,
            sigma_e_m: 0.8,
            sigma_v_m: 1.5,
            sigma_speed_mps: 0.3,
            vel_ned: [0.0, 8.0, -0.5],
            hdop: 1.0 / 3.0,
            vdop: 0.5,
            satellites: 10,
        }
    }

    #[test]
    fn nmea_sentences_are_well_formed_and_say_no_fix_honestly() {
        let s = nmea_sentences(&fix());
        let lines: Vec<&str> = s.split("\r\n").filter(|l| !l.is_empty()).collect();
        assert_eq!(lines.len(), 5, "{s}");
        for l in &lines {
            let (body, sum) = l[1..].split_once('*').expect("checksum");
            assert_eq!(
                u8::from_str_radix(sum, 16).ok(),
                Some(nmea_checksum(body)),
                "{l}"
            );
        }
        assert!(
            lines[0]
                .starts_with("$GPGGA,123456.78,4722.615620,N,00832.500380,W,1,10,0.33,432.10,M"),
            "{}",
            lines[0]
        );
        assert!(
            lines[3].contains(",A,") && lines[3].contains(",010124,"),
            "{}",
            lines[3]
        );
        // Course 90 deg (east), 8 m/s = 15.551 kn.
        assert!(
            lines[4].starts_with("$GPVTG,90.00,T,,M,15.551,N,28.800,K,A"),
            "{}",
            lines[4]
        );
        let none = nmea_sentences(&GnssFix {
            position: None,
            ..fix()
        });
        assert!(none.starts_with("$GPGGA,123456.78,,,,,0,00,"), "{none}");
        assert!(none.contains("$GPRMC,123456.78,V,"), "{none}");
        assert!(!none.contains("GPGST"), "no accuracy without a fix");
    }

    #[test]
    fn angles_carry_into_the_next_degree() {
        assert_eq!(nmea_angle(9.999_999_999, 3, 'E', 'W'), "01000.000000,E");
        assert_eq!(nmea_angle(-0.5, 2, 'N', 'S'), "0030.000000,S");
    }

    #[test]
    fn nav_pvt_has_its_length_checksum_and_fields() {
        let f = ubx_nav_pvt(&fix());
        assert_eq!(f.len(), 6 + 92 + 2);
        assert_eq!(&f[..6], &[0xB5, 0x62, 0x01, 0x07, 92, 0]);
        let p = &f[6..98];
        let i4 = |o: usize| i32::from_le_bytes([p[o], p[o + 1], p[o + 2], p[o + 3]]);
        assert_eq!(p[20], 3, "3D fix");
        assert_eq!(p[23], 10);
        assert_eq!(i4(24), -85_416_730);
        assert_eq!(i4(28), 473_769_270);
        assert_eq!(i4(40), 1000, "hAcc = |(0.6, 0.8)| = 1 m");
        assert_eq!(i4(52), 8000, "velE mm/s");
        let none = ubx_nav_pvt(&GnssFix {
            position: None,
            ..fix()
        });
        assert_eq!(
            (none[6 + 20], none[6 + 21]),
            (0, 0),
            "no fix, gnssFixOK clear"
        );
    }
}
