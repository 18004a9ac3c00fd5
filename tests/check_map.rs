//! `geoloc check-map` on the real maps of `../shared/data` (clean) and on deliberately broken copies
//! it must catch (an ortho shifted against the surface model, heights of undeclared unit in a feet
//! CRS, an area off the maps, an ortho flipped upside down), and many GeoTIFF tiles as one map
//! through a GDAL VRT.

use std::path::{Path, PathBuf};

use gdal::raster::Buffer;
use gdal::Dataset;
use geoloc_tests::*;
use serde_json::Value;

/// Runs check-map; returns (exit code, stdout, the JSON report).
fn check(config: &Path, dir: &Path) -> (i32, String, Value) {
    let json = dir.join("report.json");
    let preview = dir.join("preview.png");
    let o = geoloc(&[
        "check-map",
        "--config",
        s(config),
        "--preview",
        s(&preview),
        "--json",
        s(&json),
    ]);
    let out = String::from_utf8_lossy(&o.stdout).to_string();
    let err = String::from_utf8_lossy(&o.stderr).to_string();
    assert!(!err.contains("panicked"), "{err}");
    let code = o.status.code().unwrap_or(-1);
    eprintln!("{out}\n{err}");
    let v = if json.is_file() {
        serde_json::from_str(&std::fs::read_to_string(&json).expect("json")).expect("report")
    } else {
        Value::Null
    };
    (code, out, v)
}

fn findings<'a>(v: &'a Value, code: &str) -> Vec<&'a Value> {
    v["findings"]
        .as_array()
        .map(|a| a.iter().filter(|f| f["code"] == code).collect())
        .unwrap_or_default()
}

fn severity(v: &Value, code: &str) -> Vec<String> {
    findings(v, code)
        .iter()
        .map(|f| f["severity"].as_str().unwrap_or("").to_string())
        .collect()
}

/// A config over the Caliterra maps at `ortho` and `dem`, the easy area.
fn caliterra_config(dir: &Path, ortho: &Path, dem: &Path, area: Option<&str>) -> PathBuf {
    let text =
        std::fs::read_to_string(repo_root().join("perf/areas/caliterra.toml")).expect("config");
    let mut text = text
        .replace(
            "ortho = \"../../../shared/data/caliterra/ortho.tif\"",
            &format!("ortho = \"{}\"", ortho.display()),
        )
        .replace(
            "dem = \"../../../shared/data/caliterra/dsm.tif\"",
            &format!("dem = \"{}\"", dem.display()),
        )
        .replace("models_dir = \"../../../shared/models\"", "");
    text = text.replace("local = \"xfeat\"", "local = \"sift\"");
    if let Some(a) = area {
        let start = text.find("area = {").expect("area");
        let end = start + text[start..].find('\n').expect("eol");
        text.replace_range(start..end, a);
    }
    let p = dir.join("area.toml");
    std::fs::write(&p, text).expect("write");
    p
}

/// Caliterra's centre (lat, lon).
const CALITERRA: (f64, f64) = (30.1711, -98.0896);

/// Copies the first three bands of a raster into a new GeoTIFF (same georeferencing), the rows
/// reversed when `flip`, the origin moved by `shift_m` (east, north; metres near `at`, lat/lon).
fn copy_raster(src: &Path, dst: &Path, flip: bool, shift_m: [f64; 2], at: (f64, f64)) {
    let ds = Dataset::open(src).expect("open");
    let (w, h) = ds.raster_size();
    let n = ds.raster_count().min(3);
    let drv = gdal::DriverManager::get_driver_by_name("GTiff").expect("GTiff");
    let mut out = drv
        .create_with_band_type::<u8, _>(dst, w, h, n)
        .expect("create");
    let mut gt = ds.geo_transform().expect("gt");
    // Metres to CRS units by the pixel's size in both.
    let info = geoloc_core::maploader::describe_raster(src, at).expect("describe");
    let (ux, uy) = (gt[1] / info.pixel_size_m, gt[5].abs() / info.pixel_size_m);
    gt[0] += shift_m[0] * ux;
    gt[3] += shift_m[1] * uy;
    out.set_geo_transform(&gt).expect("gt");
    out.set_spatial_ref(&ds.spatial_ref().expect("srs"))
        .expect("srs");
    for b in 1..=n {
        let band = ds.rasterband(b).expect("band");
        let buf = band
            .read_as::<u8>((0, 0), (w, h), (w, h), None)
            .expect("read");
        let mut data = buf.data().to_vec();
        if flip {
            let rows: Vec<Vec<u8>> = data.chunks(w).map(<[u8]>::to_vec).collect();
            data = rows.into_iter().rev().flatten().collect();
        }
        let mut ob = out.rasterband(b).expect("band");
        let mut buf = Buffer::new((w, h), data);
        ob.write((0, 0), (w, h), &mut buf).expect("write");
    }
}

