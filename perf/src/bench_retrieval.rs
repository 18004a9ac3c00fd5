//! Retrieval at scale: time per query and recall@k of the compact index (PCA-whitened int8 codes in
//! an IVF) against the exact scan, and the exact f32 scan of full descriptors, at 20 k, 200 k and
//! 2 M views of synthetic clustered descriptors; bytes per view of each.
//!
//! `cargo run --release -p geoloc-perf --bin bench-retrieval -- [--sizes 20000,200000,2000000]
//! [--queries 200] [--nprobe 16,32,64,...] [--out FILE.json]`
//!
//! Synthetic model (stated, not tuned to a site; see `views`): a grid of positions x 12 headings over
//! a smooth random field, so that neighbouring views look alike and there are no clean clusters; a
//! query = a random view + noise, as a real frame resembles but does not equal its nearest render. The 2048-d f32 scan is measured up to 200 k views (the 2 M
//! matrix would be 16 GB); at 20 k the index is learned from 2048-d descriptors (PCA included, so
//! its query time includes the projection); at the larger sizes the descriptors are generated in the
//! compact space (256-d) and the projection's time (measured at 20 k) is added.

use std::time::Instant;

use anyhow::{Context, Result};
use geoloc_core::index::{self, CompactIndex, IndexSettings, Pca};
use rayon::prelude::*;
use serde::Serialize;

const HEADINGS: usize = 12;

fn arg(name: &str) -> Option<String> {
    let a: Vec<String> = std::env::args().collect();
    a.iter()
        .position(|x| x == name)
        .and_then(|i| a.get(i + 1).cloned())
}

fn list(name: &str, default: &[usize]) -> Result<Vec<usize>> {
    match arg(name) {
        None => Ok(default.to_vec()),
        Some(s) => s
            .split(',')
            .map(|x| x.trim().parse().with_context(|| format!("{name} {s}")))
            .collect(),
    }
}

/// Gaussian-ish noise from fastrand (sum of 3 uniforms).
fn noise(r: &mut fastrand::Rng) -> f32 {
    (r.f32() + r.f32() + r.f32() - 1.5) * 2.0
}

fn normalise(v: &mut [f32]) {
    let n = v.iter().map(|x| x * x).sum::<f32>().sqrt().max(1e-12);
    v.iter_mut().for_each(|x| *x /= n);
}

/// `n` views of `dim` values, deterministic per seed: a square grid of positions with 12 headings
/// each; a view's vector = a smooth random field over the ground (random vectors on a lattice every
/// 4 positions, interpolated bilinearly, so neighbouring positions look alike and there are no
/// clean clusters) + a heading term + independent noise, L2-normalised.
fn views(n: usize, dim: usize, seed: u64) -> Vec<f32> {
    let positions = n.div_ceil(HEADINGS);
    let side = (positions as f64).sqrt().ceil() as usize;
    let lat = side / 4 + 2;
    let rand_vec = |s: u64| {
        let mut r = fastrand::Rng::with_seed(s);
        (0..dim).map(|_| noise(&mut r)).collect::<Vec<f32>>()
    };
    let lattice: Vec<Vec<f32>> = (0..lat * lat)
        .into_par_iter()
        .map(|i| rand_vec(seed ^ (i as u64 + 1).wrapping_mul(0x9E37_79B9)))
        .collect();
    let headings: Vec<Vec<f32>> = (0..HEADINGS)
        .map(|h| rand_vec(seed.wrapping_add(7_000_001 + h as u64)))
        .collect();
    let mut out = vec![0f32; n * dim];
    out.par_chunks_mut(dim).enumerate().for_each(|(i, v)| {
        let (p, h) = (i / HEADINGS, i % HEADINGS);
        let (x, y) = ((p % side) as f32 / 4.0, (p / side) as f32 / 4.0);
        let (x0, y0) = (x.floor() as usize, y.floor() as usize);
        let (fx, fy) = (x - x0 as f32, y - y0 as f32);
        let w = [
            ((x0, y0), (1.0 - fx) * (1.0 - fy)),
            ((x0 + 1, y0), fx * (1.0 - fy)),
            ((x0, y0 + 1), (1.0 - fx) * fy),
            ((x0 + 1, y0 + 1), fx * fy),
        ];
        let mut r = fastrand::Rng::with_seed(seed ^ (i as u64).wrapping_mul(0xD1B5_4A32_D192_ED03));
        for (k, x) in v.iter_mut().enumerate() {
            let field: f32 = w
                .iter()
                .map(|&((a, b), wt)| wt * lattice[b * lat + a][k])
                .sum();
            *x = field + 0.7 * headings[h][k] + 0.5 * noise(&mut r);
        }
        normalise(v);
    });
    out
}

fn query(data: &[f32], dim: usize, r: &mut fastrand::Rng) -> (usize, Vec<f32>) {
    let n = data.len() / dim;
    let v = r.usize(..n);
    let mut q: Vec<f32> = data[v * dim..(v + 1) * dim]
        .iter()
        .map(|&x| x + 0.5 * noise(r) / (dim as f32).sqrt())
        .collect();
    normalise(&mut q);
    (v, q)
}

