//! ONNX Runtime backends (XFeat and ALIKED local features, EfficientNet-GeM global descriptor) and the
//! loading of the ONNX Runtime shared library.
//!
//! The library is found, in order, at `ORT_DYLIB_PATH`, at the path given by configuration
//! ([`set_runtime_path`]), or in the project-local virtualenv `.venv` that `scripts/setup.sh` creates
//! (searched upwards from the working directory and from the executable). Models are checked against
//! the contract in `models/MANIFEST.md` when they load; a model that does not fit is refused.

use std::path::{Path, PathBuf};
use std::sync::{Mutex, OnceLock};

use ort::session::builder::GraphOptimizationLevel;
use ort::session::Session;
use ort::value::TensorRef;

pub use crate::execution::{Execution, Provider};
use crate::features::{
    l2_normalize, Descriptors, ImageDescriptor, LocalExtractor, LocalFeatures, LocalKind,
};
use crate::image::RgbView;
use crate::Error;

static CONFIGURED: Mutex<Option<PathBuf>> = Mutex::new(None);
static INIT: OnceLock<Result<(PathBuf, ort::environment::Environment), Error>> = OnceLock::new();

/// Sets the ONNX Runtime library path from configuration (used when `ORT_DYLIB_PATH` is not set).
pub fn set_runtime_path(path: PathBuf) {
    if let Ok(mut g) = CONFIGURED.lock() {
        *g = Some(path);
    }
}

fn find_in_venv(start: &Path) -> Option<PathBuf> {
    for dir in start.ancestors() {
        let lib = dir.join(".venv").join("lib");
        let Ok(rd) = std::fs::read_dir(&lib) else {
            continue;
        };
        for py in rd.flatten() {
            let capi = py.path().join("site-packages/onnxruntime/capi");
            let Ok(files) = std::fs::read_dir(&capi) else {
                continue;
            };
            let mut libs: Vec<PathBuf> = files
                .flatten()
                .map(|f| f.path())
                .filter(|p| {
                    p.file_name()
                        .is_some_and(|n| n.to_string_lossy().starts_with("libonnxruntime.so"))
                })
                .collect();
            libs.sort();
            if let Some(l) = libs.pop() {
                return Some(l);
            }
        }
    }
    None
}

/// Locates the ONNX Runtime shared library without loading it.
pub fn locate_runtime() -> Result<PathBuf, Error> {
    if let Some(p) = std::env::var_os("ORT_DYLIB_PATH") {
        let p = PathBuf::from(p);
        return if p.exists() {
            Ok(p)
        } else {
            Err(Error::Backend(format!(
                "ORT_DYLIB_PATH points to {}, which does not exist",
                p.display()
            )))
        };
    }
    if let Some(p) = CONFIGURED.lock().ok().and_then(|g| g.clone()) {
        return if p.exists() {
            Ok(p)
        } else {
            Err(Error::Backend(format!(
                "the configured onnxruntime library {} does not exist",
                p.display()
            )))
        };
    }
    let mut starts = vec![];
    if let Ok(cwd) = std::env::current_dir() {
        starts.push(cwd);
    }
    if let Some(exe_dir) = std::env::current_exe()
        .ok()
        .and_then(|e| e.parent().map(Path::to_path_buf))
    {
        starts.push(exe_dir);
    }
    starts.push(PathBuf::from(env!("CARGO_MANIFEST_DIR")));
    for s in starts {
        if let Some(p) = find_in_venv(&s) {
            return Ok(p);
        }
    }
    Err(Error::Backend(
        "the ONNX Runtime library (libonnxruntime.so) was not found: run scripts/setup.sh (it installs \
         onnxruntime into .venv), or set ORT_DYLIB_PATH to the library"
            .into(),
    ))
}

