//! CPU renderer: the colour image and the depth map of the textured terrain seen by a pinhole camera.
//!
//! The terrain grid is a triangle mesh (vertices at cell centres). Triangles are rasterised with a
//! z-buffer for occlusion; then each covered pixel's ray is intersected exactly with its winning
//! triangle, which gives the depth (camera-frame z, metres along the optical axis) and the world point
//! whose bilinearly sampled texture colours the pixel. Pixels that see no map (outside the grids,
//! masked texture, nodata, beyond `max_range_m`) are invalid: depth NaN and colour black.
//! One view renders on one thread; callers parallelise across views.

use std::path::Path;

use nalgebra::Vector3;

use crate::camera::{Camera, Pose};
use crate::map::MapData;
use crate::Error;

/// Renderer limits.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RenderOptions {
    /// Ignore terrain farther than this from the camera (horizontal metres).
    pub max_range_m: f64,
    /// Most terrain cells rasterised per view; beyond it the mesh is decimated evenly.
    pub max_cells: usize,
    /// The terrain's lowest and highest finite heights (`Grid::min_max`) when the caller knows
    /// them: a build renders thousands of views of one map. `None`: found per view (a scan of
    /// the whole grid).
    pub height_range: Option<(f32, f32)>,
}

impl Default for RenderOptions {
    fn default() -> Self {
        Self {
            max_range_m: 1500.0,
            max_cells: 600_000,
            height_range: None,
        }
    }
}

/// A rendered view.
#[derive(Debug, Clone)]
pub struct Rendered {
    pub width: usize,
    pub height: usize,
    /// Interleaved RGB, row-major.
    pub rgb: Vec<u8>,
    /// Camera-frame depth (m); NaN where invalid.
    pub depth: Vec<f32>,
}

impl Rendered {
    /// Whether pixel (u, v) is valid.
    #[inline]
    pub fn valid(&self, u: usize, v: usize) -> bool {
        self.depth[v * self.width + u].is_finite()
    }

    /// Fraction of valid pixels.
    pub fn valid_fraction(&self) -> f64 {
        self.depth.iter().filter(|d| d.is_finite()).count() as f64 / self.depth.len().max(1) as f64
    }

    /// Depth at a sub-pixel keypoint: bilinear where the four neighbours are valid and agree within
    /// 2 %, else the nearest pixel's depth (so depth edges never blend foreground and background).
    pub fn depth_at(&self, x: f64, y: f64) -> Option<f64> {
        let (w, h) = (self.width as i64, self.height as i64);
        let (xn, yn) = (x.round() as i64, y.round() as i64);
        if xn < 0 || yn < 0 || xn >= w || yn >= h {
            return None;
        }
        let nearest = self.depth[(yn * w + xn) as usize] as f64;
        if !nearest.is_finite() {
            return None;
        }
        let (x0, y0) = (x.floor() as i64, y.floor() as i64);
        if x0 >= 0 && y0 >= 0 && x0 + 1 < w && y0 + 1 < h {
            let d = |xx: i64, yy: i64| self.depth[(yy * w + xx) as usize] as f64;
            let q = [d(x0, y0), d(x0 + 1, y0), d(x0, y0 + 1), d(x0 + 1, y0 + 1)];
            let (lo, hi) = q
                .iter()
                .fold((f64::MAX, f64::MIN), |(a, b), &v| (a.min(v), b.max(v)));
            if q.iter().all(|v| v.is_finite()) && hi - lo < 0.02 * lo {
                let (tx, ty) = (x - x0 as f64, y - y0 as f64);
                return Some(
                    (q[0] * (1.0 - tx) + q[1] * tx) * (1.0 - ty)
                        + (q[2] * (1.0 - tx) + q[3] * tx) * ty,
                );
            }
        }
        Some(nearest)
    }
}

/// Back-projects a pixel and its depth to the ENU point it sees.
pub fn back_project(cam: &Camera, pose: &Pose, u: f64, v: f64, depth: f64) -> [f64; 3] {
    let p = pose.r_world_from_cam() * (cam.ray(u, v) * depth) + Vector3::from(pose.position);
    [p.x, p.y, p.z]
}

