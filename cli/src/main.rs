//! `geoloc`: the user-facing command of the GPS-free drone localization system.
//!
//! Exit codes: 0 success, 2 bad input (config, maps, database), 1 other failures.

use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::sync::atomic::AtomicBool;
use std::sync::Arc;

use anyhow::{bail, Context, Result};
use clap::{Parser, Subcommand};
use geoloc_core::camera::Pose;
use geoloc_core::db::Database;
use geoloc_core::eval::{run_query_set, write_outputs, Summary};
use geoloc_core::features::LocalKind;
use geoloc_core::geodesy::Geodetic;
use geoloc_core::image::RgbImage;
use geoloc_core::localize::{Localizer, LocalizerConfig};
use geoloc_core::queryset::QuerySet;
use geoloc_core::render::{render, write_depth_exr, RenderOptions};
use geoloc_db_builder::simulate::{simulate_flight, FlightOptions};
use geoloc_db_builder::{build, config, load_map, AreaConfig, BuildError, BuildOptions};

mod commands;
use commands::build_db::{print_build, print_plan};
use commands::check_map::{check_map, CheckFailed};
use commands::db_info::db_info;
use commands::demo::demo;
use commands::export::{export, parse_format};
use commands::launch::launch;
use commands::localize::{localize, AttitudeChoice};
use commands::render::render_one;

#[derive(Parser)]
#[command(
    name = "geoloc",
    version,
    about = "GPS-free 6-DOF drone localization against a database rendered from orthophotos and DEMs",
    after_help = "Exit codes: 0 done; 2 bad input or config (retrying will not help); 75 an I/O error that may \
pass (disk full, a network file system): retry; 143 stopped by SIGTERM/SIGINT with checkpoints kept: run \
again with --resume; 1 anything else."
)]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

