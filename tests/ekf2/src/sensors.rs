//! The sensors of a flight's truth: a smooth trajectory through the truth's poses (natural cubic
//! splines of position and of the body's Euler angles against time, extended at constant velocity
//! and attitude beyond the ends, so that it stays twice differentiable), and what an IMU, a
//! barometer and a magnetometer on it measure, with white noise and constant biases of MEMS
//! grade (ECL's `test/sensor_simulator/` feeds the filter the same way: delta angles and
//! velocities per IMU sample, baro height, body-frame field).

use nalgebra::{UnitQuaternion, Vector3};

/// Standard gravity (m/s^2), as ECL's `CONSTANTS_ONE_G`.
pub const G: f64 = 9.80665;

/// One truth sample: the time (us, the harness clock), the position (NED about the local
/// origin, m) and the body-to-NED attitude.
#[derive(Debug, Clone, Copy)]
pub struct TruthPoint {
    pub t_us: u64,
    pub pos_ned: [f64; 3],
    pub q_nb: UnitQuaternion<f64>,
}

/// A natural cubic spline of one coordinate (second derivative zero at both ends).
#[derive(Debug, Clone)]
struct Spline {
    t: Vec<f64>,
    y: Vec<f64>,
    m: Vec<f64>, // second derivatives at the knots
}

impl Spline {
    fn new(t: &[f64], y: &[f64]) -> Spline {
        let n = t.len();
        let mut m = vec![0.0; n];
        if n > 2 {
            // Tridiagonal system for the interior second derivatives (Thomas algorithm).
            let mut c = vec![0.0; n];
            let mut d = vec![0.0; n];
            for i in 1..n - 1 {
                let h0 = t[i] - t[i - 1];
                let h1 = t[i + 1] - t[i];
                let a = h0 / 6.0;
                let b = (h0 + h1) / 3.0;
                let cc = h1 / 6.0;
                let r = (y[i + 1] - y[i]) / h1 - (y[i] - y[i - 1]) / h0;
                let den = b - a * c[i - 1];
                c[i] = cc / den;
                d[i] = (r - a * d[i - 1]) / den;
            }
            for i in (1..n - 1).rev() {
                m[i] = d[i] - c[i] * m[i + 1];
            }
        }
        Spline {
            t: t.to_vec(),
            y: y.to_vec(),
            m,
        }
    }

    /// Value, first and second derivative at `x` (linear beyond the ends).
    fn eval(&self, x: f64) -> (f64, f64, f64) {
        let n = self.t.len();
        if n == 1 {
            return (self.y[0], 0.0, 0.0);
        }
        let seg = |i: usize, x: f64| {
            let (t0, t1) = (self.t[i], self.t[i + 1]);
            let h = t1 - t0;
            let (a, b) = ((t1 - x) / h, (x - t0) / h);
            let (m0, m1) = (self.m[i], self.m[i + 1]);
            let y = a * self.y[i]
                + b * self.y[i + 1]
                + ((a * a * a - a) * m0 + (b * b * b - b) * m1) * h * h / 6.0;
            let dy = (self.y[i + 1] - self.y[i]) / h - (3.0 * a * a - 1.0) * h * m0 / 6.0
                + (3.0 * b * b - 1.0) * h * m1 / 6.0;
            let ddy = a * m0 + b * m1;
            (y, dy, ddy)
        };
        if x <= self.t[0] {
            let (y, dy, _) = seg(0, self.t[0]);
            return (y + dy * (x - self.t[0]), dy, 0.0);
        }
        if x >= self.t[n - 1] {
            let (y, dy, _) = seg(n - 2, self.t[n - 1]);
            return (y + dy * (x - self.t[n - 1]), dy, 0.0);
        }
        let i = match self.t.binary_search_by(|v| v.total_cmp(&x)) {
            Ok(i) => i.min(n - 2),
            Err(i) => i - 1,
        };
        seg(i, x)
    }

