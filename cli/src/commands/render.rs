//! geoloc render: one view of the map rendered to colour and depth.

use crate::*;

#[allow(clippy::too_many_arguments)]
pub(crate) fn render_one(
    cfg: &AreaConfig,
    lat: Option<f64>,
    lon: Option<f64>,
    alt_agl: f64,
    heading: f64,
    tilt: f64,
    roll: f64,
    out: &Path,
) -> Result<()> {
    let cam = cfg.camera()?;
    let map = load_map(cfg, &cam)?;
    let poly = cfg.area_polygon();
    let n = poly.len() as f64;
    let lat = lat.unwrap_or(poly.iter().map(|p| p[0]).sum::<f64>() / n);
    let lon = lon.unwrap_or(poly.iter().map(|p| p[1]).sum::<f64>() / n);
    let e = map.frame.to_enu(Geodetic {
        lat_deg: lat,
        lon_deg: lon,
        alt_m: 0.0,
    });
    let ground = map
        .ground_height(e[0], e[1], (alt_agl * 0.5).max(5.0))
        .ok_or_else(|| {
            geoloc_core::Error::Config(format!(
                "no ground below {lat:.6}, {lon:.6} (outside the map's DEM)"
            ))
        })?;
    let pose = Pose {
        position: [e[0], e[1], ground + alt_agl],
        heading_deg: heading,
        tilt_deg: tilt,
        roll_deg: roll,
    };
    let t = std::time::Instant::now();
    let r = render(
        &map,
        &cam,
        &pose,
        &RenderOptions {
            max_range_m: cfg.render.max_range_m,
            ..RenderOptions::default()
        },
    );
    let ms = t.elapsed().as_secs_f64() * 1e3;
    let png = out.with_extension("png");
    let exr = PathBuf::from(format!("{}_depth.exr", out.display()));
    RgbImage::new(r.width, r.height, r.rgb.clone())?.write(&png)?;
    write_depth_exr(&exr, &r)?;
    println!(
        "rendered {}x{} in {ms:.1} ms, {:.1} % valid -> {} and {}",
        r.width,
        r.height,
        r.valid_fraction() * 100.0,
        png.display(),
        exr.display()
    );
    Ok(())
}
