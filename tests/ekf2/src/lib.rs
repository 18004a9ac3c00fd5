//! PX4's EKF2 as a test tool: the estimator compiled from `../shared/autopilot` (PX4-ECL, see
//! `build.rs`) behind a safe wrapper ([`Ekf`]), the sensors of a flight's truth
//! ([`sensors`]), what PX4 makes of the bridge's messages ([`px4`]) and a replay of a recorded
//! flight through the estimator with what its own state shows ([`replay`]). Only the tests link it.

pub mod px4;
pub mod replay;
pub mod sensors;

use std::fmt;

/// Why the estimator could not be used.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Error {
    /// The crate was built without the source archives (the path it looked in).
    Missing(String),
    /// `Ekf` allocation or `init` failed.
    Init,
}

impl fmt::Display for Error {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Error::Missing(p) => write!(
                f,
                "PX4 EKF2 was not compiled: its source archives were not found in {p} \
                 (../shared/autopilot beside the checkout, or GEOLOC_AUTOPILOT_SRC)"
            ),
            Error::Init => write!(f, "EKF2 could not be created or initialised"),
        }
    }
}

impl std::error::Error for Error {}

/// ECL's `fusion_mode` bits (`EKF/common.h`).
pub mod mask {
    pub const USE_GPS: i32 = 1 << 0;
    pub const USE_EVPOS: i32 = 1 << 3;
    pub const USE_EVYAW: i32 = 1 << 4;
    pub const ROTATE_EV: i32 = 1 << 6;
    pub const USE_EVVEL: i32 = 1 << 8;
}

/// ECL's `filter_control_status_u` bits (`EKF/common.h`).
pub mod flag {
    pub const TILT_ALIGN: u32 = 1 << 0;
    pub const YAW_ALIGN: u32 = 1 << 1;
    pub const GPS: u32 = 1 << 2;
    pub const IN_AIR: u32 = 1 << 7;
    pub const BARO_HGT: u32 = 1 << 9;
    pub const EV_POS: u32 = 1 << 12;
    pub const EV_YAW: u32 = 1 << 13;
    pub const EV_VEL: u32 = 1 << 24;
}

/// The parameters the harness sets (a subset of ECL's `struct parameters`; names as there).
#[repr(C)]
#[derive(Debug, Clone, Copy, Default)]
pub struct Params {
    pub fusion_mode: i32,
    pub vdist_sensor_type: i32,
    pub ev_delay_ms: f32,
    pub gps_delay_ms: f32,
    pub ev_pos_innov_gate: f32,
    pub ev_vel_innov_gate: f32,
    pub gps_pos_innov_gate: f32,
    pub gps_vel_innov_gate: f32,
    pub mag_declination_deg: f32,
    pub mag_declination_source: i32,
    pub gps_check_mask: i32,
    pub req_hacc: f32,
    pub req_vacc: f32,
    pub req_sacc: f32,
    pub req_nsats: i32,
    pub req_pdop: f32,
    pub baro_noise: f32,
}

/// What the estimator shows after an update.
#[repr(C)]
#[derive(Debug, Clone, Copy, Default)]
pub struct State {
    /// The fusion horizon's time (us).
    pub time_us: u64,
    /// The output predictor's position and velocity (NED, m, m/s, at the newest IMU sample).
    pub pos_ned: [f32; 3],
    pub vel_ned: [f32; 3],
    /// Body-to-NED attitude, (w, x, y, z).
    pub quat: [f32; 4],
    /// Position variances (m^2), at the fusion horizon.
    pub pos_var: [f32; 3],
    /// `control_status` bits ([`flag`]).
    pub control_status: u32,
    /// External vision innovation test ratios: horizontal velocity, vertical velocity,
    /// horizontal position, vertical position (innovation^2 / (gate^2 x variance)).
    pub ev_innov_ratio: [f32; 4],
    pub ev_pos_innov: [f32; 3],
    pub gps_innov_ratio: [f32; 4],
    pub gps_pos_innov: [f32; 3],
    /// Horizontal position resets so far.
    pub pos_ne_resets: u8,
    pub origin_valid: u8,
    pub origin_lat: f64,
    pub origin_lon: f64,
    pub origin_alt: f32,
}

/// An external vision sample as ECL takes it (`extVisionSample`).
#[derive(Debug, Clone, Copy)]
pub struct EvSample {
    pub time_us: u64,
    pub pos: [f32; 3],
    pub vel: [f32; 3],
    pub quat: [f32; 4],
    pub pos_var: [f32; 3],
    pub vel_cov: [f32; 9],
    pub ang_var: f32,
    /// Velocity in the body frame (else the local frame).
    pub vel_body: bool,
}

/// A GNSS sample as ECL takes it (`gps_message`).
#[derive(Debug, Clone, Copy)]
pub struct GpsSample {
    pub time_us: u64,
    pub lat_e7: i32,
    pub lon_e7: i32,
    pub alt_mm: i32,
    pub fix_type: u8,
    pub eph: f32,
    pub epv: f32,
    pub sacc: f32,
    pub vel_ned: [f32; 3],
    pub vel_valid: bool,
    pub nsats: u8,
    pub pdop: f32,
}

