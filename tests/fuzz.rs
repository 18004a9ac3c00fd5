//! Fuzz targets on the stable toolchain (proptest): every parser of outside input gets seeded,
//! mutated inputs and must answer with a value or a clear error, never a panic, a hang or a value
//! that is silently wrong. Targets: the area, pipeline and camera configs, truth.csv, image
//! decoding and the photos' XMP gimbal angles (from the checked-in corpus, `tests/corpus/`), the
//! database reader (truncated, edited and extended files of a real database), and every message a
//! stage receives (headers and payloads from a hostile or buggy publisher: wrong lengths, counts
//! past the payload, NaN/inf, view ids outside the database). `GEOLOC_FUZZ_CASES` sets the cases
//! per target (CI: the defaults below); the seed is fixed, so a failure reproduces. Bugs found are
//! the named regression tests at the end.

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use geoloc_core::db::Database;
use geoloc_core::localize::{solve_candidate, CandidateMatcher, LocalizerConfig};
use geoloc_ipc_types::{
    CandidatesMeta, FeaturesMeta, MatchesMeta, SolvedCandidate, ViewCheck, MAX_CANDIDATES,
    MAX_EVIDENCE,
};
use geoloc_services::payload::{
    parse_candidates, parse_features, parse_matches, parse_solved, solved_of,
};
use geoloc_tests::*;
use proptest::prelude::*;
use proptest::test_runner::{Config, RngSeed, TestRunner};

fn cases(default: u32) -> u32 {
    std::env::var("GEOLOC_FUZZ_CASES")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}

fn runner(default_cases: u32, seed: u64) -> TestRunner {
    TestRunner::new(Config {
        cases: cases(default_cases),
        rng_seed: RngSeed::Fixed(seed),
        failure_persistence: None,
        ..Config::default()
    })
}

fn corpus(target: &str) -> Vec<(String, Vec<u8>)> {
    let dir = repo_root().join("tests/corpus").join(target);
    let mut v: Vec<(String, Vec<u8>)> = std::fs::read_dir(&dir)
        .unwrap_or_else(|e| panic!("{}: {e}", dir.display()))
        .flatten()
        .map(|e| {
            (
                e.file_name().to_string_lossy().to_string(),
                std::fs::read(e.path()).expect("corpus file"),
            )
        })
        .collect();
    v.sort();
    assert!(!v.is_empty(), "empty corpus {}", dir.display());
    v
}

const SPECIAL: &[&[u8]] = &[
    b"nan",
    b"inf",
    b"-inf",
    b"-1",
    b"0",
    b"1e308",
    b"-0",
    b"4294967296",
    b"\"\"",
    b"[]",
    b"1e-300",
];

/// One seeded edit: (position, operation, byte).
type Edit = (usize, u8, u8);

fn mutate(seed: &[u8], edits: &[Edit]) -> Vec<u8> {
    let mut b = seed.to_vec();
    for &(pos, op, byte) in edits {
        let at = if b.is_empty() { 0 } else { pos % (b.len() + 1) };
        match op % 6 {
            0 if at < b.len() => b[at] = byte,
            1 => b.insert(at, byte),
            2 if at < b.len() => {
                b.remove(at);
            }
            3 => b.truncate(at),
            4 => {
                // Replace the number starting at or after `at` with a special value.
                let Some(start) = (at..b.len()).find(|&i| b[i].is_ascii_digit()) else {
                    continue;
                };
                let end = (start..b.len())
                    .find(|&i| !(b[i].is_ascii_digit() || b[i] == b'.' || b[i] == b'e'))
                    .unwrap_or(b.len());
                let s = SPECIAL[byte as usize % SPECIAL.len()];
                b.splice(start..end, s.iter().copied());
            }
            _ => {
                // Duplicate the line at `at` (repeated keys, repeated rows).
                let start = b[..at]
                    .iter()
                    .rposition(|&c| c == b'\n')
                    .map_or(0, |i| i + 1);
                let end = (at..b.len())
                    .find(|&i| b[i] == b'\n')
                    .map_or(b.len(), |i| i + 1);
                let line = b[start..end].to_vec();
                b.splice(end..end, line);
            }
        }
    }
    b
}

