//! Which shard a build job is: `--shard I/N`, or `--shard auto` from the batch engine's environment
//! (Slurm job arrays, Kubernetes Indexed Jobs), and the per-shard output path.

use std::path::{Path, PathBuf};

use crate::error::BuildError;

/// Environment variable with the shard count for `--shard auto` (required on Kubernetes; on Slurm it
/// overrides `SLURM_ARRAY_TASK_COUNT`, so that one resubmitted array task keeps the whole build's count).
pub const SHARD_COUNT_VAR: &str = "GEOLOC_SHARD_COUNT";

/// `(index, count)` from an environment (`get` looks a variable up).
///
/// Kubernetes: `JOB_COMPLETION_INDEX` and [`SHARD_COUNT_VAR`]. Slurm: `SLURM_ARRAY_TASK_ID` and
/// [`SHARD_COUNT_VAR`], else `SLURM_ARRAY_TASK_COUNT` (then the array must be `0-(N-1)`).
pub fn shard_from_env(get: impl Fn(&str) -> Option<String>) -> Result<(usize, usize), BuildError> {
    let num = |name: &str| -> Result<Option<usize>, BuildError> {
        match get(name) {
            None => Ok(None),
            Some(v) if v.trim().is_empty() => Ok(None),
            Some(v) => v.trim().parse::<usize>().map(Some).map_err(|_| {
                BuildError::Config(format!("--shard auto: {name}={v:?} is not a shard number"))
            }),
        }
    };
    let explicit = num(SHARD_COUNT_VAR)?;
    let (index, count, engine) = if let Some(i) = num("JOB_COMPLETION_INDEX")? {
        let n = explicit.ok_or_else(|| {
            BuildError::Config(format!(
                "--shard auto on Kubernetes: set {SHARD_COUNT_VAR} to the Job's completions"
            ))
        })?;
        (i, n, "JOB_COMPLETION_INDEX")
    } else if let Some(i) = num("SLURM_ARRAY_TASK_ID")? {
        let n = match explicit {
            Some(n) => n,
            None => {
                let min = num("SLURM_ARRAY_TASK_MIN")?.unwrap_or(0);
                let max = num("SLURM_ARRAY_TASK_MAX")?;
                let n = num("SLURM_ARRAY_TASK_COUNT")?.ok_or_else(|| {
                    BuildError::Config(format!(
                        "--shard auto on Slurm: no SLURM_ARRAY_TASK_COUNT; set {SHARD_COUNT_VAR}"
                    ))
                })?;
                if min != 0 || max.is_some_and(|m| m + 1 != n) {
                    return Err(BuildError::Config(format!(
                        "--shard auto: the job array is not 0-{} (min {min}, max {max:?}, {n} tasks): \
                         submit --array=0-{} or set {SHARD_COUNT_VAR}",
                        n.saturating_sub(1),
                        n.saturating_sub(1)
                    )));
                }
                n
            }
        };
        (i, n, "SLURM_ARRAY_TASK_ID")
    } else {
        return Err(BuildError::Config(
            "--shard auto: neither SLURM_ARRAY_TASK_ID (a Slurm job array) nor JOB_COMPLETION_INDEX \
             (a Kubernetes Indexed Job) is set; pass --shard I/N"
                .into(),
        ));
    };
    if count == 0 || index >= count {
        return Err(BuildError::Config(format!(
            "--shard auto: {engine} = {index} is not below the shard count {count}"
        )));
    }
    Ok((index, count))
}