    /// Value at `x`, held constant beyond the ends.
    fn eval_held(&self, x: f64) -> f64 {
        let n = self.t.len();
        self.eval(x.clamp(self.t[0], self.t[n - 1])).0
    }
}

/// A smooth, twice-differentiable path through the truth.
#[derive(Debug, Clone)]
pub struct Trajectory {
    pos: [Spline; 3],
    euler: [Spline; 3], // roll, pitch, yaw (yaw unwrapped)
    pub t0_us: u64,
    pub t1_us: u64,
}

/// The trajectory's state at a time.
#[derive(Debug, Clone, Copy)]
pub struct Kinematics {
    pub pos: Vector3<f64>,
    pub vel: Vector3<f64>,
    pub acc: Vector3<f64>,
    pub q_nb: UnitQuaternion<f64>,
}

impl Trajectory {
    /// Through `points` (sorted by time, at least two, distinct times).
    pub fn new(points: &[TruthPoint]) -> Option<Trajectory> {
        if points.len() < 2 || points.windows(2).any(|w| w[1].t_us <= w[0].t_us) {
            return None;
        }
        let t0 = points[0].t_us;
        let ts: Vec<f64> = points.iter().map(|p| (p.t_us - t0) as f64 * 1e-6).collect();
        let axis = |k: usize| -> Vec<f64> { points.iter().map(|p| p.pos_ned[k]).collect() };
        let mut eul: [Vec<f64>; 3] = [vec![], vec![], vec![]];
        let mut last_yaw: Option<f64> = None;
        for p in points {
            let (r, pi, mut y) = p.q_nb.euler_angles();
            if let Some(l) = last_yaw {
                while y - l > std::f64::consts::PI {
                    y -= std::f64::consts::TAU;
                }
                while y - l < -std::f64::consts::PI {
                    y += std::f64::consts::TAU;
                }
            }
            last_yaw = Some(y);
            eul[0].push(r);
            eul[1].push(pi);
            eul[2].push(y);
        }
        Some(Trajectory {
            pos: [
                Spline::new(&ts, &axis(0)),
                Spline::new(&ts, &axis(1)),
                Spline::new(&ts, &axis(2)),
            ],
            euler: [
                Spline::new(&ts, &eul[0]),
                Spline::new(&ts, &eul[1]),
                Spline::new(&ts, &eul[2]),
            ],
            t0_us: t0,
            t1_us: points[points.len() - 1].t_us,
        })
    }

    /// The state at `t_us` (constant velocity and attitude beyond the truth's ends).
    pub fn at(&self, t_us: u64) -> Kinematics {
        let x = (t_us as f64 - self.t0_us as f64) * 1e-6;
        let mut p = [0.0; 3];
        let mut v = [0.0; 3];
        let mut a = [0.0; 3];
        for k in 0..3 {
            let (y, dy, ddy) = self.pos[k].eval(x);
            p[k] = y;
            v[k] = dy;
            a[k] = ddy;
        }
        let q = UnitQuaternion::from_euler_angles(
            self.euler[0].eval_held(x),
            self.euler[1].eval_held(x),
            self.euler[2].eval_held(x),
        );
        Kinematics {
            pos: Vector3::from(p),
            vel: Vector3::from(v),
            acc: Vector3::from(a),
            q_nb: q,
        }
    }
}

/// Noise and bias of the simulated sensors (1 sigma).
#[derive(Debug, Clone, Copy)]
pub struct Noise {
    /// Gyro white noise per sample (rad/s) and constant bias per axis (rad/s).
    pub gyro: f64,
    pub gyro_bias: f64,
    /// Accelerometer white noise per sample (m/s^2) and constant bias per axis (m/s^2).
    pub accel: f64,
    pub accel_bias: f64,
    /// Baro white noise (m) and its constant offset from the truth's altitude (m).
    pub baro: f64,
    pub baro_offset_m: f64,
    /// Magnetometer white noise (gauss).
    pub mag: f64,
}

