//! Real ONNX models from `../shared/models` through ONNX Runtime: extraction, the model contract, and
//! a small XFeat + EfficientNet database.

use geoloc_core::camera::{Camera, Pose};
use geoloc_core::extractors::local_extractor;
use geoloc_core::features::{FeatureConfig, GlobalKind, ImageDescriptor, LocalKind};
use geoloc_core::image::RgbImage;
use geoloc_core::onnx::{EffnetDescriptor, OnnxExtractor};
use geoloc_core::render::{render, RenderOptions};
use geoloc_core::synth::{generate, SynthParams};
use geoloc_tests::*;

fn view() -> RgbImage {
    let map = generate(&SynthParams {
        size_m: 300.0,
        ..SynthParams::default()
    });
    let cam = Camera::from_hfov(320, 240, 80.0).expect("camera");
    let pose = Pose {
        position: [0.0, 0.0, 80.0],
        heading_deg: 30.0,
        tilt_deg: 55.0,
        roll_deg: 0.0,
    };
    let r = render(&map, &cam, &pose, &RenderOptions::default());
    RgbImage::new(r.width, r.height, r.rgb).expect("image")
}

#[test]
fn onnx_extractors_and_contract() {
    let Some(shared) = require_shared() else {
        return;
    };
    let models = shared.join("models");
    let img = view();
    for (kind, file, dim) in [
        (LocalKind::Xfeat, "xfeat_k2048.onnx", 64),
        (LocalKind::Aliked, "aliked_n16_k2048.onnx", 128),
    ] {
        let fc = FeatureConfig {
            local: kind,
            global: GlobalKind::Vlad,
            max_keypoints: 300,
            vlad_clusters: 8,
            local_model: Some(models.join(file)),
            global_model: None,
            threads: 2,
            execution: Default::default(),
        };
        let mut e = local_extractor(&fc).expect("load model");
        let f = e.extract(img.view(), None).expect("extract");
        assert_eq!(f.keypoints.len(), 300, "{kind:?}");
        assert_eq!(f.descriptors.float_dim(), dim);
        if kind == LocalKind::Xfeat {
            assert!(f.scores.windows(2).all(|w| w[0] >= w[1]), "strongest first");
        }
        for k in &f.keypoints {
            assert!(
                k[0] >= -0.5 && k[0] <= 319.5 && k[1] >= -0.5 && k[1] <= 239.5,
                "{k:?}"
            );
        }
        // A 320x240 image is resized to 320x256 for the network; keypoints still land on this image.
        let f2 = e
            .extract(img.resized(320, 256).expect("resize").view(), None)
            .expect("extract");
        assert_eq!(f2.descriptors.float_dim(), dim);
    }
    let mut g = EffnetDescriptor::new(
        &models.join("effnet_lite0_gem.onnx"),
        2,
        &Default::default(),
    )
    .expect("effnet");
    let d = g.describe(img.view()).expect("describe");
    assert_eq!(d.len(), 1280);
    assert!((d.iter().map(|x| x * x).sum::<f32>() - 1.0).abs() < 1e-4);
    // A model that does not fit the contract is refused with a message naming what is missing.
    let e = OnnxExtractor::new(
        &models.join("effnet_lite0_gem.onnx"),
        LocalKind::Xfeat,
        100,
        1,
        &Default::default(),
    )
    .err()
    .expect("refused");
    assert!(e.to_string().contains("keypoints"), "{e}");
    let e = EffnetDescriptor::new(
        &models.join("xfeat_lighterglue.onnx"),
        1,
        &Default::default(),
    )
    .err()
    .expect("refused");
    assert!(e.to_string().contains("image"), "{e}");
    let bad = tempfile::NamedTempFile::new().expect("tmp");
    std::fs::write(bad.path(), b"not an onnx model").expect("write");
    let e = EffnetDescriptor::new(bad.path(), 1, &Default::default())
        .err()
        .expect("refused");
    assert!(e.to_string().contains("cannot load"), "{e}");
}

#[test]
fn xfeat_effnet_database_stays_small() {
    let Some(shared) = require_shared() else {
        return;
    };
    let tmp = tempfile::tempdir().expect("tmp");
    let extra = format!(
        "global = \"effnet\"\nmodels_dir = \"{}\"",
        shared.join("models").display()
    );
    let cfg = write_config(tmp.path(), &small_synthetic_config("xfeat", &extra));
    let out = tmp.path().join("db");
    let o = geoloc(&[
        "build-db",
        "--config",
        cfg.to_str().expect("utf8"),
        "--out",
        out.to_str().expect("utf8"),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let o = geoloc(&["db-info", out.to_str().expect("utf8"), "--json"]);
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).expect("json");
    assert_eq!(v["views"], 36);
    assert_eq!(v["global_dim"], 1280);
    assert_eq!(v["desc_encoding"], "f16");
    let bpv = v["bytes_per_view"].as_f64().expect("number");
    assert!(bpv < 100e3, "bytes per view {bpv}");
    assert!(v["keypoints_per_view"].as_f64().expect("number") > 200.0);
    assert_eq!(v["models"].as_object().expect("models").len(), 2);
}
