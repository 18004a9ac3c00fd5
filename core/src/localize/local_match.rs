//! Stage "local-match": query features matched against the stored features of candidate views,
//! and the matching cascade that decides how many candidates need the learned matcher.

use std::time::Instant;

use crate::db::Database;
use crate::features::{self};
use crate::matcher::{matcher_file, matcher_for, MatchSide, Matcher};
use crate::Error;

use super::config::LocalizerConfig;
use super::retrieve::{Retrieved, ViewEvidence};
use super::types::{dist3, model_path, resolve_threads, CandidateResult, Correspondences};

/// How the cascade ended a frame's matching.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CascadeExit {
    /// The first candidate, matched at the cascade's budget, was accepted and corroborated.
    Corroborated,
    /// Every candidate was matched with every query keypoint (or `early_accept` stopped it).
    Full,
    /// Nothing to match.
    NoCandidates,
}

/// One candidate's match and, when it was solved, PnP's verdict on it.
pub type Tried<T> = (T, Option<CandidateResult>);

/// The matching cascade over one frame's retrieved candidates, in one process and in the
/// pipeline's local-match alike. `run(view, k, solve)` matches the strongest `k` query keypoints
/// with `view` and, when `solve` is true (or whenever it likes), returns PnP's verdict; the
/// matches kept come back with their verdicts.
///
/// 1. With a budget ([`LocalizerConfig::cascade_budget`]) the first candidate is matched at it and
///    solved; accepted and [`corroborated`] by the re-ranking's independent geometry, it is the
///    frame's only candidate. When the evidence rules that out for any fix
///    ([`can_be_corroborated`]), this match is skipped: it could not have ended the frame.
/// 2. Otherwise every candidate is matched with every query keypoint, the conservative path
///    (`early_accept` may still stop it at a candidate with that many inliers): the first match is
///    reused only when the budget already was every keypoint.
pub fn match_cascade<T, E>(
    cfg: &LocalizerConfig,
    retrieved: &Retrieved,
    query_n: usize,
    mut run: impl FnMut(usize, usize, bool) -> Result<Tried<T>, E>,
) -> Result<(Vec<Tried<T>>, CascadeExit), E> {
    let views: Vec<usize> = retrieved.candidates.iter().map(|c| c.0).collect();
    let Some(&first) = views.first() else {
        return Ok((Vec::new(), CascadeExit::NoCandidates));
    };
    let mut out = Vec::with_capacity(views.len());
    let mut rest = &views[..];
    let budget = cfg
        .cascade_budget(query_n)
        .filter(|_| can_be_corroborated(cfg, first, &retrieved.evidence));
    if let Some(k) = budget {
        let tried = run(first, k, true)?;
        if tried
            .1
            .as_ref()
            .is_some_and(|r| corroborated(cfg, r, &retrieved.evidence))
        {
            return Ok((vec![tried], CascadeExit::Corroborated));
        }
        if k >= query_n {
            let done = tried.1.as_ref().is_some_and(|r| cfg.ends_matching(r));
            out.push(tried);
            if done {
                return Ok((out, CascadeExit::Full));
            }
            rest = &views[1..];
        }
    }
    for &view in rest {
        let tried = run(view, query_n, cfg.early_accept.is_some())?;
        let done = tried.1.as_ref().is_some_and(|r| cfg.ends_matching(r));
        out.push(tried);
        if done {
            break;
        }
    }
    Ok((out, CascadeExit::Full))
}

/// Whether the re-ranking's geometry backs an accepted candidate enough to skip the frame's other
/// candidates. Each verified view's cheap solve (mutual nearest neighbours on stored keypoints,
/// RANSAC PnP: [`ViewEvidence`]) is independent of the learned matcher; counted are those with at
/// least `min_inliers` inliers. Corroborated: at least one *other* view's solve puts the camera
/// within `accept.ambiguity_m` of the fix, and no counted solve (the candidate's own included)
/// lies farther than that with at least `accept.ambiguity_ratio` of the agreeing evidence's
/// inliers. That is the acceptance rule's own ambiguity test, asked of evidence that already
/// exists, plus a second view that agrees; it uses no threshold of its own, and any doubt sends
/// the frame down the conservative path.
pub fn corroborated(cfg: &LocalizerConfig, r: &CandidateResult, evidence: &[ViewEvidence]) -> bool {
    let Some(p) = r.pose.filter(|_| r.reject.is_none()) else {
        return false;
    };
    let near = |e: &ViewEvidence| dist3(e.centre, p.position) <= cfg.accept.ambiguity_m;
    let counted = |e: &&ViewEvidence| e.inliers >= cfg.min_inliers;
    let Some(support) = evidence
        .iter()
        .filter(counted)
        .filter(|e| e.view != r.view && near(e))
        .map(|e| e.inliers)
        .max()
    else {
        return false;
    };
    let own = evidence
        .iter()
        .filter(|e| e.view == r.view && near(e))
        .map(|e| e.inliers)
        .max()
        .unwrap_or(0);
    let lead = support.max(own) as f64;
    !evidence
        .iter()
        .filter(counted)
        .any(|e| !near(e) && e.inliers as f64 >= cfg.accept.ambiguity_ratio * lead)
}