// Parsed once per run: the size of the largest variant (`localize`'s options) costs nothing.
#[allow(clippy::large_enum_variant)]
#[derive(Subcommand)]
enum Cmd {
    /// Build a localization database for an area (render every candidate pose, extract features).
    ///
    /// The pose grid follows the published method: positions every `spacing_m` inside the search area,
    /// times `altitudes_agl_m`, `tilts_deg` and headings every `heading_step_deg`. If `spacing_m` is
    /// not given it defaults to the published rule, a quarter of the shorter side of the nadir ground
    /// footprint at the lowest altitude (23.6 m for an 84 deg 640x480 camera at 70 m; the paper itself
    /// flew 10 m there, so set it explicitly for a denser grid). Keep at least 50 % overlap of the
    /// horizontal FOV between headings (30 deg for 84 deg).
    #[command(allow_negative_numbers = true)]
    BuildDb {
        /// Area config (TOML). See README.md for the keys.
        #[arg(long)]
        config: PathBuf,
        /// Output database directory (must not exist). With --shard, `{index}` and `{count}` in it are
        /// replaced (e.g. `shards/part-{index}.db`); `--shard auto` requires `{index}`.
        #[arg(long, required_unless_present = "plan")]
        out: Option<PathBuf>,
        /// Continue an interrupted build from its checkpoints (`OUT.partial`); starts afresh if there
        /// are none, so a batch job can always pass it.
        #[arg(long)]
        resume: bool,
        /// Build only slice I of N (e.g. `--shard 0/4`) and join the slices with `merge-db`; or `auto`:
        /// from a Slurm job array (SLURM_ARRAY_TASK_ID, and GEOLOC_SHARD_COUNT or
        /// SLURM_ARRAY_TASK_COUNT) or a Kubernetes Indexed Job (JOB_COMPLETION_INDEX and
        /// GEOLOC_SHARD_COUNT), so one command line serves both engines.
        #[arg(long, value_parser = parse_shard_arg)]
        shard: Option<ShardArg>,
        /// Train only the area's VLAD codebook, exactly as a build would, and write it to --out (a
        /// file): the shards of a cluster build then read it with --codebook instead of each training
        /// its own. Writes nothing for a config whose global descriptor needs none (EffNet).
        #[arg(long, conflicts_with_all = ["shard", "resume", "codebook"])]
        codebook_only: bool,
        /// The VLAD codebook written by --codebook-only for this same config (refused for another
        /// config, map, models or grid); the database is the same, byte for byte.
        #[arg(long)]
        codebook: Option<PathBuf>,
        /// Plan instead of building: pose count, database bytes, CPU-hours measured on a sample of
        /// views on this machine, memory, and the shard count for --target-hours.
        #[arg(long)]
        plan: bool,
        /// With --plan: the wall time one shard job should take.
        #[arg(long, default_value_t = 2.0, requires = "plan")]
        target_hours: f64,
        /// With --plan: the CPUs each shard job gets.
        #[arg(long, default_value_t = 4, requires = "plan")]
        cpus_per_task: usize,
        /// With --plan: plan for this many shards instead of recommending a count.
        #[arg(long, requires = "plan")]
        shards: Option<usize>,
        /// With --plan: views rendered and described to measure the cost of one.
        #[arg(long, default_value_t = 16, requires = "plan")]
        plan_sample: usize,
        /// With --plan: print the plan as JSON (for job scripts).
        #[arg(long, requires = "plan")]
        json: bool,
        /// Where the feature models run, as for the onboard stages.
        #[command(flatten)]
        exec: geoloc_core::onnx::Execution,
    },
    /// Join shard databases built with `--shard I/N` into one database.
    #[command(allow_negative_numbers = true)]
    MergeDb {
        #[arg(long)]
        out: PathBuf,
        /// The shard databases, in any order.
        #[arg(required = true)]
        shards: Vec<PathBuf>,
    },
    /// Copy a database with a compact retrieval index added: global descriptors PCA-whitened to
    /// `--dims`, int8 codes, an inverted file of `--nlist` lists. For databases built without one
    /// (build-db adds it by itself from `[index] min_views` retrievable views, 10,000 by default).
    #[command(allow_negative_numbers = true)]
    IndexDb {
        /// The database to index (left as it is).
        #[arg(long)]
        db: PathBuf,
        /// Where the indexed copy goes (must not exist).
        #[arg(long)]
        out: PathBuf,
        /// Dimensions after PCA-whitening.
        #[arg(long, default_value_t = 256)]
        dims: usize,
        /// Inverted lists (0 = about the square root of the retrievable views).
        #[arg(long, default_value_t = 0)]
        nlist: usize,
    },
    /// Show what a database holds (counts, size, bytes per view, backend, area) and verify its checksums.
    #[command(allow_negative_numbers = true)]
    DbInfo {
        dir: PathBuf,
        /// Machine-readable output.
        #[arg(long)]
        json: bool,
        /// Skip the full checksum pass (structure and sizes are still checked).
        #[arg(long)]
        no_verify: bool,
    },
    /// Render one view of an area config's map: colour PNG and depth OpenEXR (camera-frame z, metres).
    #[command(allow_negative_numbers = true)]
    Render {
        /// Area config (TOML); `--demo` uses the built-in synthetic area instead.
        #[arg(long, required_unless_present = "demo")]
        config: Option<PathBuf>,
        #[arg(long)]
        demo: bool,
        /// Camera latitude and longitude (default: the centre of the search area).
        #[arg(long)]
        lat: Option<f64>,
        #[arg(long)]
        lon: Option<f64>,
        /// Altitude above the ground below the camera (m).
        #[arg(long, default_value_t = 70.0)]
        alt_agl: f64,
        /// Degrees clockwise from north.
        #[arg(long, default_value_t = 0.0)]
        heading: f64,
        /// Degrees below the horizon (90 = nadir).
        #[arg(long, default_value_t = 45.0)]
        tilt: f64,
        #[arg(long, default_value_t = 0.0)]
        roll: f64,
        /// Output prefix: writes PREFIX.png and PREFIX_depth.exr.
        #[arg(long, default_value = "view")]
        out: PathBuf,
    },
    /// Localize every image of a query set against a database; writes poses.csv, details.csv, and with
    /// truth.csv summary.json, plus trajectory.png and altitude.png.
    ///
    /// A query set is a folder with camera.toml (width, height, fx, fy, cx, cy, optional k1 k2 p1 p2
    /// k3), images/ (PNG or JPEG), optionally truth.csv
    /// (image,lat,lon,alt_m,heading_deg,tilt_deg,roll_deg) and optionally attitude.csv
    /// (image,tilt_deg,roll_deg,sigma_deg: the camera's gravity direction from the IMU). poses.csv
    /// carries each fix's 1-sigma sigma_h_m and sigma_v_m; with truth, summary.json reports how honest
    /// they were (calibration) and reliability.png draws it.
    #[command(allow_negative_numbers = true)]
    Localize {
        #[arg(long)]
        db: PathBuf,
        #[arg(long)]
        queries: PathBuf,
        #[arg(long)]
        out: PathBuf,
        /// Candidates per frame (default: the published 3, `[localize] top_n` in a pipeline); a list
        /// (e.g. 1,3,10,20,30,50) evaluates each (the first is the main result).
        #[arg(long, value_delimiter = ',')]
        top_n: Vec<usize>,
        /// Do not search near the previous fix first (every frame bootstraps from the whole database).
        #[arg(long)]
        no_tracking: bool,
        /// Attitude priors (image,tilt_deg,roll_deg,sigma_deg): the camera's gravity direction from
        /// the vehicle's IMU. Default: the query set's attitude.csv when it has one. The solve must
        /// agree with it, and it decides between poses the matches explain about equally well.
        #[arg(long, conflicts_with = "no_attitude")]
        attitude: Option<PathBuf>,
        /// Ignore the query set's attitude.csv (decide from the image alone).
        #[arg(long)]
        no_attitude: bool,
        /// Take each photo's attitude prior from its own metadata instead of attitude.csv: the
        /// gimbal's pitch and roll that DJI drones write into the JPEG's XMP packet
        /// (drone-dji:GimbalPitchDegree / GimbalRollDegree; tilt = -pitch). Photos without them get
        /// no prior.
        #[arg(long, conflicts_with_all = ["attitude", "no_attitude"])]
        attitude_from_photo: bool,
        /// The 1-sigma (deg) claimed for an attitude read from a photo (--attitude-from-photo): a
        /// gimbal's angle against the horizon and the drone's attitude estimate under it.
        #[arg(long, default_value_t = geoloc_core::xmp::PHOTO_ATTITUDE_SIGMA_DEG, value_parser = parse_sigma_deg, requires = "attitude_from_photo")]
        photo_attitude_sigma_deg: f64,
        /// The localizer's settings: the same names, defaults and checks as a pipeline config's
        /// `[localize]` table.
        #[command(flatten)]
        loc: LocalizerConfig,
    },
    /// Make a query set from a map: a simulated flight over the config's search area with off-grid
    /// positions and headings, varying altitude, tilt and roll, and real-camera effects (exposure,
    /// gamma, colour cast, blur, noise, vignetting, JPEG, lens distortion in the images and camera.toml).
    #[command(allow_negative_numbers = true)]
    SimulateFlight {
        #[arg(long, required_unless_present = "demo")]
        config: Option<PathBuf>,
        /// Use the built-in demo area.
        #[arg(long)]
        demo: bool,
        #[arg(long)]
        out: PathBuf,
        #[arg(long, default_value_t = 60)]
        frames: usize,
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Nominal altitude above ground (default: the config's first altitude).
        #[arg(long)]
        altitude: Option<f64>,
        /// Relative altitude swing about the nominal.
        #[arg(long, default_value_t = 0.2)]
        altitude_swing: f64,
        /// Tilt range (deg below the horizon); default 30..60, or with --off-nominal 20 deg below the
        /// config's lowest tilt to 20 deg above its highest (at most 90).
        #[arg(long)]
        tilt_min: Option<f64>,
        #[arg(long)]
        tilt_max: Option<f64>,
        /// Fly away from the database's nominal set-up, as real flights do: altitude between 0.7x and
        /// 1.5x the nominal (instead of the swing) and tilts +-20 deg beyond the config's tilts.
        #[arg(long)]
        off_nominal: bool,
        /// Clean pinhole renders: no distortion, no photometric changes.
        #[arg(long)]
        clean: bool,
        /// 1-sigma noise (deg) of the tilt and roll written to attitude.csv (what an IMU and the
        /// camera mount would report); 0 = no attitude.csv.
        #[arg(long, default_value_t = 1.0, value_parser = parse_metres)]
        attitude_noise_deg: f64,
        /// The flight's camera, a camera.toml (width, height, fx, fy, cx, cy; OpenCV k1 k2 p1 p2 k3):
        /// another size, field of view or lens than the database's (e.g. perf/cameras/); it must
        /// cover the database camera's view after undistortion. Default: the database camera with
        /// mild barrel distortion.
        #[arg(long)]
        camera: Option<PathBuf>,
    },
    /// Run the multi-process pipeline (capture, global-encode, retrieve, local-match, pnp, sink over
    /// iceoryx2 shared memory) from a pipeline config, supervise it, and print a per-stage summary
    /// and latency profile on exit. See launch/README.md for the config.
    #[command(allow_negative_numbers = true)]
    Launch {
        #[arg(long)]
        config: PathBuf,
        /// Serve the live map view for field tests on this address (default 127.0.0.1:8080 when
        /// given without one): open http://ADDR/ in a browser to see each fix as it arrives over
        /// the area's ortho, the MAVLink bridge's filtered position and health, and the latency
        /// per stage. A read-only subscriber (it never slows the pipeline); loopback unless you
        /// name another interface. Overrides the config's `[view] listen`.
        #[arg(long, value_name = "ADDR:PORT", num_args = 0..=1, default_missing_value = "127.0.0.1:8080")]
        view: Option<std::net::SocketAddr>,
    },
    /// Per-stage latency percentiles, queueing, throughput and drops of a pipeline run (its output
    /// folder); writes trace.json (Chrome/Perfetto, one track per stage).
    #[command(allow_negative_numbers = true)]
    Profile {
        /// The pipeline's output folder (holding timings.csv).
        dir: PathBuf,
        /// The run's database: also (re)write DIR/report.html (the fixes on the map, the frames, the
        /// stages' latency and timeline; the pipeline's sink writes one itself at shutdown).
        #[arg(long)]
        db: Option<PathBuf>,
        /// The query set's truth.csv, for the report.
        #[arg(long, requires = "db")]
        truth: Option<PathBuf>,
    },
    /// Check an area's maps before building: CRS and units, overlap with the search grid, resolution,
    /// nodata, implausible heights, and the ortho's co-registration with the surface model.
    ///
    /// Reads the config's ortho and surface model (anything GDAL reads, a VRT of many tiles too) and
    /// prints what it found: problems (that would make a bad database; exit code 3), warnings and
    /// notes, each with the threshold it used. Writes a preview PNG: the ortho with missing heights in
    /// red, the search area in yellow, the grid positions (cyan; red where no map lies under them) and
    /// the problems. Nothing is built.
    #[command(allow_negative_numbers = true)]
    CheckMap {
        #[arg(long)]
        config: PathBuf,
        /// The preview PNG.
        #[arg(long, default_value = "check-map.png")]
        preview: PathBuf,
        /// Also write the report as JSON here.
        #[arg(long)]
        json: Option<PathBuf>,
    },
    /// Write a run's fixes for GIS and ground-station tools: GeoJSON (RFC 7946), KML and GPX.
    ///
    /// Reads RUN/poses.csv (written by `localize` and by the pipeline's sink) and, with --truth (or a
    /// truth.csv in RUN), the true positions. GeoJSON: one feature per frame (`kind` = fix; rejected
    /// frames without geometry, `status` says why), the track of accepted fixes, each fix's horizontal
    /// 1-sigma circle (radius sigma_h_m, the radial RMS it claims) and the truth's points and track;
    /// KML: the same as folders (rejected frames left out); GPX: the fixes as waypoints and the tracks
    /// of fixes and truth. Longitude/latitude in WGS84, heights as poses.csv gives them (metres above
    /// the WGS84 ellipsoid).
    #[command(allow_negative_numbers = true)]
    Export {
        /// The run's output folder (holding poses.csv).
        run: PathBuf,
        /// The query set's truth.csv (image,lat,lon,alt_m,...); default: RUN/truth.csv when present.
        #[arg(long)]
        truth: Option<PathBuf>,
        /// Folder for the files (default: RUN).
        #[arg(long)]
        out: Option<PathBuf>,
        /// Formats to write (comma-separated): geojson, kml, gpx.
        #[arg(long, value_delimiter = ',', default_value = "geojson,kml,gpx", value_parser = parse_format)]
        format: Vec<geoloc_core::export::Format>,
        /// File name stem: STEM.geojson, STEM.kml, STEM.gpx.
        #[arg(long, default_value = "fixes")]
        stem: String,
    },
    /// Run the built-in demo: synthetic area, database, simulated flight, localization, report.
    #[command(allow_negative_numbers = true)]
    Demo {
        /// Output folder.
        #[arg(long, default_value = "demo-out")]
        out: PathBuf,
        /// Localize through the multi-process pipeline instead of in one process.
        #[arg(long)]
        pipeline: bool,
        /// With --pipeline: also run the flight-controller bridge, sending GPS_INPUT (and HEARTBEAT)
        /// to this MAVLink endpoint, e.g. udp:127.0.0.1:14550 for a ground station (QGroundControl,
        /// MAVProxy) or serial:/dev/ttyTHS0:921600. The flight is then flown at 12 m/s, a frame every
        /// 6 m, replayed in real time at 2 Hz (about 2.5 minutes).
        #[arg(long, value_name = "ENDPOINT", requires = "pipeline")]
        mavlink: Option<String>,
        /// Local features (sift or orb need no model files).
        #[arg(long, default_value = "sift", value_parser = parse_local)]
        features: LocalKind,
    },
}

/// `--shard I/N` or `--shard auto`.
#[derive(Debug, Clone, Copy)]
enum ShardArg {
    Fixed(usize, usize),
    Auto,
}

fn parse_shard_arg(s: &str) -> Result<ShardArg, String> {
    if s.trim() == "auto" {
        return Ok(ShardArg::Auto);
    }
    parse_shard(s).map(|(i, n)| ShardArg::Fixed(i, n))
}

fn parse_shard(s: &str) -> Result<(usize, usize), String> {
    let (a, b) = s.split_once('/').ok_or("expected I/N, e.g. 0/4")?;
    let i: usize = a.trim().parse().map_err(|_| "I must be a number")?;
    let n: usize = b.trim().parse().map_err(|_| "N must be a number")?;
    if n == 0 || i >= n {
        return Err(format!("shard index {i} must be below the count {n}"));
    }
    Ok((i, n))
}

/// A keypoint budget: 16..=4096 (what a stage message can carry).
fn parse_local(s: &str) -> Result<LocalKind, String> {
    match s {
        "sift" => Ok(LocalKind::Sift),
        "orb" => Ok(LocalKind::Orb),
        "xfeat" => Ok(LocalKind::Xfeat),
        "aliked" => Ok(LocalKind::Aliked),
        _ => Err(format!(
            "unknown local features '{s}' (sift, orb, xfeat, aliked)"
        )),
    }
}

fn init_tracing() {
    let filter =
        tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "warn".into());
    tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .init();
}

