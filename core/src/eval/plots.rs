//! The evaluation's plots: the trajectory over the map, altitude against distance travelled,
//! retrieval recall@k and the reliability of the claimed sigmas.

use std::path::Path;

use opencv::core::{Mat, Point, Scalar, Vector};
use opencv::imgproc;
use opencv::prelude::*;

use crate::image::RgbImage;
use crate::Error;

use super::row::{Row, RECALL_KS};
use super::stats::{Calibration, RetrievalRecall};

fn to_mat(img: &RgbImage) -> Result<Mat, Error> {
    let m = img.to_mat_rgb()?;
    let mut bgr = Mat::default();
    imgproc::cvt_color(&m, &mut bgr, imgproc::COLOR_RGB2BGR, 0)?;
    Ok(bgr)
}

fn text(m: &mut Mat, s: &str, at: Point, colour: Scalar) -> Result<(), Error> {
    imgproc::put_text(
        m,
        s,
        at,
        imgproc::FONT_HERSHEY_SIMPLEX,
        0.5,
        Scalar::all(0.0),
        3,
        imgproc::LINE_AA,
        false,
    )?;
    imgproc::put_text(
        m,
        s,
        at,
        imgproc::FONT_HERSHEY_SIMPLEX,
        0.5,
        colour,
        1,
        imgproc::LINE_AA,
        false,
    )?;
    Ok(())
}

/// Top view: truth (green line), initial candidates (blue), refined poses (red), corrections (yellow).
pub(super) fn plot_trajectory(
    db: &crate::db::Database,
    rows: &[Row],
    path: &Path,
) -> Result<(), Error> {
    let (mut m, info) = match db.overview() {
        Some((img, info)) => (to_mat(&img)?, info),
        None => {
            let ps: Vec<[f64; 3]> = (0..db.len()).map(|i| db.pose(i).position).collect();
            let (x0, y0, x1, y1) = ps
                .iter()
                .fold((f64::MAX, f64::MAX, f64::MIN, f64::MIN), |b, p| {
                    (b.0.min(p[0]), b.1.min(p[1]), b.2.max(p[0]), b.3.max(p[1]))
                });
            let blank = RgbImage {
                width: 800,
                height: 800,
                data: vec![40; 800 * 800 * 3],
            };
            (
                to_mat(&blank)?,
                crate::db::OverviewInfo {
                    min_x: x0 - 50.0,
                    min_y: y0 - 50.0,
                    max_x: x1 + 50.0,
                    max_y: y1 + 50.0,
                },
            )
        }
    };
    let (w, h) = (m.cols() as f64, m.rows() as f64);
    let px = |p: [f64; 3]| {
        Point::new(
            ((p[0] - info.min_x) / (info.max_x - info.min_x) * w) as i32,
            ((info.max_y - p[1]) / (info.max_y - info.min_y) * h) as i32,
        )
    };
    let truth: Vector<Point> = rows.iter().filter_map(|r| r.truth_enu.map(px)).collect();
    if truth.len() > 1 {
        let mut pts = Vector::<Vector<Point>>::new();
        pts.push(truth);
        imgproc::polylines(
            &mut m,
            &pts,
            false,
            Scalar::new(0.0, 220.0, 0.0, 0.0),
            2,
            imgproc::LINE_AA,
            0,
        )?;
    }
    for r in rows {
        let Some(f) = r.fix.as_ref().filter(|_| r.status == "ok") else {
            continue;
        };
        if let (Some(c), Some(p)) = (f.candidate_pose, f.pose) {
            imgproc::line(
                &mut m,
                px(c.position),
                px(p.position),
                Scalar::new(0.0, 220.0, 255.0, 0.0),
                1,
                imgproc::LINE_AA,
                0,
            )?;
            imgproc::circle(
                &mut m,
                px(c.position),
                3,
                Scalar::new(255.0, 80.0, 0.0, 0.0),
                -1,
                imgproc::LINE_AA,
                0,
            )?;
            imgproc::circle(
                &mut m,
                px(p.position),
                3,
                Scalar::new(0.0, 0.0, 255.0, 0.0),
                -1,
                imgproc::LINE_AA,
                0,
            )?;
        }
    }
    let acc = rows.iter().filter(|r| r.status == "ok").count();
    text(
        &mut m,
        &format!(
            "truth (green), candidate (blue), refined (red), correction (yellow): {acc}/{} fixes",
            rows.len()
        ),
        Point::new(10, 20),
        Scalar::all(255.0),
    )?;
    let ok = opencv::imgcodecs::imwrite(path.to_string_lossy().as_ref(), &m, &Vector::new())?;
    if !ok {
        return Err(Error::Image(format!("cannot write {}", path.display())));
    }
    Ok(())
}

