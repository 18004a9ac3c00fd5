//! `geoloc-view`: the live map view, a read-only subscriber of the fixes (started by `geoloc launch --view`).
fn main() -> std::process::ExitCode {
    geoloc_services::stage_main(geoloc_ipc_types::Stage::View)
}
