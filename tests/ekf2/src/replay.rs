//! A recorded flight through EKF2: the simulated sensors of the truth's trajectory and the
//! samples PX4 would have taken from the bridge, each given to the estimator at its time, and
//! what the estimator's own state then shows ([`Run`], [`Summary`]).

use nalgebra::Vector3;

use crate::sensors::{self, Noise, Sample, Trajectory};
use crate::{flag, Ekf, Error, EvSample, GpsSample, Params, State};

/// What the estimator is given besides the sensors.
#[derive(Debug, Clone, Default)]
pub struct Inputs {
    pub ev: Vec<EvSample>,
    pub gps: Vec<GpsSample>,
    /// SET_GPS_GLOBAL_ORIGIN: (arrival us, lat, lon, alt m).
    pub origin: Option<(u64, f64, f64, f32)>,
}

/// The estimator after one update.
#[derive(Debug, Clone, Copy)]
pub struct Snapshot {
    /// The newest IMU sample's time (the output predictor's position is for this time).
    pub t_us: u64,
    pub state: State,
}

/// One fusion of a measurement (a new innovation) and its test ratio.
#[derive(Debug, Clone, Copy)]
pub struct Fusion {
    pub t_us: u64,
    /// Horizontal position test ratio (innovation^2 / (gate^2 x innovation variance)).
    pub hpos_ratio: f32,
    /// Velocity test ratio (horizontal), NaN where none is fused.
    pub hvel_ratio: f32,
}

/// A replay's record.
#[derive(Debug, Clone, Default)]
pub struct Run {
    pub snapshots: Vec<Snapshot>,
    pub ev_fusions: Vec<Fusion>,
    pub gps_fusions: Vec<Fusion>,
}

/// Replays `[from_us, to_us)`: EKF2 initialised at `from_us`, in the air, with `params`; the
/// sensors of `traj` (origin altitude `alt0_m`, the earth's field `field_ned`, `noise`, `seed`);
/// every input sample given once the IMU has reached its time, as a flight controller's
/// scheduler would.
pub fn replay(
    traj: &Trajectory,
    params: &Params,
    inputs: &Inputs,
    from_us: u64,
    to_us: u64,
    alt0_m: f64,
    field_ned: Vector3<f64>,
    noise: &Noise,
    seed: u64,
) -> Result<Run, Error> {
    let mut ekf = Ekf::new(from_us)?;
    ekf.set_params(params);
    ekf.set_in_air(true);
    let samples = sensors::simulate(traj, from_us, to_us, alt0_m, field_ned, noise, seed);
    let mut ev = inputs.ev.iter().filter(|s| s.time_us >= from_us).peekable();
    let mut gps = inputs
        .gps
        .iter()
        .filter(|s| s.time_us >= from_us)
        .peekable();
    let mut origin = inputs.origin;
    let mut run = Run::default();
    let (mut last_ev, mut last_gps) = ([f32::NAN; 3], [f32::NAN; 3]);
    for s in &samples {
        let t = s.time_us();
        if let Some((at, lat, lon, alt)) = origin {
            if at <= t {
                ekf.set_origin(lat, lon, alt);
                origin = None;
            }
        }
        while let Some(e) = ev.next_if(|e| e.time_us <= t) {
            ekf.set_ev(e);
        }
        while let Some(g) = gps.next_if(|g| g.time_us <= t) {
            ekf.set_gps(g);
        }
        match *s {
            Sample::Imu {
                t_us,
                dang,
                dvel,
                dt,
            } => {
                ekf.set_imu(t_us, dang, dvel, dt);
                if ekf.update() {
                    let st = ekf.state();
                    // A new innovation is a new fusion (the values are kept between them).
                    if st.ev_pos_innov != last_ev && st.control_status & flag::EV_POS != 0 {
                        last_ev = st.ev_pos_innov;
                        run.ev_fusions.push(Fusion {
                            t_us,
                            hpos_ratio: st.ev_innov_ratio[2],
                            hvel_ratio: if st.control_status & flag::EV_VEL != 0 {
                                st.ev_innov_ratio[0]
                            } else {
                                f32::NAN
                            },
                        });
                    }
                    if st.gps_pos_innov != last_gps && st.control_status & flag::GPS != 0 {
                        last_gps = st.gps_pos_innov;
                        run.gps_fusions.push(Fusion {
                            t_us,
                            hpos_ratio: st.gps_innov_ratio[2],
                            hvel_ratio: st.gps_innov_ratio[0],
                        });
                    }
                    run.snapshots.push(Snapshot { t_us, state: st });
                }
            }
            Sample::Baro { t_us, hgt } => ekf.set_baro(t_us, hgt),
            Sample::Mag { t_us, mag } => ekf.set_mag(t_us, mag),
        }
    }
    Ok(run)
}