fn edits() -> impl Strategy<Value = Vec<Edit>> {
    proptest::collection::vec((any::<usize>(), any::<u8>(), any::<u8>()), 1..6)
}

fn text_target(target: &str, seed: u64, default_cases: u32, check: impl Fn(&str, &Path)) {
    let files = corpus(target);
    let tmp = tempfile::tempdir().expect("tmp");
    let n = files.len();
    let mut r = runner(default_cases, seed);
    r.run(&(0..n, edits()), |(k, e)| {
        let input = mutate(&files[k].1, &e);
        let text = String::from_utf8_lossy(&input);
        check(&text, tmp.path());
        Ok(())
    })
    .unwrap_or_else(|e| panic!("{target}: {e}"));
}

#[test]
fn fuzz_area_config() {
    text_target("area", 11, 400, |text, dir| {
        if let Ok(c) = geoloc_db_builder::AreaConfig::from_str(text, dir) {
            let g = &c.grid;
            if let Some(sp) = g.spacing_m {
                assert!(sp.is_finite() && sp > 0.0, "{text}");
            }
            assert!(
                g.altitudes_agl_m.iter().all(|a| a.is_finite() && *a > 0.0),
                "{text}"
            );
        }
    });
}

#[test]
fn fuzz_pipeline_config() {
    text_target("pipeline", 12, 400, |text, dir| {
        if let Ok(c) = geoloc_services::PipelineConfig::from_str(text, dir) {
            let p = &c.pipeline;
            assert!(p.rate_hz.is_finite() && p.rate_hz > 0.0, "{text}");
            assert!(
                p.frame_timeout_s.is_finite() && p.frame_timeout_s > 0.0,
                "{text}"
            );
            for s in geoloc_ipc_types::Stage::ALL {
                let st = c.stages.get(s);
                assert!(
                    st.hang_timeout_s.is_finite() && st.hang_timeout_s > 0.0,
                    "{text}"
                );
                assert!(
                    st.restart_window_s.is_finite() && st.restart_window_s >= 0.0,
                    "{text}"
                );
            }
        }
    });
}

#[test]
fn fuzz_camera_file() {
    text_target("camera", 13, 400, |text, _| {
        let Ok(cf) = toml::from_str::<geoloc_core::queryset::CameraFile>(text) else {
            return;
        };
        if let Ok(q) = cf.query_camera() {
            let c = q.camera;
            assert!(c.width > 0 && c.height > 0, "{text}");
            assert!(
                [c.fx, c.fy, c.cx, c.cy].iter().all(|v| v.is_finite()) && c.fx > 0.0 && c.fy > 0.0,
                "{text}"
            );
            assert!(q.dist.iter().all(|v| v.is_finite()), "{text}");
        }
    });
}

#[test]
fn fuzz_truth_csv() {
    text_target("truth", 14, 400, |text, dir| {
        let p = dir.join("truth.csv");
        std::fs::write(&p, text).expect("write");
        if let Ok(t) = geoloc_core::queryset::read_truth(&p) {
            for (name, r) in &t {
                assert!(
                    r.lat.is_finite() && r.lat.abs() <= 90.0,
                    "{name}: lat {} from {text}",
                    r.lat
                );
                assert!(
                    r.lon.is_finite() && r.lon.abs() <= 360.0,
                    "{name}: lon {}",
                    r.lon
                );
                assert!(r.alt_m.is_finite(), "{name}: alt {}", r.alt_m);
                for v in [r.heading_deg, r.tilt_deg, r.roll_deg]
                    .into_iter()
                    .flatten()
                {
                    assert!(v.is_finite(), "{name}: angle {v}");
                }
            }
        }
    });
}

#[test]
fn fuzz_image_decoding() {
    let files = corpus("image");
    let tmp = tempfile::tempdir().expect("tmp");
    let n = files.len();
    let mut r = runner(300, 15);
    r.run(&(0..n, edits()), |(k, e)| {
        let input = mutate(&files[k].1, &e);
        let p = tmp.path().join(&files[k].0);
        std::fs::write(&p, &input).expect("write");
        if let Ok(img) = geoloc_core::image::RgbImage::read(&p) {
            assert!(img.width > 0 && img.height > 0);
            assert_eq!(img.data.len(), img.width * img.height * 3);
        }
        Ok(())
    })
    .unwrap_or_else(|e| panic!("image: {e}"));
}

