//! XFeat's detection after its network, in Rust: the exported model cut where its dense maps are
//! made, and the steps the export wrote as dense ONNX ops (peak finding, scores, top-k, bicubic
//! descriptors) done on the peaks alone, with the results of the exported model.
//!
//! `xfeat_k2048.onnx` ends in three `GridSample`s that ONNX Runtime runs over every pixel: the
//! keypoint heatmap sampled (nearest) and the reliability map upsampled (bilinear) at all
//! 480 x 640 positions, then the descriptor map sampled (bicubic) at 2,048 keypoints, about a third
//! of the model's time on a CPU. [`derive`] finds those ops in the graph, reads the detection's
//! settings there (NMS window, threshold, top-k), and returns the model cut at the three maps they
//! read; [`Detection::run`] does the rest on the few thousand heatmap peaks only, sampling the
//! descriptors of the keypoints the caller keeps. A graph that does not have this shape is not
//! derived (the caller runs it whole).

use std::collections::{HashMap, HashSet};

use onnx_protobuf::{Message, ModelProto, NodeProto, TensorProto, ValueInfoProto};

/// The detection settings read from the exported graph.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Detection {
    /// NMS window (pixels, odd): a keypoint is the maximum of its window.
    pub nms: usize,
    /// Heatmap threshold: a keypoint's heatmap value is above it.
    pub threshold: f32,
    /// Most keypoints the exported model gives (its `TopK`).
    pub top_k: usize,
}

/// The model cut at its dense maps, with the names of its outputs and the settings of what followed.
pub struct Derived {
    /// The cut model (ONNX bytes).
    pub model: Vec<u8>,
    /// Output: the keypoint heatmap at full resolution, `[1, 1, H, W]`.
    pub heatmap: String,
    /// Output: the reliability map, `[1, 1, H/8, W/8]`.
    pub reliability: String,
    /// Output: the L2-normalised descriptor map, `[1, D, H/8, W/8]`.
    pub descriptors: String,
    pub detection: Detection,
}

/// One detected keypoint before its descriptor: pixel position and score.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Peak {
    pub x: usize,
    pub y: usize,
    pub score: f32,
}

/// Why a graph was not derived (the caller then runs the model whole).
#[derive(Debug, thiserror::Error)]
#[error("{0}")]
pub struct NotDerived(String);

fn no(why: impl Into<String>) -> NotDerived {
    NotDerived(why.into())
}

fn attr<'a>(n: &'a NodeProto, name: &str) -> Option<&'a onnx_protobuf::AttributeProto> {
    n.attribute.iter().find(|a| a.name == name)
}

/// The scalar value of a constant tensor (a `Constant` node's or an initializer).
fn scalar(t: &TensorProto) -> Option<f64> {
    const FLOAT: i32 = 1;
    const INT64: i32 = 7;
    match t.data_type {
        FLOAT => t.float_data.first().map(|&v| v as f64).or_else(|| {
            let b: [u8; 4] = t.raw_data.get(..4)?.try_into().ok()?;
            Some(f32::from_le_bytes(b) as f64)
        }),
        INT64 => t.int64_data.first().map(|&v| v as f64).or_else(|| {
            let b: [u8; 8] = t.raw_data.get(..8)?.try_into().ok()?;
            Some(i64::from_le_bytes(b) as f64)
        }),
        _ => None,
    }
}

