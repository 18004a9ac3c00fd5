//! The soak's setup: the synthetic area and flight built once, its pipeline config, the output
//! disk, and the processes of a running launch.

use std::path::{Path, PathBuf};

use anyhow::Result;

use super::*;

/// Builds the small synthetic database and the flight once (again when the area changed: the
/// features asked for are another database).
pub(super) fn prepare(work: &Path, models: Option<&Path>) -> Result<()> {
    anyhow::ensure!(
        AREA.contains(SIFT),
        "perf/areas/synthetic-small.toml has no `{SIFT}` line to swap for the models"
    );
    let text = match models {
        Some(m) => AREA.replace(
            SIFT,
            &format!(
                "local = \"xfeat\"\nglobal = \"vlad\"\nmodels_dir = {:?}",
                std::path::absolute(m)?
            ),
        ),
        None => AREA.to_string(),
    };
    let area = work.join("area.toml");
    if work.join("db/manifest.json").is_file()
        && work.join("flight/truth.csv").is_file()
        && std::fs::read_to_string(&area).ok().as_deref() == Some(text.as_str())
    {
        return Ok(());
    }
    let cfg = geoloc_db_builder::AreaConfig::from_str(&text, work)?;
    eprintln!(
        "soak: building the database and the flight in {}",
        work.display()
    );
    let _ = std::fs::remove_dir_all(work.join("db"));
    geoloc_db_builder::build(
        &cfg,
        &geoloc_db_builder::BuildOptions {
            out: work.join("db"),
            ..Default::default()
        },
    )?;
    let _ = std::fs::remove_dir_all(work.join("flight"));
    geoloc_db_builder::simulate::simulate_flight(
        &cfg,
        &work.join("flight"),
        &geoloc_db_builder::simulate::FlightOptions {
            frames: 16,
            ..Default::default()
        },
    )?;
    std::fs::write(&area, &text)?;
    Ok(())
}

/// The soak's small synthetic area (`@FEATURES@`: the `[features]` lines).
/// The area: `perf/areas/synthetic-small.toml`, shared with `perf/eval_filter.sh`.
const AREA: &str = include_str!("../../areas/synthetic-small.toml");
/// Its features line, replaced by the learned models' when the soak is given them.
const SIFT: &str = "local = \"sift\"";

/// A 2 MiB tmpfs as the output folder, so that "disk full" is a real ENOSPC (needs root).
pub(super) fn mount_tmpfs(out: &Path) -> bool {
    let _ = nix::mount::umount(out);
    let _ = std::fs::remove_dir_all(out);
    if std::fs::create_dir_all(out).is_err() {
        return false;
    }
    let r = nix::mount::mount(
        Some("tmpfs"),
        out,
        Some("tmpfs"),
        nix::mount::MsFlags::empty(),
        Some("size=2m,mode=0700"),
    );
    if let Err(e) = &r {
        eprintln!("soak: no tmpfs for the output ({e}); the disk-full fault is skipped");
    }
    r.is_ok()
}

pub(super) fn write_config(work: &Path, instance: &str, rate: f64) -> Result<PathBuf> {
    let mut s = format!(
        "[pipeline]\ndb = \"db\"\nsource = \"flight\"\nout = \"out\"\ninstance = \"{instance}\"\nmode = \"realtime\"\nrate_hz = {rate}\nrepeat = true\n"
    );
    for st in Stage::ALL.map(Stage::name) {
        // Hung after 3 s of silence; the capture after 8 s, so a 5 s camera stall is not a hang.
        let hang = if st == "capture" {
            CAPTURE_HANG_S
        } else {
            HANG_S
        };
        s.push_str(&format!(
            "[stages.{st}]\nbackoff_ms = {BACKOFF_MS}\nmax_restarts = 20\nrestart_window_s = 60\nhang_timeout_s = {hang}\n"
        ));
    }
    let p = work.join("soak-pipeline.toml");
    std::fs::write(&p, s)?;
    Ok(p)
}

/// Pids of the living children of `parent` whose name starts with `geoloc-`, with their names.
pub(super) fn children(parent: i32) -> Vec<(i32, String)> {
    let mut v = Vec::new();
    let Ok(rd) = std::fs::read_dir("/proc") else {
        return v;
    };
    for e in rd.flatten() {
        let Ok(pid) = e.file_name().to_string_lossy().parse::<i32>() else {
            continue;
        };
        let Ok(stat) = std::fs::read_to_string(format!("/proc/{pid}/stat")) else {
            continue;
        };
        // pid (comm) state ppid ...
        let Some(close) = stat.rfind(')') else {
            continue;
        };
        let comm = stat[stat.find('(').map(|i| i + 1).unwrap_or(0)..close].to_string();
        let rest: Vec<&str> = stat[close + 1..].split_whitespace().collect();
        let state = rest.first().copied().unwrap_or("");
        let ppid: i32 = rest.get(1).and_then(|p| p.parse().ok()).unwrap_or(0);
        if ppid == parent && comm.starts_with("geoloc-") && state != "Z" {
            // comm is cut at 15 characters (geoloc-global-e): the name is argv[0]'s file name.
            let name = std::fs::read(format!("/proc/{pid}/cmdline"))
                .ok()
                .and_then(|c| {
                    let argv0 = c.split(|&b| b == 0).next()?.to_vec();
                    let s = String::from_utf8_lossy(&argv0).to_string();
                    Some(s.rsplit('/').next().unwrap_or(&s).to_string())
                })
                .filter(|n| n.starts_with("geoloc-"))
                .unwrap_or(comm);
            v.push((pid, name));
        }
    }
    v
}

/// Living processes anywhere whose command line names `cfg` (stages of this soak's pipeline).
pub(super) fn processes_of(cfg: &Path) -> Vec<(i32, String)> {
    let mut v = Vec::new();
    let needle = cfg.to_string_lossy().to_string();
    let Ok(rd) = std::fs::read_dir("/proc") else {
        return v;
    };
    for e in rd.flatten() {
        let Ok(pid) = e.file_name().to_string_lossy().parse::<i32>() else {
            continue;
        };
        let Ok(cmd) = std::fs::read(format!("/proc/{pid}/cmdline")) else {
            continue;
        };
        let cmd = String::from_utf8_lossy(&cmd).replace('\0', " ");
        let zombie = std::fs::read_to_string(format!("/proc/{pid}/stat"))
            .map(|s| {
                s.rsplit(')')
                    .next()
                    .unwrap_or("")
                    .trim_start()
                    .starts_with('Z')
            })
            .unwrap_or(true);
        if cmd.contains(&needle) && !zombie {
            let comm = std::fs::read_to_string(format!("/proc/{pid}/comm")).unwrap_or_default();
            v.push((pid, comm.trim().to_string()));
        }
    }
    v
}
