//! Real ONNX models from `../shared/models` through ONNX Runtime: extraction, the model contract, and
//! a small XFeat + EfficientNet database.

use geoloc_core::camera::{Camera, Pose};
use geoloc_core::extractors::local_extractor;
use geoloc_core::features::{
    FeatureConfig, GlobalKind, ImageDescriptor, LocalExtractor, LocalKind,
};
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

/// XFeat cut at its dense maps with its detection in Rust gives the whole model's features: on real
/// photos (prepared at 640 x 480 and, resized for the network, at 800 x 600) and on a render, every
/// keypoint kept, in order but for exact near-ties, with its score and descriptor.
#[test]
fn xfeat_cut_at_its_dense_maps_gives_the_whole_models_features() {
    let Some(shared) = require_shared() else {
        return;
    };
    let model = shared.join("models/xfeat_k2048.onnx");
    let exec = Default::default();
    let mut cut = OnnxExtractor::new(&model, LocalKind::Xfeat, 2048, 1, &exec).expect("cut");
    assert!(cut.is_derived(), "the shipped XFeat model is derived");
    let mut whole = OnnxExtractor::whole(&model, LocalKind::Xfeat, 2048, 1, &exec).expect("whole");
    assert!(!whole.is_derived());
    let photos = shared.join("data/caliterra/queries/images");
    let mut images = Vec::new();
    for name in ["IMG_9356.jpg", "IMG_9366.jpg"] {
        let img = RgbImage::read(&photos.join(name)).expect("photo");
        images.push(img.resized(640, 480).expect("resize"));
        images.push(img.resized(800, 600).expect("resize"));
    }
    images.push(view());
    for (i, img) in images.iter().enumerate() {
        // Half the frame masked out: the kept keypoints are the same after the mask too.
        let mask: Vec<bool> = (0..img.width * img.height)
            .map(|p| p % img.width < img.width / 2)
            .collect();
        for m in [None, Some(mask.as_slice())] {
            let a = whole.extract(img.view(), m).expect("whole");
            let b = cut.extract(img.view(), m).expect("cut");
            let what = format!(
                "image {i} ({}x{}), mask {}",
                img.width,
                img.height,
                m.is_some()
            );
            assert!(a.keypoints.len() > 200, "{what}: {}", a.keypoints.len());
            assert_eq!(a.keypoints.len(), b.keypoints.len(), "{what}");
            let (mut ra, mut rb) = (Vec::new(), Vec::new());
            let mut swapped = 0;
            for (j, (ka, sa)) in a.keypoints.iter().zip(&a.scores).enumerate() {
                // Row order may differ between equal scores (1e-6 apart at most).
                let k = if b.keypoints[j] == *ka {
                    j
                } else {
                    swapped += 1;
                    let k = b.keypoints.iter().position(|kb| kb == ka);
                    let k = k.unwrap_or_else(|| panic!("{what}: keypoint {ka:?} missing"));
                    assert!((b.scores[k] - sa).abs() < 1e-6, "{what}: {ka:?} not a tie");
                    k
                };
                assert!((b.scores[k] - sa).abs() < 1e-6, "{what}: score of {ka:?}");
                a.descriptors.row_f32(j, &mut ra);
                b.descriptors.row_f32(k, &mut rb);
                let worst = ra
                    .iter()
                    .zip(&rb)
                    .map(|(x, y)| (x - y).abs())
                    .fold(0f32, f32::max);
                assert!(worst < 1e-5, "{what}: descriptor of {ka:?} off by {worst}");
            }
            assert!(swapped <= 4, "{what}: {swapped} rows out of order");
        }
    }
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