/// Exact f32 inner-product scan (the onboard reference), top `k` view ids.
fn exact_f32(data: &[f32], dim: usize, q: &[f32], k: usize) -> Vec<usize> {
    let mut s: Vec<(usize, f32)> = data
        .par_chunks_exact(dim)
        .with_min_len(256)
        .enumerate()
        .map(|(i, r)| (i, r.iter().zip(q).map(|(a, b)| a * b).sum::<f32>()))
        .collect();
    let k = k.min(s.len());
    s.select_nth_unstable_by(k - 1, |a, b| b.1.total_cmp(&a.1));
    s.truncate(k);
    s.sort_by(|a, b| b.1.total_cmp(&a.1));
    s.into_iter().map(|x| x.0).collect()
}

fn recall(found: &[(usize, f32)], reference: &[usize]) -> f64 {
    let hit = reference
        .iter()
        .filter(|r| found.iter().any(|f| f.0 == **r))
        .count();
    hit as f64 / reference.len().max(1) as f64
}

fn median(v: &[f64]) -> f64 {
    geoloc_core::stats::median(v).unwrap_or(f64::NAN)
}

fn p99(v: &[f64]) -> f64 {
    geoloc_core::stats::percentile(v, 0.99).unwrap_or(f64::NAN)
}

#[derive(Serialize)]
struct Row {
    views: usize,
    method: String,
    nprobe: usize,
    ms_p50: f64,
    ms_p99: f64,
    /// Against the exact scan of the int8 codes.
    recall10_vs_codes: f64,
    /// Against the exact f32 scan of the full descriptors (where measured).
    recall10_vs_f32: Option<f64>,
    /// The query's own view among the first 10.
    own_view_at10: f64,
    bytes_per_view: f64,
    build_s: f64,
}