/// Whether [`corroborated`] can hold for `first` at all, wherever its fix lies: asked before the
/// first match, so that a frame the evidence already sends down the conservative path does not pay
/// for it. A necessary condition only (false means corroborated is false for every fix; true
/// decides nothing). With `ambiguity_ratio` <= 1, the counted solve with the most inliers (M)
/// contradicts any fix farther than `ambiguity_m` (a) from it, since the agreeing evidence never
/// has more than M; so a fix that can be corroborated lies within a of it, another view's counted
/// solve must lie within 2a of it (the support), and none with ratio x M inliers may lie farther
/// than 2a from it (it would be farther than a from the fix). Distances get 1 um of slack, so that
/// rounding never turns a frame the full rule would corroborate into a conservative one.
pub fn can_be_corroborated(cfg: &LocalizerConfig, first: usize, evidence: &[ViewEvidence]) -> bool {
    let counted: Vec<&ViewEvidence> = evidence
        .iter()
        .filter(|e| e.inliers >= cfg.min_inliers)
        .collect();
    if !counted.iter().any(|e| e.view != first) {
        return false;
    }
    let ratio = cfg.accept.ambiguity_ratio;
    if ratio.is_nan() || ratio > 1.0 {
        return true;
    }
    let Some(top) = counted.iter().max_by_key(|e| e.inliers) else {
        return false;
    };
    let reach = 2.0 * cfg.accept.ambiguity_m + 1e-6;
    let within = |e: &&&ViewEvidence| dist3(e.centre, top.centre) <= reach;
    counted.iter().filter(within).any(|e| e.view != first)
        && !counted.iter().any(|e| {
            dist3(e.centre, top.centre) > reach && e.inliers as f64 >= ratio * top.inliers as f64
        })
}

/// Stage "local-match": matches query features against database views.
pub struct CandidateMatcher {
    matcher: Box<dyn Matcher>,
    /// Stored keypoints per view the matcher sees, the strongest by score (`None`: all).
    view_keypoints: Option<usize>,
    /// Per view, cached on first use (bounded): the pixels and decoded descriptors of the
    /// keypoints the matcher sees, and their indices among the view's stored keypoints.
    cache: std::collections::HashMap<usize, ViewSide>,
}

/// One database view as the matcher sees it.
struct ViewSide {
    pixels: Vec<[f32; 2]>,
    descriptors: features::Descriptors<'static>,
    stored: Vec<usize>,
}

impl ViewSide {
    /// The strongest `budget` stored keypoints of `view` (all of them without a budget), in
    /// their stored order.
    fn new(db: &Database, view: usize, budget: Option<usize>) -> Self {
        let kps = db.keypoints(view);
        let mut stored = db.strongest_keypoints(view, budget.unwrap_or(kps.len()));
        stored.sort_unstable();
        Self {
            pixels: stored.iter().map(|&i| [kps[i].u, kps[i].v]).collect(),
            descriptors: db.descriptor_rows(view, &stored),
            stored,
        }
    }
}

const MATCH_CACHE_VIEWS: usize = 4096;

impl CandidateMatcher {
    /// The matcher of a database's feature family.
    pub fn new(db: &Database, cfg: &LocalizerConfig) -> Result<Self, Error> {
        let fi = &db.manifest.features;
        let kind = fi.config.local;
        let model =
            matcher_file(kind).map(|n| model_path(&cfg.models_dir, &fi.config.local_model, n));
        if let Some(p) = &model {
            if !p.is_file() {
                return Err(Error::Model {
                    path: p.clone(),
                    msg: "matcher not found: pass the folder holding the models (--models-dir)"
                        .into(),
                });
            }
        }
        Ok(Self {
            matcher: matcher_for(
                kind,
                model.as_deref(),
                resolve_threads(cfg.threads),
                &cfg.execution,
            )?,
            view_keypoints: cfg.view_keypoints,
            cache: Default::default(),
        })
    }

