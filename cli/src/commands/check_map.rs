//! geoloc check-map: the area's maps checked before a build (the report, the preview, exit 3 on a problem).

use crate::*;

/// `geoloc check-map`: the report, the preview, exit code 3 on problems.
pub(crate) fn check_map(config: &Path, preview: &Path, json: Option<&Path>) -> Result<()> {
    use geoloc_db_builder::check_map::Severity;
    let cfg = AreaConfig::from_file(config)?;
    eprintln!("check-map: reading the maps of {}", config.display());
    let r = geoloc_db_builder::check_map::check_map(&cfg, Some(preview))?;
    for (role, x) in [("ortho", &r.ortho), ("surface model", &r.dem)] {
        if let Some(x) = x {
            println!(
                "{role}: {} ({}x{} px, {} band(s)), CRS {}{}, {} units, {:.3} m per pixel{}{}",
                x.path.display(),
                x.size.0,
                x.size.1,
                x.bands,
                x.crs,
                x.epsg.map(|c| format!(" (EPSG:{c})")).unwrap_or_default(),
                x.linear_unit,
                x.pixel_size_m,
                if role == "surface model" {
                    format!(
                        ", heights in '{}'",
                        if x.band_unit.is_empty() {
                            "(none declared)"
                        } else {
                            &x.band_unit
                        }
                    )
                } else {
                    String::new()
                },
                x.nodata_share
                    .map(|s| format!(", {:.1} % without data", 100.0 * s))
                    .unwrap_or_default()
            );
        }
    }
    if let (Some(g), Some(u)) = (r.render_gsd_m, r.ortho_used_m) {
        println!(
            "renders: {g:.3} m per pixel at the lowest altitude; ortho used at {u:.3} m per pixel"
        );
    }
    if let Some((lo, hi)) = r.heights_m {
        println!("heights: {lo:.1} .. {hi:.1} m");
    }
    if r.positions > 0 {
        println!(
            "grid: {} positions, {:.1} % with map under them",
            r.positions,
            100.0 * r.positions_covered
        );
    }
    for f in &r.findings {
        let tag = match f.severity {
            Severity::Problem => "PROBLEM",
            Severity::Warning => "warning",
            Severity::Note => "note",
        };
        println!("{tag} [{}]: {}", f.code, f.message);
    }
    if let Some(p) = &r.preview {
        println!("preview: {}", p.display());
    }
    if let Some(j) = json {
        let text = serde_json::to_string_pretty(&r)?;
        std::fs::write(j, text).with_context(|| format!("writing {}", j.display()))?;
        println!("report: {}", j.display());
    }
    if r.has_problems() {
        eprintln!("check-map: problems found: a database built from these maps would be bad");
        return Err(CheckFailed.into());
    }
    println!("check-map: no problems");
    Ok(())
}

/// `check-map` found problems (exit code 3).
#[derive(Debug)]
pub(crate) struct CheckFailed;

impl std::fmt::Display for CheckFailed {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("the maps have problems (see above)")
    }
}

impl std::error::Error for CheckFailed {}
