//! The run report (report.html) opened in a real browser: headless Chromium renders it without a
//! console error, the screenshot is not blank, and every accepted fix is drawn where poses.csv puts
//! it on the map.

use std::path::{Path, PathBuf};
use std::process::Command;

use geoloc_db_builder::simulate::FlightOptions;
use geoloc_tests::*;

/// Screenshot of a page; returns (its file, Chromium's stderr with the page's console messages).
fn screenshot(browser: &Path, page: &Path, out: &Path) -> (PathBuf, String) {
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
    assert!(out.is_file(), "no screenshot: {err}");
    (out.to_path_buf(), err)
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
    let (expected, map_width) = fix_pixels(&db_path, &out.join("poses.csv"));
    assert!(
        expected.len() >= 6,
        "the easy flight localizes: {} fixes",
        expected.len()
    );
    assert_eq!(html.matches("class=\"fix\"").count(), expected.len());

    let (img, err) = screenshot(&browser, &report, &tmp.path().join("shot.png"));
    assert!(
        console_errors(&err).is_empty(),
        "console errors: {:?}",
        console_errors(&err)
    );
    assert_not_blank(&img);
    // Every fix is a red dot at its place on the map (drawn 1000 px wide at the page's top left: at
    // the overview's own size the marks would be elsewhere).
    assert_fixes_drawn(&tmp.path().join("shot.png"), &expected, map_width);
}
