//! The onboard pipeline stages as separate processes over iceoryx2 shared memory: capture,
//! global-encode, retrieve, local-match, pnp and sink, the optional mavlink bridge to the flight
//! controller and the optional live view (`geoloc launch --view`). Each binary in `src/bin` (`geoloc-<stage>`) is a thin `main` over [`stage_main`];
//! [`runtime`] owns every stage's loop, [`stages`] holds one file per stage, and the processing
//! itself is `geoloc_core::localize`'s.

pub mod autopilot;
pub mod config;
pub mod ipc;
pub mod payload;
pub mod profile;
pub mod runtime;
pub mod source;
pub mod stages;

pub use stages::mavlink;

use std::process::ExitCode;

use geoloc_ipc_types::Stage;

pub use config::PipelineConfig;

/// The environment variable through which `geoloc launch` tells a stage its pid: the stage then
/// asks the kernel for SIGTERM when the launcher dies, so a killed supervisor leaves no orphans.
pub const LAUNCHER_PID_ENV: &str = "GEOLOC_LAUNCHER_PID";

/// Ties this process's life to the launcher named in [`LAUNCHER_PID_ENV`] (no-op without it).
/// `Err` when the launcher is already gone.
fn die_with_launcher() -> Result<(), runtime::StageError> {
    let Some(pid) = std::env::var(LAUNCHER_PID_ENV)
        .ok()
        .and_then(|v| v.parse::<i32>().ok())
    else {
        return Ok(());
    };
    nix::sys::prctl::set_pdeathsig(nix::sys::signal::Signal::SIGTERM)
        .map_err(|e| runtime::StageError::Io(format!("parent-death signal: {e}")))?;
    // The launcher may have died between our fork and the call above.
    if nix::unistd::getppid().as_raw() != pid {
        return Err(runtime::StageError::Io(format!(
            "the launcher (pid {pid}) is gone"
        )));
    }
    Ok(())
}

/// Pins the calling process to `cores` (no-op when empty).
pub fn pin_to_cores(cores: &[usize]) -> Result<(), runtime::StageError> {
    if cores.is_empty() {
        return Ok(());
    }
    let mut set = nix::sched::CpuSet::new();
    for &c in cores {
        set.set(c)
            .map_err(|e| runtime::StageError::Config(format!("core {c}: {e}")))?;
    }
    nix::sched::sched_setaffinity(nix::unistd::Pid::from_raw(0), &set)
        .map_err(|e| runtime::StageError::Io(format!("pinning to cores {cores:?}: {e}")))
}

/// Asks for SCHED_FIFO at `priority`; `Err` with the reason when the system does not permit it.
pub fn set_realtime_priority(priority: i32) -> Result<(), std::io::Error> {
    let param = libc::sched_param {
        sched_priority: priority,
    };
    // SAFETY: sched_setscheduler reads the parameter struct passed by reference and changes only
    // the scheduling of the calling process (pid 0); it has no memory effects on our side.
    let rc = unsafe { libc::sched_setscheduler(0, libc::SCHED_FIFO, &param) };
    if rc == 0 {
        Ok(())
    } else {
        Err(std::io::Error::last_os_error())
    }
}

/// Which replica this process is (`GEOLOC_REPLICA`, set by the launcher; 0 when unset).
fn replica_of_this_process(stage: Stage, replicas: usize) -> Result<usize, runtime::StageError> {
    match std::env::var(geoloc_ipc_types::REPLICA_ENV) {
        Err(_) => Ok(0),
        Ok(v) => match v.parse::<usize>() {
            Ok(k) if k < replicas => Ok(k),
            _ => Err(runtime::StageError::Config(format!(
                "{}={v}: not a replica of {} ({} configured)",
                geoloc_ipc_types::REPLICA_ENV,
                stage.name(),
                replicas
            ))),
        },
    }
}

/// The `main` of a stage binary: `geoloc-<stage> --config PIPELINE.toml`.
/// Exit codes: 0 after a termination request, 2 bad config or database, 1 runtime failure.
pub fn stage_main(stage: Stage) -> ExitCode {
    // Every line carries the stage (and replica) as fields: RUST_LOG=info,geoloc_services=debug
    // or a filter on the target narrows it. The end-of-run reports (copies per frame, early exits)
    // are at info.
    let filter =
        tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into());
    use std::io::IsTerminal;
    tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_ansi(std::io::stderr().is_terminal())
        .with_writer(std::io::stderr)
        .init();
    if let Err(e) = die_with_launcher() {
        eprintln!("{}: error: {e}", stage.name());
        return ExitCode::from(1);
    }
    let args: Vec<String> = std::env::args().collect();
    let Some(path) = args
        .iter()
        .position(|a| a == "--config")
        .and_then(|i| args.get(i + 1))
    else {
        eprintln!(
            "usage: geoloc-{} --config PIPELINE.toml (normally started by `geoloc launch`)",
            stage.name()
        );
        return ExitCode::from(2);
    };
    let cfg = match PipelineConfig::from_file(std::path::Path::new(path)) {
        Ok(c) => c,
        Err(e) => {
            eprintln!("{}: error: {e}", stage.name());
            return ExitCode::from(2);
        }
    };
    let st = cfg.stages.get(stage);
    let replica = match replica_of_this_process(stage, st.replicas) {
        Ok(k) => k,
        Err(e) => {
            eprintln!("{}: error: {e}", stage.name());
            return ExitCode::from(2);
        }
    };
    if let Err(e) = pin_to_cores(&cfg.replica_cores(stage, replica)) {
        eprintln!("{}: error: {e}", stage.name());
        return ExitCode::from(2);
    }
    if let Some(p) = st.realtime_priority {
        if let Err(e) = set_realtime_priority(p) {
            eprintln!("{}: warning: real-time priority {p} not permitted ({e}); running with normal scheduling", stage.name());
        }
    }
    let ctx = match runtime::Ctx::open(cfg, stage, replica) {
        Ok(c) => c,
        Err(e) => {
            eprintln!("{}: error: {e}", stage.name());
            return ExitCode::from(2);
        }
    };
    match stages::run(ctx) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("{}: error: {e}", stage.name());
            // A model, database or config that cannot be used will not work after a restart either.
            // So is a service whose attributes (database, camera, descriptors) differ from ours.
            let service_mismatch =
                matches!(&e, runtime::StageError::Ipc(i) if i.what.starts_with("service "));
            let refused = service_mismatch
                || matches!(
                    e,
                    runtime::StageError::Config(_)
                        | runtime::StageError::Core(
                            geoloc_core::Error::Model { .. }
                                | geoloc_core::Error::Config(_)
                                | geoloc_core::Error::Database { .. }
                        )
                );
            ExitCode::from(if refused { 2 } else { 1 })
        }
    }
}
