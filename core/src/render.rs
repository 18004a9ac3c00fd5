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
}

impl Default for RenderOptions {
    fn default() -> Self {
        Self {
            max_range_m: 1500.0,
            max_cells: 600_000,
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
    let Some((zmin, zmax)) = t.min_max() else {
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

    // Rasterise with a 1/z buffer; remember the winning triangle.
    let mut inv_z = vec![0f64; w * h];
    let mut tri = vec![u32::MAX; w * h];
    for j in 0..nr - 1 {
        for i in 0..nc - 1 {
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
    for v in 0..h {
        for u in 0..w {
            let pix = v * w + u;
            let id = tri[pix];
            if id == u32::MAX {
                continue;
            }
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
            let d = r_wc * cam.ray(u as f64, v as f64);
            let denom = nrm.dot(&d);
            if denom.abs() < 1e-12 {
                continue;
            }
            let depth = nrm.dot(&(p0 - c)) / denom;
            if !(depth > 0.0) {
                continue;
            }
            let p = c + d * depth;
            if let Some(rgb) = map.texture.sample_rgb(p.x, p.y) {
                out.depth[pix] = depth as f32;
                for k in 0..3 {
                    out.rgb[pix * 3 + k] = rgb[k].round().clamp(0.0, 255.0) as u8;
                }
            }
        }
    }
    out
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
        .find(|c| c.name == Text::from("Z"))
        .ok_or_else(|| crate::Error::Image(format!("{}: no Z channel", path.display())))?;
    let data: Vec<f32> = ch.sample_data.values_as_f32().collect();
    Ok((size.0, size.1, data))
}
