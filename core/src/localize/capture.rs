//! Stage "capture" (query side): a real camera and the preparation of its images for the database
//! (anti-alias, undistort and resample onto the database camera, blur to the renders' resolution).

use opencv::core::{Mat, Scalar, Size, CV_32FC1};
use opencv::prelude::*;
use opencv::{calib3d, imgproc};
use serde::{Deserialize, Serialize};

use crate::camera::Camera;
use crate::image::RgbImage;
use crate::Error;

use super::types::k_mat;

/// A real camera: pinhole intrinsics plus OpenCV distortion (k1, k2, p1, p2, k3).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct QueryCamera {
    pub camera: Camera,
    pub dist: [f64; 5],
}

/// Undistorts query images and resamples them onto the database camera (precomputed maps).
pub struct QueryPreparer {
    query: QueryCamera,
    target: Camera,
    map1: Mat,
    map2: Mat,
    mask: Vec<bool>,
    /// Gaussian sigma (query pixels) applied before resampling: anti-aliasing when the query
    /// camera has finer pixels than the database camera.
    pre_sigma: f64,
    /// Gaussian sigma (database-camera pixels) applied after resampling: resolution matching.
    post_sigma: f64,
}

/// Blur (database-camera pixels) that brings a sharp query to the detail of the database's renders.
/// A view rendered at height `h` and tilt `t` from an ortho of `r` m per pixel shows a texel as
/// `rho = r * f * sin(t) / h` pixels; bilinear texture lookup blurs it to a sigma of about
/// `0.41 rho` (a triangle kernel of width `rho`). A real photo has about 0.5 px of blur, so the query
/// gets the difference. `rho` is the median over the database's altitudes and tilts (the vehicle's
/// height is not known before the fix). 0 where the renders are sharper than their pixels.
pub fn resolution_match_sigma(db: &crate::db::Manifest) -> f64 {
    let Some(r) = db.map_resolution_m.filter(|r| *r > 0.0) else {
        return 0.0;
    };
    let f = db.camera.fx.min(db.camera.fy);
    let mut rho: Vec<f64> = db
        .grid
        .altitudes_agl_m
        .iter()
        .flat_map(|&h| {
            db.grid
                .tilts_deg
                .iter()
                .map(move |&t| r * f * t.to_radians().sin().max(0.1) / h.max(1.0))
        })
        .collect();
    rho.sort_by(f64::total_cmp);
    let Some(&m) = rho.get(rho.len() / 2) else {
        return 0.0;
    };
    ((0.41 * m).powi(2) - 0.25).max(0.0).sqrt()
}

impl QueryPreparer {
    /// Maps from the database camera's pixels into the query image. Refuses a query camera that does
    /// not cover at least 97 % of the database camera's view.
    pub fn new(query: QueryCamera, target: Camera) -> Result<Self, Error> {
        let kq = k_mat(&query.camera)?;
        let kt = k_mat(&target)?;
        let dist = Mat::from_slice(&query.dist)?.try_clone()?;
        let (mut map1, mut map2) = (Mat::default(), Mat::default());
        let size = Size::new(target.width as i32, target.height as i32);
        calib3d::init_undistort_rectify_map(
            &kq,
            &dist,
            &Mat::default(),
            &kt,
            size,
            CV_32FC1,
            &mut map1,
            &mut map2,
        )?;
        let mx = map1.data_typed::<f32>()?;
        let my = map2.data_typed::<f32>()?;
        let (qw, qh) = (query.camera.width as f32, query.camera.height as f32);
        let mask: Vec<bool> = mx
            .iter()
            .zip(my)
            .map(|(&x, &y)| x >= 0.0 && y >= 0.0 && x <= qw - 1.0 && y <= qh - 1.0)
            .collect();
        let cover = mask.iter().filter(|&&m| m).count() as f64 / mask.len() as f64;
        if cover < 0.97 {
            return Err(Error::Config(format!(
                "the query camera ({}x{}, hfov {:.1} deg) covers only {:.0} % of the database camera's view ({}x{}, hfov {:.1} deg): \
                 it cannot be mapped onto it; rebuild the database for a narrower camera",
                query.camera.width,
                query.camera.height,
                query.camera.hfov_deg(),
                cover * 100.0,
                target.width,
                target.height,
                target.hfov_deg()
            )));
        }
        // Anti-aliasing: a query pixel pitch finer than the target's by s needs sigma 0.5 sqrt(s^2 - 1).
        let s = (query.camera.fx / target.fx).min(query.camera.fy / target.fy);
        let pre_sigma = if s > 1.05 {
            0.5 * (s * s - 1.0).sqrt()
        } else {
            0.0
        };
        Ok(Self {
            query,
            target,
            map1,
            map2,
            mask,
            pre_sigma,
            post_sigma: 0.0,
        })
    }

    /// The preparer for a database: anti-aliasing, and with `match_resolution` the query is also
    /// brought to the detail of the database's renders ([`resolution_match_sigma`]).
    pub fn for_database(
        query: QueryCamera,
        db: &crate::db::Manifest,
        match_resolution: bool,
    ) -> Result<Self, Error> {
        let mut p = Self::new(query, db.camera)?;
        if match_resolution {
            p.post_sigma = resolution_match_sigma(db);
        }
        Ok(p)
    }

    /// Blur after resampling (database-camera pixels; 0 = none).
    pub fn resolution_sigma(&self) -> f64 {
        self.post_sigma
    }

    /// The database camera.
    pub fn target(&self) -> &Camera {
        &self.target
    }

    /// Pixels of the prepared image that come from the query image.
    pub fn mask(&self) -> &[bool] {
        &self.mask
    }

