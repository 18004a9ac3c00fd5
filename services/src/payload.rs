//! Typed views of the stage messages' payloads: every message a stage receives is read here, by a
//! checked function (the database's descriptor layout, lengths that add up, finite values, view ids
//! inside the database), borrowed in place from shared memory; anything else is `None`, which the
//! runtime turns into an error frame, never a crash (fuzzed in `tests/fuzz.rs`). [`Message`] ties
//! each header type to its view, so a stage never parses bytes itself.

use std::borrow::Cow;

use geoloc_core::camera::Pose;
use geoloc_core::db::Database;
use geoloc_core::features::{Descriptors, LocalFeatures};
use geoloc_core::image::RgbView;
use geoloc_core::localize::{
    CandidateResult, Correspondences, ErrorTerms, Retrieved, Status, ViewEvidence,
};
use geoloc_ipc_types::{
    CandidatesMeta, ErrorCode, FeaturesMeta, FrameHeader, FrameMeta, MatchesMeta, PoseMsg,
    SolvedCandidate, ViewCheck, MAX_CANDIDATES, MAX_EVIDENCE, MAX_KEYPOINTS,
};
use iceoryx2::prelude::ZeroCopySend;

/// A stage message's header type: its frame header and the typed view of its payload.
pub trait Message: std::fmt::Debug + ZeroCopySend + Default + Copy + 'static {
    /// The payload read in place.
    type View<'a>;
    fn header(&self) -> &FrameHeader;
    fn header_mut(&mut self) -> &mut FrameHeader;
    /// Reads the payload; `None` for anything a correct sender never sends.
    fn view<'a>(&self, payload: &'a [u8], db: &Database) -> Option<Self::View<'a>>;
    /// Payload bytes the view had to copy out of shared memory (0 when read in place).
    fn copied(_view: &Self::View<'_>) -> usize {
        0
    }
    /// The error code of a frame whose payload does not read.
    fn malformed() -> ErrorCode {
        ErrorCode::Internal
    }
}

impl Message for FrameMeta {
    type View<'a> = RgbView<'a>;
    fn header(&self) -> &FrameHeader {
        &self.header
    }
    fn header_mut(&mut self) -> &mut FrameHeader {
        &mut self.header
    }
    fn malformed() -> ErrorCode {
        ErrorCode::WrongSize
    }
    /// The prepared frame in the database camera's size.
    fn view<'a>(&self, payload: &'a [u8], db: &Database) -> Option<RgbView<'a>> {
        let cam = db.manifest.camera;
        if (self.width, self.height) != (cam.width, cam.height)
            || payload.len() != self.width as usize * self.height as usize * 3
        {
            return None;
        }
        RgbView::new(self.width as usize, self.height as usize, payload).ok()
    }
}

impl Message for FeaturesMeta {
    type View<'a> = QueryFeatures<'a>;
    fn header(&self) -> &FrameHeader {
        &self.header
    }
    fn header_mut(&mut self) -> &mut FrameHeader {
        &mut self.header
    }
    fn view<'a>(&self, payload: &'a [u8], db: &Database) -> Option<QueryFeatures<'a>> {
        parse_features(self, payload, db)
    }
    fn copied(view: &QueryFeatures<'_>) -> usize {
        features_copied(view)
    }
}

impl Message for CandidatesMeta {
    type View<'a> = Retrieved;
    fn header(&self) -> &FrameHeader {
        &self.header
    }
    fn header_mut(&mut self) -> &mut FrameHeader {
        &mut self.header
    }
    fn view(&self, _payload: &[u8], db: &Database) -> Option<Retrieved> {
        parse_candidates(self, db.len())
    }
}

impl Message for MatchesMeta {
    type View<'a> = Vec<Correspondences<'a>>;
    fn header(&self) -> &FrameHeader {
        &self.header
    }
    fn header_mut(&mut self) -> &mut FrameHeader {
        &mut self.header
    }
    fn view<'a>(&self, payload: &'a [u8], db: &Database) -> Option<Vec<Correspondences<'a>>> {
        parse_matches(self, payload, db.len())
    }
    fn copied(view: &Vec<Correspondences<'_>>) -> usize {
        matches_copied(view)
    }
}

impl Message for PoseMsg {
    /// A pose is its header: no payload.
    type View<'a> = ();
    fn header(&self) -> &FrameHeader {
        &self.header
    }
    fn header_mut(&mut self) -> &mut FrameHeader {
        &mut self.header
    }
    fn view(&self, _payload: &[u8], _db: &Database) -> Option<()> {
        Some(())
    }
}

