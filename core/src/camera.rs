//! Pinhole camera intrinsics and camera poses in the local ENU frame (OpenCV axis convention).
//!
//! Pixel convention: (0, 0) is the centre of the top-left pixel (OpenCV). Camera axes: x right, y down,
//! z forward. A pose is a position in ENU plus heading (degrees clockwise from north), tilt (degrees
//! below the horizon, 90 = nadir) and roll (degrees about the optical axis, clockwise in the image).

use nalgebra::{Matrix3, Rotation3, Vector3};
use serde::{Deserialize, Serialize};

use crate::Error;

/// Pinhole intrinsics of an undistorted camera.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Camera {
    pub width: u32,
    pub height: u32,
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
}

impl Camera {
    /// A camera with square pixels and the principal point at the image centre.
    pub fn from_hfov(width: u32, height: u32, hfov_deg: f64) -> Result<Self, Error> {
        if !(1.0..179.0).contains(&hfov_deg) {
            return Err(Error::Config(format!(
                "hfov_deg must be in (1, 179), got {hfov_deg}"
            )));
        }
        let fx = (width as f64 / 2.0) / (hfov_deg.to_radians() / 2.0).tan();
        Self::new(
            width,
            height,
            fx,
            fx,
            (width as f64 - 1.0) / 2.0,
            (height as f64 - 1.0) / 2.0,
        )
    }

    /// A camera from explicit intrinsics, validated.
    pub fn new(width: u32, height: u32, fx: f64, fy: f64, cx: f64, cy: f64) -> Result<Self, Error> {
        if width < 16 || height < 16 || width > 16384 || height > 16384 {
            return Err(Error::Config(format!(
                "camera size {width}x{height} out of range 16..16384"
            )));
        }
        if !(fx.is_finite() && fy.is_finite() && fx > 0.0 && fy > 0.0) {
            return Err(Error::Config(format!(
                "focal lengths must be positive, got fx={fx} fy={fy}"
            )));
        }
        if !(cx.is_finite() && cy.is_finite()) {
            return Err(Error::Config("principal point must be finite".into()));
        }
        Ok(Self {
            width,
            height,
            fx,
            fy,
            cx,
            cy,
        })
    }

    /// Horizontal field of view (degrees).
    pub fn hfov_deg(&self) -> f64 {
        2.0 * ((self.width as f64 / 2.0) / self.fx).atan().to_degrees()
    }

    /// Vertical field of view (degrees).
    pub fn vfov_deg(&self) -> f64 {
        2.0 * ((self.height as f64 / 2.0) / self.fy).atan().to_degrees()
    }

    /// The 3x3 intrinsic matrix K.
    pub fn k(&self) -> Matrix3<f64> {
        Matrix3::new(self.fx, 0.0, self.cx, 0.0, self.fy, self.cy, 0.0, 0.0, 1.0)
    }

    /// Ground footprint (width, height in metres) of a nadir view from `alt` metres over flat ground.
    pub fn nadir_footprint(&self, alt: f64) -> (f64, f64) {
        (
            alt * self.width as f64 / self.fx,
            alt * self.height as f64 / self.fy,
        )
    }

    /// Direction (camera frame, z = 1) of the ray through pixel (u, v).
    pub fn ray(&self, u: f64, v: f64) -> Vector3<f64> {
        Vector3::new((u - self.cx) / self.fx, (v - self.cy) / self.fy, 1.0)
    }

    /// Projects a camera-frame point to pixels; `None` behind the camera.
    pub fn project(&self, p: &Vector3<f64>) -> Option<(f64, f64)> {
        if p.z <= 1e-9 {
            return None;
        }
        Some((self.fx * p.x / p.z + self.cx, self.fy * p.y / p.z + self.cy))
    }
}

/// A camera pose in the local ENU frame.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Pose {
    /// Camera centre, ENU metres.
    pub position: [f64; 3],
    /// Forward direction, degrees clockwise from north.
    pub heading_deg: f64,
    /// Degrees below the horizon (90 = straight down).
    pub tilt_deg: f64,
    /// Degrees about the optical axis.
    pub roll_deg: f64,
}