fn main() -> ExitCode {
    init_tracing();
    let cli = Cli::parse();
    match run(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::from(exit_code(&e))
        }
    }
}

/// The exit code of a failed command (see `geoloc --help`): 2 bad input (do not retry), 75 an I/O
/// error that may pass (retry), 143 stopped by SIGTERM/SIGINT with checkpoints kept, 1 otherwise.
fn exit_code(e: &anyhow::Error) -> u8 {
    for c in e.chain() {
        if let Some(b) = c.downcast_ref::<BuildError>() {
            return b.exit_code();
        }
        if let Some(g) = c.downcast_ref::<geoloc_core::Error>() {
            return match g {
                geoloc_core::Error::Io { source, .. } => geoloc_db_builder::io_exit_code(source),
                _ => 2,
            };
        }
        if c.downcast_ref::<CheckFailed>().is_some() {
            return 3;
        }
        if let Some(l) = c.downcast_ref::<geoloc_launch::LaunchError>() {
            if matches!(
                l,
                geoloc_launch::LaunchError::Config(_)
                    | geoloc_launch::LaunchError::PipelineConfig(_)
            ) {
                return 2;
            }
        }
    }
    1
}

fn run(cli: Cli) -> Result<()> {
    match cli.cmd {
        Cmd::BuildDb {
            config,
            out,
            resume,
            shard,
            codebook_only,
            codebook,
            plan,
            target_hours,
            cpus_per_task,
            shards,
            plan_sample,
            json,
            exec,
        } => {
            let mut cfg = AreaConfig::from_file(&config)?;
            cfg.execution = exec;
            if plan {
                let p = geoloc_db_builder::plan(
                    &cfg,
                    &geoloc_db_builder::PlanOptions {
                        sample_views: plan_sample,
                        target_hours,
                        cpus_per_task,
                        shards,
                    },
                )?;
                if json {
                    println!("{}", serde_json::to_string_pretty(&p)?);
                } else {
                    print_plan(&p);
                }
                return Ok(());
            }
            let out = out.context("--out is required")?;
            if codebook_only {
                if out.exists() {
                    anyhow::bail!("{} already exists; choose another --out", out.display());
                }
                if geoloc_db_builder::train_shared_codebook(&cfg, &out, true)? {
                    println!("codebook: {}", out.display());
                } else {
                    println!("codebook: none needed (the global descriptor is not VLAD); nothing written");
                }
                return Ok(());
            }
            let (shard, auto) = match shard {
                None => (None, false),
                Some(ShardArg::Fixed(i, n)) => (Some((i, n)), false),
                Some(ShardArg::Auto) => (
                    Some(geoloc_db_builder::shard::shard_from_env(|k| {
                        std::env::var(k).ok()
                    })?),
                    true,
                ),
            };
            let out = geoloc_db_builder::shard::shard_out(&out, shard, auto)?;
            // SIGTERM (Slurm/Kubernetes preemption, scancel: often delivered twice, to the job
            // script and to this process) and Ctrl-C stop at the next checkpoint; a second Ctrl-C
            // exits at once.
            let stop = Arc::new(AtomicBool::new(false));
            signal_hook::flag::register_conditional_shutdown(
                signal_hook::consts::SIGINT,
                130,
                Arc::clone(&stop),
            )?;
            for sig in [signal_hook::consts::SIGTERM, signal_hook::consts::SIGINT] {
                signal_hook::flag::register(sig, Arc::clone(&stop))?;
            }
            if let Some((i, n)) = shard {
                eprintln!("build-db: shard {i}/{n} -> {}", out.display());
            }
            let r = build(
                &cfg,
                &BuildOptions {
                    out: out.clone(),
                    resume,
                    shard,
                    progress: true,
                    stop: Some(stop),
                    codebook,
                },
            )?;
            print_build(&r);
            Ok(())
        }
        Cmd::MergeDb { out, shards } => {
            let m = geoloc_db_builder::merge::merge(&shards, &out)?;
            println!(
                "merged {} shards into {}: {} views",
                shards.len(),
                out.display(),
                m.views
            );
            Ok(())
        }
        Cmd::IndexDb {
            db,
            out,
            dims,
            nlist,
        } => {
            let d = geoloc_core::db::Database::open(&db)?;
            let t = std::time::Instant::now();
            eprintln!(
                "indexing {} retrievable views of {} ...",
                d.retrievable().len(),
                db.display()
            );
            let settings = geoloc_core::index::IndexSettings {
                build: geoloc_core::index::IndexBuild::Always,
                dims,
                nlist,
                ..Default::default()
            };
            let m = d.write_with_index(&out, &settings)?;
            let l = m.index.context("index missing after writing")?;
            let bytes = m.files.get("index.bin").map_or(0, |e| e.bytes);
            println!(
                "{}: {} views indexed, {} dims, {} lists, {} probed by default, {:.0} B per view, {:.1} s",
                out.display(),
                l.entries,
                l.dims,
                l.nlist,
                l.nprobe,
                bytes as f64 / l.entries.max(1) as f64,
                t.elapsed().as_secs_f64()
            );
            Ok(())
        }
        Cmd::DbInfo {
            dir,
            json,
            no_verify,
        } => db_info(&dir, json, !no_verify),
        Cmd::Render {
            config,
            demo,
            lat,
            lon,
            alt_agl,
            heading,
            tilt,
            roll,
            out,
        } => {
            let cfg = match (demo, config) {
                (true, _) => config::demo_config(LocalKind::Sift),
                (false, Some(p)) => AreaConfig::from_file(&p)?,
                (false, None) => bail!("give --config or --demo"),
            };
            render_one(&cfg, lat, lon, alt_agl, heading, tilt, roll, &out)
        }
        Cmd::Demo {
            out,
            features,
            pipeline,
            mavlink,
        } => demo(&out, features, pipeline, mavlink.as_deref()),
        Cmd::Launch { config, view } => launch(&config, view).map(|_| ()),
        Cmd::CheckMap {
            config,
            preview,
            json,
        } => check_map(&config, &preview, json.as_deref()),
        Cmd::Export {
            run,
            truth,
            out,
            format,
            stem,
        } => export(&run, truth.as_deref(), out.as_deref(), &format, &stem),
        Cmd::Profile { dir, db, truth } => {
            let p = geoloc_services::profile::profile(&dir.join("timings.csv"))?;
            print!("{}", geoloc_services::profile::format_profile(&p));
            geoloc_services::profile::write_trace(
                &dir.join("timings.csv"),
                &dir.join("trace.json"),
            )?;
            println!("trace: {}", dir.join("trace.json").display());
            if let Some(db) = db {
                let db = Database::open(&db)?;
                let truth = match truth {
                    Some(t) => geoloc_core::queryset::read_truth(&t)?,
                    None => Default::default(),
                };
                let extras = geoloc_services::profile::report_extras(
                    &dir.join("timings.csv"),
                    &format!("geoloc pipeline: {}", dir.display()),
                )?;
                let report = dir.join("report.html");
                geoloc_core::report::write_report(
                    &report,
                    &db,
                    &geoloc_core::export::read_poses(&dir.join("poses.csv"))?,
                    &truth,
                    &extras,
                )?;
                println!("report: {}", report.display());
            }
            Ok(())
        }
        Cmd::Localize {
            db,
            queries,
            out,
            top_n,
            no_tracking,
            attitude,
            no_attitude,
            attitude_from_photo,
            photo_attitude_sigma_deg,
            loc,
        } => {
            let top_n = if top_n.is_empty() {
                vec![loc.top_n]
            } else {
                top_n
            };
            let cfg = LocalizerConfig {
                top_n: top_n[0],
                ..loc
            };
            let att = match (attitude, no_attitude, attitude_from_photo) {
                (_, _, true) => AttitudeChoice::Photo(photo_attitude_sigma_deg),
                (Some(p), _, _) => AttitudeChoice::File(p),
                (None, true, _) => AttitudeChoice::None,
                (None, false, _) => AttitudeChoice::QuerySet,
            };
            localize(&db, &queries, &out, &top_n, !no_tracking, cfg, att).map(|_| ())
        }
        Cmd::SimulateFlight {
            config,
            demo,
            out,
            frames,
            seed,
            altitude,
            altitude_swing,
            tilt_min,
            tilt_max,
            off_nominal,
            clean,
            attitude_noise_deg,
            camera,
        } => {
            let cfg = match (demo, config) {
                (true, _) => config::demo_config(LocalKind::Sift),
                (false, Some(p)) => AreaConfig::from_file(&p)?,
                (false, None) => bail!("give --config or --demo"),
            };
            let t = &cfg.grid.tilts_deg;
            let (t_lo, t_hi) = if off_nominal {
                let lo = t.iter().copied().fold(90.0, f64::min);
                let hi = t.iter().copied().fold(0.0, f64::max);
                ((lo - 20.0).max(5.0), (hi + 20.0).min(90.0))
            } else {
                (30.0, 60.0)
            };
            let opts = FlightOptions {
                frames,
                seed,
                altitude_agl_m: altitude,
                altitude_swing,
                altitude_factors: off_nominal.then_some([0.7, 1.5]),
                tilt_min_deg: tilt_min.unwrap_or(t_lo),
                tilt_max_deg: tilt_max.unwrap_or(t_hi),
                realistic: !clean,
                attitude_noise_deg: (attitude_noise_deg > 0.0).then_some(attitude_noise_deg),
                camera: camera
                    .map(|p| geoloc_core::queryset::CameraFile::read(&p))
                    .transpose()?,
                ..FlightOptions::default()
            };
            let r = simulate_flight(&cfg, &out, &opts)?;
            println!(
                "simulated {} frames over {:.0} m into {}",
                r.frames,
                r.length_m,
                out.display()
            );
            Ok(())
        }
    }
}

/// A non-negative, finite number (metres or degrees).
fn parse_sigma_deg(s: &str) -> Result<f64, String> {
    match s.parse::<f64>() {
        Ok(v) if v.is_finite() && v > 0.0 && v <= 45.0 => Ok(v),
        _ => Err(format!("'{s}' is not an angle in (0, 45] degrees")),
    }
}

fn parse_metres(s: &str) -> Result<f64, String> {
    match s.parse::<f64>() {
        Ok(v) if v.is_finite() && v >= 0.0 => Ok(v),
        _ => Err(format!("'{s}' is not a number >= 0")),
    }
}