fn main() -> Result<()> {
    let sizes = list("--sizes", &[20_000, 200_000, 2_000_000])?;
    let nq: usize = arg("--queries")
        .map(|s| s.parse())
        .transpose()?
        .unwrap_or(200);
    let probes = list("--nprobe", &[8, 16, 32, 64, 128])?;
    let out = arg("--out");
    let threads = rayon::current_num_threads();
    println!("# bench-retrieval: {threads} threads, {nq} queries per size, top 10");
    println!("| views | method | nprobe | p50 ms | p99 ms | recall@10 vs codes | recall@10 vs f32 | own view @10 | bytes/view | build s |");
    println!("|---|---|---|---|---|---|---|---|---|---|");
    let mut rows = Vec::new();
    let mut projection_ms = 0.0;
    for &n in &sizes {
        // 2048-d where the full matrix fits comfortably (<= 200 k: 1.6 GB), else the compact space.
        let full = n <= 200_000;
        let dim = if full { 2048 } else { 256 };
        let t = Instant::now();
        let data = views(n, dim, 1 + n as u64);
        eprintln!(
            "{n} views x {dim} generated in {:.1} s",
            t.elapsed().as_secs_f64()
        );
        let settings = IndexSettings {
            build: geoloc_core::index::IndexBuild::Always,
            ..Default::default()
        };
        let all: Vec<usize> = (0..n).collect();
        let t = Instant::now();
        let pca = if dim == settings.dims {
            Some(Pca::identity(dim))
        } else {
            None
        };
        let (bytes, layout) = index::build(
            |v| &data[v * dim..(v + 1) * dim],
            dim,
            n,
            &all,
            &settings,
            pca,
        )?;
        let build_s = t.elapsed().as_secs_f64();
        eprintln!(
            "index: {} lists, {} dims, {:.0} B/view, built in {build_s:.1} s",
            layout.nlist,
            layout.dims,
            bytes.len() as f64 / n as f64
        );
        let buf = index::AlignedBytes::copy_of(&bytes);
        drop(bytes);
        let idx = CompactIndex::open(buf.as_ref(), n)?;
        let mut sizes = idx.list_sizes();
        sizes.sort();
        eprintln!(
            "lists: median {} entries, p99 {}, largest {} (mean {:.0})",
            sizes[sizes.len() / 2],
            sizes[(sizes.len() - 1) * 99 / 100],
            sizes[sizes.len() - 1],
            n as f64 / sizes.len() as f64
        );
        let mut r = fastrand::Rng::with_seed(99);
        let qs: Vec<(usize, Vec<f32>)> = (0..nq).map(|_| query(&data, dim, &mut r)).collect();
        // Projection of each query (when the index has a PCA) and the exact code scan.
        let mut proj_t = Vec::new();
        let mut cq = Vec::new();
        for (_, q) in &qs {
            let t = Instant::now();
            let y = if full {
                idx.project(q).context("projection")?
            } else {
                q.clone()
            };
            proj_t.push(t.elapsed().as_secs_f64() * 1e3);
            cq.push(y);
        }
        if full {
            projection_ms = median(&proj_t);
        }
        let mut f32_ref = Vec::new();
        if full {
            let mut ts = Vec::new();
            for (_, q) in &qs {
                let t = Instant::now();
                f32_ref.push(exact_f32(&data, dim, q, 10));
                ts.push(t.elapsed().as_secs_f64() * 1e3);
            }
            let own = qs
                .iter()
                .zip(&f32_ref)
                .filter(|((v, _), r)| r.contains(v))
                .count() as f64
                / nq as f64;
            rows.push(Row {
                views: n,
                method: "exact f32 (2048-d)".into(),
                nprobe: 0,
                ms_p50: median(&ts),
                ms_p99: p99(&ts),
                recall10_vs_codes: f64::NAN,
                recall10_vs_f32: Some(1.0),
                own_view_at10: own,
                bytes_per_view: (dim * 4) as f64,
                build_s: 0.0,
            });
        }
        // Every compact row includes the query's projection: measured per query at 2048-d, else
        // the median measured at the 2048-d size.
        let extra = |i: usize| if full { proj_t[i] } else { projection_ms };
        // One untimed exact pass: every page of the index mapped in (as the first frames on a
        // vehicle do), but no query's own lists left in the caches by a rehearsal of it.
        std::hint::black_box(idx.search_exact(&cq[0], 10, None));
        let mut code_ref = Vec::new();
        let mut ts = Vec::new();
        for y in &cq {
            let t = Instant::now();
            code_ref.push(idx.search_exact(y, 10, None));
            ts.push(t.elapsed().as_secs_f64() * 1e3 + extra(ts.len()));
        }
        let own_of = |res: &[Vec<(usize, f32)>]| {
            qs.iter()
                .zip(res)
                .filter(|((v, _), r)| r.iter().any(|x| x.0 == *v))
                .count() as f64
                / nq as f64
        };
        let vs_f32 = |res: &[Vec<(usize, f32)>]| {
            full.then(|| {
                res.iter()
                    .zip(&f32_ref)
                    .map(|(a, b)| recall(a, b))
                    .sum::<f64>()
                    / nq as f64
            })
        };
        rows.push(Row {
            views: n,
            method: format!("exact int8 ({}-d)", layout.dims),
            nprobe: layout.nlist,
            ms_p50: median(&ts),
            ms_p99: p99(&ts),
            recall10_vs_codes: 1.0,
            recall10_vs_f32: vs_f32(&code_ref),
            own_view_at10: own_of(&code_ref),
            bytes_per_view: idx.bytes_per_view(),
            build_s,
        });
        let mut ps: Vec<usize> = probes.clone();
        if !ps.contains(&layout.nprobe) {
            ps.push(layout.nprobe);
        }
        ps.sort();
        for &p in ps.iter().filter(|&&p| p <= layout.nlist) {
            let mut ts = Vec::new();
            let mut res = Vec::new();
            for (i, y) in cq.iter().enumerate() {
                let t = Instant::now();
                res.push(idx.search(y, 10, p));
                ts.push(t.elapsed().as_secs_f64() * 1e3 + extra(i));
            }
            let scanned = cq.iter().map(|y| idx.scanned(y, p)).sum::<usize>() as f64 / nq as f64;
            eprintln!(
                "nprobe {p}: {scanned:.0} entries scanned per query ({:.1} MB)",
                scanned * (layout.dims + 4) as f64 / 1e6
            );
            let rc = res
                .iter()
                .zip(&code_ref)
                .map(|(a, b)| recall(a, &b.iter().map(|x| x.0).collect::<Vec<_>>()))
                .sum::<f64>()
                / nq as f64;
            rows.push(Row {
                views: n,
                method: format!(
                    "IVF int8 ({} lists{})",
                    layout.nlist,
                    if p == layout.nprobe { ", default" } else { "" }
                ),
                nprobe: p,
                ms_p50: median(&ts),
                ms_p99: p99(&ts),
                recall10_vs_codes: rc,
                recall10_vs_f32: vs_f32(&res),
                own_view_at10: own_of(&res),
                bytes_per_view: idx.bytes_per_view(),
                build_s,
            });
        }
        for r in rows.iter().filter(|r| r.views == n) {
            println!(
                "| {} | {} | {} | {:.2} | {:.2} | {} | {} | {:.2} | {:.0} | {:.1} |",
                r.views,
                r.method,
                r.nprobe,
                r.ms_p50,
                r.ms_p99,
                if r.recall10_vs_codes.is_nan() {
                    "-".into()
                } else {
                    format!("{:.3}", r.recall10_vs_codes)
                },
                r.recall10_vs_f32
                    .map(|x| format!("{x:.3}"))
                    .unwrap_or("-".into()),
                r.own_view_at10,
                r.bytes_per_view,
                r.build_s
            );
        }
    }
    if !sizes.iter().any(|&n| n <= 200_000) {
        println!("(no size <= 200 k: the query projection time is not included above)");
    } else {
        println!("query projection 2048 -> 256 (PCA-whitening): {projection_ms:.3} ms, included in every compact row");
    }
    if let Some(p) = out {
        std::fs::write(&p, serde_json::to_string_pretty(&rows)?)?;
    }
    Ok(())
}