#[test]
fn check_map_passes_the_real_maps_and_catches_broken_copies() {
    let Some(shared) = require_shared() else {
        return;
    };
    let cal = shared.join("data/caliterra");
    let (ortho, dsm) = (cal.join("ortho.tif"), cal.join("dsm.tif"));
    let tmp = tempfile::tempdir().expect("tmp");

    // Clean: the real Caliterra maps as they are (a construction site: little relief, so the edge
    // correlation is weak and its estimate is reported, not trusted).
    let d = tmp.path().join("clean");
    std::fs::create_dir_all(&d).expect("dir");
    let (code, out, v) = check(&caliterra_config(&d, &ortho, &dsm, None), &d);
    assert_eq!(code, 0, "{out}");
    assert!(out.contains("check-map: no problems"), "{out}");
    assert_ne!(severity(&v, "coregistration"), ["problem"], "{v}");
    let est = |v: &Value| {
        let c = &v["coregistration"]["shift_m"];
        (c[0].as_f64().expect("e"), c[1].as_f64().expect("n"))
    };
    let clean = est(&v);
    assert!(
        v["positions_covered"].as_f64().expect("covered") > 0.9,
        "{v}"
    );
    let png = opencv::imgcodecs::imread(s(&d.join("preview.png")), opencv::imgcodecs::IMREAD_COLOR)
        .expect("preview");
    use opencv::prelude::MatTraitConst;
    // Readable: 1024 pixels wide whatever the ortho's resolution.
    assert!(
        png.cols() >= 1000 && png.rows() > 100,
        "preview {}x{}",
        png.cols(),
        png.rows()
    );
    let mean = opencv::core::mean(&png, &opencv::core::no_array()).expect("mean");
    assert!(
        mean[0] + mean[1] + mean[2] > 30.0,
        "the preview is blank: {mean:?}"
    );
    // ... also from an ortho averaged to 2 m (the preview upsamples it, not 1 pixel per 2 m).
    let d2 = tmp.path().join("coarse");
    std::fs::create_dir_all(&d2).expect("dir");
    let cfg = caliterra_config(&d2, &ortho, &dsm, None);
    let text = std::fs::read_to_string(&cfg)
        .expect("config")
        .replace("[map]\n", "[map]\northo_resolution_m = 2.0\n");
    std::fs::write(&cfg, text).expect("write");
    let (code, out, _) = check(&cfg, &d2);
    assert!(code == 0 || code == 3, "{out}");
    let png =
        opencv::imgcodecs::imread(s(&d2.join("preview.png")), opencv::imgcodecs::IMREAD_COLOR)
            .expect("preview");
    assert!(
        png.cols() >= 1000,
        "preview of a 2 m ortho {}x{}",
        png.cols(),
        png.rows()
    );

    // The ortho moved 5 m east and 3 m south of the surface model: the estimate moves with it.
    let d = tmp.path().join("shifted");
    std::fs::create_dir_all(&d).expect("dir");
    let shifted = d.join("ortho.tif");
    copy_raster(&ortho, &shifted, false, [5.0, -3.0], CALITERRA);
    let (_, out, v) = check(&caliterra_config(&d, &shifted, &dsm, None), &d);
    let moved = est(&v);
    let (de, dn) = (moved.0 - clean.0, moved.1 - clean.1);
    assert!(
        (de - 5.0).abs() < 1.5 && (dn + 3.0).abs() < 1.5,
        "moved by {de:.2}, {dn:.2}: {out}"
    );
    // The unshifted three-band copy estimates what the original does: it is the shift that moved it.
    let d2 = tmp.path().join("copy");
    std::fs::create_dir_all(&d2).expect("dir");
    let copy = d2.join("ortho.tif");
    copy_raster(&ortho, &copy, false, [0.0, 0.0], CALITERRA);
    let (code, out, v) = check(&caliterra_config(&d2, &copy, &dsm, None), &d2);
    assert_eq!(code, 0, "{out}");
    let same = est(&v);
    assert!(
        (same.0 - clean.0).hypot(same.1 - clean.1) < 0.5,
        "{same:?} vs {clean:?}"
    );

    // The ortho flipped upside down: its edges no longer lie on the surface model's.
    let d = tmp.path().join("flipped");
    std::fs::create_dir_all(&d).expect("dir");
    let flipped = d.join("ortho.tif");
    copy_raster(&ortho, &flipped, true, [0.0, 0.0], CALITERRA);
    let (_, out, v) = check(&caliterra_config(&d, &flipped, &dsm, None), &d);
    let sev = severity(&v, "coregistration");
    assert!(
        sev == ["problem"] || sev == ["warning"],
        "a flipped ortho passed: {out}"
    );

    // Heights without a unit in a CRS in feet: refused until the unit is declared.
    let d = tmp.path().join("feet");
    std::fs::create_dir_all(&d).expect("dir");
    let cfg = geoloc_db_builder::AreaConfig::from_file(&caliterra_config(&d, &ortho, &dsm, None))
        .expect("config");
    let map = geoloc_db_builder::load_map(&cfg, &cfg.camera().expect("camera")).expect("map");
    for (units, want) in [("ft", 3), ("m", 0)] {
        let (o, h) = (
            d.join(format!("o-{units}.tif")),
            d.join(format!("h-{units}.tif")),
        );
        geoloc_core::maploader::write_geotiff(&map, &o, &h, units).expect("write");
        let (code, out, v) = check(&caliterra_config(&d, &o, &h, None), &d);
        assert_eq!(code, want, "{units}: {out}");
        let sev = severity(&v, "heights_unit");
        if units == "ft" {
            assert_eq!(sev, ["problem"], "{out}");
        } else {
            assert_eq!(sev, ["note"], "{out}");
        }
    }

    // The search area 5 km away from the maps.
    let d = tmp.path().join("elsewhere");
    std::fs::create_dir_all(&d).expect("dir");
    let area = "area = { min_lat = 30.21065, min_lon = -98.09044, max_lat = 30.21166, max_lon = -98.08889 }";
    let (code, out, v) = check(&caliterra_config(&d, &ortho, &dsm, Some(area)), &d);
    assert_eq!(code, 3, "{out}");
    assert_eq!(severity(&v, "no_overlap"), ["problem"], "{out}");
}