/// The photo metadata reader (`--attitude-from-photo`): mutated DJI-style XMP packets in JPEG
/// headers give an angle pair of finite numbers, no angle, or an error, never a panic; the seeds
/// themselves read back as written.
#[test]
fn fuzz_photo_xmp() {
    let files = corpus("xmp");
    for (name, bytes) in &files {
        let got = geoloc_core::xmp::gimbal_angles(bytes).expect("a seed reads");
        let want = match name.as_str() {
            "dji-attributes.jpg" => (-89.9, 0.0),
            "dji-elements.jpg" => (-45.0, -1.5),
            other => panic!("seed {other} without its expected angles"),
        };
        assert_eq!(got, Some(want), "{name}");
    }
    let n = files.len();
    let mut r = runner(600, 19);
    r.run(&(0..n, edits()), |(k, e)| {
        let input = mutate(&files[k].1, &e);
        if let Ok(Some((pitch, roll))) = geoloc_core::xmp::gimbal_angles(&input) {
            assert!(pitch.is_finite() && roll.is_finite(), "{pitch} {roll}");
        }
        Ok(())
    })
    .unwrap_or_else(|e| panic!("xmp: {e}"));
}

/// A small real SIFT database, built once for the database and message targets.
fn database() -> &'static PathBuf {
    static DB: OnceLock<PathBuf> = OnceLock::new();
    // Read only: the small database of the run, where it was built.
    DB.get_or_init(|| {
        once_per_run("fuzz-db", |dir| {
            small_db(dir);
        })
        .join("db")
    })
}

#[test]
fn fuzz_database_reader() {
    let db = database();
    let mut names: Vec<String> = std::fs::read_dir(db)
        .expect("db")
        .flatten()
        .map(|e| e.file_name().to_string_lossy().to_string())
        .collect();
    names.sort();
    let tmp = tempfile::tempdir().expect("tmp");
    let mut r = runner(48, 16);
    let n = names.len();
    let case = std::cell::Cell::new(0usize);
    r.run(
        &(0..n, 0u8..4, any::<u64>(), any::<u8>(), edits()),
        |(k, op, pos, byte, text_edits)| {
            case.set(case.get() + 1);
            let d = tmp.path().join(format!("db{}", case.get()));
            copy_dir(db, &d);
            let name = &names[k];
            let p = d.join(name);
            let mut b = std::fs::read(&p).expect("read");
            let len = b.len() as u64;
            let what = if name == "manifest.json" {
                b = mutate(&b, &text_edits);
                "edited"
            } else {
                match op {
                    0 => {
                        b.truncate((pos % len.max(1)) as usize);
                        "truncated"
                    }
                    1 => {
                        b.extend_from_slice(&[byte; 24]);
                        "extended"
                    }
                    _ => {
                        let i = (pos % len.max(1)) as usize;
                        if let Some(x) = b.get_mut(i) {
                            *x ^= byte | 1;
                        }
                        "flipped"
                    }
                }
            };
            std::fs::write(&p, &b).expect("write");
            let changed = b != std::fs::read(db.join(name)).expect("orig");
            let mapped = name.ends_with(".bin");
            match Database::open(&d) {
                Err(e) => assert!(!e.to_string().is_empty()),
                Ok(opened) => {
                    // A mapped file of another size is refused at open; any other change to any
                    // file is found by the checksums (the pipeline's `db-info` check).
                    assert!(
                        !(mapped && changed && what != "flipped"),
                        "{name} {what}: open accepted it"
                    );
                    if changed && name != "manifest.json" {
                        let verified = opened.verify();
                        assert!(verified.is_err(), "{name} {what}: verify accepted it");
                    }
                }
            }
            let _ = std::fs::remove_dir_all(&d);
            Ok(())
        },
    )
    .unwrap_or_else(|e| panic!("database: {e}"));
}

