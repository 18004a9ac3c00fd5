//! The run report a person opens: one self-contained HTML file (no network; the map is embedded as a
//! PNG) with the area's ortho as the background, the truth and the fixes with their 1-sigma circles,
//! rejected frames marked with their reasons, the per-frame table, the per-stage latency (percentiles,
//! and a timeline for pipeline runs) and, with truth, the calibration of the claimed uncertainty.
//!
//! The map is drawn at one image pixel per CSS pixel at the top left of the page (`#map`), so a
//! screenshot can be compared with the fixes' positions; every mark carries `data-image`.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::Path;

use base64::Engine as _;

use crate::db::Database;
use crate::export::{lookup_truth, PoseRow};
use crate::geodesy::Geodetic;
use crate::queryset::Truth;
use crate::Error;

/// The colours of the marks (the browser test looks for them).
pub const FIX_COLOUR: &str = "#ff0000";
pub const TRUTH_COLOUR: &str = "#00e000";
pub const REJECTED_COLOUR: &str = "#ff00ff";

/// One stage's latency (ms).
#[derive(Debug, Clone)]
pub struct StageLatency {
    pub stage: String,
    pub p50_ms: f64,
    pub p90_ms: f64,
    pub p99_ms: f64,
    pub max_ms: f64,
}

/// One frame's stage spans for the timeline (ms from the first frame's capture).
#[derive(Debug, Clone)]
pub struct FrameSpans {
    pub frame: usize,
    pub spans: Vec<(String, f64, f64)>,
}

/// What the report shows besides the fixes.
#[derive(Debug, Clone, Default)]
pub struct ReportExtras {
    pub title: String,
    pub stages: Vec<StageLatency>,
    pub timeline: Vec<FrameSpans>,
    /// Lines of context (command, database, settings).
    pub notes: Vec<String>,
}

fn esc(s: &str) -> String {
    s.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
        .replace('"', "&quot;")
}

/// Width of the page's map in page pixels (the overview is scaled to it).
pub const MAP_WIDTH_PX: usize = 1000;

/// The size the map is drawn at for an overview of `w` x `h` pixels: [`MAP_WIDTH_PX`] wide, or
/// narrower for an area more than 3 times taller than wide (at most 3 x MAP_WIDTH_PX tall).
pub fn drawn_size(w: usize, h: usize) -> (usize, usize) {
    let (w, h) = (w.max(1) as f64, h.max(1) as f64);
    let s = (MAP_WIDTH_PX as f64 / w).min(3.0 * MAP_WIDTH_PX as f64 / h);
    (
        ((w * s).round() as usize).max(1),
        ((h * s).round() as usize).max(1),
    )
}

/// Pixel of an ENU point on the page's map (the database's overview, scaled to [`drawn_size`]).
#[derive(Debug, Clone, Copy)]
pub struct MapFrame {
    min_x: f64,
    max_y: f64,
    /// Metres per map pixel.
    pub m_per_px: f64,
}

impl MapFrame {
    /// The map pixel (x right, y down) of an ENU point of the database.
    pub fn px(&self, e: [f64; 3]) -> (f64, f64) {
        (
            (e[0] - self.min_x) / self.m_per_px,
            (self.max_y - e[1]) / self.m_per_px,
        )
    }
}

/// Writes the report of a run (its `poses.csv` rows, the truth where there is one) over `db`'s map.
pub fn write_report(
    path: &Path,
    db: &Database,
    rows: &[PoseRow],
    truth: &BTreeMap<String, Truth>,
    extras: &ReportExtras,
) -> Result<(), Error> {
    let (html, _) = page(db, rows, truth, extras, false)?;
    std::fs::write(path, html).map_err(|e| Error::io(path, e))
}

/// The live view's page (services/src/stages/view/): the report's page with no frames yet and a
/// script that draws each fix as it arrives from `/events` (server-sent events), the health the
/// MAVLink bridge reports and the per-stage latency of the latest frames.
pub struct LivePage {
    pub html: String,
    /// Where an ENU point is drawn on the page's map.
    pub map: MapFrame,
}