/// Renders one view of `map` from `pose`.
pub fn render(map: &MapData, cam: &Camera, pose: &Pose, opts: &RenderOptions) -> Rendered {
    let (w, h) = (cam.width as usize, cam.height as usize);
    let mut out = Rendered {
        width: w,
        height: h,
        rgb: vec![0; w * h * 3],
        depth: vec![f32::NAN; w * h],
    };
    let t = &map.terrain;
    let Some((zmin, zmax)) = opts.height_range.or_else(|| t.min_max()) else {
        return out;
    };
    let r_cw = pose.r_cam_from_world();
    let r_wc = pose.r_world_from_cam();
    let c = Vector3::from(pose.position);

    // Ground region the frustum can see: border rays against the lowest and highest terrain planes.
    let (mut bx0, mut by0, mut bx1, mut by1) = (c.x, c.y, c.x, c.y);
    let n = 16;
    let mut extend = |x: f64, y: f64| {
        bx0 = bx0.min(x);
        by0 = by0.min(y);
        bx1 = bx1.max(x);
        by1 = by1.max(y);
    };
    for k in 0..=n {
        let s = k as f64 / n as f64;
        let (wu, hv) = (w as f64 - 0.5, h as f64 - 0.5);
        for (u, v) in [
            (s * wu - 0.5, -0.5),
            (s * wu - 0.5, hv),
            (-0.5, s * hv - 0.5),
            (wu, s * hv - 0.5),
        ] {
            let d = r_wc * cam.ray(u, v);
            let horiz = (d.x * d.x + d.y * d.y).sqrt().max(1e-12);
            let tmax = opts.max_range_m / horiz;
            for z in [zmin as f64, zmax as f64] {
                let tt = if d.z < -1e-12 {
                    ((z - c.z) / d.z).clamp(0.0, tmax)
                } else {
                    tmax
                };
                let tt = if tt <= 0.0 && c.z >= z { tmax } else { tt };
                extend(c.x + d.x * tt, c.y + d.y * tt);
            }
        }
    }
    let (fc0, fr0) = t.frac(bx0, by0);
    let (fc1, fr1) = t.frac(bx1, by1);
    let c0 = (fc0.floor() as i64 - 1).clamp(0, t.width as i64 - 1) as usize;
    let r0 = (fr0.floor() as i64 - 1).clamp(0, t.height as i64 - 1) as usize;
    let c1 = (fc1.ceil() as i64 + 1).clamp(0, t.width as i64 - 1) as usize;
    let r1 = (fr1.ceil() as i64 + 1).clamp(0, t.height as i64 - 1) as usize;
    if c1 <= c0 || r1 <= r0 {
        return out;
    }
    let cells = (c1 - c0) * (r1 - r0);
    let stride = ((cells as f64 / opts.max_cells as f64).sqrt().ceil() as usize).max(1);
    let nc = (c1 - c0) / stride + 1;
    let nr = (r1 - r0) / stride + 1;

    // Project the mesh vertices once.
    const NEAR: f64 = 0.05;
    let mut verts: Vec<[f64; 3]> = Vec::with_capacity(nc * nr);
    for j in 0..nr {
        for i in 0..nc {
            let (col, row) = ((c0 + i * stride).min(c1), (r0 + j * stride).min(r1));
            let hgt = t.at(col, row) as f64;
            let (x, y) = t.centre(col, row);
            let p = r_cw * (Vector3::new(x, y, hgt) - c);
            let far = ((x - c.x).powi(2) + (y - c.y).powi(2)).sqrt() > opts.max_range_m;
            if !hgt.is_finite() || p.z < NEAR || far {
                verts.push([f64::NAN; 3]);
            } else {
                verts.push([
                    cam.fx * p.x / p.z + cam.cx,
                    cam.fy * p.y / p.z + cam.cy,
                    1.0 / p.z,
                ]);
            }
        }
    }

    // Cull to the frustum: tiles of TILE x TILE cells whose projected vertices all lie beside
    // the image (or behind the camera, or beyond range) cannot cover a pixel, so their triangles
    // are skipped. The others are rasterised in the same order as without culling (the z-buffer
    // keeps the first of equal depths), so the output is the same to the bit.
    const TILE: usize = 8;
    let (tx, ty) = ((nc - 1).div_ceil(TILE), (nr - 1).div_ceil(TILE));
    let mut visible = vec![false; tx * ty];
    for (k, vis) in visible.iter_mut().enumerate() {
        let (ti, tj) = (k % tx, k / tx);
        let (mut x0, mut y0, mut x1, mut y1) = (f64::MAX, f64::MAX, f64::MIN, f64::MIN);
        for j in tj * TILE..=((tj + 1) * TILE).min(nr - 1) {
            for i in ti * TILE..=((ti + 1) * TILE).min(nc - 1) {
                let v = verts[j * nc + i];
                if !v[0].is_nan() {
                    x0 = x0.min(v[0]);
                    x1 = x1.max(v[0]);
                    y0 = y0.min(v[1]);
                    y1 = y1.max(v[1]);
                }
            }
        }
        *vis = x1 >= 0.0 && y1 >= 0.0 && x0 <= w as f64 - 1.0 && y0 <= h as f64 - 1.0;
    }

    // Rasterise with a 1/z buffer; remember the winning triangle.
    let mut inv_z = vec![0f64; w * h];
    let mut tri = vec![u32::MAX; w * h];
    for j in 0..nr - 1 {
        let cells = (0..tx)
            .filter(|&ti| visible[(j / TILE) * tx + ti])
            .flat_map(|ti| ti * TILE..((ti + 1) * TILE).min(nc - 1));
        for i in cells {
            let a = j * nc + i;
            let quad = [a, a + 1, a + nc + 1, a + nc];
            for (half, idx) in [[quad[0], quad[1], quad[2]], [quad[0], quad[2], quad[3]]]
                .iter()
                .enumerate()
            {
                let v0 = verts[idx[0]];
                let v1 = verts[idx[1]];
                let v2 = verts[idx[2]];
                if v0[0].is_nan() || v1[0].is_nan() || v2[0].is_nan() {
                    continue;
                }
                let id = ((a as u32) << 1) | half as u32;
                raster_triangle(v0, v1, v2, w, h, id, &mut inv_z, &mut tri);
            }
        }
    }

    // Resolve: exact ray/triangle-plane intersection per pixel, then texture.
    let world_vertex = |k: usize| {
        let (i, j) = (k % nc, k / nc);
        let (col, row) = ((c0 + i * stride).min(c1), (r0 + j * stride).min(r1));
        let (x, y) = t.centre(col, row);
        Vector3::new(x, y, t.at(col, row) as f64)
    };
    // The plane of the last triangle met (neighbouring pixels mostly share one): its normal and
    // the normal's dot product with (first vertex - camera).
    let mut plane: Option<(u32, Vector3<f64>, f64)> = None;
    for v in 0..h {
        for u in 0..w {
            let pix = v * w + u;
            let id = tri[pix];
            if id == u32::MAX {
                continue;
            }
            let (nrm, num) = match plane {
                Some((last, nrm, num)) if last == id => (nrm, num),
                _ => {
                    let a = (id >> 1) as usize;
                    let quad = [a, a + 1, a + nc + 1, a + nc];
                    let idx = if id & 1 == 0 {
                        [quad[0], quad[1], quad[2]]
                    } else {
                        [quad[0], quad[2], quad[3]]
                    };
                    let (p0, p1, p2) = (
                        world_vertex(idx[0]),
                        world_vertex(idx[1]),
                        world_vertex(idx[2]),
                    );
                    let nrm = (p1 - p0).cross(&(p2 - p0));
                    let num = nrm.dot(&(p0 - c));
                    plane = Some((id, nrm, num));
                    (nrm, num)
                }
            };
            let d = r_wc * cam.ray(u as f64, v as f64);
            let denom = nrm.dot(&d);
            if denom.abs() < 1e-12 {
                continue;
            }
            let depth = num / denom;
            if depth.is_nan() || depth <= 0.0 {
                continue;
            }
            let p = c + d * depth;
            if let Some(rgb) = map.texture.sample_rgb(p.x, p.y) {
                out.depth[pix] = depth as f32;
                for k in 0..3 {
                    out.rgb[pix * 3 + k] = to_u8(rgb[k]);
                }
            }
        }
    }
    out
}