/// Loads ONNX Runtime once per process; returns the library path and the environment.
pub fn ensure_runtime() -> Result<(PathBuf, &'static ort::environment::Environment), Error> {
    let r = INIT.get_or_init(|| {
        let path = locate_runtime()?;
        let builder = ort::init_from(&path)
            .map_err(|e| Error::Backend(format!("cannot load {}: {e}", path.display())))?;
        let env = builder
            .with_name("geoloc")
            .build()
            .map_err(|e| Error::Backend(format!("ONNX Runtime environment: {e}")))?;
        Ok((path, env))
    });
    match r {
        Ok((p, env)) => Ok((p.clone(), env)),
        // The first failure, told again to every later caller (an `Error` is not `Clone`).
        Err(e) => Err(Error::Backend(e.to_string())),
    }
}

pub(crate) fn model_err(path: &Path, msg: impl std::fmt::Display) -> Error {
    Error::Model {
        path: path.to_path_buf(),
        msg: msg.to_string(),
    }
}

/// Opens a session and checks its input and output names.
pub(crate) fn open_session(
    path: &Path,
    threads: usize,
    exec: &Execution,
    inputs: &[&str],
    outputs: &[&str],
) -> Result<Session, Error> {
    open_session_of(path, None, threads, exec, inputs, outputs)
}

/// [`open_session`] of the model `path`, or of `model` (bytes derived from it) when given.
fn open_session_of(
    path: &Path,
    model: Option<&[u8]>,
    threads: usize,
    exec: &Execution,
    inputs: &[&str],
    outputs: &[&str],
) -> Result<Session, Error> {
    if !path.exists() {
        return Err(model_err(path, "file does not exist"));
    }
    let (_, env) = ensure_runtime()?;
    let dev = exec.gpu as i32;
    let eps: Vec<ort::ep::ExecutionProviderDispatch> = match exec.provider {
        Provider::Cuda => vec![ort::ep::CUDA::default()
            .with_device_id(dev)
            .build()
            .error_on_failure()],
        Provider::Tensorrt => {
            let mut trt = ort::ep::TensorRT::default()
                .with_device_id(dev)
                .with_engine_cache(true)
                .with_timing_cache(true)
                .with_fp16(exec.trt_fp16);
            if let Some(c) = &exec.trt_cache {
                trt = trt
                    .with_engine_cache_path(c.display())
                    .with_timing_cache_path(c.display());
            }
            vec![
                trt.build().error_on_failure(),
                ort::ep::CUDA::default()
                    .with_device_id(dev)
                    .build()
                    .error_on_failure(),
            ]
        }
        Provider::Cpu => Vec::new(),
    };
    let ep_name = exec.provider;
    let session = Session::builder(env)
        .and_then(|b| Ok(b.with_optimization_level(GraphOptimizationLevel::Level3)?))
        .and_then(|b| Ok(b.with_intra_threads(threads.max(1))?))
        .and_then(|b| {
            if eps.is_empty() {
                Ok(b)
            } else {
                b.with_execution_providers(eps).map_err(|e| {
                    ort::Error::new(format!(
                        "execution provider {ep_name} did not load (no fallback to CPU): {e}"
                    ))
                })
            }
        })
        .and_then(|mut b| match model {
            Some(bytes) => b.commit_from_memory(bytes),
            None => b.commit_from_file(path),
        })
        .map_err(|e| model_err(path, format!("ONNX Runtime cannot load it: {e}")))?;
    let have_in: Vec<String> = session
        .inputs()
        .iter()
        .map(|i| i.name().to_string())
        .collect();
    let have_out: Vec<String> = session
        .outputs()
        .iter()
        .map(|o| o.name().to_string())
        .collect();
    for want in inputs {
        if !have_in.iter().any(|h| h == want) {
            return Err(model_err(
                path,
                format!("expected an input '{want}', the model has {have_in:?}"),
            ));
        }
    }
    if have_in.len() != inputs.len() {
        return Err(model_err(
            path,
            format!("expected inputs {inputs:?}, the model has {have_in:?}"),
        ));
    }
    for want in outputs {
        if !have_out.iter().any(|h| h == want) {
            return Err(model_err(
                path,
                format!("expected an output '{want}', the model has {have_out:?}"),
            ));
        }
    }
    Ok(session)
}

