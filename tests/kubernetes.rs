//! The Kubernetes manifests of the sharded build (deploy/k8s), checked without a cluster by
//! deploy/k8s/validate.py against the Kubernetes API models; broken copies must fail.

use std::path::Path;
use std::process::Command;

use geoloc_tests::*;

fn validate(build: &Path, merge: &Path) -> (bool, String) {
    let py = repo_root().join(".venv/bin/python");
    assert!(
        py.exists(),
        "run scripts/setup.sh first (.venv with the kubernetes client)"
    );
    let o = Command::new(py)
        .arg(repo_root().join("deploy/k8s/validate.py"))
        .arg(build)
        .arg(merge)
        .output()
        .expect("run validate.py");
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
    (o.status.success(), text)
}

#[test]
fn the_indexed_job_and_its_merge_are_valid_and_broken_copies_are_caught() {
    let k8s = repo_root().join("deploy/k8s");
    let (build, merge) = (k8s.join("build-job.yaml"), k8s.join("merge-job.yaml"));
    let (ok, text) = validate(&build, &merge);
    assert!(ok, "{text}");
    let original = std::fs::read_to_string(&build).expect("build-job.yaml");
    let tmp = tempfile::tempdir().expect("tmp");
    let cases = [
        (
            "backoffLimitPerIndex: 3",
            "backoffLimitPerIndx: 3",
            "no such field",
        ),
        (
            "completions: 16",
            "completions: 12",
            "GEOLOC_SHARD_COUNT must equal",
        ),
        (
            "/data/area.db.shards/part-{index}.db",
            "/data/area.db.shards/part.db",
            "{index}",
        ),
        (
            "completionMode: Indexed",
            "completionMode: NonIndexed",
            "Indexed",
        ),
        ("values: [2]", "values: [1]", "exit code 2"),
    ];
    for (from, to, want) in cases {
        assert!(original.contains(from), "{from}");
        let p = tmp.path().join("build-job.yaml");
        std::fs::write(&p, original.replace(from, to)).expect("write");
        let (ok, text) = validate(&p, &merge);
        assert!(!ok && text.contains(want), "{from} -> {to}: {text}");
    }
}
