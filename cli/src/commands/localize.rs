//! geoloc localize: every image of a query set against a database, with evaluation.

use crate::*;

/// Where `localize` takes attitude priors from.
pub(crate) enum AttitudeChoice {
    QuerySet,
    File(PathBuf),
    None,
    /// From each photo's XMP gimbal angles, with this sigma (deg).
    Photo(f64),
}

pub(crate) fn localize(
    db: &Path,
    queries: &Path,
    out: &Path,
    top_n: &[usize],
    tracking: bool,
    cfg: LocalizerConfig,
    attitude: AttitudeChoice,
) -> Result<Summary> {
    if top_n.is_empty() || top_n.contains(&0) {
        bail!("--top-n needs positive numbers");
    }
    let qs = QuerySet::open(queries)?;
    let qs = match attitude {
        AttitudeChoice::QuerySet => qs,
        AttitudeChoice::File(p) => qs.with_attitude(Some(&p))?,
        AttitudeChoice::None => qs.with_attitude(None)?,
        AttitudeChoice::Photo(sigma) => {
            let qs = qs.with_photo_attitude(sigma);
            println!(
                "attitude from the photos' metadata: {} of {} photos carry one (sigma {sigma} deg)",
                qs.attitude.len(),
                qs.images.len()
            );
            qs
        }
    };
    if qs.images.is_empty() {
        bail!(
            "{} has no PNG or JPEG images",
            queries.join("images").display()
        );
    }
    let mut loc = Localizer::open(db, cfg)?;
    let bar = indicatif::ProgressBar::new(qs.images.len() as u64);
    bar.set_style(
        indicatif::ProgressStyle::with_template(
            "  localize [{bar:40}] {pos}/{len} frames, {per_sec}, eta {eta}",
        )
        .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar())
        .progress_chars("=> "),
    );
    let rows = run_query_set(&mut loc, &qs, top_n, tracking, |k, _| {
        bar.set_position(k as u64)
    })?;
    bar.finish_and_clear();
    let s = write_outputs(&loc.db, &qs, out, top_n, &rows)?;
    let times: Vec<geoloc_core::localize::StageTimes> = rows
        .first()
        .map(|r| {
            r.iter()
                .filter_map(|r| r.fix.as_ref().map(|f| f.times))
                .collect()
        })
        .unwrap_or_default();
    let report = out.join("report.html");
    geoloc_core::report::write_report(
        &report,
        &loc.db,
        &geoloc_core::export::read_poses(&out.join("poses.csv"))?,
        &qs.truth,
        &geoloc_core::report::ReportExtras {
            title: format!("geoloc localize: {}", queries_label(&qs)),
            stages: geoloc_core::report::stage_latency_of(&times),
            timeline: Vec::new(),
            notes: vec![format!("database {}", loc.db.dir.display())],
        },
    )?;
    let f = |v: Option<f64>| v.map(|x| format!("{x:.2}")).unwrap_or_else(|| "-".into());
    println!("localized {} frames -> {}", qs.images.len(), out.display());
    println!("  top-n  accepted  <=5m  5-10m  FALSE>10m  rejected  recall@5m  rmse3d  rmse2d  median3d  p90_3d  latency_ms");
    for m in &s.per_top_n {
        println!(
            "  {:>5}  {:>4}/{:<4} {:>4}  {:>5}  {:>9}  {:>8} {:>9.1}%  {:>6}  {:>6}  {:>8}  {:>6}  {:>9.1}",
            m.top_n,
            m.accepted,
            m.queries,
            m.correct_accepts,
            m.marginal_accepts,
            m.false_accepts,
            m.rejected,
            m.recall_5m * 100.0,
            f(m.rmse_3d_m),
            f(m.rmse_2d_m),
            f(m.median_err_3d_m),
            f(m.p90_err_3d_m),
            m.mean_latency_ms
        );
    }
    if !s.main.reject_reasons.is_empty() {
        let r: Vec<String> = s
            .main
            .reject_reasons
            .iter()
            .map(|(k, v)| format!("{k} {v}"))
            .collect();
        println!("  not accepted (top-{}): {}", s.main.top_n, r.join(", "));
    }
    if s.retrieval.frames > 0 {
        let r: Vec<String> = s
            .retrieval
            .recall_at
            .iter()
            .map(|(k, v)| format!("@{k} {:.0}%", v * 100.0))
            .collect();
        println!(
            "  retrieval recall (a view the truth camera sees, {} frames): {}",
            s.retrieval.frames,
            r.join("  ")
        );
    }
    let t = &s.main.mean_stage_ms;
    println!(
        "  stages (mean ms): prepare {:.1}, local {:.1}, global {:.1}, retrieve {:.2}, match {:.1}, pnp {:.1}",
        t.prepare_ms, t.local_ms, t.global_ms, t.retrieve_ms, t.match_ms, t.pnp_ms
    );
    println!("  report: {}", report.display());
    Ok(s)
}

/// The query set's folder name, for titles.
pub(crate) fn queries_label(qs: &QuerySet) -> String {
    qs.dir
        .file_name()
        .map(|n| n.to_string_lossy().to_string())
        .unwrap_or_else(|| qs.dir.display().to_string())
}