/// A features header and a candidates header: mostly in the database's layout, sometimes anything.
fn features_meta(db: &Database) -> impl Strategy<Value = (FeaturesMeta, CandidatesMeta)> {
    let f = &db.manifest.features;
    let dim = f.desc_dim as u32;
    let gdim = f.global_dim as u32;
    let views = db.len() as u32;
    (
        prop_oneof![Just(dim), any::<u32>()],
        prop_oneof![Just(0u32), Just(1u32), any::<u32>()],
        prop_oneof![Just(gdim), any::<u32>()],
        prop_oneof![0u32..300, any::<u32>()],
        prop_oneof![0u32..=MAX_CANDIDATES as u32, any::<u32>()],
        proptest::array::uniform8(prop_oneof![0..views.max(1), any::<u32>()]),
        (
            prop_oneof![0u32..=MAX_EVIDENCE as u32, any::<u32>()],
            prop_oneof![
                Just(0.0f64),
                Just(f64::NAN),
                Just(f64::INFINITY),
                -1e4f64..1e4
            ],
        ),
    )
        .prop_map(|(dim, binary, global_dim, n, k, c, (ne, x))| {
            let m = FeaturesMeta {
                n,
                dim,
                binary,
                global_dim,
                ..Default::default()
            };
            let mut cm = CandidatesMeta {
                n_candidates: k,
                ..Default::default()
            };
            for (i, v) in cm.candidates.iter_mut().enumerate() {
                *v = c[i % c.len()];
            }
            cm.n_evidence = ne;
            for (i, e) in cm.evidence.iter_mut().enumerate() {
                *e = ViewCheck {
                    view: c[(i + 3) % c.len()],
                    inliers: c[i % c.len()],
                    centre: [x, -x, 1.0],
                };
            }
            (m, cm)
        })
}

/// A payload of the header's length or of another, of f32 values that may be NaN or huge.
fn payload(len: usize) -> impl Strategy<Value = Vec<u8>> {
    let floats = prop_oneof![
        4 => -400.0f32..400.0,
        1 => Just(f32::NAN),
        1 => Just(f32::INFINITY),
        1 => Just(1e38f32),
    ];
    let exact = proptest::collection::vec(floats, len / 4..=len / 4)
        .prop_map(|v| bytemuck::cast_slice::<f32, u8>(&v).to_vec());
    prop_oneof![
        3 => exact,
        1 => proptest::collection::vec(any::<u8>(), 0..4096),
    ]
}

/// Features and candidates messages, into what local-match does with them.
#[test]
fn fuzz_stage_messages() {
    let db = Database::open(database()).expect("db");
    let cfg = LocalizerConfig::default();
    let matcher = std::cell::RefCell::new(CandidateMatcher::new(&db, &cfg).expect("matcher"));
    let mut r = runner(300, 17);
    let strategy = features_meta(&db).prop_flat_map(|(m, cm)| {
        let len = m.payload_len().unwrap_or(0).min(1 << 20);
        (Just(m), Just(cm), payload(len))
    });
    r.run(&strategy, |(m, cm, p)| {
        let parsed = parse_features(&m, &p, &db);
        if let Some((kp, desc, g)) = &parsed {
            assert_eq!(kp.len(), m.n as usize);
            assert_eq!(desc.len(), m.n as usize);
            assert_eq!(g.len(), db.manifest.features.global_dim);
            assert!(kp.iter().flatten().chain(g.iter()).all(|x| x.is_finite()));
        }
        let views = parse_candidates(&cm, db.len());
        if let Some(v) = &views {
            assert!(v.candidates.iter().all(|&(c, _)| c < db.len()));
            assert!(v.evidence.len() <= MAX_EVIDENCE);
            assert!(v
                .evidence
                .iter()
                .all(|e| e.view < db.len() && e.centre.iter().all(|c| c.is_finite())));
        }
        // What local-match does with an accepted message must not fail.
        if let (Some((kp, desc, _)), Some(views)) = (parsed, views) {
            for &(v, _) in views.candidates.iter().take(2) {
                let c = matcher.borrow_mut().match_view(&db, &kp, &desc, v);
                assert!(c.is_ok(), "match_view: {c:?}");
            }
        }
        Ok(())
    })
    .unwrap_or_else(|e| panic!("features message: {e}"));
}