/// Largest features payload of a database (bytes).
pub fn features_capacity(db: &Database) -> usize {
    let f = &db.manifest.features;
    MAX_KEYPOINTS * (8 + f.desc_dim * 4) + f.global_dim * 4
}

/// Bytes of a matches payload: per candidate its pixels (u, v) then its points (x, y, z), f64.
pub fn matches_len(found: &[Correspondences<'_>]) -> usize {
    found.iter().map(|c| c.pts2.len() * 40).sum()
}

/// Writes a matches payload ([`matches_len`] bytes) so that pnp reads both halves as slices.
pub fn write_matches(buf: &mut [u8], found: &[Correspondences<'_>]) {
    let mut at = 0;
    for c in found {
        for bytes in [
            bytemuck::cast_slice::<_, u8>(&c.pts2[..]),
            bytemuck::cast_slice(&c.pts3[..]),
        ] {
            if let Some(dst) = buf.get_mut(at..at + bytes.len()) {
                dst.copy_from_slice(bytes);
            }
            at += bytes.len();
        }
    }
}

/// Keypoints sent, descriptor width and whether descriptors are bits, as `FeaturesMeta` holds them.
pub fn features_layout(f: &LocalFeatures) -> (u32, u32, u32) {
    let n = f.keypoints.len().min(MAX_KEYPOINTS);
    match &f.descriptors {
        Descriptors::Float { dim, .. } => (n as u32, *dim as u32, 0),
        Descriptors::Binary { bytes, .. } => (n as u32, *bytes as u32, 1),
    }
}

/// Writes a features payload (keypoints, descriptors, global descriptor) into `buf`, which has
/// the length `FeaturesMeta::payload_len` gives for [`features_layout`].
pub fn write_features(buf: &mut [u8], f: &LocalFeatures, g: &[f32]) {
    let n = f.keypoints.len().min(MAX_KEYPOINTS);
    let parts: [&[u8]; 3] = [
        bytemuck::cast_slice(&f.keypoints[..n]),
        match &f.descriptors {
            Descriptors::Float { dim, data } => bytemuck::cast_slice(&data[..n * dim]),
            Descriptors::Binary { bytes, data } => &data[..n * bytes],
        },
        bytemuck::cast_slice(g),
    ];
    let mut at = 0;
    for p in parts {
        if let Some(dst) = buf.get_mut(at..at + p.len()) {
            dst.copy_from_slice(p);
        }
        at += p.len();
    }
}

/// Query keypoints, descriptors and global descriptor of a features message, borrowed in place
/// from the message (the services' payloads are 8-byte aligned), copied only where a payload is
/// not aligned for them (see [`features_copied`]).
pub type QueryFeatures<'a> = (Cow<'a, [[f32; 2]]>, Descriptors<'a>, Cow<'a, [f32]>);

/// Bytes of `f` that [`parse_features`] had to copy out of the message (0 for an aligned one).
pub fn features_copied(f: &QueryFeatures<'_>) -> usize {
    let d = match &f.1 {
        Descriptors::Float { data, .. } => owned_bytes(data),
        Descriptors::Binary { data, .. } => owned_bytes(data),
    };
    owned_bytes(&f.0) + d + owned_bytes(&f.2)
}

/// The bytes of `c` when it had to be copied ([`pod_slice`] of an unaligned payload), else 0.
// The variant is the point, so it takes the `Cow` itself, not the slice clippy suggests.
#[allow(clippy::ptr_arg)]
fn owned_bytes<T: Clone>(c: &Cow<'_, [T]>) -> usize {
    match c {
        Cow::Owned(v) => std::mem::size_of_val(v.as_slice()),
        Cow::Borrowed(_) => 0,
    }
}

/// `p` as a slice of `T` in place, or copied where it is not aligned for `T`.
fn pod_slice<T: bytemuck::Pod>(p: &[u8]) -> Cow<'_, [T]> {
    match bytemuck::try_cast_slice(p) {
        Ok(v) => Cow::Borrowed(v),
        Err(_) => Cow::Owned(bytemuck::pod_collect_to_vec(p)),
    }
}