impl Pose {
    /// Rotation taking camera-frame vectors to ENU (columns: camera x, y, z axes in ENU).
    pub fn r_world_from_cam(&self) -> Matrix3<f64> {
        let (h, t) = (self.heading_deg.to_radians(), self.tilt_deg.to_radians());
        let f = Vector3::new(h.sin() * t.cos(), h.cos() * t.cos(), -t.sin());
        let r0 = Vector3::new(h.cos(), -h.sin(), 0.0);
        let d0 = f.cross(&r0);
        let roll = self.roll_deg.to_radians();
        let (sr, cr) = roll.sin_cos();
        // Roll rotates the image axes about the optical axis.
        let x = r0 * cr + d0 * sr;
        let y = -r0 * sr + d0 * cr;
        Matrix3::from_columns(&[x, y, f])
    }

    /// Rotation taking ENU vectors to the camera frame.
    pub fn r_cam_from_world(&self) -> Matrix3<f64> {
        self.r_world_from_cam().transpose()
    }

    /// World point to camera frame.
    pub fn world_to_cam(&self, p: &Vector3<f64>) -> Vector3<f64> {
        self.r_cam_from_world() * (p - Vector3::from(self.position))
    }

    /// Recovers heading/tilt/roll from a camera-to-world rotation.
    pub fn from_rotation(position: [f64; 3], r_world_from_cam: &Matrix3<f64>) -> Self {
        let f = r_world_from_cam.column(2);
        let x = r_world_from_cam.column(0);
        let tilt = (-f.z).clamp(-1.0, 1.0).asin();
        // Heading of the forward axis; near nadir, take it from the image "up" direction (-y).
        let horiz = (f.x * f.x + f.y * f.y).sqrt();
        let heading = if horiz > 1e-6 {
            f.x.atan2(f.y)
        } else {
            let up = -r_world_from_cam.column(1);
            up.x.atan2(up.y)
        };
        let h = heading;
        let r0 = Vector3::new(h.cos(), -h.sin(), 0.0);
        let f3 = Vector3::new(f.x, f.y, f.z);
        let d0 = f3.cross(&r0);
        let roll = x.dot(&d0).atan2(x.dot(&r0));
        Self {
            position,
            heading_deg: heading.to_degrees().rem_euclid(360.0),
            tilt_deg: tilt.to_degrees(),
            roll_deg: roll.to_degrees(),
        }
    }

    /// The rotation as a unit quaternion (w, x, y, z) of camera-to-ENU.
    pub fn quaternion_wxyz(&self) -> [f64; 4] {
        let q = nalgebra::UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(
            self.r_world_from_cam(),
        ));
        [q.w, q.i, q.j, q.k]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn published_spacing_example() {
        let cam = Camera::from_hfov(640, 480, 84.0).expect("camera");
        let (w, h) = cam.nadir_footprint(70.0);
        let spacing = w.min(h) / 4.0;
        assert!((spacing - 23.6).abs() < 0.1, "spacing {spacing}");
    }

    #[test]
    fn nadir_north_up_image_top_is_north() {
        let p = Pose {
            position: [0.0, 0.0, 100.0],
            heading_deg: 0.0,
            tilt_deg: 90.0,
            roll_deg: 0.0,
        };
        let cam = Camera::from_hfov(640, 480, 60.0).expect("camera");
        let north = p.world_to_cam(&Vector3::new(0.0, 10.0, 0.0));
        let (_, v) = cam.project(&north).expect("in front");
        assert!(v < cam.cy, "north should be above centre, v={v}");
        let east = p.world_to_cam(&Vector3::new(10.0, 0.0, 0.0));
        let (u, _) = cam.project(&east).expect("in front");
        assert!(u > cam.cx);
    }

    #[test]
    fn rotation_round_trip() {
        for &(h, t, r) in &[
            (30.0, 45.0, 0.0),
            (200.0, 60.0, 5.0),
            (359.0, 20.0, -7.0),
            (90.0, 89.0, 2.0),
        ] {
            let p = Pose {
                position: [1.0, 2.0, 3.0],
                heading_deg: h,
                tilt_deg: t,
                roll_deg: r,
            };
            let q = Pose::from_rotation(p.position, &p.r_world_from_cam());
            assert!((q.heading_deg - h).abs() < 1e-6, "{q:?}");
            assert!((q.tilt_deg - t).abs() < 1e-6);
            assert!((q.roll_deg - r).abs() < 1e-6);
            let m = p.r_world_from_cam();
            assert!((m.determinant() - 1.0).abs() < 1e-9);
        }
    }
}