/// Matches messages, into what pnp does with them (a target of its own: the solves take most of the
/// fuzzing time, and two targets run side by side).
#[test]
fn fuzz_matches_messages() {
    let db = Database::open(database()).expect("db");
    let cfg = LocalizerConfig::default();
    let mut r = runner(300, 18);
    let views = db.len() as u32;
    let strategy = (
        prop_oneof![0u32..=MAX_CANDIDATES as u32, any::<u32>()],
        proptest::array::uniform8(prop_oneof![0..views, any::<u32>()]),
        proptest::array::uniform8(prop_oneof![0u32..40, any::<u32>()]),
        proptest::collection::vec(
            prop_oneof![
                6 => -500.0f64..500.0,
                1 => Just(f64::NAN),
                1 => Just(f64::NEG_INFINITY),
                1 => Just(1e300f64),
            ],
            0..1200,
        ),
    );
    r.run(&strategy, |(k, cands, counts, rows)| {
        let mut mm = MatchesMeta {
            n_candidates: k,
            ..Default::default()
        };
        for i in 0..MAX_CANDIDATES {
            mm.candidates[i] = cands[i % 8];
            mm.counts[i] = counts[i % 8];
        }
        // A verdict of garbage: accepted by parse_solved only when it fits candidate 0 and is
        // finite, and then choose must take it without a panic.
        mm.solved = counts[1] % 3;
        mm.first = SolvedCandidate {
            view: cands[counts[2] as usize % 8],
            matches: counts[3],
            inliers: counts[4],
            reject: counts[5] % 20,
            has: counts[6] % 10,
            pose: [rows.first().copied().unwrap_or(0.0); 6],
            cov: [rows.get(1).copied().unwrap_or(1.0); 9],
            ..Default::default()
        };
        if let Some(r) = parse_solved(&mm) {
            assert_eq!(r.view as u32, mm.candidates[0]);
            assert!(r
                .pose
                .iter()
                .all(|p| p.position.iter().all(|v| v.is_finite())));
            let _ = geoloc_core::localize::choose(
                &db,
                &cfg,
                &geoloc_core::geodesy::EnuFrame::new(db.manifest.origin),
                vec![r],
                Default::default(),
            );
        }
        let payload: Vec<u8> = bytemuck::cast_slice(&rows).to_vec();
        if let Some(cs) = parse_matches(&mm, &payload, db.len()) {
            for c in &cs {
                assert!(c.view < db.len());
                assert_eq!(c.pts2.len(), c.pts3.len());
                // Solving may reject; it must not panic.
                let _ = geoloc_core::localize::solve_candidate(&db, &cfg, c, None);
            }
        }
        Ok(())
    })
    .unwrap_or_else(|e| panic!("matches message: {e}"));
}

// Regression tests for what the targets above found.

/// Found by `fuzz_truth_csv`: `nan`/`inf` coordinates were read as truth (evaluations then
/// reported NaN errors instead of refusing the file).
#[test]
fn truth_with_non_finite_or_out_of_range_values_is_refused() {
    let tmp = tempfile::tempdir().expect("tmp");
    let p = tmp.path().join("truth.csv");
    let header = "image,lat,lon,alt_m,heading_deg,tilt_deg,roll_deg\n";
    for row in [
        "a.jpg,nan,8.5,100,,,",
        "a.jpg,-inf,8.5,100,,,",
        "a.jpg,47.3,inf,100,,,",
        "a.jpg,47.3,8.5,nan,,,",
        "a.jpg,47.3,8.5,100,nan,,",
        "a.jpg,91.0,8.5,100,,,",
    ] {
        std::fs::write(&p, format!("{header}{row}\n")).expect("write");
        let e = geoloc_core::queryset::read_truth(&p).expect_err(row);
        assert!(e.to_string().contains("line 2"), "{row}: {e}");
    }
    std::fs::write(&p, format!("{header}a.jpg,-33.5,-70.6,812.5,10,80,0\n")).expect("write");
    assert!(geoloc_core::queryset::read_truth(&p).is_ok());
}