    /// Undistorts and resamples one query image.
    pub fn prepare(&self, img: &RgbImage) -> Result<RgbImage, Error> {
        let (w, h) = (self.target.width as usize, self.target.height as usize);
        let mut data = vec![0u8; w * h * 3];
        self.prepare_into(img, &mut data)?;
        RgbImage::new(w, h, data)
    }

    fn remap(
        &self,
        src: &impl opencv::core::ToInputArray,
        dst: &mut impl opencv::core::ToOutputArray,
    ) -> Result<(), Error> {
        imgproc::remap(
            src,
            dst,
            &self.map1,
            &self.map2,
            imgproc::INTER_LINEAR,
            opencv::core::BORDER_CONSTANT,
            Scalar::all(0.0),
        )?;
        Ok(())
    }

    /// Bytes of a prepared image (the database camera's size, RGB).
    pub fn prepared_len(&self) -> usize {
        self.target.width as usize * self.target.height as usize * 3
    }

    /// Undistorts and resamples one query image straight into `out` ([`Self::prepared_len`]
    /// bytes, RGB rows of the database camera): in the pipeline, the frame's loaned shared-memory
    /// sample, so the prepared frame is written once and never copied.
    pub fn prepare_into(&self, img: &RgbImage, out: &mut [u8]) -> Result<(), Error> {
        let c = &self.query.camera;
        if img.width != c.width as usize || img.height != c.height as usize {
            return Err(Error::Image(format!(
                "wrong size: {}x{}, the query camera is {}x{}",
                img.width, img.height, c.width, c.height
            )));
        }
        if out.len() != self.prepared_len() {
            return Err(Error::Image(format!(
                "the prepared frame needs {} bytes, the buffer has {}",
                self.prepared_len(),
                out.len()
            )));
        }
        // A matrix header over the decoded bytes (no copy).
        let flat = Mat::from_slice(&img.data)?;
        let src = flat.reshape(3, img.height as i32)?;
        let mut blurred = Mat::default();
        if self.pre_sigma > 0.0 {
            imgproc::gaussian_blur_def(&src, &mut blurred, Size::new(0, 0), self.pre_sigma)?;
        }
        let (rows, cols) = (self.target.height as i32, self.target.width as i32);
        let ptr = out.as_ptr();
        let mut dst = Mat::new_rows_cols_with_bytes_mut::<opencv::core::Vec3b>(rows, cols, out)?;
        // Straight into `out`, or into a temporary that the blur then writes into `out`.
        let mut resampled = Mat::default();
        match (self.pre_sigma > 0.0, self.post_sigma > 0.0) {
            (false, false) => self.remap(&src, &mut dst)?,
            (true, false) => self.remap(&blurred, &mut dst)?,
            (false, true) => self.remap(&src, &mut resampled)?,
            (true, true) => self.remap(&blurred, &mut resampled)?,
        }
        if self.post_sigma > 0.0 {
            imgproc::gaussian_blur_def(&resampled, &mut dst, Size::new(0, 0), self.post_sigma)?;
        }
        // OpenCV writes into a destination of the right size and type in place; anything else
        // would have reallocated it and left `out` unwritten.
        if dst.data() != ptr {
            return Err(Error::Image(
                "OpenCV reallocated the prepared frame instead of writing it in place".into(),
            ));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The reference: the same OpenCV steps into freshly allocated matrices.
    fn reference(p: &QueryPreparer, img: &RgbImage) -> Vec<u8> {
        let mut src = img.to_mat_rgb().expect("mat");
        if p.pre_sigma > 0.0 {
            let mut b = Mat::default();
            imgproc::gaussian_blur_def(&src, &mut b, Size::new(0, 0), p.pre_sigma).expect("blur");
            src = b;
        }
        let mut dst = Mat::default();
        p.remap(&src, &mut dst).expect("remap");
        if p.post_sigma > 0.0 {
            let mut b = Mat::default();
            imgproc::gaussian_blur_def(&dst, &mut b, Size::new(0, 0), p.post_sigma).expect("blur");
            dst = b;
        }
        dst.data_bytes().expect("bytes").to_vec()
    }

    #[test]
    fn prepared_in_place_equals_freshly_allocated_for_every_blur() {
        let target = Camera::from_hfov(64, 48, 70.0).expect("camera");
        // A finer, distorted query camera: anti-aliasing, undistortion and resampling all act.
        let query = QueryCamera {
            camera: Camera::from_hfov(96, 72, 72.0).expect("camera"),
            dist: [-0.08, 0.01, 0.001, -0.001, 0.0],
        };
        // A deterministic texture with detail at every scale.
        let bytes = (0..96 * 72 * 3u32)
            .map(|i| (i.wrapping_mul(2_654_435_761) >> 24) as u8)
            .collect();
        let img = RgbImage::new(96, 72, bytes).expect("img");
        for post in [0.0, 0.8] {
            let mut p = QueryPreparer::new(query, target).expect("preparer");
            assert!(p.pre_sigma > 0.0);
            p.post_sigma = post;
            for pre in [p.pre_sigma, 0.0] {
                p.pre_sigma = pre;
                let want = reference(&p, &img);
                // A buffer with stale bytes in it, like a reused shared-memory sample.
                let mut out = vec![7u8; p.prepared_len()];
                p.prepare_into(&img, &mut out).expect("prepare");
                assert_eq!(out, want, "pre {pre} post {post}");
                assert_eq!(p.prepare(&img).expect("prepare").data, want);
            }
        }
        let p = QueryPreparer::new(query, target).expect("preparer");
        let mut short = vec![0u8; p.prepared_len() - 1];
        assert!(p.prepare_into(&img, &mut short).is_err());
    }
}
