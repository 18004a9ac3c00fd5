//! Local matching of a query's features against a database view's: the learned matchers
//! (LighterGlue for XFeat, LightGlue for ALIKED) through ONNX Runtime, and mutual nearest neighbours
//! with a ratio test for the classical backends (L2 for SIFT, Hamming for ORB).

use std::path::{Path, PathBuf};

use ort::session::Session;
use ort::value::TensorRef;

use crate::features::{Descriptors, LocalKind};
use crate::onnx::{model_err, open_session, Execution};
use crate::Error;

/// Keypoints and descriptors of one side of a match, with the size of the image they came from.
#[derive(Debug, Clone, Copy)]
pub struct MatchSide<'a> {
    pub keypoints: &'a [[f32; 2]],
    pub descriptors: &'a Descriptors<'a>,
    pub width: usize,
    pub height: usize,
}

/// A matcher: pairs of (query index, database index).
pub trait Matcher: Send {
    fn match_pair(
        &mut self,
        query: MatchSide<'_>,
        db: MatchSide<'_>,
    ) -> Result<Vec<(usize, usize)>, Error>;
}

/// LightGlue-family matcher (ONNX).
pub struct GlueMatcher {
    session: Session,
    path: PathBuf,
    dim: usize,
    /// Keep matches with probability above this (MANIFEST: 0.1).
    pub threshold: f32,
}

impl GlueMatcher {
    /// Loads the matcher for descriptors of `dim` values.
    pub fn new(path: &Path, dim: usize, threads: usize, exec: &Execution) -> Result<Self, Error> {
        let session = open_session(
            path,
            threads,
            exec,
            &["kpts0", "kpts1", "desc0", "desc1"],
            &["matches0", "mscores0"],
        )?;
        Ok(Self {
            session,
            path: path.to_path_buf(),
            dim,
            threshold: 0.1,
        })
    }
}

fn normalise(k: &[[f32; 2]], w: usize, h: usize) -> Vec<f32> {
    let (cx, cy, s) = (w as f32 / 2.0, h as f32 / 2.0, w.max(h) as f32 / 2.0);
    k.iter()
        .flat_map(|p| [(p[0] - cx) / s, (p[1] - cy) / s])
        .collect()
}

impl Matcher for GlueMatcher {
    fn match_pair(
        &mut self,
        q: MatchSide<'_>,
        d: MatchSide<'_>,
    ) -> Result<Vec<(usize, usize)>, Error> {
        let (m, n) = (q.keypoints.len(), d.keypoints.len());
        if m == 0 || n == 0 {
            return Ok(Vec::new()); // the model needs at least one keypoint on each side
        }
        let (
            Descriptors::Float {
                dim: d0,
                data: q_desc,
            },
            Descriptors::Float {
                dim: d1,
                data: d_desc,
            },
        ) = (q.descriptors, d.descriptors)
        else {
            return Err(Error::Backend(
                "LightGlue matchers need float descriptors".into(),
            ));
        };
        if d0 != &self.dim || d1 != &self.dim {
            return Err(model_err(
                &self.path,
                format!(
                    "descriptors are {d0}/{d1}-d, the matcher takes {}",
                    self.dim
                ),
            ));
        }
        let k0 = normalise(q.keypoints, q.width, q.height);
        let k1 = normalise(d.keypoints, d.width, d.height);
        let e = |e: ort::Error| model_err(&self.path, e);
        let inputs = ort::inputs![
            "kpts0" => TensorRef::from_array_view(([1usize, m, 2], k0.as_slice())).map_err(e)?,
            "kpts1" => TensorRef::from_array_view(([1usize, n, 2], k1.as_slice())).map_err(e)?,
            "desc0" => TensorRef::from_array_view(([1usize, m, self.dim], &q_desc[..])).map_err(e)?,
            "desc1" => TensorRef::from_array_view(([1usize, n, self.dim], &d_desc[..])).map_err(e)?,
        ];
        let path = self.path.clone();
        let out = self.session.run(inputs).map_err(|e| model_err(&path, e))?;
        let (_, m0) = out["matches0"]
            .try_extract_tensor::<i64>()
            .map_err(|e| model_err(&path, e))?;
        let (_, s0) = out["mscores0"]
            .try_extract_tensor::<f32>()
            .map_err(|e| model_err(&path, e))?;
        if m0.len() != m || s0.len() != m {
            return Err(model_err(
                &path,
                "matches0/mscores0 do not have one entry per query keypoint",
            ));
        }
        Ok((0..m)
            .filter(|&i| m0[i] >= 0 && (m0[i] as usize) < n && s0[i] > self.threshold)
            .map(|i| (i, m0[i] as usize))
            .collect())
    }
}

/// Mutual nearest neighbours with Lowe's ratio test.
pub struct NearestNeighbourMatcher {
    pub ratio: f32,
}

fn l2(a: &[f32], b: &[f32]) -> f32 {
    a.iter().zip(b).map(|(x, y)| (x - y) * (x - y)).sum()
}

fn hamming(a: &[u8], b: &[u8]) -> f32 {
    a.iter()
        .zip(b)
        .map(|(x, y)| (x ^ y).count_ones())
        .sum::<u32>() as f32
}

