//! The Kubernetes manifests of the sharded build (deploy/k8s): checked without a cluster by
//! deploy/k8s/validate.py against the Kubernetes API models (broken copies must fail), and their
//! commands run on this machine by deploy/k8s/run_local.py to the bytes of one build.

use std::path::{Path, PathBuf};
use std::process::Command;

use geoloc_core::db::Database;
use geoloc_tests::*;

/// The three manifests, codebook first.
fn manifests(dir: &Path) -> [PathBuf; 3] {
    ["codebook-job.yaml", "build-job.yaml", "merge-job.yaml"].map(|n| dir.join(n))
}

/// Runs a deploy/k8s script with the project's .venv Python; returns (exit status, output).
fn k8s_script(script: &str, args: &[std::ffi::OsString]) -> (bool, String) {
    let py = repo_root().join(".venv/bin/python");
    assert!(
        py.exists(),
        "run scripts/setup.sh first (.venv with the kubernetes client)"
    );
    let o = Command::new(py)
        .arg(repo_root().join("deploy/k8s").join(script))
        .args(args)
        .output()
        .unwrap_or_else(|e| panic!("run {script}: {e}"));
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
    (o.status.success(), text)
}

fn validate(files: &[PathBuf; 3]) -> (bool, String) {
    let args: Vec<_> = files.iter().map(|f| f.as_os_str().to_owned()).collect();
    k8s_script("validate.py", &args)
}

#[test]
fn the_three_jobs_are_valid_and_broken_copies_are_caught() {
    let k8s = repo_root().join("deploy/k8s");
    let files = manifests(&k8s);
    let (ok, text) = validate(&files);
    assert!(ok, "{text}");
    let tmp = tempfile::tempdir().expect("tmp");
    // (manifest index, from, to, expected complaint)
    let cases = [
        (
            1,
            "backoffLimitPerIndex: 3",
            "backoffLimitPerIndx: 3",
            "no such field",
        ),
        (
            1,
            "completions: 16",
            "completions: 12",
            "GEOLOC_SHARD_COUNT must equal",
        ),
        (
            1,
            "/data/area.db.shards/part-{index}.db",
            "/data/area.db.shards/part.db",
            "{index}",
        ),
        (
            1,
            "completionMode: Indexed",
            "completionMode: NonIndexed",
            "Indexed",
        ),
        (1, "values: [2]", "values: [1]", "exit code 2"),
        (
            1,
            "- /data/area.db.shards/codebook.bin",
            "- /data/codebook.bin",
            "must be this Job's --out",
        ),
        (0, "- --codebook-only", "- --resume", "--codebook-only"),
        (
            0,
            "- /config/area.toml",
            "- /config/other.toml",
            "--config must be the build's",
        ),
        (0, "claimName: geoloc-build", "claimName: scratch", "volume"),
        (0, "action: FailJob", "action: Count", "exit code 2"),
    ];
    for (which, from, to, want) in cases {
        let original = std::fs::read_to_string(&files[which]).expect("manifest");
        assert!(original.contains(from), "{from}");
        let mut broken = files.clone();
        broken[which] = tmp.path().join(files[which].file_name().expect("name"));
        std::fs::write(&broken[which], original.replace(from, to)).expect("write");
        let (ok, text) = validate(&broken);
        assert!(!ok && text.contains(want), "{from} -> {to}: {text}");
    }
}

/// Runs deploy/k8s/run_local.py on `files` with the volumes in `root` (data/, config/); returns
/// (exit status, output).
fn run_local(files: &[PathBuf], root: &Path) -> (bool, String) {
    let mut args: Vec<std::ffi::OsString> = vec!["--geoloc".into(), geoloc_bin().into()];
    for (flag, dir) in [("--volume=data=", "data"), ("--volume=config=", "config")] {
        args.push(format!("{flag}{}", root.join(dir).display()).into());
    }
    args.push(format!("--logs={}", root.join("logs").display()).into());
    args.extend(files.iter().map(|f| f.as_os_str().to_owned()));
    k8s_script("run_local.py", &args)
}

#[test]
fn the_jobs_run_in_order_give_the_bytes_of_one_build_with_one_codebook() {
    let tmp = tempfile::tempdir().expect("tmp");
    // The manifests with 2 shards instead of 16 (still valid: the count agrees in all three places).
    let k8s = tmp.path().join("k8s");
    std::fs::create_dir(&k8s).expect("mkdir");
    let files = manifests(&repo_root().join("deploy/k8s")).map(|f| {
        let text = std::fs::read_to_string(&f)
            .expect("manifest")
            .replace("completions: 16", "completions: 2")
            .replace("parallelism: 16", "parallelism: 2")
            .replace("value: \"16\"", "value: \"2\"");
        let p = k8s.join(f.file_name().expect("name"));
        std::fs::write(&p, text).expect("write");
        p
    });
    let (ok, text) = validate(&files);
    assert!(ok, "{text}");
    for d in ["data", "config", "logs"] {
        std::fs::create_dir(tmp.path().join(d)).expect("mkdir");
    }
    let config = write_config(
        &tmp.path().join("config"),
        &small_synthetic_config("sift", ""),
    );
    let (ok, text) = run_local(&files, tmp.path());
    assert!(ok, "{text}");
    let log = |name: &str| {
        std::fs::read_to_string(tmp.path().join("logs").join(format!("{name}.log")))
            .unwrap_or_else(|e| panic!("log of {name}: {e}"))
    };
    assert!(log("geoloc-codebook").contains("codebook: "));
    for i in 0..2 {
        let l = log(&format!("geoloc-build-{i}"));
        assert!(
            !l.contains("codebook: "),
            "shard {i} trained a codebook: {l}"
        );
    }
    // One build of the same config, by the same binary, gives the same database.
    let whole = tmp.path().join("whole.db");
    run_ok(&["build-db", "--config", s(&config), "--out", s(&whole)]);
    let (w, m) = (
        Database::open(&whole).expect("whole"),
        Database::open(&tmp.path().join("data/area.db")).expect("merged"),
    );
    assert_eq!(w.manifest.files, m.manifest.files);
    assert_eq!(w.manifest.db_id, m.manifest.db_id);
    // The build Job alone, before its codebook exists, fails its first index with exit 2 (bad
    // input: FailIndex) and says why, rather than training a codebook per shard.
    std::fs::remove_dir_all(tmp.path().join("data")).expect("rm");
    std::fs::create_dir(tmp.path().join("data")).expect("mkdir");
    let (ok, text) = run_local(&files[1..2], tmp.path());
    assert!(!ok && text.contains("geoloc-build-0: exit 2"), "{text}");
    let l = log("geoloc-build-0");
    assert!(l.contains("codebook"), "{l}");
}
