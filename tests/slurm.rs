//! Sharded database builds on a real Slurm cluster (munged, slurmctld and slurmd from Debian's packages,
//! started for the test by `deploy/slurm/cluster.sh`): a codebook job, a 4-task job array after it and their merge give the same
//! bytes as one build, also after a task is cancelled mid-way and resubmitted.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

use geoloc_db_builder::{build, AreaConfig, BuildOptions};
use geoloc_tests::*;

/// A running private cluster; stopped (jobs cancelled, daemons ended) when dropped.
struct Cluster {
    state: PathBuf,
    conf: String,
}

impl Cluster {
    fn start(state: &Path) -> Cluster {
        let script = repo_root().join("deploy/slurm/cluster.sh");
        // Started with a PATH that lacks the sbin folders (as many users' PATH does): the script
        // must find the daemons where Debian puts them by itself.
        let path: Vec<String> = std::env::var("PATH")
            .unwrap_or_default()
            .split(':')
            .filter(|d| !d.ends_with("sbin"))
            .map(str::to_string)
            .collect();
        let o = Command::new(&script)
            .env("PATH", path.join(":"))
            .arg("start")
            .arg(state)
            .output()
            .expect("run cluster.sh");
        assert!(
            o.status.success(),
            "cluster.sh start failed (is Slurm installed by scripts/setup.sh, and are we root?): {}",
            String::from_utf8_lossy(&o.stderr)
        );
        let line = String::from_utf8_lossy(&o.stdout).to_string();
        let conf = line
            .trim()
            .strip_prefix("export SLURM_CONF=")
            .unwrap_or_else(|| panic!("unexpected cluster.sh output: {line}"))
            .to_string();
        Cluster {
            state: state.to_path_buf(),
            conf,
        }
    }

    fn cmd(&self, program: &str) -> Command {
        let mut c = Command::new(program);
        c.env("SLURM_CONF", &self.conf);
        c
    }

    /// Runs a Slurm client command and returns its stdout.
    fn run(&self, program: &str, args: &[&str]) -> String {
        let o = self
            .cmd(program)
            .args(args)
            .output()
            .unwrap_or_else(|e| panic!("{program}: {e}"));
        assert!(
            o.status.success(),
            "{program} {args:?}: {}",
            String::from_utf8_lossy(&o.stderr)
        );
        String::from_utf8_lossy(&o.stdout).to_string()
    }

    /// Submits with deploy/slurm/submit.sh; returns (codebook job id or "kept", array job id,
    /// merge job id).
    fn submit(&self, config: &Path, out: &Path, extra: &[&str]) -> (String, String, String) {
        let script = repo_root().join("deploy/slurm/submit.sh");
        let mut args = vec![
            "--config",
            config.to_str().expect("utf8"),
            "--out",
            out.to_str().expect("utf8"),
            "--shards",
            "4",
            "--cpus-per-task",
            "1",
            "--mem",
            "600",
        ];
        args.extend_from_slice(extra);
        let bin = geoloc_bin();
        args.extend_from_slice(&["--geoloc", bin.to_str().expect("utf8")]);
        let o = self.run(script.to_str().expect("utf8"), &args);
        let f: Vec<&str> = o.split_whitespace().collect();
        assert!(
            f.len() == 6 && f[0] == "codebook" && f[2] == "array" && f[4] == "merge",
            "submit.sh said: {o}"
        );
        (f[1].to_string(), f[3].to_string(), f[5].to_string())
    }

    /// Waits until none of `jobs` is pending or running.
    fn wait(&self, jobs: &[&str], limit: Duration) {
        let t0 = Instant::now();
        loop {
            let q = self.run("squeue", &["-h", "-o", "%i %T"]);
            let busy: Vec<&str> = q
                .lines()
                .filter(|l| {
                    jobs.iter()
                        .any(|j| l.starts_with(&format!("{j}_")) || l.starts_with(&format!("{j} ")))
                })
                .collect();
            if busy.is_empty() {
                return;
            }
            assert!(
                t0.elapsed() < limit,
                "jobs still queued after {limit:?}: {busy:?}\n{}",
                self.logs()
            );
            std::thread::sleep(Duration::from_millis(250));
        }
    }

    /// The state of a job (COMPLETED, CANCELLED, FAILED, ...).
    fn state(&self, job: &str) -> String {
        let s = self.run("scontrol", &["show", "job", job]);
        s.split_whitespace()
            .find_map(|w| w.strip_prefix("JobState="))
            .unwrap_or("?")
            .to_string()
    }

    fn logs(&self) -> String {
        let mut s = String::new();
        for f in ["slurmctld.log", "slurmd.log"] {
            let t = std::fs::read_to_string(self.state.join(f)).unwrap_or_default();
            let tail: Vec<&str> = t.lines().rev().take(15).collect();
            s += &format!(
                "--- {f}\n{}\n",
                tail.into_iter().rev().collect::<Vec<_>>().join("\n")
            );
        }
        s
    }
}

impl Drop for Cluster {
    fn drop(&mut self) {
        let _ = Command::new(repo_root().join("deploy/slurm/cluster.sh"))
            .arg("stop")
            .arg(&self.state)
            .output();
    }
}