/// Reads a features message (`FeaturesMeta` + payload) in the database's layout. `None` for
/// anything a correct encoder never sends: a payload of another length than the header says, more
/// keypoints than `MAX_KEYPOINTS`, another descriptor layout than the database's, non-finite
/// coordinates or values. The receiving stage turns `None` into an error frame, never a crash.
pub fn parse_features<'a>(
    m: &FeaturesMeta,
    p: &'a [u8],
    db: &Database,
) -> Option<QueryFeatures<'a>> {
    let f = &db.manifest.features;
    let binary = u32::from(f.desc_encoding == geoloc_core::features::DescEncoding::Bits);
    if m.binary != binary
        || m.dim as usize != f.desc_dim
        || m.global_dim as usize != f.global_dim
        || m.n as usize > MAX_KEYPOINTS
        || Some(p.len()) != m.payload_len()
    {
        return None;
    }
    let n = m.n as usize;
    let kp: Cow<'a, [[f32; 2]]> = pod_slice(&p[..n * 8]);
    let db = m.desc_bytes();
    let d = &p[n * 8..n * 8 + n * db];
    let desc = if m.binary == 1 {
        Descriptors::Binary {
            bytes: m.dim as usize,
            data: Cow::Borrowed(d),
        }
    } else {
        let v: Cow<'a, [f32]> = pod_slice(d);
        if !v.iter().all(|x| x.is_finite()) {
            return None;
        }
        Descriptors::Float {
            dim: m.dim as usize,
            data: v,
        }
    };
    let g: Cow<'a, [f32]> = pod_slice(&p[n * 8 + n * db..]);
    if !kp.iter().flatten().chain(g.iter()).all(|x| x.is_finite()) {
        return None;
    }
    Some((kp, desc, g))
}

/// The candidates' correspondences of a matches message (`MatchesMeta` + per candidate its
/// `counts[j]` pixels (u, v) then as many points (x, y, z), f64), read in place (copied only from
/// a payload that is not 8-byte aligned; see [`matches_copied`]). `None` for a message a correct
/// matcher never sends: more candidates than `MAX_CANDIDATES`, a view id outside the database
/// (`views`), counts that do not add up to the payload, or non-finite values.
pub fn parse_matches<'a>(
    mm: &MatchesMeta,
    payload: &'a [u8],
    views: usize,
) -> Option<Vec<Correspondences<'a>>> {
    let k = mm.n_candidates as usize;
    if k > MAX_CANDIDATES {
        return None;
    }
    let total: usize = mm.counts[..k].iter().map(|&c| c as usize).sum();
    if total.checked_mul(40) != Some(payload.len()) {
        return None;
    }
    let mut at = 0;
    let mut out = Vec::with_capacity(k);
    for j in 0..k {
        let cnt = mm.counts[j] as usize;
        let view = mm.candidates[j] as usize;
        if view >= views {
            return None;
        }
        let pts2: Cow<'a, [[f64; 2]]> = pod_slice(&payload[at..at + 16 * cnt]);
        let pts3: Cow<'a, [[f64; 3]]> = pod_slice(&payload[at + 16 * cnt..at + 40 * cnt]);
        at += 40 * cnt;
        if !pts2
            .iter()
            .flatten()
            .chain(pts3.iter().flatten())
            .all(|x| x.is_finite())
        {
            return None;
        }
        out.push(Correspondences {
            view,
            pts2,
            pts3,
            match_ms: mm.match_ms[j] as f64,
        });
    }
    Some(out)
}

/// Bytes of `c` that [`parse_matches`] had to copy out of the message (0 for an aligned one).
pub fn matches_copied(c: &[Correspondences<'_>]) -> usize {
    c.iter()
        .map(|c| owned_bytes(&c.pts2) + owned_bytes(&c.pts3))
        .sum()
}

/// The candidate views (similarity not carried: 0) and the re-ranking's evidence of a candidates
/// message, `None` when a view lies outside the database or a count exceeds its array.
pub fn parse_candidates(m: &CandidatesMeta, views: usize) -> Option<Retrieved> {
    let (k, e) = (m.n_candidates as usize, m.n_evidence as usize);
    if k > MAX_CANDIDATES || e > MAX_EVIDENCE {
        return None;
    }
    let candidates: Vec<(usize, f32)> = m.candidates[..k]
        .iter()
        .map(|&c| (c as usize, 0.0))
        .collect();
    let evidence: Vec<ViewEvidence> = m.evidence[..e]
        .iter()
        .map(|c| ViewEvidence {
            view: c.view as usize,
            inliers: c.inliers as usize,
            centre: c.centre,
        })
        .collect();
    let sound = |c: &ViewEvidence| c.view < views && c.centre.iter().all(|v| v.is_finite());
    (candidates.iter().all(|&(c, _)| c < views) && evidence.iter().all(sound)).then_some(
        Retrieved {
            candidates,
            evidence,
        },
    )
}

/// Writes retrieval's candidates and the strongest [`MAX_EVIDENCE`] re-ranking checks into `m`
/// (at most [`MAX_CANDIDATES`] candidates).
pub fn write_candidates(m: &mut CandidatesMeta, r: &Retrieved) {
    let k = r.candidates.len().min(MAX_CANDIDATES);
    m.n_candidates = k as u32;
    for (slot, (v, _)) in m.candidates.iter_mut().zip(&r.candidates[..k]) {
        *slot = *v as u32;
    }
    let e = r.evidence.len().min(MAX_EVIDENCE);
    m.n_evidence = e as u32;
    for (slot, c) in m.evidence.iter_mut().zip(&r.evidence[..e]) {
        *slot = ViewCheck {
            view: c.view as u32,
            inliers: c.inliers as u32,
            centre: c.centre,
        };
    }
}

/// The localizer's verdict a pose message carries: `Ok` with a fix, else its reject reason (a code
/// no build wrote, or `Ok` without a fix, is `Rejected`).
pub fn pose_verdict(m: &PoseMsg) -> Status {
    if m.ok == 1 {
        Status::Ok
    } else {
        Status::from_code(m.reason)
            .filter(|r| !r.is_ok())
            .unwrap_or(Status::Rejected)
    }
}

/// The frame's status as poses.csv writes it: `ok`, the reject reason, or the pipeline's error.
pub fn pose_status(m: &PoseMsg) -> &'static str {
    if m.header.error != 0 {
        ErrorCode::status(m.header.error)
    } else {
        pose_verdict(m).as_str()
    }
}