impl Default for Noise {
    /// A consumer-grade MEMS IMU (ICM-20602 class: ~0.005 rad/s and ~0.05 m/s^2 of noise per
    /// 250 Hz sample, biases of a few mrad/s and cm/s^2 after calibration), a baro with 0.3 m
    /// of noise, a magnetometer with 5 mgauss.
    fn default() -> Noise {
        Noise {
            gyro: 0.005,
            gyro_bias: 0.003,
            accel: 0.05,
            accel_bias: 0.05,
            baro: 0.3,
            baro_offset_m: 12.0,
            mag: 0.005,
        }
    }
}

/// One sensor sample for the estimator.
#[derive(Debug, Clone, Copy)]
pub enum Sample {
    Imu {
        t_us: u64,
        dang: [f32; 3],
        dvel: [f32; 3],
        dt: f32,
    },
    Baro {
        t_us: u64,
        hgt: f32,
    },
    Mag {
        t_us: u64,
        mag: [f32; 3],
    },
}

impl Sample {
    pub fn time_us(&self) -> u64 {
        match *self {
            Sample::Imu { t_us, .. } | Sample::Baro { t_us, .. } | Sample::Mag { t_us, .. } => t_us,
        }
    }
}

/// Rates of the simulated sensors (Hz), as ECL's own tests run them.
pub const IMU_HZ: u64 = 250;
pub const BARO_HZ: u64 = 25;
pub const MAG_HZ: u64 = 50;

/// A seeded Gaussian source.
#[derive(Debug)]
pub struct Gauss(fastrand::Rng);