/// Every file below `a` and `b`, byte for byte.
fn assert_same_tree(a: &Path, b: &Path) {
    fn files(root: &Path, dir: &Path, out: &mut Vec<PathBuf>) {
        let mut es: Vec<_> = std::fs::read_dir(dir)
            .unwrap_or_else(|e| panic!("{}: {e}", dir.display()))
            .map(|e| e.expect("entry").path())
            .collect();
        es.sort();
        for p in es {
            if p.is_dir() {
                files(root, &p, out);
            } else {
                out.push(p.strip_prefix(root).expect("below").to_path_buf());
            }
        }
    }
    let (mut fa, mut fb) = (Vec::new(), Vec::new());
    files(a, a, &mut fa);
    files(b, b, &mut fb);
    assert_eq!(fa, fb, "file lists differ");
    assert!(fa.len() > 3, "{fa:?}");
    for f in &fa {
        let (x, y) = (
            std::fs::read(a.join(f)).expect("a"),
            std::fs::read(b.join(f)).expect("b"),
        );
        assert!(
            x == y,
            "{} differs ({} vs {} bytes)",
            f.display(),
            x.len(),
            y.len()
        );
    }
}

fn log_of(out: &Path, array: &str, task: usize) -> String {
    let p = PathBuf::from(format!(
        "{}.shards/logs/build-{array}_{task}.log",
        out.display()
    ));
    std::fs::read_to_string(&p).unwrap_or_else(|e| panic!("{}: {e}", p.display()))
}

#[test]
fn a_slurm_job_array_builds_the_same_database_as_one_process_also_after_a_cancelled_task() {
    let tmp = tempfile::tempdir().expect("tmp");
    // 56 positions x 6 headings = 336 poses, 84 per shard (3 checkpoints each: the cancelled task
    // has two chunks left after its first, time for scancel; 448 poses made this the suite's
    // longest test).
    let text = synthetic_config("orb", (47.3769, 8.5417), 105.0, 600.0, "")
        .replace("heading_step_deg = 90.0", "heading_step_deg = 60.0");
    let config = write_config(tmp.path(), &text);
    let cfg = AreaConfig::from_str(&text, tmp.path()).expect("config");
    let whole = tmp.path().join("whole.db");
    let r = build(
        &cfg,
        &BuildOptions {
            out: whole.clone(),
            ..Default::default()
        },
    )
    .expect("single-process build");
    assert!(r.poses_total >= 300, "{} poses", r.poses_total);

    let cluster = Cluster::start(&tmp.path().join("slurm"));
    let limit = Duration::from_secs(600);

    // 1. Four array tasks and the merge that waits for them.
    let out = tmp.path().join("array.db");
    let (codebook, array, merge) = cluster.submit(&config, &out, &[]);
    cluster.wait(&[&codebook, &array, &merge], limit);
    assert_eq!(cluster.state(&codebook), "COMPLETED", "{}", cluster.logs());
    assert_eq!(cluster.state(&merge), "COMPLETED", "{}", cluster.logs());
    // The codebook was trained once, by its job; no shard trained one.
    let cb_log = std::fs::read_to_string(format!(
        "{}.shards/logs/codebook-{codebook}.log",
        out.display()
    ))
    .expect("codebook log");
    assert!(cb_log.contains("codebook: "), "{cb_log}");
    for t in 0..4 {
        let log = log_of(&out, &array, t);
        assert!(
            log.contains(&format!("shard {t}/4")) && log.contains("exit 0"),
            "{log}"
        );
        assert!(
            !log.contains("codebook: "),
            "shard {t} trained a codebook: {log}"
        );
    }
    assert_same_tree(&whole, &out);
    assert!(
        !PathBuf::from(format!("{}.shards/part-0.db", out.display())).exists(),
        "the merge removes the shard databases after verifying"
    );

    // 2. Task 2 cancelled once its first checkpoint exists, then resubmitted alone.
    let out = tmp.path().join("cancelled.db");
    let (_, array, merge) = cluster.submit(&config, &out, &[]);
    let partial = PathBuf::from(format!("{}.shards/part-2.db.partial", out.display()));
    let t0 = Instant::now();
    while !partial.join("chunk-000000.bin").exists() {
        assert!(
            t0.elapsed() < limit,
            "task 2 wrote no checkpoint\n{}",
            cluster.logs()
        );
        std::thread::sleep(Duration::from_millis(20));
    }
    cluster.run("scancel", &[&format!("{array}_2")]);
    cluster.wait(&[&array], limit);
    let log = log_of(&out, &array, 2);
    assert!(
        log.contains("stopped on request") && log.contains("exit 143"),
        "the cancelled task must stop at a checkpoint: {log}"
    );
    assert!(
        partial.join("chunk-000000.bin").exists(),
        "checkpoints kept"
    );
    assert!(!out.exists(), "no database from an incomplete array");
    cluster.wait(&[&merge], limit);
    assert_ne!(cluster.state(&merge), "COMPLETED");
    let (kept, again, merge2) = cluster.submit(&config, &out, &["--only", "2"]);
    assert_eq!(kept, "kept", "a resubmission reuses the area's codebook");
    cluster.wait(&[&again, &merge2], limit);
    assert_eq!(cluster.state(&merge2), "COMPLETED", "{}", cluster.logs());
    let log = log_of(&out, &again, 2);
    let resumed: usize = log
        .split(" resumed)")
        .next()
        .and_then(|s| s.rsplit(", ").next())
        .and_then(|s| s.trim().parse().ok())
        .unwrap_or_else(|| panic!("no resume count in {log}"));
    assert!(
        resumed >= 32,
        "the resubmitted task must resume its checkpoints: {log}"
    );
    assert_same_tree(&whole, &out);
}