/// NCHW float tensor data in [0, 1] of an RGB image.
fn nchw(img: RgbView<'_>) -> Vec<f32> {
    let plane = img.width * img.height;
    let mut out = vec![0f32; plane * 3];
    for (i, px) in img.data.chunks_exact(3).enumerate() {
        for c in 0..3 {
            out[c * plane + i] = px[c] as f32 / 255.0;
        }
    }
    out
}

/// One [0, 1] plane of an RGB image's channel mean, as XFeat's first op (ReduceMean over the
/// channels) computes it from the planes of [`nchw`]: XFeat reads a gray image the same.
fn gray_plane(img: RgbView<'_>) -> Vec<f32> {
    img.data
        .chunks_exact(3)
        .map(|px| (px[0] as f32 / 255.0 + px[1] as f32 / 255.0 + px[2] as f32 / 255.0) / 3.0)
        .collect()
}

/// XFeat or ALIKED through ONNX Runtime.
pub struct OnnxExtractor {
    session: Session,
    kind: LocalKind,
    path: PathBuf,
    max_keypoints: usize,
    /// XFeat cut at its dense maps, its detection done in Rust ([`crate::xfeat`]); `None`: the
    /// model runs whole.
    dense: Option<Dense>,
}

/// The outputs of a derived XFeat model and the detection that follows them.
struct Dense {
    heatmap: String,
    reliability: String,
    descriptors: String,
    detection: crate::xfeat::Detection,
}

impl OnnxExtractor {
    /// Loads and checks the model. An XFeat model of the exported shape runs cut at its dense
    /// maps, with its detection in Rust ([`crate::xfeat`]: the same keypoints, scores and
    /// descriptors, a third less time); any other runs whole.
    pub fn new(
        path: &Path,
        kind: LocalKind,
        max_keypoints: usize,
        threads: usize,
        exec: &Execution,
    ) -> Result<Self, Error> {
        Self::open(path, kind, max_keypoints, threads, exec, true)
    }

    /// [`Self::new`], the model always run whole (the reference the derived model is checked
    /// against).
    pub fn whole(
        path: &Path,
        kind: LocalKind,
        max_keypoints: usize,
        threads: usize,
        exec: &Execution,
    ) -> Result<Self, Error> {
        Self::open(path, kind, max_keypoints, threads, exec, false)
    }

    fn open(
        path: &Path,
        kind: LocalKind,
        max_keypoints: usize,
        threads: usize,
        exec: &Execution,
        derive: bool,
    ) -> Result<Self, Error> {
        if !matches!(kind, LocalKind::Xfeat | LocalKind::Aliked) {
            return Err(Error::Backend(format!("{kind:?} is not an ONNX extractor")));
        }
        let whole = || -> Result<Self, Error> {
            let session = open_session(
                path,
                threads,
                exec,
                &["image"],
                &["keypoints", "scores", "descriptors"],
            )?;
            Ok(Self {
                session,
                kind,
                path: path.to_path_buf(),
                max_keypoints,
                dense: None,
            })
        };
        if !(derive && kind == LocalKind::Xfeat && path.exists()) {
            return whole();
        }
        let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
        let d = match crate::xfeat::derive(&bytes) {
            Ok(d) => d,
            Err(why) => {
                tracing::info!(
                    "{}: runs whole (its detection is not the exported XFeat's: {why})",
                    path.display()
                );
                return whole();
            }
        };
        // `derive` found the contract's three outputs in the graph; the cut session checks the
        // input, and each extraction the maps' shapes (no second session, nor a second TensorRT
        // engine, for the whole model).
        let session = open_session_of(
            path,
            Some(&d.model),
            threads,
            exec,
            &["image"],
            &[&d.heatmap, &d.reliability, &d.descriptors],
        )?;
        tracing::debug!(
            "{}: cut at its dense maps, detection in Rust ({:?})",
            path.display(),
            d.detection
        );
        Ok(Self {
            session,
            kind,
            path: path.to_path_buf(),
            max_keypoints,
            dense: Some(Dense {
                heatmap: d.heatmap,
                reliability: d.reliability,
                descriptors: d.descriptors,
                detection: d.detection,
            }),
        })
    }