/// The output path of one shard: `{index}` and `{count}` in `out` are replaced (the index padded to
/// the count's width, so that the shards sort). With `required`, a sharded build whose `out` has no
/// `{index}` is refused: every job of the array would write the same path.
pub fn shard_out(
    out: &Path,
    shard: Option<(usize, usize)>,
    required: bool,
) -> Result<PathBuf, BuildError> {
    let lossy = out.to_string_lossy();
    let Some((i, n)) = shard else {
        if lossy.contains("{index}") || lossy.contains("{count}") {
            return Err(BuildError::Config(format!(
                "--out {lossy}: {{index}}/{{count}} need --shard"
            )));
        }
        return Ok(out.to_path_buf());
    };
    // Expanding {index} rewrites the path as text: refuse one that is not UTF-8 rather than alter it.
    let text = out.to_str().ok_or_else(|| {
        BuildError::Config(format!(
            "--out {lossy}: with --shard the path must be UTF-8"
        ))
    })?;
    let has = text.contains("{index}");
    if !has && required && n > 1 {
        return Err(BuildError::Config(format!(
            "--out {text}: with --shard auto every task of the array would write this one path; put \
             {{index}} in it (e.g. shards/part-{{index}}.db)"
        )));
    }
    let width = n.saturating_sub(1).max(1).to_string().len();
    Ok(PathBuf::from(
        text.replace("{index}", &format!("{i:0width$}"))
            .replace("{count}", &n.to_string()),
    ))
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::HashMap;

    fn env(pairs: &[(&str, &str)]) -> impl Fn(&str) -> Option<String> {
        let m: HashMap<String, String> = pairs
            .iter()
            .map(|(k, v)| (k.to_string(), v.to_string()))
            .collect();
        move |k| m.get(k).cloned()
    }

    #[test]
    fn slurm_array_and_kubernetes_index_give_the_shard() {
        let s = [
            ("SLURM_ARRAY_TASK_ID", "2"),
            ("SLURM_ARRAY_TASK_COUNT", "4"),
            ("SLURM_ARRAY_TASK_MIN", "0"),
            ("SLURM_ARRAY_TASK_MAX", "3"),
        ];
        assert_eq!(shard_from_env(env(&s)).expect("slurm"), (2, 4));
        // A resubmitted single task (--array=2) keeps the build's count from GEOLOC_SHARD_COUNT.
        let r = [
            ("SLURM_ARRAY_TASK_ID", "2"),
            ("SLURM_ARRAY_TASK_COUNT", "1"),
            ("SLURM_ARRAY_TASK_MIN", "2"),
            ("SLURM_ARRAY_TASK_MAX", "2"),
            (SHARD_COUNT_VAR, "4"),
        ];
        assert_eq!(shard_from_env(env(&r)).expect("resubmitted"), (2, 4));
        let k = [("JOB_COMPLETION_INDEX", "7"), (SHARD_COUNT_VAR, "8")];
        assert_eq!(shard_from_env(env(&k)).expect("k8s"), (7, 8));
    }

    #[test]
    fn a_wrong_environment_is_refused_with_what_to_do() {
        let cases: [(&[(&str, &str)], &str); 5] = [
            (&[], "neither"),
            (&[("JOB_COMPLETION_INDEX", "1")], SHARD_COUNT_VAR),
            (
                &[("JOB_COMPLETION_INDEX", "4"), (SHARD_COUNT_VAR, "4")],
                "not below",
            ),
            (
                &[
                    ("SLURM_ARRAY_TASK_ID", "2"),
                    ("SLURM_ARRAY_TASK_COUNT", "1"),
                    ("SLURM_ARRAY_TASK_MIN", "2"),
                ],
                "not 0-0",
            ),
            (
                &[
                    ("SLURM_ARRAY_TASK_ID", "-1"),
                    ("SLURM_ARRAY_TASK_COUNT", "2"),
                ],
                "not a shard number",
            ),
        ];
        for (pairs, want) in cases {
            let e = shard_from_env(env(pairs)).expect_err("must be refused");
            assert!(e.to_string().contains(want), "{pairs:?}: {e}");
        }
    }

    #[test]
    fn every_shard_gets_its_own_path() {
        let p = Path::new("out/part-{index}-of-{count}.db");
        assert_eq!(
            shard_out(p, Some((3, 12)), true).expect("path"),
            PathBuf::from("out/part-03-of-12.db")
        );
        assert!(shard_out(Path::new("out/db"), Some((0, 4)), true).is_err());
        assert_eq!(
            shard_out(Path::new("out/db"), Some((0, 4)), false).expect("explicit"),
            PathBuf::from("out/db")
        );
        assert!(shard_out(p, None, false).is_err());
        use std::os::unix::ffi::OsStrExt;
        let bad = Path::new(std::ffi::OsStr::from_bytes(b"out/\xff-{index}.db"));
        assert!(shard_out(bad, Some((0, 2)), true).is_err());
        let plain = Path::new(std::ffi::OsStr::from_bytes(b"out/\xff.db"));
        assert_eq!(shard_out(plain, None, false).expect("untouched"), plain);
    }
}