    /// Matches query features `(keypoints, descriptors)` with view `view`.
    pub fn match_view(
        &mut self,
        db: &Database,
        keypoints: &[[f32; 2]],
        descriptors: &features::Descriptors,
        view: usize,
    ) -> Result<Correspondences<'static>, Error> {
        let cam = db.manifest.camera;
        let s = Instant::now();
        if self.cache.len() >= MATCH_CACHE_VIEWS && !self.cache.contains_key(&view) {
            self.cache.clear();
        }
        let budget = self.view_keypoints;
        let side = self
            .cache
            .entry(view)
            .or_insert_with(|| ViewSide::new(db, view, budget));
        let (w, h) = (cam.width as usize, cam.height as usize);
        let pairs = self.matcher.match_pair(
            MatchSide {
                keypoints,
                descriptors,
                width: w,
                height: h,
            },
            MatchSide {
                keypoints: &side.pixels,
                descriptors: &side.descriptors,
                width: w,
                height: h,
            },
        )?;
        let kps = db.keypoints(view);
        Ok(Correspondences {
            view,
            pts2: pairs
                .iter()
                .map(|&(i, _)| [keypoints[i][0] as f64, keypoints[i][1] as f64])
                .collect(),
            pts3: pairs
                .iter()
                .map(|&(_, j)| {
                    let k = &kps[side.stored[j]];
                    [k.x as f64, k.y as f64, k.z as f64]
                })
                .collect(),
            match_ms: s.elapsed().as_secs_f64() * 1e3,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::camera::Pose;

    fn accepted(view: usize, at: [f64; 3]) -> CandidateResult {
        CandidateResult {
            view,
            matches: 80,
            inliers: 60,
            pose: Some(Pose {
                position: at,
                heading_deg: 0.0,
                tilt_deg: 45.0,
                roll_deg: 0.0,
            }),
            correction_m: 1.0,
            inlier_ratio: 0.75,
            spread: 0.4,
            overlap: 0.8,
            height_above_ground_m: 70.0,
            position_cov: None,
            terms: None,
            match_ms: 1.0,
            pnp_ms: 1.0,
            reject: None,
        }
    }

    fn ev(view: usize, inliers: usize, centre: [f64; 3]) -> ViewEvidence {
        ViewEvidence {
            view,
            inliers,
            centre,
        }
    }

    #[test]
    fn a_fix_is_corroborated_only_by_another_view_that_agrees_and_none_that_disagrees() {
        let cfg = LocalizerConfig::default();
        let r = accepted(7, [100.0, 50.0, 70.0]);
        // Another view 3 m away: corroborated.
        let agree = ev(9, 40, [102.0, 52.0, 70.5]);
        assert!(corroborated(
            &cfg,
            &r,
            &[ev(7, 50, [100.5, 50.0, 70.0]), agree]
        ));
        // Only its own view agrees: not corroborated.
        assert!(!corroborated(&cfg, &r, &[ev(7, 50, [100.5, 50.0, 70.0])]));
        // The agreeing view is too weak to count (fewer than min_inliers).
        assert!(!corroborated(&cfg, &r, &[ev(9, 10, [101.0, 50.0, 70.0])]));
        // A strong view 30 m away contradicts it.
        let far = ev(11, 38, [130.0, 50.0, 70.0]);
        assert!(!corroborated(&cfg, &r, &[agree, far]));
        // A weak far view (below ambiguity_ratio of the agreeing evidence) does not.
        let weak_far = ev(11, 25, [130.0, 50.0, 70.0]);
        assert!(corroborated(&cfg, &r, &[agree, weak_far]));
        // Its own view's cheap solve far from the learned fix counts as a contradiction.
        assert!(!corroborated(
            &cfg,
            &r,
            &[agree, ev(7, 45, [120.0, 50.0, 70.0])]
        ));
        // A rejected candidate is never corroborated.
        let mut rej = r.clone();
        rej.reject = Some(crate::localize::Status::TooFewInliers);
        assert!(!corroborated(&cfg, &rej, &[agree]));
    }

    #[test]
    fn a_frame_is_never_sent_down_the_conservative_path_that_the_full_rule_would_corroborate() {
        // Random evidence (clustered, so that agreements and contradictions both occur) and
        // random fixes: wherever `corroborated` holds, the check made before the match must too;
        // and it must rule out some frames, or it saves nothing.
        let mut state = 0x9e37_79b9_7f4a_7c15u64;
        let mut next = move || {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            (state >> 11) as f64 / (1u64 << 53) as f64
        };
        let (mut corroborated_n, mut ruled_out) = (0, 0);
        for ratio in [0.5, 0.8, 1.0] {
            let mut cfg = LocalizerConfig::default();
            cfg.accept.ambiguity_ratio = ratio;
            for _ in 0..4000 {
                let spread = [3.0, 12.0, 40.0][(next() * 3.0) as usize % 3];
                let evidence: Vec<ViewEvidence> = (0..1 + (next() * 6.0) as usize)
                    .map(|_| {
                        ev(
                            (next() * 4.0) as usize,
                            (next() * 60.0) as usize,
                            [next() * spread, next() * spread, 70.0],
                        )
                    })
                    .collect();
                let first = (next() * 4.0) as usize;
                let possible = can_be_corroborated(&cfg, first, &evidence);
                ruled_out += usize::from(!possible);
                for _ in 0..8 {
                    let r = accepted(first, [next() * spread, next() * spread, 70.0]);
                    if corroborated(&cfg, &r, &evidence) {
                        corroborated_n += 1;
                        assert!(possible, "{evidence:?} {:?}", r.pose);
                    }
                }
            }
        }
        assert!(
            corroborated_n > 100 && ruled_out > 100,
            "{corroborated_n} {ruled_out}"
        );
    }

    #[test]
    fn the_cascade_skips_the_other_candidates_only_when_corroborated() {
        let cfg = LocalizerConfig::default();
        let retrieved = |evidence| Retrieved {
            candidates: vec![(7, 0.9), (9, 0.8), (11, 0.7)],
            evidence,
        };
        // Every candidate PnP accepts at the same place; returns the views kept, the exit and
        // the (view, keypoints) of every match.
        let trace = |cfg: &LocalizerConfig, r: &Retrieved, n: usize| {
            let mut calls = Vec::new();
            let (got, exit) = match_cascade(cfg, r, n, |view, k, _| {
                calls.push((view, k));
                Ok::<_, Error>((view, Some(accepted(view, [100.0, 50.0, 70.0]))))
            })
            .expect("cascade");
            let got: Vec<usize> = got.into_iter().map(|(view, _)| view).collect();
            (got, exit, calls)
        };
        let good = retrieved(vec![ev(9, 40, [101.0, 50.0, 70.0])]);
        assert_eq!(
            trace(&cfg, &good, 512),
            (vec![7], CascadeExit::Corroborated, vec![(7, 256)])
        );
        // No agreeing evidence: the first match is not reused (it saw half the keypoints) and
        // every candidate is matched with all 512.
        let none = retrieved(vec![ev(9, 40, [160.0, 50.0, 70.0])]);
        assert_eq!(
            trace(&cfg, &none, 512),
            (
                vec![7, 9, 11],
                CascadeExit::Full,
                vec![(7, 256), (7, 512), (9, 512), (11, 512)]
            )
        );
        // Off: the conservative path only.
        let off = LocalizerConfig {
            cascade: false,
            ..LocalizerConfig::default()
        };
        assert_eq!(
            trace(&off, &good, 512),
            (
                vec![7, 9, 11],
                CascadeExit::Full,
                vec![(7, 512), (9, 512), (11, 512)]
            )
        );
        // Evidence that rules out corroboration for any fix (only the first view's own solve
        // counts; two strong solves 60 m apart): the first match at half is not even made.
        for evidence in [
            vec![
                ev(7, 40, [101.0, 50.0, 70.0]),
                ev(9, 10, [101.0, 50.0, 70.0]),
            ],
            vec![
                ev(9, 40, [101.0, 50.0, 70.0]),
                ev(11, 38, [161.0, 50.0, 70.0]),
            ],
        ] {
            assert!(!can_be_corroborated(&cfg, 7, &evidence));
            assert_eq!(
                trace(&cfg, &retrieved(evidence), 512),
                (
                    vec![7, 9, 11],
                    CascadeExit::Full,
                    vec![(7, 512), (9, 512), (11, 512)]
                )
            );
        }
        // Few keypoints: the first match already saw them all and is reused.
        assert_eq!(
            trace(&cfg, &none, 40),
            (
                vec![7, 9, 11],
                CascadeExit::Full,
                vec![(7, 40), (9, 40), (11, 40)]
            )
        );
    }
}