    /// Whether the model runs cut at its dense maps (XFeat's detection in Rust).
    pub fn is_derived(&self) -> bool {
        self.dense.is_some()
    }
}

/// A keypoint `(x, y)` of the extractor's input, in the pixels of an image it was resized from by
/// `(sx, sy)`, if `mask` keeps it.
fn kept_keypoint(
    (x, y): (f32, f32),
    (sx, sy): (f32, f32),
    img: RgbView<'_>,
    mask: Option<&[bool]>,
) -> Option<[f32; 2]> {
    let x = (x + 0.5) / sx - 0.5;
    let y = (y + 0.5) / sy - 0.5;
    if let Some(m) = mask {
        let (xi, yi) = (x.round() as isize, y.round() as isize);
        if xi < 0 || yi < 0 || xi as usize >= img.width || yi as usize >= img.height {
            return None;
        }
        if !m[yi as usize * img.width + xi as usize] {
            return None;
        }
    }
    Some([x, y])
}

impl LocalExtractor for OnnxExtractor {
    fn extract(&mut self, img: RgbView<'_>, mask: Option<&[bool]>) -> Result<LocalFeatures, Error> {
        // Both extractors need H and W multiples of 32.
        let w32 = ((img.width as f64 / 32.0).round() as usize).max(1) * 32;
        let h32 = ((img.height as f64 / 32.0).round() as usize).max(1) * 32;
        let scale = (
            w32 as f32 / img.width as f32,
            h32 as f32 / img.height as f32,
        );
        // Read in place when the size already fits (no copy of the frame).
        let resized;
        let src = if (w32, h32) == (img.width, img.height) {
            img
        } else {
            resized = img.resized(w32, h32)?;
            resized.view()
        };
        // The cut XFeat takes the channel mean its whole model would compute first.
        let (data, channels) = if self.dense.is_some() {
            (gray_plane(src), 1)
        } else {
            (nchw(src), 3)
        };
        let input = TensorRef::from_array_view(([1usize, channels, h32, w32], data.as_slice()))
            .map_err(|e| model_err(&self.path, e))?;
        let outputs = self
            .session
            .run(ort::inputs!["image" => input])
            .map_err(|e| model_err(&self.path, e))?;
        let tensor = |name: &str| {
            outputs[name]
                .try_extract_tensor::<f32>()
                .map_err(|e| model_err(&self.path, e))
        };
        let expect_dim = self.kind.encoding().1;
        let (mut keypoints, mut scores, mut desc) = (Vec::new(), Vec::new(), Vec::new());
        if let Some(dense) = &self.dense {
            let (hs, heat) = tensor(&dense.heatmap)?;
            let (rs, rel) = tensor(&dense.reliability)?;
            let (ds, dmap) = tensor(&dense.descriptors)?;
            let (h8, w8) = (h32 / 8, w32 / 8);
            let fits = hs[..] == [1, 1, h32 as i64, w32 as i64]
                && rs[..] == [1, 1, h8 as i64, w8 as i64]
                && ds[..] == [1, expect_dim as i64, h8 as i64, w8 as i64];
            if !fits {
                return Err(model_err(
                    &self.path,
                    format!("the cut model's maps do not fit: heatmap {hs:?}, reliability {rs:?}, descriptors {ds:?} for a {w32}x{h32} image"),
                ));
            }
            let peaks = dense.detection.peaks(
                crate::xfeat::Map {
                    data: heat,
                    w: w32,
                    h: h32,
                },
                crate::xfeat::Map {
                    data: rel,
                    w: w8,
                    h: h8,
                },
            );
            for p in peaks {
                let Some(k) = kept_keypoint((p.x as f32, p.y as f32), scale, img, mask) else {
                    continue;
                };
                keypoints.push(k);
                scores.push(p.score);
                crate::xfeat::descriptor(dmap, expect_dim, (w8, h8), (w32, h32), p, &mut desc);
                if keypoints.len() >= self.max_keypoints {
                    break;
                }
            }
            return Ok(LocalFeatures {
                keypoints,
                scores,
                descriptors: Descriptors::Float {
                    dim: expect_dim,
                    data: desc.into(),
                },
            });
        }
        let (ks, kp) = tensor("keypoints")?;
        let (_, sc) = tensor("scores")?;
        let (ds, de) = tensor("descriptors")?;
        let n = sc.len();
        let dim = *ds.last().unwrap_or(&0) as usize;
        if ks.len() != 2 || kp.len() != 2 * n || dim != expect_dim || de.len() != n * dim {
            return Err(model_err(
                &self.path,
                format!("outputs do not fit the contract: keypoints {ks:?}, {n} scores, descriptors {ds:?} (want dim {expect_dim})"),
            ));
        }
        for i in 0..n {
            if sc[i] <= 0.0 {
                continue; // XFeat padding rows
            }
            let Some(k) = kept_keypoint((kp[2 * i], kp[2 * i + 1]), scale, img, mask) else {
                continue;
            };
            keypoints.push(k);
            scores.push(sc[i]);
            desc.extend_from_slice(&de[i * dim..(i + 1) * dim]);
            if keypoints.len() >= self.max_keypoints {
                break;
            }
        }
        Ok(LocalFeatures {
            keypoints,
            scores,
            descriptors: Descriptors::Float {
                dim,
                data: desc.into(),
            },
        })
    }
}

