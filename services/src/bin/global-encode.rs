//! The `global-encode` stage process: a thin main over [`geoloc_services::stage_main`].
fn main() -> std::process::ExitCode {
    geoloc_services::stage_main(geoloc_ipc_types::Stage::GlobalEncode)
}