impl Gauss {
    pub fn new(seed: u64) -> Gauss {
        Gauss(fastrand::Rng::with_seed(seed))
    }
    /// A standard normal draw (Box-Muller).
    pub fn sample(&mut self) -> f64 {
        let u1 = self.0.f64().max(1e-300);
        let u2 = self.0.f64();
        (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
    }
    fn vec3(&mut self, s: f64) -> Vector3<f64> {
        Vector3::new(self.sample() * s, self.sample() * s, self.sample() * s)
    }
}

/// The sensors' samples over `[from_us, to_us)`, in time order: IMU delta angles and velocities
/// from the trajectory's attitude change and specific force, the baro's height above mean sea
/// level (`alt0_m` is the local origin's), and the earth's field `field_ned` (gauss) in the body
/// frame.
pub fn simulate(
    traj: &Trajectory,
    from_us: u64,
    to_us: u64,
    alt0_m: f64,
    field_ned: Vector3<f64>,
    noise: &Noise,
    seed: u64,
) -> Vec<Sample> {
    let mut g = Gauss::new(seed);
    let gyro_bias = g.vec3(noise.gyro_bias);
    let accel_bias = g.vec3(noise.accel_bias);
    let dt_us = 1_000_000 / IMU_HZ;
    let dt = dt_us as f64 * 1e-6;
    let gravity = Vector3::new(0.0, 0.0, G);
    let mut out = Vec::with_capacity(((to_us - from_us) / dt_us) as usize * 2);
    let mut prev = traj.at(from_us);
    let mut t = from_us + dt_us;
    let baro_every = IMU_HZ / BARO_HZ;
    let mag_every = IMU_HZ / MAG_HZ;
    let mut k: u64 = 0;
    while t < to_us {
        let now = traj.at(t);
        let mid = traj.at(t - dt_us / 2);
        // Delta angle: the body rotation from the previous sample to this one, in the body frame.
        let dq = prev.q_nb.inverse() * now.q_nb;
        let dang = dq.scaled_axis() + (gyro_bias + g.vec3(noise.gyro)) * dt;
        // Delta velocity: the specific force (acceleration minus gravity) in the body frame.
        let f_body = mid.q_nb.inverse() * (mid.acc - gravity);
        let dvel = (f_body + accel_bias + g.vec3(noise.accel)) * dt;
        out.push(Sample::Imu {
            t_us: t,
            dang: [dang.x as f32, dang.y as f32, dang.z as f32],
            dvel: [dvel.x as f32, dvel.y as f32, dvel.z as f32],
            dt: dt as f32,
        });
        k += 1;
        if k.is_multiple_of(baro_every) {
            let hgt = alt0_m - now.pos.z + noise.baro_offset_m + g.sample() * noise.baro;
            out.push(Sample::Baro {
                t_us: t,
                hgt: hgt as f32,
            });
        }
        if k.is_multiple_of(mag_every) {
            let m = now.q_nb.inverse() * field_ned + g.vec3(noise.mag);
            out.push(Sample::Mag {
                t_us: t,
                mag: [m.x as f32, m.y as f32, m.z as f32],
            });
        }
        prev = now;
        t += dt_us;
    }
    out
}

/// The earth's field (NED, gauss) from declination, inclination (deg) and strength.
pub fn field_ned(decl_deg: f64, incl_deg: f64, gauss: f64) -> Vector3<f64> {
    let (d, i) = (decl_deg.to_radians(), incl_deg.to_radians());
    Vector3::new(
        gauss * i.cos() * d.cos(),
        gauss * i.cos() * d.sin(),
        gauss * i.sin(),
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_spline_passes_through_its_knots_and_derives_a_parabola() {
        let t: Vec<f64> = (0..20).map(|i| i as f64 * 0.25).collect();
        let y: Vec<f64> = t.iter().map(|x| 0.5 * x * x).collect();
        let s = Spline::new(&t, &y);
        for (x, v) in t.iter().zip(&y) {
            assert!((s.eval(*x).0 - v).abs() < 1e-9);
        }
        // Away from the natural ends, velocity and acceleration of x^2 / 2.
        let (_, dy, ddy) = s.eval(2.4);
        assert!((dy - 2.4).abs() < 0.02, "{dy}");
        assert!((ddy - 1.0).abs() < 0.05, "{ddy}");
    }

    #[test]
    fn a_level_vehicle_at_rest_measures_gravity_and_no_rotation() {
        let q = UnitQuaternion::from_euler_angles(0.0, 0.0, 0.7);
        let pts: Vec<TruthPoint> = (0..5)
            .map(|i| TruthPoint {
                t_us: i * 1_000_000,
                pos_ned: [1.0, 2.0, -50.0],
                q_nb: q,
            })
            .collect();
        let traj = Trajectory::new(&pts).expect("trajectory");
        let quiet = Noise {
            gyro: 0.0,
            gyro_bias: 0.0,
            accel: 0.0,
            accel_bias: 0.0,
            baro: 0.0,
            baro_offset_m: 0.0,
            mag: 0.0,
        };
        let s = simulate(
            &traj,
            0,
            2_000_000,
            100.0,
            field_ned(10.0, 60.0, 0.5),
            &quiet,
            1,
        );
        let mut imu = 0;
        for x in &s {
            match *x {
                Sample::Imu { dang, dvel, dt, .. } => {
                    imu += 1;
                    assert!(dang.iter().all(|a| a.abs() < 1e-6), "{dang:?}");
                    assert!(
                        (dvel[2] / dt + G as f32).abs() < 1e-3 && dvel[0].abs() < 1e-5,
                        "{dvel:?}"
                    );
                }
                Sample::Baro { hgt, .. } => assert!((hgt - 150.0).abs() < 1e-3, "{hgt}"),
                Sample::Mag { mag, .. } => {
                    let n = (mag[0] * mag[0] + mag[1] * mag[1] + mag[2] * mag[2]).sqrt();
                    assert!((n - 0.5).abs() < 1e-4, "{n}");
                }
            }
        }
        assert_eq!(imu, 499);
    }
}