/// EfficientNet-Lite0 + GeM global descriptor (1280-d).
pub struct EffnetDescriptor {
    session: Session,
    path: PathBuf,
}

impl EffnetDescriptor {
    /// Loads and checks the model.
    pub fn new(path: &Path, threads: usize, exec: &Execution) -> Result<Self, Error> {
        let session = open_session(path, threads, exec, &["image"], &["descriptor"])?;
        Ok(Self {
            session,
            path: path.to_path_buf(),
        })
    }
}

impl ImageDescriptor for EffnetDescriptor {
    fn describe(&mut self, img: RgbView<'_>) -> Result<Vec<f32>, Error> {
        let data = nchw(img);
        let input =
            TensorRef::from_array_view(([1usize, 3, img.height, img.width], data.as_slice()))
                .map_err(|e| model_err(&self.path, e))?;
        let outputs = self
            .session
            .run(ort::inputs!["image" => input])
            .map_err(|e| model_err(&self.path, e))?;
        let (_, d) = outputs["descriptor"]
            .try_extract_tensor::<f32>()
            .map_err(|e| model_err(&self.path, e))?;
        if d.is_empty() {
            return Err(model_err(&self.path, "empty descriptor"));
        }
        let mut v = d.to_vec();
        l2_normalize(&mut v);
        Ok(v)
    }
}

/// SHA-256 of a file, hex.
pub fn file_sha256(path: &Path) -> Result<String, Error> {
    use sha2::{Digest, Sha256};
    use std::io::Read;
    let mut f = std::fs::File::open(path).map_err(|e| Error::io(path, e))?;
    let mut h = Sha256::new();
    let mut buf = vec![0u8; 1 << 20];
    loop {
        let n = f.read(&mut buf).map_err(|e| Error::io(path, e))?;
        if n == 0 {
            break;
        }
        h.update(&buf[..n]);
    }
    Ok(hex(&h.finalize()))
}

/// Lower-case hex of bytes.
pub fn hex(b: &[u8]) -> String {
    b.iter().map(|x| format!("{x:02x}")).collect()
}