/// `v.round().clamp(0.0, 255.0) as u8` for a colour channel (finite, >= 0: a bilinear mix of
/// bytes) without libm's `roundf`: the fraction above the truncation is exact, and rounding half
/// away from zero is stepping up from 0.5.
#[inline(always)]
fn to_u8(v: f32) -> u8 {
    let t = v as u32; // truncates; saturates at 0 below (and for NaN)
    let up = u32::from(v - t as f32 >= 0.5);
    (t + up).min(255) as u8
}

#[allow(clippy::too_many_arguments)]
#[inline]
fn raster_triangle(
    v0: [f64; 3],
    v1: [f64; 3],
    v2: [f64; 3],
    w: usize,
    h: usize,
    id: u32,
    inv_z: &mut [f64],
    tri: &mut [u32],
) {
    let area = (v1[0] - v0[0]) * (v2[1] - v0[1]) - (v1[1] - v0[1]) * (v2[0] - v0[0]);
    if area.abs() < 1e-12 {
        return;
    }
    let minx = v0[0].min(v1[0]).min(v2[0]).ceil().max(0.0);
    let maxx = v0[0].max(v1[0]).max(v2[0]).floor().min(w as f64 - 1.0);
    let miny = v0[1].min(v1[1]).min(v2[1]).ceil().max(0.0);
    let maxy = v0[1].max(v1[1]).max(v2[1]).floor().min(h as f64 - 1.0);
    if minx > maxx || miny > maxy {
        return;
    }
    let inv_area = 1.0 / area;
    const EPS: f64 = -1e-9;
    for y in miny as usize..=maxy as usize {
        let py = y as f64;
        for x in minx as usize..=maxx as usize {
            let px = x as f64;
            let w0 = ((v1[0] - px) * (v2[1] - py) - (v1[1] - py) * (v2[0] - px)) * inv_area;
            let w1 = ((v2[0] - px) * (v0[1] - py) - (v2[1] - py) * (v0[0] - px)) * inv_area;
            let w2 = 1.0 - w0 - w1;
            if w0 < EPS || w1 < EPS || w2 < EPS {
                continue;
            }
            let iz = w0 * v0[2] + w1 * v1[2] + w2 * v2[2];
            let k = y * w + x;
            if iz > inv_z[k] {
                inv_z[k] = iz;
                tri[k] = id;
            }
        }
    }
}