/// Found by `fuzz_pipeline_config`: `restart_window_s = nan` (and a NaN hang timeout) were
/// accepted, which disables the restart limit or the hang detection without a word.
#[test]
fn pipeline_config_refuses_non_finite_timings() {
    let base = std::fs::read_to_string(repo_root().join("tests/corpus/pipeline/soak.toml"))
        .expect("corpus");
    let dir = std::path::Path::new("/tmp");
    assert!(geoloc_services::PipelineConfig::from_str(&base, dir).is_ok());
    for (from, to, says) in [
        (
            "restart_window_s = 60",
            "restart_window_s = nan",
            "restart_window_s",
        ),
        (
            "hang_timeout_s = 3",
            "hang_timeout_s = inf",
            "hang_timeout_s",
        ),
        (
            "hang_timeout_s = 3",
            "hang_timeout_s = -1",
            "hang_timeout_s",
        ),
    ] {
        let bad = base.replacen(from, to, 1);
        assert_ne!(bad, base, "{from} not in the corpus file");
        let e = geoloc_services::PipelineConfig::from_str(&bad, dir)
            .expect_err(to)
            .to_string();
        assert!(e.contains(says), "{to}: {e}");
    }
}

/// Found by `fuzz_camera_file` in the long run (4,000 cases): `p2 = -inf` (any non-finite
/// distortion coefficient) was accepted, so undistortion maps were NaN and every frame was lost
/// without a word about the calibration.
#[test]
fn camera_with_non_finite_distortion_is_refused() {
    let base = std::fs::read_to_string(repo_root().join("tests/corpus/camera/distorted.toml"))
        .expect("corpus");
    let ok: geoloc_core::queryset::CameraFile = toml::from_str(&base).expect("toml");
    assert!(ok.query_camera().is_ok());
    for (k, v) in [("k1", "nan"), ("p2", "-inf"), ("k3", "inf")] {
        let line = base
            .lines()
            .find(|l| l.starts_with(&format!("{k} =")))
            .expect("key")
            .to_string();
        let bad = base.replace(&line, &format!("{k} = {v}"));
        let cf: geoloc_core::queryset::CameraFile = toml::from_str(&bad).expect("toml");
        let e = cf.query_camera().expect_err(k);
        assert!(e.to_string().contains("distortion"), "{k}: {e}");
    }
}

/// Found by `fuzz_stage_messages`: a features header's payload length overflowed for huge counts
/// (a panic in debug builds, a wrapped length that could pass the check in release builds).
#[test]
fn features_header_with_huge_counts_has_no_payload_length() {
    let m = FeaturesMeta {
        n: u32::MAX,
        dim: u32::MAX,
        global_dim: u32::MAX,
        ..Default::default()
    };
    assert_eq!(m.payload_len(), None);
    let db = Database::open(database()).expect("db");
    assert!(parse_features(&m, &[0u8; 64], &db).is_none());
}

/// Found by the bad-input table (`tests/bad_input.rs`): OpenCV decodes a JPEG cut short without
/// an error (grey where the data stops), so a partial frame was localized as if it were whole.
#[test]
fn a_cut_jpeg_is_refused() {
    let tmp = tempfile::tempdir().expect("tmp");
    let b = std::fs::read(repo_root().join("tests/corpus/image/frame.jpg")).expect("corpus");
    let p = tmp.path().join("cut.jpg");
    for keep in [b.len() - 2, b.len() * 9 / 10, b.len() / 2] {
        std::fs::write(&p, &b[..keep]).expect("write");
        let e = geoloc_core::image::RgbImage::read(&p).expect_err("cut JPEG");
        assert!(e.to_string().contains("truncated JPEG"), "{e}");
    }
    // Data after the end marker (as some cameras write: motion photos, previews) is fine.
    let mut longer = b.clone();
    longer.extend_from_slice(&vec![7u8; 200_000]);
    std::fs::write(&p, &longer).expect("write");
    assert!(geoloc_core::image::RgbImage::read(&p).is_ok());
    // Real camera photos (with EXIF, thumbnails) are whole: every one of them read (without
    // ../shared this fails, unless skipping is allowed knowingly).
    if let Some(sh) = require_shared() {
        let dir = sh.join("data/caliterra/queries/images");
        let mut read = 0;
        for e in std::fs::read_dir(&dir).expect("the real photos").flatten() {
            let r = geoloc_core::image::RgbImage::read(&e.path());
            assert!(r.is_ok(), "{}: {:?}", e.path().display(), r.err());
            read += 1;
        }
        assert!(read >= 10, "{read} real photos in {}", dir.display());
    }
}

