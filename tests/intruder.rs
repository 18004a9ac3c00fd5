//! `geoloc-intruder`: what another local user would try against a running pipeline (used by
//! `tests/security.rs`, run under another uid): read and write the pipeline's shared-memory and
//! iceoryx2 files, create a node of the instance, subscribe to its frames, publish a fake pose.
//! Prints one JSON object; every attempt records "ok" or the error it met.
//!
//! `geoloc-intruder --instance I --db-id ID --image WxH --descriptors D --build B [--no-publish] FILE...`

use std::collections::BTreeMap;

fn arg(args: &[String], name: &str) -> String {
    args.iter()
        .position(|a| a == name)
        .and_then(|i| args.get(i + 1))
        .cloned()
        .unwrap_or_default()
}

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let instance = arg(&args, "--instance");
    let attrs = geoloc_services::ipc::Attrs {
        db_id: arg(&args, "--db-id"),
        image: arg(&args, "--image"),
        descriptors: arg(&args, "--descriptors"),
        build: arg(&args, "--build"),
    };
    let publish = !args.iter().any(|a| a == "--no-publish");
    let values = [
        "--instance",
        "--db-id",
        "--image",
        "--descriptors",
        "--build",
    ];
    let files: Vec<&String> = args
        .iter()
        .enumerate()
        .filter(|(i, a)| {
            !a.starts_with("--") && (*i == 0 || !values.contains(&args[i - 1].as_str()))
        })
        .map(|(_, a)| a)
        .collect();
    let mut read = BTreeMap::new();
    let mut write = BTreeMap::new();
    let res = |r: std::io::Result<()>| match r {
        Ok(()) => "ok".to_string(),
        Err(e) => e.to_string(),
    };
    for f in files {
        read.insert(
            f.clone(),
            res(std::fs::read(f).map(|_| ()).or_else(|e| {
                if e.raw_os_error() == Some(libc_eisdir()) {
                    std::fs::read_dir(f).map(|_| ())
                } else {
                    Err(e)
                }
            })),
        );
        write.insert(
            f.clone(),
            res(std::fs::OpenOptions::new().write(true).open(f).map(|_| ())),
        );
    }
    let mut out = serde_json::json!({
        "uid": nix::unistd::getuid().as_raw(),
        "read": read,
        "write": write,
    });
    match geoloc_services::ipc::node(&instance, "intruder") {
        Err(e) => out["node"] = e.to_string().into(),
        Ok(node) => {
            out["node"] = "ok".into();
            let names = geoloc_ipc_types::ServiceNames::new(&instance);
            out["subscribe_frames"] =
                match geoloc_services::ipc::In::<geoloc_ipc_types::FrameMeta>::open(
                    &node,
                    &names.frames,
                    &attrs,
                ) {
                    Ok(_) => "ok".into(),
                    Err(e) => e.to_string().into(),
                };
            if publish {
                out["publish_pose"] =
                    match geoloc_services::ipc::PoseOut::open(&node, &names.poses, &attrs) {
                        Err(e) => e.to_string().into(),
                        Ok(p) => {
                            let mut m = geoloc_ipc_types::PoseMsg {
                                ok: 1,
                                ..Default::default()
                            };
                            m.header.sequence = 999_999;
                            match p.send(m) {
                                Ok(()) => "ok".into(),
                                Err(e) => e.to_string().into(),
                            }
                        }
                    };
            }
        }
    }
    println!("{out}");
}

/// EISDIR: reading a folder as a file.
fn libc_eisdir() -> i32 {
    nix::errno::Errno::EISDIR as i32
}
