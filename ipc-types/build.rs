//! Build script of geoloc-ipc-types: computes the build id that every pipeline service carries
//! as an attribute (`geoloc.build`), so that stages of two different builds never connect. It is
//! a SHA-256 over the package version and the sources of the crates that define what crosses a
//! process boundary and how it is read (ipc-types, services, core); `GEOLOC_BUILD_ID` at build
//! time overrides it (e.g. a release tag).

use sha2::{Digest, Sha256};
use std::path::{Path, PathBuf};

fn sources(dir: &Path, out: &mut Vec<PathBuf>) {
    let Ok(rd) = std::fs::read_dir(dir) else {
        return;
    };
    for e in rd.flatten() {
        let p = e.path();
        if p.is_dir() {
            sources(&p, out);
        } else if p.extension().is_some_and(|x| x == "rs") {
            out.push(p);
        }
    }
}

fn main() {
    println!("cargo:rerun-if-env-changed=GEOLOC_BUILD_ID");
    let id = match std::env::var("GEOLOC_BUILD_ID") {
        Ok(v) if !v.is_empty() => v,
        _ => {
            let here = PathBuf::from(std::env::var("CARGO_MANIFEST_DIR").unwrap_or_default());
            let mut files = Vec::new();
            for c in ["ipc-types", "services", "core"] {
                let d = here.join("..").join(c).join("src");
                println!("cargo:rerun-if-changed={}", d.display());
                sources(&d, &mut files);
            }
            files.sort();
            let mut h = Sha256::new();
            h.update(std::env::var("CARGO_PKG_VERSION").unwrap_or_default());
            for f in &files {
                h.update(
                    f.strip_prefix(&here)
                        .unwrap_or(f)
                        .to_string_lossy()
                        .as_bytes(),
                );
                h.update(std::fs::read(f).unwrap_or_default());
            }
            let d = h.finalize();
            let hex: String = d.iter().take(8).map(|b| format!("{b:02x}")).collect();
            format!(
                "{}-{hex}",
                std::env::var("CARGO_PKG_VERSION").unwrap_or_default()
            )
        }
    };
    println!("cargo:rustc-env=GEOLOC_BUILD_ID={id}");
}