#[cfg(not(ekf2_missing))]
mod ffi {
    use super::{Params, State};
    use std::ffi::c_void;
    extern "C" {
        pub fn geoloc_ekf_new() -> *mut c_void;
        pub fn geoloc_ekf_free(e: *mut c_void);
        pub fn geoloc_ekf_init(e: *mut c_void, time_us: u64) -> i32;
        pub fn geoloc_ekf_get_params(e: *mut c_void, p: *mut Params);
        pub fn geoloc_ekf_set_params(e: *mut c_void, p: *const Params);
        pub fn geoloc_ekf_set_in_air(e: *mut c_void, in_air: i32);
        pub fn geoloc_ekf_set_imu(
            e: *mut c_void,
            time_us: u64,
            dang: *const f32,
            dvel: *const f32,
            dt: f32,
        );
        pub fn geoloc_ekf_set_baro(e: *mut c_void, time_us: u64, hgt: f32);
        pub fn geoloc_ekf_set_mag(e: *mut c_void, time_us: u64, mag: *const f32);
        pub fn geoloc_ekf_set_gps(
            e: *mut c_void,
            time_us: u64,
            lat: i32,
            lon: i32,
            alt_mm: i32,
            fix_type: u8,
            eph: f32,
            epv: f32,
            sacc: f32,
            vel_ned: *const f32,
            vel_valid: i32,
            nsats: u8,
            pdop: f32,
        );
        pub fn geoloc_ekf_set_ev(
            e: *mut c_void,
            time_us: u64,
            pos: *const f32,
            vel: *const f32,
            quat: *const f32,
            pos_var: *const f32,
            vel_cov: *const f32,
            ang_var: f32,
            vel_frame: i32,
        );
        pub fn geoloc_ekf_set_origin(e: *mut c_void, lat: f64, lon: f64, alt: f32) -> i32;
        pub fn geoloc_ekf_update(e: *mut c_void) -> i32;
        pub fn geoloc_ekf_state(e: *mut c_void, out: *mut State);
        pub fn geoloc_ekf_mag_field(
            lat: f32,
            lon: f32,
            decl_deg: *mut f32,
            incl_deg: *mut f32,
            gauss: *mut f32,
        );
    }
}

/// One EKF2 instance (PX4-ECL's `Ekf`), owned; not shared between threads.
pub struct Ekf {
    #[cfg(not(ekf2_missing))]
    ptr: std::ptr::NonNull<std::ffi::c_void>,
}

impl fmt::Debug for Ekf {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str("Ekf")
    }
}

/// Where the build looked for the archives.
pub fn source_dir() -> &'static str {
    env!("GEOLOC_EKF2_SRC")
}

#[cfg(ekf2_missing)]
impl Ekf {
    /// Always fails: the crate was built without the sources.
    pub fn new(_time_us: u64) -> Result<Ekf, Error> {
        Err(Error::Missing(source_dir().to_string()))
    }
    pub fn params(&self) -> Params {
        unreachable!("no Ekf exists without the sources")
    }
    pub fn set_params(&mut self, _p: &Params) {}
    pub fn set_in_air(&mut self, _in_air: bool) {}
    pub fn set_imu(&mut self, _t: u64, _dang: [f32; 3], _dvel: [f32; 3], _dt: f32) {}
    pub fn set_baro(&mut self, _t: u64, _hgt: f32) {}
    pub fn set_mag(&mut self, _t: u64, _mag: [f32; 3]) {}
    pub fn set_gps(&mut self, _g: &GpsSample) {}
    pub fn set_ev(&mut self, _s: &EvSample) {}
    pub fn set_origin(&mut self, _lat: f64, _lon: f64, _alt: f32) -> bool {
        false
    }
    pub fn update(&mut self) -> bool {
        false
    }
    pub fn state(&self) -> State {
        State::default()
    }
}

/// The earth's magnetic field at a place from ECL's tables: (declination deg, inclination deg,
/// strength gauss); zeros without the sources.
pub fn mag_field(lat_deg: f64, lon_deg: f64) -> (f32, f32, f32) {
    #[cfg(not(ekf2_missing))]
    {
        let (mut d, mut i, mut s) = (0f32, 0f32, 0f32);
        // SAFETY: three valid out-pointers to f32; the function only reads its tables.
        unsafe {
            ffi::geoloc_ekf_mag_field(lat_deg as f32, lon_deg as f32, &mut d, &mut i, &mut s)
        };
        (d, i, s)
    }
    #[cfg(ekf2_missing)]
    {
        let _ = (lat_deg, lon_deg);
        (0.0, 0.0, 0.0)
    }
}