/// Retrieval recall@k: share of frames whose truth-seeing view is within the first k retrieved.
pub(super) fn plot_recall(r: &RetrievalRecall, path: &Path) -> Result<(), Error> {
    let (w, h, margin) = (720usize, 380usize, 60i32);
    let blank = RgbImage {
        width: w,
        height: h,
        data: vec![255; w * h * 3],
    };
    let mut m = to_mat(&blank)?;
    let (w, h) = (w as i32, h as i32);
    let kmax = RECALL_KS.iter().copied().max().unwrap_or(50) as f64;
    let p = |k: f64, y: f64| {
        Point::new(
            margin + ((k / kmax) * (w - 2 * margin) as f64) as i32,
            h - margin - (y * (h - 2 * margin) as f64) as i32,
        )
    };
    let black = Scalar::all(0.0);
    let put = |m: &mut Mat, s: &str, at: Point| {
        imgproc::put_text(
            m,
            s,
            at,
            imgproc::FONT_HERSHEY_SIMPLEX,
            0.42,
            black,
            1,
            imgproc::LINE_AA,
            false,
        )
    };
    for (a, b) in [((0.0, 0.0), (kmax, 0.0)), ((0.0, 0.0), (0.0, 1.0))] {
        imgproc::line(
            &mut m,
            p(a.0, a.1),
            p(b.0, b.1),
            black,
            1,
            imgproc::LINE_8,
            0,
        )?;
    }
    let pts: Vector<Point> = r.recall_at.iter().map(|(&k, &v)| p(k as f64, v)).collect();
    let mut poly = Vector::<Vector<Point>>::new();
    poly.push(pts);
    imgproc::polylines(
        &mut m,
        &poly,
        false,
        Scalar::new(200.0, 80.0, 0.0, 0.0),
        2,
        imgproc::LINE_AA,
        0,
    )?;
    for (n, (&k, &v)) in r.recall_at.iter().enumerate() {
        let at = p(k as f64, v);
        imgproc::circle(&mut m, at, 3, black, -1, imgproc::LINE_AA, 0)?;
        // Labels alternate above and below the curve so that close points stay readable.
        let dy = if n % 2 == 0 { -10 } else { 18 };
        put(
            &mut m,
            &format!("{:.0}%", v * 100.0),
            at + Point::new(-12, dy),
        )?;
        put(
            &mut m,
            &k.to_string(),
            p(k as f64, 0.0) + Point::new(-6, 18),
        )?;
    }
    put(&mut m, "100%", p(0.0, 1.0) + Point::new(-45, 4))?;
    put(&mut m, "0%", p(0.0, 0.0) + Point::new(-30, 4))?;
    put(
        &mut m,
        "k (retrieved views)",
        p(kmax, 0.0) + Point::new(-120, 36),
    )?;
    put(
        &mut m,
        &format!(
            "retrieval recall@k: share of {} frames with a view the truth camera sees in the top k",
            r.frames
        ),
        Point::new(10, 22),
    )?;
    let ok = opencv::imgcodecs::imwrite(path.to_string_lossy().as_ref(), &m, &Vector::new())?;
    if !ok {
        return Err(Error::Image(format!("cannot write {}", path.display())));
    }
    Ok(())
}

