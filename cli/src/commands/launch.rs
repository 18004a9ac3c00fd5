//! geoloc launch: the multi-process pipeline started and supervised.

use crate::*;

pub(crate) fn launch(
    config: &Path,
    view: Option<std::net::SocketAddr>,
) -> Result<geoloc_launch::LaunchReport> {
    let exe = std::env::current_exe().context("locating the geoloc executable")?;
    let bin_dir = exe.parent().context("executable without a folder")?;
    if let Some(a) = view {
        eprintln!("launch: live view at http://{a}/");
    }
    let opts = geoloc_launch::LaunchOptions { view };
    let report = geoloc_launch::launch_with(config, bin_dir, &opts, |m| eprintln!("launch: {m}"))?;
    println!("pipeline finished; per stage:");
    for s in &report.stages {
        println!(
            "  {:<14} starts {}  restarts {}  hangs {}  exits [{}]",
            s.name,
            s.starts,
            s.restarts,
            s.hangs,
            s.exits.join(", ")
        );
    }
    let timings = report.out.join("timings.csv");
    if timings.exists() {
        let p = geoloc_services::profile::profile(&timings)?;
        print!("{}", geoloc_services::profile::format_profile(&p));
    }
    if let Ok(text) = std::fs::read_to_string(report.out.join("mavlink_summary.json")) {
        let v: serde_json::Value = serde_json::from_str(&text)?;
        let num = |k: &str| {
            v[k].as_f64()
                .map(|x| format!("{x:.2}"))
                .unwrap_or_else(|| "-".into())
        };
        println!(
            "mavlink: {} messages sent ({} Hz, longest gap {} ms), {} received, {} fixes fused, {} gated, {} refused by attitude, {} by baro; horizontal RMSE raw {} m -> filtered {} m (RMS error / RMS claimed sigma {})",
            v["messages_sent"],
            num("output_rate_hz"),
            num("max_output_gap_ms"),
            v["messages_received"],
            v["fused"],
            v["gated"],
            v["attitude_refused"],
            v["baro_refused"],
            num("raw_rmse_h_m"),
            num("filtered_rmse_h_m"),
            num("accuracy_ratio"),
        );
    }
    if let Ok(text) = std::fs::read_to_string(report.out.join("summary.json")) {
        let v: serde_json::Value = serde_json::from_str(&text)?;
        println!(
            "accepted {}/{}, recall@5m {:.1} %, rmse3d {} m -> {}",
            v["accepted"],
            v["queries"],
            v["recall_5m"].as_f64().unwrap_or(0.0) * 100.0,
            v["rmse_3d_m"]
                .as_f64()
                .map(|x| format!("{x:.2}"))
                .unwrap_or_else(|| "-".into()),
            report.out.display()
        );
    }
    Ok(report)
}
