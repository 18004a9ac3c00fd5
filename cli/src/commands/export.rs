//! geoloc export: a run's fixes as GeoJSON, KML and GPX.

use crate::*;

pub(crate) fn parse_format(s: &str) -> Result<geoloc_core::export::Format, String> {
    geoloc_core::export::Format::parse(s)
        .ok_or_else(|| format!("unknown format `{s}` (geojson, kml or gpx)"))
}

/// `geoloc export`: a run's poses.csv (and truth) as GeoJSON, KML and GPX.
pub(crate) fn export(
    run: &Path,
    truth: Option<&Path>,
    out: Option<&Path>,
    formats: &[geoloc_core::export::Format],
    stem: &str,
) -> Result<()> {
    // Bad input is exit code 2, as everywhere (a geoloc_core::Error).
    let bad = |path: &Path, msg: String| geoloc_core::Error::Output {
        path: path.to_path_buf(),
        msg,
    };
    let poses = run.join("poses.csv");
    if !poses.is_file() {
        return Err(bad(
            run,
            "has no poses.csv: give the output folder of `geoloc localize` or of a pipeline run"
                .into(),
        )
        .into());
    }
    if stem.is_empty() || stem.contains('/') {
        return Err(bad(Path::new(stem), "--stem must be a plain file name".into()).into());
    }
    let rows = geoloc_core::export::read_poses(&poses)?;
    let truth_path = truth
        .map(Path::to_path_buf)
        .or_else(|| Some(run.join("truth.csv")).filter(|p| p.is_file()));
    let truth = match &truth_path {
        Some(p) => geoloc_core::queryset::read_truth(p)?,
        None => Default::default(),
    };
    let matched = rows
        .iter()
        .filter(|r| geoloc_core::export::lookup_truth(&truth, &r.image).is_some())
        .count();
    if let (Some(t), 0, false) = (&truth_path, matched, rows.is_empty()) {
        return Err(bad(
            t,
            format!(
                "no image of {} has a row here (rows match by file name or stem)",
                poses.display()
            ),
        )
        .into());
    }
    let e = geoloc_core::export::export(&rows, &truth, out.unwrap_or(run), stem, formats)?;
    println!(
        "{} frames, {} accepted{}",
        e.frames,
        e.accepted,
        if truth_path.is_some() {
            format!(", {} with truth", e.with_truth)
        } else {
            String::new()
        }
    );
    for f in &e.files {
        println!("wrote {}", f.display());
    }
    Ok(())
}