/// Reliability diagram: claimed probability (x) against the share of fixes whose error is inside
/// the claimed region (y), horizontal (blue) and vertical (orange); an honest sigma lies on the
/// diagonal, an optimistic one below it.
pub(super) fn plot_reliability(c: &Calibration, path: &Path) -> Result<(), Error> {
    let (w, h, margin) = (520usize, 520usize, 60i32);
    let blank = RgbImage {
        width: w,
        height: h,
        data: vec![255; w * h * 3],
    };
    let mut m = to_mat(&blank)?;
    let (w, h) = (w as i32, h as i32);
    let p = |x: f64, y: f64| {
        Point::new(
            margin + (x * (w - 2 * margin) as f64) as i32,
            h - margin - (y * (h - 2 * margin) as f64) as i32,
        )
    };
    let black = Scalar::all(0.0);
    let grey = Scalar::all(170.0);
    for (a, b) in [((0.0, 0.0), (1.0, 0.0)), ((0.0, 0.0), (0.0, 1.0))] {
        imgproc::line(
            &mut m,
            p(a.0, a.1),
            p(b.0, b.1),
            black,
            1,
            imgproc::LINE_8,
            0,
        )?;
    }
    imgproc::line(
        &mut m,
        p(0.0, 0.0),
        p(1.0, 1.0),
        grey,
        1,
        imgproc::LINE_AA,
        0,
    )?;
    let curves = [
        (Scalar::new(200.0, 80.0, 0.0, 0.0), true),
        (Scalar::new(0.0, 140.0, 255.0, 0.0), false),
    ];
    for (colour, horizontal) in curves {
        let pts: Vector<Point> = std::iter::once(p(0.0, 0.0))
            .chain(c.reliability.iter().map(|r| {
                p(
                    r.claimed,
                    if horizontal {
                        r.observed_h
                    } else {
                        r.observed_v
                    },
                )
            }))
            .collect();
        let mut poly = Vector::<Vector<Point>>::new();
        poly.push(pts.clone());
        imgproc::polylines(&mut m, &poly, false, colour, 2, imgproc::LINE_AA, 0)?;
        for q in pts.iter().skip(1) {
            imgproc::circle(&mut m, q, 3, colour, -1, imgproc::LINE_AA, 0)?;
        }
    }
    let put = |m: &mut Mat, s: &str, at: Point, colour: Scalar| {
        imgproc::put_text(
            m,
            s,
            at,
            imgproc::FONT_HERSHEY_SIMPLEX,
            0.42,
            colour,
            1,
            imgproc::LINE_AA,
            false,
        )
    };
    put(
        &mut m,
        &format!(
            "claimed vs observed coverage of {} fixes (diagonal = honest)",
            c.fixes
        ),
        Point::new(10, 22),
        black,
    )?;
    for (k, (name, within, max)) in [
        ("horizontal (blue)", c.within_sigma_h, c.max_ratio_h),
        ("vertical (orange)", c.within_sigma_v, c.max_ratio_v),
    ]
    .into_iter()
    .enumerate()
    {
        put(
            &mut m,
            &format!(
                "{name}: within 1/2/3 sigma {:.0}/{:.0}/{:.0}%, max {max:.1} sigma",
                within[0] * 100.0,
                within[1] * 100.0,
                within[2] * 100.0
            ),
            Point::new(10, 40 + 16 * k as i32),
            curves[k].0,
        )?;
    }
    put(
        &mut m,
        "claimed probability",
        p(1.0, 0.0) + Point::new(-150, 36),
        black,
    )?;
    put(&mut m, "observed", p(0.0, 1.0) + Point::new(-55, -8), black)?;
    put(&mut m, "0", p(0.0, 0.0) + Point::new(-15, 15), black)?;
    put(&mut m, "1", p(1.0, 0.0) + Point::new(-4, 18), black)?;
    put(&mut m, "1", p(0.0, 1.0) + Point::new(-15, 4), black)?;
    let ok = opencv::imgcodecs::imwrite(path.to_string_lossy().as_ref(), &m, &Vector::new())?;
    if !ok {
        return Err(Error::Image(format!("cannot write {}", path.display())));
    }
    Ok(())
}