/// The Autzen maps in both CRSs (UTM metres and Oregon Lambert feet) pass.
#[test]
fn check_map_passes_autzen_in_both_crs() {
    let Some(shared) = require_shared() else {
        return;
    };
    let tmp = tempfile::tempdir().expect("tmp");
    let a = shared.join("data/autzen");
    for ortho in ["ortho_0.3m_utm10n.tif", "ortho_1ft_oregon_lambert.tif"] {
        let text = format!(
            "[map]\northo = \"{}\"\ndem = \"{}\"\n\n[camera]\nwidth = 640\nheight = 480\nhfov_deg = 66.0\n\n\
             [grid]\narea = {{ min_lat = 44.05582, min_lon = -123.07030, max_lat = 44.05798, max_lon = -123.06730 }}\n\
             altitudes_agl_m = [100.0]\ntilts_deg = [90.0]\nheading_step_deg = 90.0\nspacing_m = 30.0\n\n\
             [features]\nlocal = \"sift\"\n",
            a.join(ortho).display(),
            a.join("dsm_1m_utm10n.tif").display()
        );
        let cfg = write_config(tmp.path(), &text);
        let (code, out, v) = check(&cfg, tmp.path());
        assert_eq!(code, 0, "{ortho}: {out}");
        assert_eq!(v["dem"]["epsg"], 32610, "{v}");
    }
}