#[cfg(not(ekf2_missing))]
impl Ekf {
    /// A new estimator, initialised at `time_us` (ECL's `init`).
    pub fn new(time_us: u64) -> Result<Ekf, Error> {
        // SAFETY: plain constructor; null on allocation failure.
        let raw = unsafe { ffi::geoloc_ekf_new() };
        let ptr = std::ptr::NonNull::new(raw).ok_or(Error::Init)?;
        let e = Ekf { ptr };
        // SAFETY: ptr is a live Ekf owned by e.
        if unsafe { ffi::geoloc_ekf_init(e.ptr.as_ptr(), time_us) } == 0 {
            return Err(Error::Init);
        }
        Ok(e)
    }

    /// The current parameters.
    pub fn params(&self) -> Params {
        let mut p = Params::default();
        // SAFETY: live Ekf, valid out-pointer.
        unsafe { ffi::geoloc_ekf_get_params(self.ptr.as_ptr(), &mut p) };
        p
    }

    /// Sets the parameters (as PX4's ekf2 module copies its EKF2_* parameters in).
    pub fn set_params(&mut self, p: &Params) {
        // SAFETY: live Ekf, valid pointer to a Params of the shim's layout.
        unsafe { ffi::geoloc_ekf_set_params(self.ptr.as_ptr(), p) };
    }

    /// The land detector's verdict.
    pub fn set_in_air(&mut self, in_air: bool) {
        // SAFETY: live Ekf.
        unsafe { ffi::geoloc_ekf_set_in_air(self.ptr.as_ptr(), i32::from(in_air)) };
    }

    /// One IMU sample: delta angle (rad) and delta velocity (m/s) over `dt` s, body FRD.
    pub fn set_imu(&mut self, time_us: u64, dang: [f32; 3], dvel: [f32; 3], dt: f32) {
        // SAFETY: live Ekf; two arrays of 3 f32 read during the call.
        unsafe {
            ffi::geoloc_ekf_set_imu(self.ptr.as_ptr(), time_us, dang.as_ptr(), dvel.as_ptr(), dt)
        };
    }

    /// Barometric altitude (m).
    pub fn set_baro(&mut self, time_us: u64, hgt: f32) {
        // SAFETY: live Ekf.
        unsafe { ffi::geoloc_ekf_set_baro(self.ptr.as_ptr(), time_us, hgt) };
    }

    /// Magnetometer (gauss, body FRD).
    pub fn set_mag(&mut self, time_us: u64, mag: [f32; 3]) {
        // SAFETY: live Ekf; an array of 3 f32.
        unsafe { ffi::geoloc_ekf_set_mag(self.ptr.as_ptr(), time_us, mag.as_ptr()) };
    }

    /// A GNSS sample (ECL applies `gps_delay_ms`).
    pub fn set_gps(&mut self, g: &GpsSample) {
        // SAFETY: live Ekf; an array of 3 f32.
        unsafe {
            ffi::geoloc_ekf_set_gps(
                self.ptr.as_ptr(),
                g.time_us,
                g.lat_e7,
                g.lon_e7,
                g.alt_mm,
                g.fix_type,
                g.eph,
                g.epv,
                g.sacc,
                g.vel_ned.as_ptr(),
                i32::from(g.vel_valid),
                g.nsats,
                g.pdop,
            )
        };
    }

    /// An external vision sample (ECL applies `ev_delay_ms`).
    pub fn set_ev(&mut self, s: &EvSample) {
        // SAFETY: live Ekf; arrays of 3, 3, 4, 3 and 9 f32.
        unsafe {
            ffi::geoloc_ekf_set_ev(
                self.ptr.as_ptr(),
                s.time_us,
                s.pos.as_ptr(),
                s.vel.as_ptr(),
                s.quat.as_ptr(),
                s.pos_var.as_ptr(),
                s.vel_cov.as_ptr(),
                s.ang_var,
                if s.vel_body { 0 } else { 1 },
            )
        };
    }

    /// The global origin of the local frame (PX4: SET_GPS_GLOBAL_ORIGIN through
    /// VEHICLE_CMD_SET_GPS_GLOBAL_ORIGIN into `setEkfGlobalOrigin`).
    pub fn set_origin(&mut self, lat: f64, lon: f64, alt: f32) -> bool {
        // SAFETY: live Ekf.
        unsafe { ffi::geoloc_ekf_set_origin(self.ptr.as_ptr(), lat, lon, alt) != 0 }
    }

    /// Runs the filter on what has been set (true when it updated at the fusion horizon).
    pub fn update(&mut self) -> bool {
        // SAFETY: live Ekf.
        unsafe { ffi::geoloc_ekf_update(self.ptr.as_ptr()) != 0 }
    }

    /// What the estimator shows now.
    pub fn state(&self) -> State {
        let mut s = State::default();
        // SAFETY: live Ekf, valid out-pointer of the shim's layout.
        unsafe { ffi::geoloc_ekf_state(self.ptr.as_ptr(), &mut s) };
        s
    }
}

#[cfg(not(ekf2_missing))]
impl Drop for Ekf {
    fn drop(&mut self) {
        // SAFETY: ptr came from geoloc_ekf_new and is freed once.
        unsafe { ffi::geoloc_ekf_free(self.ptr.as_ptr()) };
    }
}