/// Cuts an exported XFeat model (`keypoints`, `scores`, `descriptors`) at its dense maps.
pub fn derive(bytes: &[u8]) -> Result<Derived, NotDerived> {
    let mut model =
        ModelProto::parse_from_bytes(bytes).map_err(|e| no(format!("not an ONNX model: {e}")))?;
    let graph = model.graph.as_mut().ok_or_else(|| no("no graph"))?;
    let mut consts: HashMap<&str, &TensorProto> = HashMap::new();
    for n in &graph.node {
        if n.op_type == "Constant" {
            if let (Some(out), Some(a)) = (n.output.first(), attr(n, "value")) {
                if let Some(t) = a.t.as_ref() {
                    consts.insert(out.as_str(), t);
                }
            }
        }
    }
    for t in &graph.initializer {
        consts.insert(t.name.as_str(), t);
    }
    let one = |op: &str, mode: Option<&str>| -> Result<&NodeProto, NotDerived> {
        let found: Vec<&NodeProto> = graph
            .node
            .iter()
            .filter(|n| n.op_type == op)
            .filter(|n| mode.is_none_or(|m| attr(n, "mode").is_some_and(|a| a.s == m.as_bytes())))
            .collect();
        match found.as_slice() {
            [n] => Ok(n),
            _ => Err(no(format!(
                "{} {op} nodes{}, want one",
                found.len(),
                mode.map(|m| format!(" of mode {m}")).unwrap_or_default()
            ))),
        }
    };
    let input0 = |n: &NodeProto| -> Result<String, NotDerived> {
        n.input
            .first()
            .cloned()
            .ok_or_else(|| no(format!("{} has no input", n.name)))
    };
    let nearest = one("GridSample", Some("nearest"))?;
    let bilinear = one("GridSample", Some("bilinear"))?;
    let bicubic = one("GridSample", Some("bicubic"))?;
    for g in [nearest, bilinear, bicubic] {
        let zeros = attr(g, "padding_mode").is_none_or(|a| a.s == b"zeros");
        let corners = attr(g, "align_corners").is_none_or(|a| a.i == 0);
        if !(zeros && corners) {
            return Err(no(format!(
                "{} is not zeros-padded with align_corners 0",
                g.name
            )));
        }
    }
    let heatmap = input0(nearest)?;
    let reliability = input0(bilinear)?;
    let descriptors = input0(bicubic)?;
    // The NMS: MaxPool of the heatmap, stride 1, padded to keep the size.
    let pool = one("MaxPool", None)?;
    if input0(pool)? != heatmap {
        return Err(no("the MaxPool does not read the heatmap"));
    }
    let kernel = attr(pool, "kernel_shape").map(|a| a.ints.clone());
    let nms = match kernel.as_deref() {
        Some([a, b]) if a == b && *a > 0 && a % 2 == 1 => *a as usize,
        _ => return Err(no(format!("MaxPool kernel {kernel:?}"))),
    };
    let half = (nms / 2) as i64;
    let pads_ok = attr(pool, "pads").is_some_and(|a| a.ints.iter().all(|&p| p == half));
    let strides_ok = attr(pool, "strides").is_none_or(|a| a.ints.iter().all(|&s| s == 1));
    if !(pads_ok && strides_ok) {
        return Err(no("MaxPool pads or strides do not keep the size"));
    }
    let greater = one("Greater", None)?;
    if input0(greater)? != heatmap {
        return Err(no("the threshold does not apply to the heatmap"));
    }
    let threshold = greater
        .input
        .get(1)
        .and_then(|c| consts.get(c.as_str()))
        .and_then(|t| scalar(t))
        .ok_or_else(|| no("the threshold is not a constant"))? as f32;
    let topk = one("TopK", None)?;
    let top_k = topk
        .input
        .get(1)
        .and_then(|c| consts.get(c.as_str()))
        .and_then(|t| scalar(t))
        .filter(|k| *k >= 1.0)
        .ok_or_else(|| no("TopK's k is not a constant"))? as usize;
    let largest = attr(topk, "largest").is_none_or(|a| a.i == 1);
    if !largest {
        return Err(no("TopK keeps the smallest"));
    }
    for want in ["keypoints", "scores", "descriptors"] {
        if !graph.output.iter().any(|o| o.name == want) {
            return Err(no(format!("no output {want}")));
        }
    }
    let detection = Detection {
        nms,
        threshold,
        top_k,
    };
    // Keep the nodes the three maps need, and the initializers those read.
    let mut need: HashSet<String> = [&heatmap, &reliability, &descriptors]
        .into_iter()
        .cloned()
        .collect();
    let mut keep = vec![false; graph.node.len()];
    for (i, n) in graph.node.iter().enumerate().rev() {
        if n.output.iter().any(|o| need.contains(o)) {
            keep[i] = true;
            need.extend(n.input.iter().filter(|s| !s.is_empty()).cloned());
        }
    }
    let nodes = std::mem::take(&mut graph.node);
    graph.node = nodes
        .into_iter()
        .zip(keep)
        .filter_map(|(n, k)| k.then_some(n))
        .collect();
    graph.initializer.retain(|t| need.contains(&t.name));
    graph.value_info.retain(|v| need.contains(&v.name));
    graph.output = [&heatmap, &reliability, &descriptors]
        .into_iter()
        .map(|name| {
            let mut v = ValueInfoProto::new();
            v.name = name.clone();
            v
        })
        .collect();
    let model = model
        .write_to_bytes()
        .map_err(|e| no(format!("cannot write the cut model: {e}")))?;
    Ok(Derived {
        model,
        heatmap,
        reliability,
        descriptors,
        detection,
    })
}