/// A buggy or hostile publisher of the same user and build on the pipeline's own services (features,
/// candidates, matches): seeded garbage headers and payloads between the real frames for 4 s. No
/// stage dies or restarts, no garbage message becomes an accepted fix, every real pose belongs to its
/// frame, and every frame captured after the garbage stops gets its pose. (While it lasts, realtime
/// mode's latest-wins rule may drop real frames: garbage is newer.)
#[test]
fn garbage_on_the_stage_services_never_kills_a_stage_or_makes_a_fix() {
    use geoloc_ipc_types::{ServiceNames, MAX_KEYPOINTS};
    use geoloc_services::ipc::{Attrs, Out};
    use std::time::Duration;
    let tmp = tempfile::tempdir().expect("tmp");
    let d = tmp.path();
    small_db_and_flight(
        d,
        geoloc_db_builder::simulate::FlightOptions {
            frames: 20,
            ..Default::default()
        },
    );
    let inst = format!("t{}_garbage", std::process::id());
    let cfg = pipeline_config(d, &inst, "mode = \"realtime\"\nrate_hz = 2.0", "");
    let mut child = launch_until_poses(&cfg, d, 1);
    let db = Database::open(&d.join("db")).expect("db");
    let attrs = Attrs::of_database(&db);
    let node = geoloc_services::ipc::node(&inst, "garbage").expect("node");
    let names = ServiceNames::new(&inst);
    let cap = MAX_KEYPOINTS * (8 + 512) + 8192;
    let feats: Out<FeaturesMeta> = Out::open(&node, &names.features, &attrs, cap).expect("pub");
    let cands: Out<CandidatesMeta> = Out::open(&node, &names.candidates, &attrs, 8).expect("pub");
    let matches: Out<MatchesMeta> = Out::open(&node, &names.matches, &attrs, 1 << 16).expect("pub");
    let mut rng = fastrand::Rng::with_seed(21);
    let f = &db.manifest.features;
    let mut sent = 0;
    let start = std::time::Instant::now();
    while child.try_wait().expect("wait").is_none()
        && sent < 400
        && start.elapsed() < Duration::from_secs(4)
    {
        // Near-valid features: the database's layout, a payload that may or may not fit.
        let n = rng.u32(0..64);
        let mut fm = FeaturesMeta {
            n,
            dim: if rng.bool() {
                f.desc_dim as u32
            } else {
                rng.u32(..)
            },
            binary: rng.u32(0..2),
            global_dim: if rng.bool() {
                f.global_dim as u32
            } else {
                rng.u32(0..9000)
            },
            ..Default::default()
        };
        fm.header.sequence = 1_000_000 + sent as u64;
        fm.header.image_index = rng.u32(0..20);
        let mut cm = CandidatesMeta {
            header: fm.header,
            n_candidates: rng.u32(0..12),
            ..Default::default()
        };
        for c in cm.candidates.iter_mut() {
            *c = rng.u32(0..(db.len() as u32 + 5));
        }
        cm.n_evidence = rng.u32(0..(MAX_EVIDENCE as u32 + 3));
        for e in cm.evidence.iter_mut() {
            let x = match rng.u8(0..6) {
                0 => f64::NAN,
                _ => rng.f64() * 400.0 - 200.0,
            };
            *e = ViewCheck {
                view: rng.u32(0..(db.len() as u32 + 5)),
                inliers: rng.u32(0..200),
                centre: [x, x, 70.0],
            };
        }
        let len = fm.payload_len().unwrap_or(64).min(cap) + if rng.bool() { 0 } else { 4 };
        let mut payload: Vec<f32> = (0..len / 4)
            .map(|_| match rng.u8(0..10) {
                0 => f32::NAN,
                1 => f32::INFINITY,
                _ => rng.f32() * 300.0,
            })
            .collect();
        payload.truncate(len / 4);
        let bytes = bytemuck::cast_slice::<f32, u8>(&payload);
        feats.send(fm, bytes).expect("send");
        cands.send(cm, &[]).expect("send");
        let mut mm = MatchesMeta {
            n_candidates: rng.u32(0..10),
            ..Default::default()
        };
        mm.header.sequence = 2_000_000 + sent as u64;
        let mut rows = 0;
        for k in 0..MAX_CANDIDATES {
            mm.candidates[k] = rng.u32(0..(db.len() as u32 + 5));
            mm.counts[k] = rng.u32(0..30);
            rows += mm.counts[k] as usize;
        }
        let vals: Vec<f64> = (0..rows * 5 + rng.usize(0..2))
            .map(|_| {
                if rng.u8(0..50) == 0 {
                    f64::NAN
                } else {
                    rng.f64() * 200.0 - 100.0
                }
            })
            .collect();
        matches.send(mm, bytemuck::cast_slice(&vals)).expect("send");
        sent += 1;
        std::thread::sleep(Duration::from_millis(10));
    }
    drop((feats, cands, matches));
    drop(node);
    let o = child.wait_with_output().expect("wait");
    let log = format!(
        "{}\n{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
    assert!(o.status.success(), "{log}");
    assert!(!log.contains("died"), "a stage died: {log}");
    assert!(sent > 20, "only {sent} garbage messages were sent");
    let timings = std::fs::read_to_string(d.join("out/timings.csv")).expect("timings");
    let (mut real, mut garbage) = (0, 0);
    let mut late: Vec<u64> = Vec::new();
    for l in timings.lines().skip(1) {
        let v: Vec<&str> = l.split(',').collect();
        let seq: u64 = v[0].parse().expect("seq");
        let ok = v[5] == "1";
        if seq >= 1_000_000 {
            garbage += 1;
            assert!(!ok, "a garbage message became a fix: {l}");
        } else {
            real += 1;
            assert_eq!(v[1].parse::<u64>().expect("index"), seq - 1, "{l}");
            if seq >= 17 {
                late.push(seq);
            }
        }
    }
    eprintln!("{real} real frames and {garbage} garbage messages reached the sink");
    // Frames 17-20 are captured 8-10 s after the first pose, well after the garbage stopped.
    late.sort_unstable();
    assert_eq!(late, vec![17, 18, 19, 20], "late real frames\n{timings}");
    // The garbage went through the stages (as error frames) rather than being lost on the way.
    assert!(
        garbage > 20,
        "only {garbage} garbage messages reached the sink"
    );
}

/// A candidate's verdict survives the trip through a matches message unchanged (what pnp then
/// chooses from is what local-match solved).
#[test]
fn a_solved_candidate_round_trips_through_a_matches_message() {
    let dbh = Database::open(database()).expect("db");
    let cfg = LocalizerConfig::default();
    let mut matcher = CandidateMatcher::new(&dbh, &cfg).expect("matcher");
    // A view matched with itself: its stored features as the query.
    let view = dbh.retrievable()[0];
    let kps: Vec<[f32; 2]> = dbh.keypoints(view).iter().map(|k| [k.u, k.v]).collect();
    let all: Vec<usize> = (0..kps.len()).collect();
    let desc = dbh.descriptor_rows(view, &all);
    let c = matcher.match_view(&dbh, &kps, &desc, view).expect("match");
    let r = solve_candidate(&dbh, &cfg, &c, None).expect("solve");
    assert!(r.pose.is_some(), "the view solves against itself: {r:?}");
    let mut mm = MatchesMeta {
        n_candidates: 1,
        solved: 1,
        first: solved_of(&r),
        ..Default::default()
    };
    mm.candidates[0] = view as u32;
    // Debug text: NaN fields (no attitude prior) compare equal there.
    assert_eq!(
        format!("{:?}", parse_solved(&mm)),
        format!("{:?}", Some(r.clone()))
    );
    // Another first candidate, or no flag: not taken.
    mm.candidates[0] = view as u32 + 1;
    assert_eq!(parse_solved(&mm), None);
    mm.candidates[0] = view as u32;
    mm.solved = 0;
    assert_eq!(parse_solved(&mm), None);
}