/// A candidate's PnP verdict as plain data for a matches message ([`parse_solved`] reads it).
pub fn solved_of(r: &CandidateResult) -> SolvedCandidate {
    let mut s = SolvedCandidate {
        view: r.view as u32,
        matches: r.matches as u32,
        inliers: r.inliers as u32,
        reject: r.reject.map_or(0, Status::code),
        evidence: [
            r.correction_m,
            r.inlier_ratio,
            r.spread,
            r.overlap,
            r.height_above_ground_m,
        ],
        ms: [r.match_ms, r.pnp_ms],
        ..Default::default()
    };
    if let Some(p) = r.pose {
        s.has |= 1;
        let [x, y, z] = p.position;
        s.pose = [x, y, z, p.heading_deg, p.tilt_deg, p.roll_deg];
    }
    if let Some(c) = r.position_cov {
        s.has |= 2;
        for (k, v) in s.cov.iter_mut().enumerate() {
            *v = c[(k / 3, k % 3)];
        }
    }
    if let Some(t) = r.terms {
        s.has |= 4;
        s.terms = [
            t.pnp_h_m,
            t.design_effect,
            t.map_h_m,
            t.split_h_m,
            t.alternatives_h_m,
            t.alternative_m,
            t.attitude_deg,
        ];
    }
    s
}

/// local-match's verdict on a matches message's first candidate, when it carries one that fits
/// (the same view as candidate 0, a known reject code, a finite pose and covariance); `None`
/// otherwise, and pnp solves the candidate itself.
pub fn parse_solved(m: &MatchesMeta) -> Option<CandidateResult> {
    let s = &m.first;
    if m.solved != 1 || m.n_candidates == 0 || s.view != m.candidates[0] {
        return None;
    }
    let reject = match s.reject {
        0 => None,
        c => Some(Status::from_code(c).filter(|r| !r.is_ok())?),
    };
    if s.has > 7 {
        return None;
    }
    let pose = (s.has & 1 != 0).then_some(Pose {
        position: [s.pose[0], s.pose[1], s.pose[2]],
        heading_deg: s.pose[3],
        tilt_deg: s.pose[4],
        roll_deg: s.pose[5],
    });
    let cov = (s.has & 2 != 0).then(|| nalgebra::Matrix3::from_row_slice(&s.cov));
    if !s.pose.iter().chain(&s.cov).all(|v| v.is_finite()) {
        return None;
    }
    let t = &s.terms;
    Some(CandidateResult {
        view: s.view as usize,
        matches: s.matches as usize,
        inliers: s.inliers as usize,
        pose,
        correction_m: s.evidence[0],
        inlier_ratio: s.evidence[1],
        spread: s.evidence[2],
        overlap: s.evidence[3],
        height_above_ground_m: s.evidence[4],
        position_cov: cov,
        terms: (s.has & 4 != 0).then_some(ErrorTerms {
            pnp_h_m: t[0],
            design_effect: t[1],
            map_h_m: t[2],
            split_h_m: t[3],
            alternatives_h_m: t[4],
            alternative_m: t[5],
            attitude_deg: t[6],
        }),
        match_ms: s.ms[0],
        pnp_ms: s.ms[1],
        reject,
    })
}