/// The p-th percentile (0..=100) of `v` (nearest rank; NaN when empty).
pub fn percentile(v: &[f64], p: f64) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    let mut s = v.to_vec();
    s.sort_by(f64::total_cmp);
    let k = ((p / 100.0) * (s.len() - 1) as f64).round() as usize;
    s[k.min(s.len() - 1)]
}

/// What the estimator's state shows over a run, for one aiding source (`source_flag`).
#[derive(Debug, Clone, Default)]
pub struct Summary {
    /// From the first sample the bridge sent to the first update fusing it (s).
    pub time_to_first_fusion_s: f64,
    /// Updates after the first fusion (outside `excused`) without the source's flag.
    pub updates_without_fusion: usize,
    /// Horizontal position resets after the first fusion, outside `excused`.
    pub resets_after_start: u32,
    pub fusions: usize,
    /// Horizontal position test ratios: share below 1, percentiles 50, 95, 99, max.
    pub ratio_below_1: f64,
    pub ratio_p50: f64,
    pub ratio_p95: f64,
    pub ratio_p99: f64,
    pub ratio_max: f64,
    /// Horizontal error of the estimator's position against the truth, from 2 s after the first
    /// fusion to the end (outside `excused`), at 10 Hz: RMS and max (m).
    pub rms_h_m: f64,
    pub max_h_m: f64,
    pub samples: usize,
}

/// Summarises `run` for the source whose flag is `source_flag` ([`flag::EV_POS`] or
/// [`flag::GPS`]); `first_sent_us` is when the bridge's first sample arrived; `excused` is an
/// interval (an outage and the recovery after it) where loss of fusion and a reset are expected.
pub fn summarise(
    run: &Run,
    traj: &Trajectory,
    source_flag: u32,
    first_sent_us: u64,
    excused: Option<(u64, u64)>,
) -> Summary {
    let inside = |t: u64| excused.is_some_and(|(a, b)| t >= a && t < b);
    let mut s = Summary::default();
    let Some(first) = run
        .snapshots
        .iter()
        .find(|x| x.state.control_status & source_flag != 0)
    else {
        s.time_to_first_fusion_s = f64::INFINITY;
        return s;
    };
    s.time_to_first_fusion_s = (first.t_us as f64 - first_sent_us as f64) * 1e-6;
    let resets0 = first.state.pos_ne_resets;
    let mut last_resets = resets0;
    let mut errs = Vec::new();
    let mut next_err = first.t_us + 2_000_000;
    for x in run.snapshots.iter().filter(|x| x.t_us >= first.t_us) {
        let r = x.state.pos_ne_resets;
        if r != last_resets {
            if !inside(x.t_us) {
                s.resets_after_start += u32::from(r.wrapping_sub(last_resets));
            }
            last_resets = r;
        }
        if inside(x.t_us) {
            continue;
        }
        if x.state.control_status & source_flag == 0 {
            s.updates_without_fusion += 1;
        }
        if x.t_us >= next_err {
            next_err = x.t_us + 100_000;
            let truth = traj.at(x.t_us).pos;
            let p = x.state.pos_ned;
            errs.push(((p[0] as f64 - truth.x).powi(2) + (p[1] as f64 - truth.y).powi(2)).sqrt());
        }
    }
    let fusions = if source_flag == flag::GPS {
        &run.gps_fusions
    } else {
        &run.ev_fusions
    };
    let ratios: Vec<f64> = fusions
        .iter()
        .filter(|f| !inside(f.t_us))
        .map(|f| f.hpos_ratio as f64)
        .collect();
    s.fusions = ratios.len();
    s.ratio_below_1 =
        ratios.iter().filter(|r| **r < 1.0).count() as f64 / ratios.len().max(1) as f64;
    s.ratio_p50 = percentile(&ratios, 50.0);
    s.ratio_p95 = percentile(&ratios, 95.0);
    s.ratio_p99 = percentile(&ratios, 99.0);
    s.ratio_max = ratios.iter().copied().fold(f64::NAN, f64::max);
    s.samples = errs.len();
    s.rms_h_m = (errs.iter().map(|e| e * e).sum::<f64>() / errs.len().max(1) as f64).sqrt();
    s.max_h_m = errs.iter().copied().fold(0.0, f64::max);
    s
}