/// Writes a depth map as a single-channel (`Z`) f32 OpenEXR file, ZIP-compressed (lossless).
pub fn write_depth_exr(path: &Path, r: &Rendered) -> Result<(), Error> {
    use exr::prelude::*;
    let ch = AnyChannel::new("Z", FlatSamples::F32(r.depth.clone()));
    let enc = Encoding {
        compression: Compression::ZIP16,
        ..Encoding::default()
    };
    let layer = Layer::new(
        (r.width, r.height),
        LayerAttributes::named("depth"),
        enc,
        AnyChannels::sort(SmallVec::from_vec(vec![ch])),
    );
    Image::from_layer(layer)
        .write()
        .to_file(path)
        .map_err(|e| crate::Error::Image(format!("writing {}: {e}", path.display())))
}

/// Reads the `Z` channel of a depth EXR written by [`write_depth_exr`].
pub fn read_depth_exr(path: &Path) -> Result<(usize, usize, Vec<f32>), Error> {
    use exr::prelude::*;
    let img = read_first_flat_layer_from_file(path)
        .map_err(|e| crate::Error::Image(format!("reading {}: {e}", path.display())))?;
    let layer = img.layer_data;
    let size = layer.size;
    let ch = layer
        .channel_data
        .list
        .iter()
        .find(|c| c.name.to_string() == "Z")
        .ok_or_else(|| crate::Error::Image(format!("{}: no Z channel", path.display())))?;
    let data: Vec<f32> = ch.sample_data.values_as_f32().collect();
    Ok((size.0, size.1, data))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geodesy::{EnuFrame, Geodetic};
    use crate::map::Grid;
    use opencv::core::{Mat, Scalar, Size};
    use opencv::prelude::*;

    fn textured_map(height: impl Fn(f64, f64) -> f32) -> MapData {
        let res = 0.5;
        let n = 800; // 400 m square
        let x0 = -200.0;
        let mut texture = Grid::new(x0, x0, res, n, n, [0u8; 4]);
        for r in 0..n {
            for c in 0..n {
                let h = (c as u64).wrapping_mul(2654435761) ^ (r as u64).wrapping_mul(40503);
                let v = ((h >> 7) % 200) as u8 + 30;
                texture.data[r * n + c] = [v, v.wrapping_mul(3), 255 - v, 255];
            }
        }
        let tn = 401;
        let mut terrain = Grid::new(x0, x0, 1.0, tn - 1, tn - 1, 0f32);
        for r in 0..tn - 1 {
            for c in 0..tn - 1 {
                let (x, y) = terrain.centre(c, r);
                terrain.data[r * (tn - 1) + c] = height(x, y);
            }
        }
        MapData {
            frame: EnuFrame::new(Geodetic {
                lat_deg: 45.0,
                lon_deg: 7.0,
                alt_m: 0.0,
            }),
            terrain,
            texture,
            source: "test".into(),
        }
    }

    #[test]
    fn flat_plane_renders_to_the_homography_warped_ortho() {
        let map = textured_map(|_, _| 10.0);
        let cam = Camera::from_hfov(320, 240, 60.0).expect("camera");
        let pose = Pose {
            position: [3.0, -7.0, 60.0],
            heading_deg: 25.0,
            tilt_deg: 60.0,
            roll_deg: 4.0,
        };
        let r = render(&map, &cam, &pose, &RenderOptions::default());
        // Homography from texture pixel (col, row_from_top) to image pixel.
        let t = &map.texture;
        let n = t.height as f64;
        // world (x, y, 10) = (x0 + (c + 0.5) res, y0 + (n - 1 - rt + 0.5) res, 10)
        let a = nalgebra::Matrix3::new(
            t.res,
            0.0,
            t.x0 + 0.5 * t.res,
            0.0,
            -t.res,
            t.y0 + (n - 0.5) * t.res,
            0.0,
            0.0,
            1.0,
        );
        let rcw = pose.r_cam_from_world();
        let cpos = Vector3::from(pose.position);
        // p_cam = R (X - C), X = (x, y, 10): columns for x, y, 1.
        let m = nalgebra::Matrix3::from_columns(&[
            rcw.column(0).into_owned(),
            rcw.column(1).into_owned(),
            rcw * (Vector3::new(0.0, 0.0, 10.0) - cpos),
        ]);
        let h = cam.k() * m * a;
        // Texture as an image, top row = north.
        let mut img = vec![0u8; t.width * t.height * 3];
        for row in 0..t.height {
            for col in 0..t.width {
                let p = t.at(col, t.height - 1 - row);
                img[(row * t.width + col) * 3..][..3].copy_from_slice(&p[..3]);
            }
        }
        let src = Mat::from_slice(&img).expect("mat");
        let src = src.reshape(3, t.height as i32).expect("reshape");
        let hm = Mat::from_slice_2d(&[
            [h[(0, 0)], h[(0, 1)], h[(0, 2)]],
            [h[(1, 0)], h[(1, 1)], h[(1, 2)]],
            [h[(2, 0)], h[(2, 1)], h[(2, 2)]],
        ])
        .expect("H");
        let mut dst = Mat::default();
        opencv::imgproc::warp_perspective(
            &src,
            &mut dst,
            &hm,
            Size::new(320, 240),
            opencv::imgproc::INTER_LINEAR,
            opencv::core::BORDER_CONSTANT,
            Scalar::all(0.0),
        )
        .expect("warp");
        let warped = dst.data_bytes().expect("bytes");
        let (mut sum, mut n_px, mut worst) = (0.0, 0usize, 0i32);
        for v in 0..240 {
            for u in 0..320 {
                if !r.valid(u, v) {
                    continue;
                }
                for k in 0..3 {
                    let i = (v * 320 + u) * 3 + k;
                    let d = (r.rgb[i] as i32 - warped[i] as i32).abs();
                    sum += d as f64;
                    worst = worst.max(d);
                    n_px += 1;
                }
            }
        }
        assert!(r.valid_fraction() > 0.99, "valid {}", r.valid_fraction());
        let mean = sum / n_px as f64;
        // OpenCV's bilinear warp uses 5-bit fixed-point weights; allow that rounding.
        assert!(mean < 1.0, "mean abs diff {mean}");
        assert!(worst <= 8, "worst diff {worst}");
        // Exactly: the inverse homography of every pixel, sampled bilinearly in f64, gives the same
        // colour up to the final rounding to 8 bits.
        let hinv = h.try_inverse().expect("invertible");
        for v in (0..240).step_by(3) {
            for u in (0..320).step_by(3) {
                if !r.valid(u, v) {
                    continue;
                }
                let q = hinv * Vector3::new(u as f64, v as f64, 1.0);
                let (col, row_top) = (q.x / q.z, q.y / q.z);
                let x = t.x0 + (col + 0.5) * t.res;
                let y = t.y0 + (n - 0.5 - row_top) * t.res;
                let c = t.sample_rgb(x, y).expect("inside");
                for k in 0..3 {
                    let d = (r.rgb[(v * 320 + u) * 3 + k] as f64 - c[k] as f64).abs();
                    assert!(
                        d <= 0.5 + 1e-3,
                        "pixel ({u},{v}) channel {k}: {} vs {}",
                        r.rgb[(v * 320 + u) * 3 + k],
                        c[k]
                    );
                }
            }
        }
    }

    #[test]
    fn depth_of_plane_and_box_are_analytic_and_back_project_to_their_colour() {
        // A 40 m x 40 m box of height 25 m on a plane at 5 m.
        let map = textured_map(|x, y| {
            if x.abs() < 20.0 && y.abs() < 20.0 {
                30.0
            } else {
                5.0
            }
        });
        let cam = Camera::from_hfov(200, 160, 70.0).expect("camera");
        let nadir = Pose {
            position: [0.0, 0.0, 100.0],
            heading_deg: 0.0,
            tilt_deg: 90.0,
            roll_deg: 0.0,
        };
        let r = render(&map, &cam, &nadir, &RenderOptions::default());
        // Centre pixel sees the roof: depth 70 m; a corner pixel sees the ground: depth 95 m.
        let dc = r.depth[80 * 200 + 100];
        assert!((dc - 70.0).abs() < 1e-3, "roof depth {dc}");
        let dg = r.depth[3 * 200 + 3];
        assert!((dg - 95.0).abs() < 1e-3, "ground depth {dg}");
        // Tilted view of the plane: depth equals the ray/plane intersection.
        let tilted = Pose {
            position: [-150.0, 120.0, 80.0],
            heading_deg: 200.0,
            tilt_deg: 40.0,
            roll_deg: -3.0,
        };
        let r = render(&map, &cam, &tilted, &RenderOptions::default());
        let mut checked = 0;
        for v in (0..160).step_by(7) {
            for u in (0..200).step_by(7) {
                let d = r.depth[v * 200 + u];
                if !d.is_finite() {
                    continue;
                }
                let p = back_project(&cam, &tilted, u as f64, v as f64, d as f64);
                let ray = tilted.r_world_from_cam() * cam.ray(u as f64, v as f64);
                if p[0].abs() > 21.5 || p[1].abs() > 21.5 {
                    // On the ground plane z = 5 (away from the box's sloped walls).
                    let expect = (5.0 - tilted.position[2]) / ray.z;
                    assert!(
                        (d as f64 - expect).abs() < 1e-3 * expect,
                        "depth {d} vs {expect}"
                    );
                    assert!((p[2] - 5.0).abs() < 1e-3);
                }
                // The back-projected point is the one whose texture coloured the pixel.
                let c = map.texture.sample_rgb(p[0], p[1]).expect("texture");
                for k in 0..3 {
                    assert!((r.rgb[(v * 200 + u) * 3 + k] as f32 - c[k]).abs() <= 1.0);
                }
                checked += 1;
            }
        }
        assert!(checked > 300, "checked {checked}");
        // Looking above the horizon past the map: invalid pixels, not garbage.
        let sky = Pose {
            position: [0.0, 0.0, 100.0],
            heading_deg: 0.0,
            tilt_deg: 1.0,
            roll_deg: 0.0,
        };
        let r = render(&map, &cam, &sky, &RenderOptions::default());
        assert!(!r.valid(100, 2), "the sky must be invalid");
        assert_eq!(&r.rgb[(2 * 200 + 100) * 3..][..3], &[0, 0, 0]);
    }

    #[test]
    fn depth_exr_round_trips_bit_exactly() {
        let r = Rendered {
            width: 3,
            height: 2,
            rgb: vec![0; 18],
            depth: vec![1.5, f32::NAN, 70.25, 1e-3, 123456.7, 0.0],
        };
        let dir = tempfile::tempdir().expect("tmp");
        let p = dir.path().join("d.exr");
        write_depth_exr(&p, &r).expect("write");
        let (w, h, d) = read_depth_exr(&p).expect("read");
        assert_eq!((w, h), (3, 2));
        for (a, b) in d.iter().zip(&r.depth) {
            assert!(a.to_bits() == b.to_bits() || (a.is_nan() && b.is_nan()));
        }
    }
}