/// The live view's page over `db`'s map.
pub fn live_page(db: &Database, extras: &ReportExtras) -> Result<LivePage, Error> {
    let (html, map) = page(db, &[], &BTreeMap::new(), extras, true)?;
    Ok(LivePage { html, map })
}

/// The page: the map with the marks of `rows`, the counts, the stages and the per-frame table;
/// `live` adds the containers and the script of the live view.
fn page(
    db: &Database,
    rows: &[PoseRow],
    truth: &BTreeMap<String, Truth>,
    extras: &ReportExtras,
    live: bool,
) -> Result<(String, MapFrame), Error> {
    let frame = crate::geodesy::EnuFrame::new(db.manifest.origin);
    // Background: the database's overview of the ortho, else a dark field over the views.
    let (png, info, w, h) = match db.overview() {
        Some((img, info)) => (img.encode(".png", None)?, info, img.width, img.height),
        None => {
            let ps: Vec<[f64; 3]> = (0..db.len()).map(|i| db.pose(i).position).collect();
            let b = ps
                .iter()
                .fold((f64::MAX, f64::MAX, f64::MIN, f64::MIN), |b, p| {
                    (b.0.min(p[0]), b.1.min(p[1]), b.2.max(p[0]), b.3.max(p[1]))
                });
            let img = crate::image::RgbImage {
                width: 800,
                height: 800,
                data: vec![40; 800 * 800 * 3],
            };
            (
                img.encode(".png", None)?,
                crate::db::OverviewInfo {
                    min_x: b.0 - 50.0,
                    min_y: b.1 - 50.0,
                    max_x: b.2 + 50.0,
                    max_y: b.3 + 50.0,
                },
                800,
                800,
            )
        }
    };
    // Drawn MAP_WIDTH_PX wide whatever the overview's size (3 times that tall at most): the browser
    // upsamples the overview and the marks are drawn in page pixels over it, so they stay sharp.
    let (dw, dh) = drawn_size(w, h);
    let mf = MapFrame {
        min_x: info.min_x,
        max_y: info.max_y,
        m_per_px: (info.max_x - info.min_x) / dw as f64,
    };
    let enu = |g: Geodetic| frame.to_enu(g);
    let tg = |t: &Truth| Geodetic {
        lat_deg: t.lat,
        lon_deg: t.lon,
        alt_m: t.alt_m,
    };

    // The map's marks.
    let mut svg = String::new();
    let b64 = base64::engine::general_purpose::STANDARD.encode(&png);
    let _ = write!(
        svg,
        "<svg id=\"map\" xmlns=\"http://www.w3.org/2000/svg\" width=\"{dw}\" height=\"{dh}\" viewBox=\"0 0 {dw} {dh}\">\
         <image href=\"data:image/png;base64,{b64}\" x=\"0\" y=\"0\" width=\"{dw}\" height=\"{dh}\" preserveAspectRatio=\"none\"/>"
    );
    let truth_pts: Vec<(f64, f64)> = rows
        .iter()
        .filter_map(|r| lookup_truth(truth, &r.image))
        .map(|t| mf.px(enu(tg(t))))
        .collect();
    if truth_pts.len() > 1 {
        let pts: Vec<String> = truth_pts
            .iter()
            .map(|(x, y)| format!("{x:.1},{y:.1}"))
            .collect();
        let _ = write!(
            svg,
            "<polyline class=\"truth-track\" points=\"{}\" fill=\"none\" stroke=\"{TRUTH_COLOUR}\" stroke-width=\"2\"/>",
            pts.join(" ")
        );
    }
    for r in rows {
        let t = lookup_truth(truth, &r.image).map(|t| mf.px(enu(tg(t))));
        match (r.status.as_str(), r.position) {
            ("ok", Some(p)) => {
                let (x, y) = mf.px(enu(p));
                if let Some((tx, ty)) = t {
                    let _ = write!(
                        svg,
                        "<line x1=\"{x:.1}\" y1=\"{y:.1}\" x2=\"{tx:.1}\" y2=\"{ty:.1}\" stroke=\"#ffff00\" stroke-width=\"1\"/>"
                    );
                }
                if let Some(s) = r.sigma_h_m {
                    let _ = write!(
                        svg,
                        "<circle class=\"sigma\" data-image=\"{}\" cx=\"{x:.1}\" cy=\"{y:.1}\" r=\"{:.1}\" fill=\"none\" stroke=\"#ffffff\" stroke-width=\"1\" stroke-opacity=\"0.8\"/>",
                        esc(&r.image),
                        s / mf.m_per_px
                    );
                }
                let _ = write!(
                    svg,
                    "<circle class=\"fix\" data-image=\"{}\" cx=\"{x:.1}\" cy=\"{y:.1}\" r=\"4\" fill=\"{FIX_COLOUR}\"><title>{}: sigma_h {} m</title></circle>",
                    esc(&r.image),
                    esc(&r.image),
                    r.sigma_h_m.map(|s| format!("{s:.2}")).unwrap_or_else(|| "-".into())
                );
            }
            (status, _) => {
                if let Some((tx, ty)) = t {
                    let _ = write!(
                        svg,
                        "<g class=\"rejected\" data-image=\"{}\"><title>{}: rejected ({})</title>\
                         <line x1=\"{:.1}\" y1=\"{:.1}\" x2=\"{:.1}\" y2=\"{:.1}\" stroke=\"{REJECTED_COLOUR}\" stroke-width=\"3\"/>\
                         <line x1=\"{:.1}\" y1=\"{:.1}\" x2=\"{:.1}\" y2=\"{:.1}\" stroke=\"{REJECTED_COLOUR}\" stroke-width=\"3\"/></g>",
                        esc(&r.image),
                        esc(&r.image),
                        esc(status),
                        tx - 5.0,
                        ty - 5.0,
                        tx + 5.0,
                        ty + 5.0,
                        tx - 5.0,
                        ty + 5.0,
                        tx + 5.0,
                        ty - 5.0
                    );
                }
            }
        }
    }
    for (x, y) in &truth_pts {
        let _ = write!(
            svg,
            "<circle class=\"truth\" cx=\"{x:.1}\" cy=\"{y:.1}\" r=\"2\" fill=\"{TRUTH_COLOUR}\"/>"
        );
    }
    if live {
        // The live marks go here: truth under the track under the fixes, the filtered position on top.
        svg.push_str(
            "<g id=\"live-truth\"></g><polyline id=\"live-track\" points=\"\" fill=\"none\" \
             stroke=\"#ff8080\" stroke-width=\"1.5\"/><g id=\"live-fixes\"></g><g id=\"live-filtered\"></g>",
        );
    }
    svg.push_str("</svg>");

    // Counts and calibration.
    let accepted: Vec<&PoseRow> = rows.iter().filter(|r| r.status == "ok").collect();
    let mut reasons: BTreeMap<&str, usize> = BTreeMap::new();
    for r in rows.iter().filter(|r| r.status != "ok") {
        *reasons.entry(r.status.as_str()).or_insert(0) += 1;
    }
    let errs: Vec<(f64, Option<f64>)> = accepted
        .iter()
        .filter_map(|r| {
            let t = lookup_truth(truth, &r.image)?;
            let e = crate::geodesy::EnuFrame::new(tg(t)).to_enu(r.position?);
            Some((e[0].hypot(e[1]), r.sigma_h_m))
        })
        .collect();
    let mut summary = format!(
        "<p id=\"summary\">{} frames, <b>{} accepted</b>, {} rejected",
        rows.len(),
        accepted.len(),
        rows.len() - accepted.len()
    );
    if !reasons.is_empty() {
        let r: Vec<String> = reasons
            .iter()
            .map(|(k, v)| format!("{} {v}", esc(k)))
            .collect();
        let _ = write!(summary, " ({})", r.join(", "));
    }
    summary.push_str(".</p>");
    if !errs.is_empty() {
        let n = errs.len() as f64;
        let within = |k: f64| {
            errs.iter()
                .filter(|(e, s)| s.is_some_and(|s| *e <= k * s))
                .count() as f64
                / n
        };
        let bad = errs.iter().filter(|(e, _)| *e > 10.0).count();
        let good = errs.iter().filter(|(e, _)| *e <= 5.0).count();
        let _ = write!(
            summary,
            "<p>Against the truth: {good} within 5 m, {} at 5-10 m, <b>{bad} false accepts (&gt; 10 m)</b>. \
             Horizontal error within 1, 2, 3 claimed sigma: {:.0} %, {:.0} %, {:.0} % \
             (an honest sigma_h, the radial RMS, gives about 63 %, 98 %, 100 %).</p>",
            errs.len() - good - bad,
            100.0 * within(1.0),
            100.0 * within(2.0),
            100.0 * within(3.0)
        );
    }

    // The per-frame table.
    let mut table = String::from(
        "<table id=\"frames\"><tr><th>image</th><th>status</th><th>lat</th><th>lon</th><th>alt m</th>\
         <th>sigma_h m</th><th>sigma_v m</th><th>error h m</th><th>inliers</th><th>latency ms</th></tr>",
    );
    for r in rows {
        let err = r.position.filter(|_| r.status == "ok").and_then(|p| {
            let t = lookup_truth(truth, &r.image)?;
            let e = crate::geodesy::EnuFrame::new(tg(t)).to_enu(p);
            Some(e[0].hypot(e[1]))
        });
        let o = |v: Option<f64>, d: usize| v.map(|x| format!("{x:.d$}")).unwrap_or_default();
        let _ = write!(
            table,
            "<tr class=\"{}\"><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td></tr>",
            if r.status == "ok" { "ok" } else { "rejected" },
            esc(&r.image),
            esc(&r.status),
            o(r.position.map(|p| p.lat_deg), 7),
            o(r.position.map(|p| p.lon_deg), 7),
            o(r.position.map(|p| p.alt_m), 1),
            o(r.sigma_h_m, 2),
            o(r.sigma_v_m, 2),
            o(err, 2),
            r.inliers.map(|i| i.to_string()).unwrap_or_default(),
            o(r.latency_ms, 1)
        );
    }
    table.push_str("</table>");

    // Stages.
    let mut stages = String::new();
    if live {
        stages.push_str(
            "<h2>Health</h2><div id=\"health\">waiting for the first fix</div>\
             <h2>Latency per stage (latest frames)</h2><table id=\"stages\"></table>",
        );
    }
    if !extras.stages.is_empty() {
        stages.push_str(
            "<h2>Latency per stage</h2><table id=\"stages\"><tr><th>stage</th><th>p50 ms</th><th>p90 ms</th><th>p99 ms</th><th>max ms</th></tr>",
        );
        for s in &extras.stages {
            let _ = write!(
                stages,
                "<tr><td>{}</td><td>{:.1}</td><td>{:.1}</td><td>{:.1}</td><td>{:.1}</td></tr>",
                esc(&s.stage),
                s.p50_ms,
                s.p90_ms,
                s.p99_ms,
                s.max_ms
            );
        }
        stages.push_str("</table>");
    }
    if !extras.timeline.is_empty() {
        stages.push_str(&timeline_svg(&extras.timeline));
    }
    let notes: String = extras
        .notes
        .iter()
        .map(|n| format!("<li>{}</li>", esc(n)))
        .collect();
    let title = esc(&extras.title);
    let script = if live {
        format!(
            "<script>const FIX_COLOUR = \"{FIX_COLOUR}\", TRUTH_COLOUR = \"{TRUTH_COLOUR}\", \
             REJECTED_COLOUR = \"{REJECTED_COLOUR}\";\n{}</script>",
            include_str!("report_live.js")
        )
    } else {
        String::new()
    };
    let html = format!(
        "<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\"><title>{title}</title>\
         <style>body{{margin:0;font-family:sans-serif;background:#fff;color:#111}}#map{{display:block}}\
         main{{padding:8px 16px}}table{{border-collapse:collapse;font-size:13px}}td,th{{border:1px solid #ccc;padding:2px 6px;text-align:right}}\
         tr.rejected{{background:#fde}}</style></head><body>\n{svg}\n<main><h1>{title}</h1>{summary}\
         <p>Map: the area's ortho (its {w} x {h} px overview drawn {dw} x {dh}, {:.2} m per drawn pixel). Red: accepted fixes, white: their \
         1-sigma circles (sigma_h), green: truth, yellow: fix to truth, magenta crosses: rejected frames \
         at their truth (hover for the reason).</p><ul>{notes}</ul>{stages}<h2>Frames</h2>{table}</main>{script}</body></html>\n",
        mf.m_per_px
    );
    Ok((html, mf))
}

