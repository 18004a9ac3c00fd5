//! The stage runtime without iceoryx2: a transform (pnp) driven with hand-made messages through
//! `runtime::handle`, as `run_transform` drives it: a view's own stored keypoints give back the
//! view's pose, and a malformed or failed frame becomes an error frame with both stamps.

use geoloc_core::db::Database;
use geoloc_ipc_types::{ErrorCode, MatchesMeta, PoseMsg, Stage};
use geoloc_services::runtime::{handle, Env};
use geoloc_services::stages::pnp::Pnp;
use geoloc_services::PipelineConfig;
use geoloc_tests::*;

fn env(dir: &std::path::Path) -> Env {
    small_db(dir);
    let cfg = pipeline_config(dir, "runtime_unit", "", "");
    let cfg = PipelineConfig::from_file(&cfg).expect("pipeline config");
    Env::open(cfg, Stage::Pnp, 0).expect("env")
}

/// A matches message of one candidate: view `v`'s stored keypoints as (u, v) -> (x, y, z).
/// The rows are f64, so the payload is 8-byte aligned as a shared-memory sample is.
fn matches_of_view(db: &Database, v: usize) -> (MatchesMeta, Vec<f64>) {
    let kps = db.keypoints(v);
    let mut m = MatchesMeta {
        n_candidates: 1,
        ..Default::default()
    };
    m.header.sequence = 7;
    m.candidates[0] = v as u32;
    m.counts[0] = kps.len() as u32;
    let mut rows: Vec<f64> = kps.iter().flat_map(|k| [k.u as f64, k.v as f64]).collect();
    rows.extend(
        kps.iter()
            .flat_map(|k| [k.x as f64, k.y as f64, k.z as f64]),
    );
    (m, rows)
}

#[test]
fn a_transform_runs_without_iceoryx2_and_malformed_frames_become_error_frames() {
    let tmp = tempfile::tempdir().expect("tmp");
    let env = env(tmp.path());
    let mut pnp = Pnp::new(&env);
    let v = 4;
    let (meta, rows) = matches_of_view(&env.db, v);
    let payload: &[u8] = bytemuck::cast_slice(&rows);
    let (msg, copied): (PoseMsg, _) = {
        let (emit, copied) = handle(&mut pnp, &env, &meta, payload).expect("handle");
        (emit.meta, copied)
    };
    assert_eq!(copied, Some(0), "an aligned payload is read in place");
    assert_eq!(msg.ok, 1, "the view's own points give a fix: {msg:?}");
    let truth = env.db.pose(v).position;
    let d: f64 = (0..3)
        .map(|k| (msg.enu[k] - truth[k]).powi(2))
        .sum::<f64>()
        .sqrt();
    assert!(d < 0.5, "{d} m from the view's pose");
    assert_eq!(
        msg.header.sequence, 7,
        "the output belongs to its input frame"
    );
    assert!(msg.header.stage_ns(Stage::Pnp).is_some(), "stamped");
    assert!(msg.sigma_h_m > 0.0 && msg.sigma_v_m > 0.0);

    // Counts that do not add up to the payload: an error frame, never a crash.
    let mut bad = meta;
    bad.counts[0] += 1;
    let (msg, copied) = {
        let (emit, copied) = handle(&mut pnp, &env, &bad, payload).expect("handle");
        (emit.meta, copied)
    };
    assert_eq!(copied, None);
    assert_eq!(msg.ok, 0);
    assert_eq!(msg.header.error, ErrorCode::Internal as u32);
    assert!(msg.header.stage_ns(Stage::Pnp).is_some());

    // A frame an earlier stage failed keeps its error code and is not solved.
    let mut failed = meta;
    failed.header.error = ErrorCode::Unreadable as u32;
    let msg = handle(&mut pnp, &env, &failed, payload)
        .expect("handle")
        .0
        .meta;
    assert_eq!(msg.header.error, ErrorCode::Unreadable as u32);
    assert_eq!(msg.ok, 0);
}