/// Altitude against ground distance travelled: truth (green line) and estimates (red dots).
pub(super) fn plot_altitude(rows: &[Row], path: &Path) -> Result<(), Error> {
    let (w, h, margin) = (900, 400, 50);
    let blank = RgbImage {
        width: w,
        height: h,
        data: vec![255; w * h * 3],
    };
    let mut m = to_mat(&blank)?;
    let mut dist = Vec::new();
    let mut d = 0.0;
    let mut last: Option<[f64; 3]> = None;
    for r in rows {
        if let (Some(t), Some(l)) = (r.truth_enu, last) {
            d += ((t[0] - l[0]).powi(2) + (t[1] - l[1]).powi(2)).sqrt();
        }
        if r.truth_enu.is_some() {
            last = r.truth_enu;
        }
        dist.push(d);
    }
    let alts: Vec<f64> = rows
        .iter()
        .flat_map(|r| {
            let est = r
                .fix
                .as_ref()
                .filter(|_| r.status == "ok")
                .and_then(|f| f.pose)
                .map(|p| p.position[2]);
            r.truth_enu.map(|t| t[2]).into_iter().chain(est)
        })
        .collect();
    if alts.is_empty() {
        return Ok(());
    }
    let (lo, hi) = alts
        .iter()
        .fold((f64::MAX, f64::MIN), |(a, b), &v| (a.min(v), b.max(v)));
    let (lo, hi) = (lo - 5.0, hi + 5.0);
    let dmax = d.max(1.0);
    let p = |x: f64, y: f64| {
        Point::new(
            margin + ((x / dmax) * (w as f64 - 2.0 * margin as f64)) as i32,
            h as i32 - margin - (((y - lo) / (hi - lo)) * (h as f64 - 2.0 * margin as f64)) as i32,
        )
    };
    let black = Scalar::all(0.0);
    imgproc::line(
        &mut m,
        p(0.0, lo),
        p(dmax, lo),
        black,
        1,
        imgproc::LINE_8,
        0,
    )?;
    imgproc::line(&mut m, p(0.0, lo), p(0.0, hi), black, 1, imgproc::LINE_8, 0)?;
    let truth: Vector<Point> = rows
        .iter()
        .zip(&dist)
        .filter_map(|(r, &x)| r.truth_enu.map(|t| p(x, t[2])))
        .collect();
    if truth.len() > 1 {
        let mut pts = Vector::<Vector<Point>>::new();
        pts.push(truth);
        imgproc::polylines(
            &mut m,
            &pts,
            false,
            Scalar::new(0.0, 160.0, 0.0, 0.0),
            2,
            imgproc::LINE_AA,
            0,
        )?;
    }
    for (r, &x) in rows.iter().zip(&dist) {
        if let Some(pz) = r
            .fix
            .as_ref()
            .filter(|_| r.status == "ok")
            .and_then(|f| f.pose)
            .map(|q| q.position[2])
        {
            imgproc::circle(
                &mut m,
                p(x, pz),
                3,
                Scalar::new(0.0, 0.0, 230.0, 0.0),
                -1,
                imgproc::LINE_AA,
                0,
            )?;
        }
    }
    let put = |m: &mut Mat, s: &str, at: Point| {
        imgproc::put_text(
            m,
            s,
            at,
            imgproc::FONT_HERSHEY_SIMPLEX,
            0.45,
            black,
            1,
            imgproc::LINE_AA,
            false,
        )
    };
    put(
        &mut m,
        "altitude (m, local Up) vs ground distance travelled (m): truth green, estimate red",
        Point::new(margin, 25),
    )?;
    put(
        &mut m,
        &format!("{lo:.0}"),
        Point::new(5, h as i32 - margin),
    )?;
    put(&mut m, &format!("{hi:.0}"), Point::new(5, margin))?;
    put(
        &mut m,
        &format!("{dmax:.0} m"),
        Point::new(w as i32 - margin - 30, h as i32 - margin + 20),
    )?;
    let ok = opencv::imgcodecs::imwrite(path.to_string_lossy().as_ref(), &m, &Vector::new())?;
    if !ok {
        return Err(Error::Image(format!("cannot write {}", path.display())));
    }
    Ok(())
}