/// The parameters of PX4 set up as launch/README.md says for the bridge's local-frame output:
/// external vision horizontal position (and velocity when `vel`), baro height, the magnetometer
/// for yaw with the declination PX4 saved (`decl_deg`), `EKF2_EV_DELAY` = the link's delay.
pub fn px4_vision_params(ekf: &Params, vel: bool, decl_deg: f32, ev_delay_ms: f32) -> Params {
    let mut p = *ekf;
    p.fusion_mode = crate::mask::USE_EVPOS | if vel { crate::mask::USE_EVVEL } else { 0 };
    p.vdist_sensor_type = 0; // VDIST_SENSOR_BARO
    p.ev_delay_ms = ev_delay_ms;
    p.mag_declination_deg = decl_deg;
    p
}

/// The same for the GPS path (`EKF2_GPS_CTRL` on, `EKF2_GPS_DELAY` = the link's delay).
pub fn px4_gps_params(ekf: &Params, decl_deg: f32, gps_delay_ms: f32) -> Params {
    let mut p = *ekf;
    p.fusion_mode = crate::mask::USE_GPS;
    p.vdist_sensor_type = 0;
    p.gps_delay_ms = gps_delay_ms;
    p.mag_declination_deg = decl_deg;
    p
}

/// ECL's default parameters.
pub fn default_params() -> Result<Params, Error> {
    Ok(Ekf::new(0)?.params())
}

#[cfg(all(test, not(ekf2_missing)))]
mod tests {
    use super::*;
    use crate::sensors::{Gauss, TruthPoint};
    use nalgebra::UnitQuaternion;

    /// A circle of 60 m radius at 5 m/s, 40 m up, heading along the track, 60 s.
    fn circle() -> (Vec<TruthPoint>, u64) {
        let t0 = 1_000_000_000u64;
        let pts = (0..=240)
            .map(|k| {
                let t = k as f64 * 0.25;
                let a = t * 5.0 / 60.0;
                TruthPoint {
                    t_us: t0 + (t * 1e6) as u64,
                    pos_ned: [60.0 * a.sin(), 60.0 * (1.0 - a.cos()), -40.0],
                    q_nb: UnitQuaternion::from_euler_angles(0.0, 0.0, a),
                }
            })
            .collect();
        (pts, t0)
    }

    fn fly(sigma_claimed: f32, swap: bool) -> Summary {
        let (pts, t0) = circle();
        let traj = Trajectory::new(&pts).expect("trajectory");
        let mut g = Gauss::new(7);
        let ev: Vec<EvSample> = (20..590)
            .map(|k| {
                let t = t0 + k * 100_000;
                let p = traj.at(t).pos;
                let (n, e) = (p.x + g.sample(), p.y + g.sample());
                let (n, e) = if swap { (e, n) } else { (n, e) };
                EvSample {
                    time_us: t,
                    pos: [n as f32, e as f32, p.z as f32],
                    vel: [f32::NAN; 3],
                    quat: [f32::NAN; 4],
                    pos_var: [sigma_claimed * sigma_claimed; 3],
                    vel_cov: [0.0; 9],
                    ang_var: 0.01,
                    vel_body: false,
                }
            })
            .collect();
        let params = px4_vision_params(&default_params().expect("ekf"), false, 0.0, 0.0);
        let run = replay(
            &traj,
            &params,
            &Inputs {
                ev: ev.clone(),
                ..Default::default()
            },
            t0 - 5_000_000,
            t0 + 60_000_000,
            100.0,
            sensors::field_ned(0.0, 60.0, 0.5),
            &Noise::default(),
            3,
        )
        .expect("replay");
        summarise(&run, &traj, flag::EV_POS, ev[0].time_us, None)
    }

    #[test]
    fn honest_vision_fixes_are_fused_and_beat_their_own_noise() {
        let s = fly(1.0, false);
        eprintln!("{s:?}");
        assert!(s.time_to_first_fusion_s < 2.0, "{s:?}");
        assert_eq!(s.updates_without_fusion, 0, "{s:?}");
        assert!(s.ratio_below_1 >= 0.95, "{s:?}");
        // Better than the fixes themselves (1 m per axis: sqrt(2) m horizontally).
        assert!(s.rms_h_m < 2f64.sqrt(), "{s:?}");
    }

    #[test]
    fn overconfident_or_swapped_fixes_show_in_the_estimator() {
        let s = fly(0.2, false);
        eprintln!("x0.2: {s:?}");
        assert!(s.ratio_below_1 < 0.95, "{s:?}");
        let s = fly(1.0, true);
        eprintln!("swapped: {s:?}");
        assert!(s.ratio_below_1 < 0.95 || s.rms_h_m > 5.0, "{s:?}");
    }
}
