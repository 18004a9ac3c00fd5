//! Compiles PX4's EKF2 (PX4-ECL at its last standalone commit, with the matrix library it pins)
//! from the source archives in `../shared/autopilot` (or `GEOLOC_AUTOPILOT_SRC`), with the C ABI
//! shim `shim.cpp`, as the README there describes: every `.cpp` of `EKF/`, `geo/` and
//! `geo_lookup/`, `-std=c++14 -DECL_STANDALONE`. Without the archives the crate still builds
//! (cfg `ekf2_missing`) and [`Ekf::new`] says where it looked: the tests that need it then fail
//! with that message (the project's precondition rule).

use std::path::{Path, PathBuf};

const ECL: &str = "px4-ecl-b3fed06.tar.gz";
const MATRIX: &str = "px4-matrix-f981cea.tar.gz";

fn unpack(archive: &Path, into: &Path) -> std::io::Result<()> {
    let f = std::fs::File::open(archive)?;
    tar::Archive::new(flate2::read::GzDecoder::new(f)).unpack(into)
}

fn main() {
    println!("cargo::rustc-check-cfg=cfg(ekf2_missing)");
    println!("cargo::rerun-if-changed=shim.cpp");
    println!("cargo::rerun-if-env-changed=GEOLOC_AUTOPILOT_SRC");
    let manifest = PathBuf::from(std::env::var("CARGO_MANIFEST_DIR").expect("cargo sets it"));
    let src = std::env::var_os("GEOLOC_AUTOPILOT_SRC")
        .map(PathBuf::from)
        .unwrap_or_else(|| manifest.join("../../../shared/autopilot"));
    let (ecl, matrix) = (src.join(ECL), src.join(MATRIX));
    println!("cargo::rerun-if-changed={}", ecl.display());
    println!("cargo::rerun-if-changed={}", matrix.display());
    println!("cargo::rustc-env=GEOLOC_EKF2_SRC={}", src.display());
    if !(ecl.is_file() && matrix.is_file()) {
        println!("cargo::rustc-cfg=ekf2_missing");
        println!(
            "cargo::warning=PX4 EKF2 sources not found in {} ({ECL}, {MATRIX}): geoloc-ekf2 builds without the estimator",
            src.display()
        );
        return;
    }
    let out = PathBuf::from(std::env::var("OUT_DIR").expect("cargo sets it")).join("src");
    let _ = std::fs::remove_dir_all(&out);
    std::fs::create_dir_all(&out).expect("OUT_DIR");
    unpack(&ecl, &out).expect("unpack the ECL archive");
    unpack(&matrix, &out).expect("unpack the matrix archive");
    let root = out.join("px4-ecl");
    let mut files: Vec<PathBuf> = Vec::new();
    for dir in ["EKF", "geo", "geo_lookup"] {
        let mut v: Vec<PathBuf> = std::fs::read_dir(root.join(dir))
            .expect("ECL folder")
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.extension().is_some_and(|x| x == "cpp"))
            .collect();
        v.sort();
        files.extend(v);
    }
    cc::Build::new()
        .cpp(true)
        .std("c++14")
        .define("ECL_STANDALONE", None)
        .include(&root)
        .include(root.join("EKF"))
        .include(out.join("px4-matrix"))
        .files(&files)
        .file(manifest.join("shim.cpp"))
        .opt_level(2)
        .warnings(false)
        .flag_if_supported("-w")
        .compile("px4ecl");
}