/// Imagery arrives as tiles: four GeoTIFF tiles of the ortho joined by a GDAL VRT load to exactly the
/// map the single file gives, and check-map reads the VRT.
#[test]
fn tiles_joined_by_a_vrt_load_as_one_map() {
    let Some(shared) = require_shared() else {
        return;
    };
    let ortho = shared.join("data/caliterra/ortho.tif");
    let dsm = shared.join("data/caliterra/dsm.tif");
    let tmp = tempfile::tempdir().expect("tmp");
    let ds = Dataset::open(&ortho).expect("open");
    let (w, h) = ds.raster_size();
    let n = ds.raster_count().min(3);
    let gt = ds.geo_transform().expect("gt");
    let drv = gdal::DriverManager::get_driver_by_name("GTiff").expect("GTiff");
    let mut tiles = Vec::new();
    let (hw, hh) = (w / 2, h / 2);
    for (c0, r0, cw, rh) in [
        (0, 0, hw, hh),
        (hw, 0, w - hw, hh),
        (0, hh, hw, h - hh),
        (hw, hh, w - hw, h - hh),
    ] {
        let p = tmp.path().join(format!("tile_{c0}_{r0}.tif"));
        let mut t = drv
            .create_with_band_type::<u8, _>(&p, cw, rh, n)
            .expect("tile");
        let mut tg = gt;
        tg[0] = gt[0] + c0 as f64 * gt[1] + r0 as f64 * gt[2];
        tg[3] = gt[3] + c0 as f64 * gt[4] + r0 as f64 * gt[5];
        t.set_geo_transform(&tg).expect("gt");
        t.set_spatial_ref(&ds.spatial_ref().expect("srs"))
            .expect("srs");
        for b in 1..=n {
            let buf = ds
                .rasterband(b)
                .expect("band")
                .read_as::<u8>((c0 as isize, r0 as isize), (cw, rh), (cw, rh), None)
                .expect("read");
            let mut buf = Buffer::new((cw, rh), buf.data().to_vec());
            t.rasterband(b)
                .expect("band")
                .write((0, 0), (cw, rh), &mut buf)
                .expect("write");
        }
        drop(t);
        tiles.push(Dataset::open(&p).expect("tile"));
    }
    let vrt = tmp.path().join("ortho.vrt");
    gdal::programs::raster::build_vrt(Some(&vrt), &tiles, None).expect("build_vrt");
    drop(tiles);
    // The single-file reference: the same three bands in one GeoTIFF.
    let single = tmp.path().join("single.tif");
    copy_raster(&ortho, &single, false, [0.0, 0.0], CALITERRA);
    let load = |o: &Path| {
        let d = tmp.path().join(o.file_stem().expect("stem"));
        std::fs::create_dir_all(&d).expect("dir");
        let cfg = geoloc_db_builder::AreaConfig::from_file(&caliterra_config(&d, o, &dsm, None))
            .expect("config");
        geoloc_db_builder::load_map(&cfg, &cfg.camera().expect("camera")).expect("map")
    };
    let (a, b) = (load(&vrt), load(&single));
    assert_eq!(
        (a.texture.width, a.texture.height),
        (b.texture.width, b.texture.height)
    );
    assert!(
        a.texture.data == b.texture.data,
        "the VRT's texture differs from the single file's"
    );
    assert!(
        a.terrain
            .data
            .iter()
            .zip(&b.terrain.data)
            .all(|(x, y)| x.to_bits() == y.to_bits()),
        "terrain differs"
    );
    let d = tmp.path().join("vrt-check");
    std::fs::create_dir_all(&d).expect("dir");
    let (code, out, _) = check(&caliterra_config(&d, &vrt, &dsm, None), &d);
    assert_eq!(code, 0, "{out}");
    assert!(out.contains("ortho.vrt"), "{out}");
}

/// Maps with relief (the synthetic area's buildings and trees stand up in its surface model), written
/// as GeoTIFFs: clean they pass with the co-registration trusted; with the ortho moved 4 m west it is
/// a problem (exit code 3) that names the shift and its correction.
#[test]
fn a_shifted_ortho_over_a_surface_with_relief_is_a_problem() {
    let tmp = tempfile::tempdir().expect("tmp");
    let text = small_synthetic_config("sift", "");
    let cfg = geoloc_db_builder::AreaConfig::from_str(&text, tmp.path()).expect("config");
    let map = geoloc_db_builder::load_map(&cfg, &cfg.camera().expect("camera")).expect("map");
    let (o, h) = (tmp.path().join("ortho.tif"), tmp.path().join("dsm.tif"));
    geoloc_core::maploader::write_geotiff(&map, &o, &h, "m").expect("write");
    let on_files = |ortho: &Path, dir: &Path| {
        std::fs::create_dir_all(dir).expect("dir");
        let start = text.find("synthetic = {").expect("synthetic");
        let end = start + text[start..].find('\n').expect("eol");
        let mut t = text.clone();
        t.replace_range(
            start..end,
            &format!("ortho = \"{}\"\ndem = \"{}\"", ortho.display(), h.display()),
        );
        write_config(dir, &t)
    };
    let d = tmp.path().join("clean");
    let (code, out, v) = check(&on_files(&o, &d), &d);
    assert_eq!(code, 0, "{out}");
    assert_eq!(severity(&v, "coregistration"), ["note"], "{out}");
    let d = tmp.path().join("shifted");
    std::fs::create_dir_all(&d).expect("dir");
    let shifted = d.join("ortho.tif");
    copy_raster(&o, &shifted, false, [-4.0, 0.0], (47.3769, 8.5417));
    let (code, out, v) = check(&on_files(&shifted, &d), &d);
    assert_eq!(code, 3, "{out}");
    assert_eq!(severity(&v, "coregistration"), ["problem"], "{out}");
    let c = &v["coregistration"]["shift_m"];
    let (e, n) = (c[0].as_f64().expect("e"), c[1].as_f64().expect("n"));
    assert!(
        (e + 4.0).abs() < 0.7 && n.abs() < 0.7,
        "estimated {e}, {n}: {out}"
    );
    assert!(
        out.contains("ortho_shift_m = [4."),
        "the correction is named: {out}"
    );
}