/// For each row of `a`, the best and second-best distance in `b` and the best index.
fn best_two(na: usize, nb: usize, dist: &dyn Fn(usize, usize) -> f32) -> Vec<(usize, f32, f32)> {
    (0..na)
        .map(|i| {
            let (mut b1, mut b2, mut bi) = (f32::MAX, f32::MAX, 0);
            for j in 0..nb {
                let d = dist(i, j);
                if d < b1 {
                    b2 = b1;
                    b1 = d;
                    bi = j;
                } else if d < b2 {
                    b2 = d;
                }
            }
            (bi, b1, b2)
        })
        .collect()
}

impl NearestNeighbourMatcher {
    /// Mutual nearest neighbours of two descriptor sets (pairs of row indices).
    pub fn match_descriptors(
        &self,
        a: &Descriptors,
        b: &Descriptors,
    ) -> Result<Vec<(usize, usize)>, Error> {
        let (m, n) = (a.len(), b.len());
        if m == 0 || n == 0 {
            return Ok(Vec::new());
        }
        // Ratio on squared L2 needs the squared ratio; Hamming distances compare directly.
        let (fwd, bwd, r) = match (a, b) {
            (Descriptors::Float { dim, data: a }, Descriptors::Float { dim: db, data: b })
                if dim == db =>
            {
                let f =
                    |i: usize, j: usize| l2(&a[i * dim..(i + 1) * dim], &b[j * dim..(j + 1) * dim]);
                let g = |j: usize, i: usize| f(i, j);
                (
                    best_two(m, n, &f),
                    best_two(n, m, &g),
                    self.ratio * self.ratio,
                )
            }
            (
                Descriptors::Binary { bytes, data: a },
                Descriptors::Binary { bytes: bb, data: b },
            ) if bytes == bb => {
                let f = |i: usize, j: usize| {
                    hamming(
                        &a[i * bytes..(i + 1) * bytes],
                        &b[j * bytes..(j + 1) * bytes],
                    )
                };
                let g = |j: usize, i: usize| f(i, j);
                (best_two(m, n, &f), best_two(n, m, &g), self.ratio)
            }
            _ => {
                return Err(Error::Backend(
                    "query and database descriptors differ in kind or size".into(),
                ))
            }
        };
        Ok(fwd
            .iter()
            .enumerate()
            .filter(|(i, (j, d1, d2))| bwd[*j].0 == *i && *d1 < r * *d2)
            .map(|(i, (j, _, _))| (i, *j))
            .collect())
    }
}

impl Matcher for NearestNeighbourMatcher {
    fn match_pair(
        &mut self,
        q: MatchSide<'_>,
        d: MatchSide<'_>,
    ) -> Result<Vec<(usize, usize)>, Error> {
        self.match_descriptors(q.descriptors, d.descriptors)
    }
}

/// The matcher of a local feature family: LighterGlue for XFeat, LightGlue for ALIKED (model path
/// required), mutual NN + ratio 0.8 for SIFT and ORB.
pub fn matcher_for(
    kind: LocalKind,
    model: Option<&Path>,
    threads: usize,
    exec: &Execution,
) -> Result<Box<dyn Matcher>, Error> {
    match kind {
        LocalKind::Sift | LocalKind::Orb => Ok(Box::new(NearestNeighbourMatcher { ratio: 0.8 })),
        LocalKind::Xfeat | LocalKind::Aliked => {
            let p = model.ok_or_else(|| {
                Error::Config(format!("{kind:?} matching needs its matcher model"))
            })?;
            Ok(Box::new(GlueMatcher::new(
                p,
                kind.encoding().1,
                threads,
                exec,
            )?))
        }
    }
}

/// MANIFEST file name of the matcher model of a family.
pub fn matcher_file(kind: LocalKind) -> Option<&'static str> {
    match kind {
        LocalKind::Xfeat => Some("xfeat_lighterglue.onnx"),
        LocalKind::Aliked => Some("aliked_lightglue.onnx"),
        _ => None,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn mutual_nn_with_ratio() {
        let a = Descriptors::Float {
            dim: 2,
            data: vec![0.0, 0.0, 10.0, 10.0, 5.0, 5.1].into(),
        };
        let b = Descriptors::Float {
            dim: 2,
            data: vec![10.1, 10.0, 0.1, 0.0, 5.0, 5.0, 5.0, 5.2].into(),
        };
        let kp = [[0.0f32, 0.0]; 4];
        let side = |d| MatchSide {
            keypoints: &kp[..],
            descriptors: d,
            width: 10,
            height: 10,
        };
        let mut m = NearestNeighbourMatcher { ratio: 0.8 };
        let got = m.match_pair(side(&a), side(&b)).expect("match");
        // Row 2 is ambiguous between b[2] and b[3]: rejected by the ratio test.
        assert_eq!(got, vec![(0, 1), (1, 0)]);
        let x = Descriptors::Binary {
            bytes: 1,
            data: vec![0b0000_0000, 0b1111_0000].into(),
        };
        let y = Descriptors::Binary {
            bytes: 1,
            data: vec![0b1111_0001, 0b0000_0001].into(),
        };
        let got = m.match_pair(side(&x), side(&y)).expect("match");
        assert_eq!(got, vec![(0, 1), (1, 0)]);
    }
}
