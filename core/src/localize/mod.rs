//! Onboard localization of one camera image against a database: query preparation (undistort and
//! resample to the database camera), global retrieval, local matching per candidate, PnP with RANSAC
//! and refinement, acceptance, and conversion to WGS84 with an uncertainty.
//!
//! Each onboard stage's code is in the file named like its service and process: `capture.rs`
//! (query camera and preparation), `global_encode.rs`, `retrieve.rs` (retrieval and re-ranking),
//! `local_match.rs`, `pnp.rs` (pose, acceptance, the choice of a fix). `config.rs` holds the settings; this file the result types and [`Localizer`], all stages in one process (`geoloc localize`, evaluation);
//! the multi-process pipeline (`services/`) wraps the same functions.

mod capture;
mod config;
mod global_encode;
mod local_match;
mod pnp;
mod retrieve;
mod types;
pub mod uncertainty;

pub use crate::db::MapError;
pub use capture::*;
pub use config::*;
pub use global_encode::*;
pub use local_match::*;
pub use pnp::*;
pub use retrieve::*;
pub use types::{CandidateResult, Correspondences, Fix, StageTimes, Status};
pub use uncertainty::{AttitudePrior, ErrorTerms};

use std::path::Path;
use std::time::Instant;

use crate::camera::Camera;
use crate::db::Database;
use crate::features::LocalFeatures;
use crate::geodesy::EnuFrame;
use crate::image::RgbImage;
use crate::Error;

/// The onboard localizer in one process: the stage components over one open database.
pub struct Localizer {
    pub db: Database,
    pub cfg: LocalizerConfig,
    encoder: QueryEncoder,
    matcher: CandidateMatcher,
    frame: EnuFrame,
}

impl Localizer {
    /// Opens a database and the backends it was built with (checking the model hashes).
    pub fn open(db_dir: &Path, cfg: LocalizerConfig) -> Result<Self, Error> {
        cfg.validate()?;
        let db = Database::open(db_dir)?;
        let encoder = QueryEncoder::new(&db, &cfg)?;
        let matcher = CandidateMatcher::new(&db, &cfg)?;
        let frame = EnuFrame::new(db.manifest.origin);
        Ok(Self {
            db,
            cfg,
            encoder,
            matcher,
            frame,
        })
    }

    /// The database camera (prepared images must have its size).
    pub fn camera(&self) -> Camera {
        self.db.manifest.camera
    }

    /// The local ENU frame of the database.
    pub fn frame(&self) -> &EnuFrame {
        &self.frame
    }

    /// Local features and global descriptor of a prepared image.
    pub fn describe(
        &mut self,
        img: &RgbImage,
        mask: Option<&[bool]>,
        t: &mut StageTimes,
    ) -> Result<(LocalFeatures, Vec<f32>), Error> {
        self.encoder.encode(img.view(), mask, t)
    }

    /// Localizes a prepared image (database camera, undistorted). `prior` is a recent position (ENU)
    /// to search near first; without a fix there, the whole database is searched.
    pub fn localize(
        &mut self,
        img: &RgbImage,
        mask: Option<&[bool]>,
        prior: Option<[f64; 3]>,
        attitude: Option<&AttitudePrior>,
    ) -> Result<Fix, Error> {
        let cam = self.camera();
        if img.width != cam.width as usize || img.height != cam.height as usize {
            return Err(Error::Image(format!(
                "prepared image is {}x{}, the database camera {}x{}",
                img.width, img.height, cam.width, cam.height
            )));
        }
        let mut times = StageTimes::default();
        let (f, g) = self.describe(img, mask, &mut times)?;
        if let Some(p) = prior {
            let near = views_near(&self.db, p, self.cfg.prior_radius_m);
            if !near.is_empty() {
                let fix = self.solve(&f, &g, Some(&near), self.cfg.top_n, times, attitude)?;
                if fix.status.is_ok() {
                    return Ok(fix);
                }
            }
        }
        self.solve(&f, &g, None, self.cfg.top_n, times, attitude)
    }

    /// Retrieval, matching and PnP for given query features.
    pub fn solve(
        &mut self,
        f: &LocalFeatures,
        g: &[f32],
        subset: Option<&[usize]>,
        top_n: usize,
        mut times: StageTimes,
        attitude: Option<&AttitudePrior>,
    ) -> Result<Fix, Error> {
        let s = Instant::now();
        let cands = retrieve_candidates(
            &self.db,
            &self.cfg,
            &f.keypoints,
            &f.descriptors,
            g,
            top_n,
            subset,
        )?;
        times.retrieve_ms = s.elapsed().as_secs_f64() * 1e3;
        let (results, _) = self.match_candidates(f, &cands, attitude)?;
        times.match_ms = results.iter().map(|r| r.match_ms).sum();
        times.pnp_ms = results.iter().map(|r| r.pnp_ms).sum();
        Ok(self.choose(results, times))
    }

    /// Matches and solves a frame's candidates through the cascade ([`match_cascade`]).
    pub fn match_candidates(
        &mut self,
        f: &LocalFeatures,
        retrieved: &Retrieved,
        attitude: Option<&AttitudePrior>,
    ) -> Result<(Vec<CandidateResult>, CascadeExit), Error> {
        let (db, cfg, matcher) = (&self.db, &self.cfg, &mut self.matcher);
        let (tried, exit) = match_cascade(cfg, retrieved, f.keypoints.len(), |view, k, _| {
            let c = matcher.match_view(db, &f.keypoints[..k], &f.descriptors.head(k), view)?;
            Ok::<_, Error>(((), Some(solve_candidate(db, cfg, &c, attitude)?)))
        })?;
        // Every candidate is solved here: each match has its verdict.
        Ok((tried.into_iter().filter_map(|(_, r)| r).collect(), exit))
    }

    /// Picks the accepted candidate with the most inliers.
    pub fn choose(&self, results: Vec<CandidateResult>, times: StageTimes) -> Fix {
        choose(&self.db, &self.cfg, &self.frame, results, times)
    }
}
