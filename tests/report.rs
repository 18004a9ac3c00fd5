//! The run report (report.html) opened in a real browser: headless Chromium renders it without a
//! console error, the screenshot is not blank, and every accepted fix is drawn where poses.csv puts
//! it on the map.

use std::path::{Path, PathBuf};
use std::process::Command;

use geoloc_core::db::Database;
use geoloc_core::geodesy::{EnuFrame, Geodetic};
use geoloc_db_builder::simulate::FlightOptions;
use geoloc_tests::*;
use opencv::prelude::*;

/// Debian's Chromium (scripts/setup.sh installs it), or a failure (a skip with the variable).
fn chromium() -> Option<PathBuf> {
    let p = PathBuf::from("/usr/bin/chromium");
    if p.is_file() {
        Some(p)
    } else {
        missing("/usr/bin/chromium (Debian's chromium package, scripts/setup.sh --tests) is needed for the browser tests");
        None
    }
}

/// Screenshot of a page; returns (image, Chromium's stderr with the page's console messages).
fn screenshot(browser: &Path, page: &Path, out: &Path) -> (opencv::core::Mat, String) {
    let profile = tempfile::tempdir().expect("profile");
    let o = Command::new(browser)
        .args([
            "--headless",
            "--no-sandbox",
            "--disable-gpu",
            "--hide-scrollbars",
            "--no-first-run",
            "--enable-logging=stderr",
            "--v=0",
            "--window-size=1400,1200",
        ])
        .arg(format!("--user-data-dir={}", profile.path().display()))
        .arg(format!("--screenshot={}", out.display()))
        .arg(format!("file://{}", page.display()))
        .output()
        .expect("chromium runs");
    let err = String::from_utf8_lossy(&o.stderr).to_string();
    assert!(o.status.success(), "chromium failed: {err}");
    let img =
        opencv::imgcodecs::imread(s(out), opencv::imgcodecs::IMREAD_COLOR).expect("screenshot");
    assert!(img.cols() > 0, "no screenshot: {err}");
    (img, err)
}

/// Console errors Chromium logged for the page.
fn console_errors(stderr: &str) -> Vec<&str> {
    stderr
        .lines()
        .filter(|l| l.contains("CONSOLE") || l.contains("Uncaught"))
        .collect()
}

#[test]
fn the_report_renders_in_a_browser_with_every_fix_where_poses_csv_puts_it() {
    let Some(browser) = chromium() else { return };
    let tmp = tempfile::tempdir().expect("tmp");
    small_db_and_flight(
        tmp.path(),
        FlightOptions {
            frames: 8,
            ..Default::default()
        },
    );
    let db_path = tmp.path().join("db");
    let out = tmp.path().join("out");
    let said = run_ok(&[
        "localize",
        "--db",
        s(&db_path),
        "--queries",
        s(&tmp.path().join("flight")),
        "--out",
        s(&out),
        "--no-tracking",
    ]);
    let report = out.join("report.html");
    assert!(
        said.contains(&format!("report: {}", report.display())),
        "{said}"
    );
    let html = std::fs::read_to_string(&report).expect("report");
    // Self-contained: nothing fetched from anywhere.
    for fetch in ["https://", "src=\"http", "href=\"http", "url(http"] {
        assert!(
            !html.contains(fetch),
            "the report fetches something: {fetch}"
        );
    }

    // Where each accepted fix must be drawn: poses.csv -> the database's ENU frame -> its overview.
    let db = Database::open(&db_path).expect("db");
    let (ov, info) = db.overview().expect("the database has an overview");
    let frame = EnuFrame::new(db.manifest.origin);
    let m_per_px = (info.max_x - info.min_x) / ov.width as f64;
    let text = std::fs::read_to_string(out.join("poses.csv")).expect("poses");
    let mut expected = Vec::new();
    for l in text.lines().skip(1) {
        let f: Vec<&str> = l.split(',').collect();
        if f[1] != "ok" {
            continue;
        }
        let g = Geodetic {
            lat_deg: f[2].parse().expect("lat"),
            lon_deg: f[3].parse().expect("lon"),
            alt_m: f[4].parse().expect("alt"),
        };
        let e = frame.to_enu(g);
        expected.push((
            f[0].to_string(),
            (e[0] - info.min_x) / m_per_px,
            (info.max_y - e[1]) / m_per_px,
        ));
    }
    assert!(expected.len() >= 6, "the easy flight localizes: {text}");
    assert_eq!(html.matches("class=\"fix\"").count(), expected.len());

    let (img, err) = screenshot(&browser, &report, &tmp.path().join("shot.png"));
    assert!(
        console_errors(&err).is_empty(),
        "console errors: {:?}",
        console_errors(&err)
    );
    // Not blank: the map and the text give the page contrast.
    let mut mean = opencv::core::Scalar::default();
    let mut dev = opencv::core::Scalar::default();
    opencv::core::mean_std_dev(&img, &mut mean, &mut dev, &opencv::core::no_array())
        .expect("stats");
    assert!(
        dev[0] + dev[1] + dev[2] > 30.0,
        "a blank page: mean {mean:?}, deviation {dev:?}"
    );
    // Every fix is a red dot at its place on the map (the map is drawn 1:1 at the page's top left).
    let red = |x: i32, y: i32| -> bool {
        if x < 0 || y < 0 || x >= img.cols() || y >= img.rows() {
            return false;
        }
        let p = img.at_2d::<opencv::core::Vec3b>(y, x).expect("pixel");
        p[2] > 200 && p[1] < 70 && p[0] < 70
    };
    for (name, x, y) in &expected {
        let (cx, cy) = (x.round() as i32, y.round() as i32);
        let found = (-2..=2).any(|dy| (-2..=2).any(|dx| red(cx + dx, cy + dy)));
        assert!(
            found,
            "{name}: no fix drawn at ({cx}, {cy}) of the screenshot"
        );
    }
    // And red is where the fixes are, not everywhere: a corner of the map far from them is not red.
    let far = (0..img.cols().min(ov.width as i32))
        .step_by(7)
        .filter(|&x| {
            expected
                .iter()
                .all(|(_, ex, ey)| (ex - x as f64).hypot(*ey - 3.0) > 20.0)
        })
        .filter(|&x| red(x, 3))
        .count();
    assert_eq!(far, 0, "red marks away from every fix");
}
