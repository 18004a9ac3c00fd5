//! geoloc demo: the built-in demo area, end to end.

use crate::*;

pub(crate) fn demo(
    out: &Path,
    features: LocalKind,
    pipeline: bool,
    mavlink: Option<&str>,
) -> Result<()> {
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let cfg = config::demo_config(features);
    let db = out.join("demo.db");
    if db.exists() {
        std::fs::remove_dir_all(&db)
            .with_context(|| format!("removing the previous {}", db.display()))?;
    }
    let partial = out.join("demo.db.partial");
    if partial.exists() {
        std::fs::remove_dir_all(&partial)?;
    }
    println!(
        "demo: synthetic area (seed 1, 700 m square), {features:?} features, database in {}",
        db.display()
    );
    let r = build(
        &cfg,
        &BuildOptions {
            out: db.clone(),
            resume: false,
            shard: None,
            progress: true,
            stop: None,
            codebook: None,
        },
    )?;
    print_build(&r);
    db_info(&db, false, true)?;
    render_one(&cfg, None, None, 70.0, 30.0, 45.0, 0.0, &out.join("view"))?;
    let flight = out.join("flight");
    if flight.exists() {
        std::fs::remove_dir_all(&flight)?;
    }
    let mut r = simulate_flight(
        &cfg,
        &flight,
        &FlightOptions {
            frames: 40,
            ..FlightOptions::default()
        },
    )?;
    if mavlink.is_some() {
        // Replayed in real time at 2 Hz for the flight controller: the same path with a frame every
        // 6 m, i.e. 12 m/s (40 frames would be 50 m/s round the figure-eight's 50 m turns).
        std::fs::remove_dir_all(&flight)?;
        let frames = (r.length_m / 6.0).ceil().max(40.0) as usize;
        r = simulate_flight(
            &cfg,
            &flight,
            &FlightOptions {
                frames,
                ..FlightOptions::default()
            },
        )?;
    }
    println!(
        "simulated flight: {} frames over {:.0} m, 56-84 m AGL, tilt 30-60 deg, distorted camera -> {}",
        r.frames,
        r.length_m,
        flight.display()
    );
    if pipeline {
        let mut cfg = format!(
            "[pipeline]\ndb = \"demo.db\"\nsource = \"flight\"\nout = \"localization\"\ninstance = \"demo_{}\"\ntracking = true\n{}\n\
             [stages.capture]\n[stages.global-encode]\n[stages.retrieve]\n[stages.local-match]\n[stages.pnp]\n[stages.sink]\n",
            std::process::id(),
            if mavlink.is_some() { "mode = \"realtime\"\nrate_hz = 2.0\n" } else { "" }
        );
        if let Some(ep) = mavlink {
            let ep = serde_json::to_string(ep)?; // a quoted string TOML also reads
            cfg.push_str(&format!(
                // The flight is simulated: whatever attitude or baro a peer sends is not its own.
                "[stages.mavlink]\n\n[mavlink]\nendpoint = {ep}\nautopilot = \"ardupilot\"\noutput = \"gps_input\"\nattitude_check_deg = 0.0\nbaro_check_m = 0.0\n"
            ));
        }
        let p = out.join("pipeline.toml");
        std::fs::write(&p, cfg).with_context(|| format!("writing {}", p.display()))?;
        launch(&p, None)?;
    } else {
        localize(
            &db,
            &flight,
            &out.join("localization"),
            &[3],
            true,
            LocalizerConfig::default(),
            AttitudeChoice::QuerySet,
        )?;
    }
    println!(
        "plots: {} and {}",
        out.join("localization/trajectory.png").display(),
        out.join("localization/altitude.png").display()
    );
    println!(
        "report (open in a browser): {}",
        out.join("localization/report.html").display()
    );
    Ok(())
}