/// A map of `w x h` values, row-major.
#[derive(Debug, Clone, Copy)]
pub struct Map<'a> {
    pub data: &'a [f32],
    pub w: usize,
    pub h: usize,
}

impl Map<'_> {
    fn at(&self, x: i64, y: i64) -> f32 {
        if x < 0 || y < 0 || x as usize >= self.w || y as usize >= self.h {
            0.0
        } else {
            self.data[y as usize * self.w + x as usize]
        }
    }
}

/// The grid coordinate of pixel `p` of an `n`-pixel axis, as the exported model writes it
/// (`2 p / (n - 1) - 1`), then unnormalised onto an axis of `len` cells the way GridSample does
/// with align_corners 0 (`((g + 1) len - 1) / 2`). In f32, in the model's order of operations.
fn sample_coord(p: usize, n: usize, len: usize) -> f32 {
    let g = (p as f32 * 2.0) / (n as f32 - 1.0) - 1.0;
    ((g + 1.0) * len as f32 - 1.0) / 2.0
}

/// Bicubic weights (A = -0.75, PyTorch's and ONNX's) of the taps at -1, 0, 1, 2 for fraction `t`.
fn cubic_weights(t: f32) -> [f32; 4] {
    const A: f32 = -0.75;
    let near = |x: f32| ((A + 2.0) * x - (A + 3.0)) * x * x + 1.0;
    let far = |x: f32| ((A * x - 5.0 * A) * x + 8.0 * A) * x - 4.0 * A;
    [far(t + 1.0), near(t), near(1.0 - t), far(2.0 - t)]
}

impl Detection {
    /// The keypoints of a heatmap, strongest first, as the exported model gives them (its rows
    /// of score > 0): the NMS peaks above the threshold (pixel (0, 0) excluded, as the export
    /// does), scored by the heatmap (nearest) times the reliability map (bilinear, zero-padded),
    /// the `top_k` strongest, ties by pixel index.
    pub fn peaks(&self, heat: Map<'_>, rel: Map<'_>) -> Vec<Peak> {
        let (w, h) = (heat.w, heat.h);
        let r = (self.nms / 2) as i64;
        let mut out = Vec::new();
        for y in 0..h {
            let row = &heat.data[y * w..(y + 1) * w];
            for (x, &v) in row.iter().enumerate() {
                // NaN fails the threshold as it fails Greater.
                if v.partial_cmp(&self.threshold) != Some(std::cmp::Ordering::Greater) {
                    continue;
                }
                if x == 0 && y == 0 {
                    continue;
                }
                let (xi, yi) = (x as i64, y as i64);
                let mut peak = true;
                'win: for yy in (yi - r).max(0)..=(yi + r).min(h as i64 - 1) {
                    let wrow = &heat.data[yy as usize * w..(yy as usize + 1) * w];
                    for &u in &wrow[(xi - r).max(0) as usize..=(xi + r).min(w as i64 - 1) as usize]
                    {
                        if u > v {
                            peak = false;
                            break 'win;
                        }
                    }
                }
                if !peak {
                    continue;
                }
                // The heatmap sampled nearest at its own pixel: the same pixel, except on the
                // last row or column where GridSample's rounding falls outside (score 0).
                let nx = sample_coord(x, w, w).round_ties_even() as i64;
                let ny = sample_coord(y, h, h).round_ties_even() as i64;
                let kv = heat.at(nx, ny);
                let (bx, by) = (sample_coord(x, w, rel.w), sample_coord(y, h, rel.h));
                let (x0, y0) = (bx.floor(), by.floor());
                let (fx, fy) = (bx - x0, by - y0);
                let (x0, y0) = (x0 as i64, y0 as i64);
                let hv = rel.at(x0, y0) * (1.0 - fx) * (1.0 - fy)
                    + rel.at(x0 + 1, y0) * fx * (1.0 - fy)
                    + rel.at(x0, y0 + 1) * (1.0 - fx) * fy
                    + rel.at(x0 + 1, y0 + 1) * fx * fy;
                let score = kv * hv;
                if score > 0.0 {
                    out.push(Peak { x, y, score });
                }
            }
        }
        let by_strength = |a: &Peak, b: &Peak| {
            b.score
                .total_cmp(&a.score)
                .then((a.y * w + a.x).cmp(&(b.y * w + b.x)))
        };
        if out.len() > self.top_k {
            out.select_nth_unstable_by(self.top_k - 1, by_strength);
            out.truncate(self.top_k);
        }
        out.sort_unstable_by(by_strength);
        out
    }
}