/// A Gantt chart of the first frames' stage spans.
fn timeline_svg(frames: &[FrameSpans]) -> String {
    let shown: Vec<&FrameSpans> = frames.iter().take(40).collect();
    let end = shown
        .iter()
        .flat_map(|f| f.spans.iter().map(|s| s.1 + s.2))
        .fold(1.0f64, f64::max);
    let mut stages: Vec<&str> = Vec::new();
    for f in &shown {
        for s in &f.spans {
            if !stages.contains(&s.0.as_str()) {
                stages.push(&s.0);
            }
        }
    }
    let colours = [
        "#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2", "#7f7f7f",
    ];
    let (w, row) = (900.0, 14.0);
    let h = shown.len() as f64 * row + 30.0;
    let mut s = format!(
        "<h2>Timeline (first {} frames)</h2><svg id=\"timeline\" xmlns=\"http://www.w3.org/2000/svg\" width=\"{w}\" height=\"{h}\">",
        shown.len()
    );
    for (i, f) in shown.iter().enumerate() {
        let y = i as f64 * row;
        for sp in &f.spans {
            let k = stages.iter().position(|x| *x == sp.0).unwrap_or(0);
            let _ = write!(
                s,
                "<rect x=\"{:.1}\" y=\"{y:.1}\" width=\"{:.1}\" height=\"{:.1}\" fill=\"{}\"><title>frame {} {}: {:.1} ms</title></rect>",
                sp.1 / end * w,
                (sp.2 / end * w).max(0.5),
                row - 2.0,
                colours[k % colours.len()],
                f.frame,
                esc(&sp.0),
                sp.2
            );
        }
    }
    let mut x = 0.0;
    for (k, st) in stages.iter().enumerate() {
        let _ = write!(
            s,
            "<rect x=\"{x}\" y=\"{:.1}\" width=\"10\" height=\"10\" fill=\"{}\"/><text x=\"{}\" y=\"{:.1}\" font-size=\"11\">{}</text>",
            h - 14.0,
            colours[k % colours.len()],
            x + 13.0,
            h - 5.0,
            esc(st)
        );
        x += 110.0;
    }
    let _ = write!(
        s,
        "<text x=\"{}\" y=\"{:.1}\" font-size=\"11\" text-anchor=\"end\">{end:.0} ms</text></svg>",
        w,
        h - 5.0
    );
    s
}

/// Percentiles (nearest rank) of a list of milliseconds: p50, p90, p99, max; `None` when empty.
pub fn percentiles(v: Vec<f64>) -> Option<[f64; 4]> {
    crate::stats::percentiles(&v, [0.5, 0.9, 0.99, 1.0])
}

/// Per-stage latency of a single-process run from its frames' stage times.
pub fn stage_latency_of(times: &[crate::localize::StageTimes]) -> Vec<StageLatency> {
    type Get = fn(&crate::localize::StageTimes) -> f64;
    let stages: [(&str, Get); 7] = [
        ("prepare", |t| t.prepare_ms),
        ("local features", |t| t.local_ms),
        ("global descriptor", |t| t.global_ms),
        ("retrieve", |t| t.retrieve_ms),
        ("match", |t| t.match_ms),
        ("pnp", |t| t.pnp_ms),
        ("total", |t| t.total_ms()),
    ];
    stages
        .iter()
        .filter_map(|(name, get)| {
            let p = percentiles(times.iter().map(get).collect())?;
            Some(StageLatency {
                stage: name.to_string(),
                p50_ms: p[0],
                p90_ms: p[1],
                p99_ms: p[2],
                max_ms: p[3],
            })
        })
        .collect()
}