/// The descriptor of a keypoint of an `image_w x image_h` image: the `[D, h, w]` descriptor map
/// sampled bicubically (zero-padded) where the exported model samples it, L2-normalised, appended
/// to `out`.
pub fn descriptor(
    map: &[f32],
    dim: usize,
    (w, h): (usize, usize),
    (image_w, image_h): (usize, usize),
    p: Peak,
    out: &mut Vec<f32>,
) {
    let (cx, cy) = (sample_coord(p.x, image_w, w), sample_coord(p.y, image_h, h));
    let (x0, y0) = (cx.floor(), cy.floor());
    let (wx, wy) = (cubic_weights(cx - x0), cubic_weights(cy - y0));
    let (x0, y0) = (x0 as i64, y0 as i64);
    let start = out.len();
    out.resize(start + dim, 0.0);
    let d = &mut out[start..];
    let plane = w * h;
    for (i, wyi) in wy.iter().enumerate() {
        let yy = y0 - 1 + i as i64;
        if yy < 0 || yy as usize >= h {
            continue;
        }
        for (j, wxj) in wx.iter().enumerate() {
            let xx = x0 - 1 + j as i64;
            if xx < 0 || xx as usize >= w {
                continue;
            }
            let k = wyi * wxj;
            let off = yy as usize * w + xx as usize;
            for (c, v) in d.iter_mut().enumerate() {
                *v += map[c * plane + off] * k;
            }
        }
    }
    let norm = d.iter().map(|v| v * v).sum::<f32>().sqrt().max(1e-12);
    d.iter_mut().for_each(|v| *v /= norm);
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cubic_weights_sum_to_one_and_interpolate() {
        for t in [0.0f32, 0.25, 0.5, 0.9] {
            let w = cubic_weights(t);
            assert!((w.iter().sum::<f32>() - 1.0).abs() < 1e-6, "{t}: {w:?}");
        }
        assert_eq!(cubic_weights(0.0), [0.0, 1.0, 0.0, 0.0]);
    }

    #[test]
    fn peaks_are_window_maxima_above_the_threshold_strongest_first() {
        let (w, h) = (16, 16);
        let mut heat = vec![0.01f32; w * h];
        heat[5 * w + 5] = 0.5; // a peak
        heat[5 * w + 6] = 0.4; // beside it: not a peak
        heat[12 * w + 3] = 0.3; // a second peak
        heat[0] = 0.9; // pixel (0, 0): excluded
        heat[9 * w + 12] = 0.04; // below the threshold
        let rel = vec![1.0f32; 4];
        let d = Detection {
            nms: 5,
            threshold: 0.05,
            top_k: 10,
        };
        let heat = Map { data: &heat, w, h };
        let rel = Map {
            data: &rel,
            w: 2,
            h: 2,
        };
        let p = d.peaks(heat, rel);
        let at: Vec<(usize, usize)> = p.iter().map(|p| (p.x, p.y)).collect();
        assert_eq!(at, vec![(5, 5), (3, 12)]);
        assert!(p[0].score > p[1].score);
        let one = Detection { top_k: 1, ..d };
        let p1 = one.peaks(heat, rel);
        assert_eq!(p1.len(), 1);
        assert_eq!((p1[0].x, p1[0].y), (5, 5));
    }

    #[test]
    fn a_graph_without_the_three_samplers_is_not_derived() {
        let m = ModelProto::new();
        let bytes = m.write_to_bytes().expect("an empty model encodes");
        assert!(derive(&bytes).is_err());
        assert!(derive(b"not a model").is_err());
    }
}
