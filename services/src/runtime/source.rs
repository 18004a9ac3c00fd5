//! The frame source's loop (part of the stage runtime): [`FrameSource`] and [`run_source`], which
//! paces the frames (the frame clock in realtime mode, poses in flight in fast mode) and keeps the
//! resume point.

use std::time::{Duration, Instant};

use geoloc_ipc_types::{FrameHeader, Stage};

use crate::ipc::now_ns;

use super::{stamp_start, Ctx, Env, PoseIn, StageError};

/// A stage that produces the frames (capture): the runtime paces it (the frame clock in realtime
/// mode, at most `max_in_flight` frames without a pose in fast mode), numbers the frames, keeps the
/// resume point and waits for the last poses.
pub trait FrameSource: Sized {
    fn open(ctx: &mut Ctx) -> Result<Self, StageError>;
    /// Images the source has (`None` for a stream).
    fn total(&self) -> Option<usize>;
    /// Moves to image `index` (after a restart).
    fn seek(&mut self, index: usize) -> Result<(), StageError>;
    /// Reads image `index` and sends it as frame `header`; `false` when the source has ended.
    fn produce(&mut self, env: &Env, index: usize, header: FrameHeader)
        -> Result<bool, StageError>;
}

/// Runs the frame source until it ends (and its frames' poses arrived or timed out) or a
/// termination request.
pub fn run_source<S: FrameSource>(mut ctx: Ctx) -> Result<(), StageError> {
    let mut src = S::open(&mut ctx)?;
    let poses = PoseIn::open(&ctx.node, &ctx.names.poses, &ctx.attrs)?;
    // Resume after a restart from the progress file (the launcher removes it for a fresh run).
    let outdir = ctx.out_dir();
    std::fs::create_dir_all(&outdir).map_err(|e| StageError::Io(e.to_string()))?;
    let progress = outdir.join("capture.progress");
    let start: usize = match std::fs::read_to_string(&progress)
        .ok()
        .and_then(|s| s.trim().parse::<usize>().ok())
    {
        Some(i) => i + super::test_faults::skip_on_resume(),
        None => 0,
    };
    src.seek(start)?;
    let images = src.total();
    let repeat = ctx.cfg.pipeline.repeat && images.is_some_and(|n| n > 0);
    // Replayed: `max_frames` frames in all (forever without it).
    let total = if repeat {
        ctx.cfg.pipeline.max_frames
    } else {
        images
    };
    let timeout = Duration::from_secs_f64(ctx.cfg.pipeline.frame_timeout_s);
    let mut in_flight: std::collections::BTreeMap<u64, Instant> = Default::default();
    let t0 = Instant::now();
    let period = Duration::from_secs_f64(1.0 / ctx.cfg.pipeline.rate_hz);
    // In realtime mode a capture that fell behind the clock by more than this (stopped, starved)
    // skips the frames it missed, as a camera would, instead of sending a burst of stale ones.
    let max_behind = Duration::from_secs(1).max(period * 2);
    let drain =
        |in_flight: &mut std::collections::BTreeMap<u64, Instant>| -> Result<(), StageError> {
            while let Some(p) = poses.receive()? {
                in_flight.remove(&p.header.sequence);
            }
            in_flight.retain(|_, t| t.elapsed() < timeout);
            Ok(())
        };
    let mut progress_failing = false;
    let mut i = start;
    loop {
        if total.is_some_and(|t| i >= t) || crate::ipc::stop_requested(&ctx.node, Duration::ZERO) {
            break;
        }
        if ctx.realtime() {
            let due = t0 + period.mul_f64((i - start) as f64);
            while Instant::now() < due {
                if crate::ipc::stop_requested(&ctx.node, Duration::from_millis(2)) {
                    return Ok(());
                }
                ctx.beat()?;
            }
            // Checked after the wait, just before the frame is taken: a capture stopped while it
            // waited wakes up behind, and takes the frame of now, not one due seconds ago.
            let now = Instant::now();
            if now > due + max_behind {
                let at =
                    start + (now.duration_since(t0).as_secs_f64() / period.as_secs_f64()) as usize;
                let missed = at.saturating_sub(i);
                tracing::warn!(
                    stage = ctx.stage.name(),
                    "capture: {:.1} s behind the frame clock; skipped {missed} frames",
                    now.duration_since(due).as_secs_f64()
                );
                i = at;
                if total.is_some_and(|t| i >= t) {
                    break;
                }
            }
        } else {
            loop {
                drain(&mut in_flight)?;
                if in_flight.len() < ctx.cfg.pipeline.max_in_flight {
                    break;
                }
                ctx.beat()?;
                if crate::ipc::stop_requested(&ctx.node, Duration::from_millis(1)) {
                    return Ok(());
                }
            }
        }
        let index = match images {
            Some(n) if repeat => i % n,
            _ => i,
        };
        let mut hd = FrameHeader {
            sequence: i as u64 + 1,
            capture_ns: now_ns(),
            image_index: index as u32,
            total_frames: images.unwrap_or(0) as u32,
            ..Default::default()
        };
        stamp_start(&mut hd, Stage::Capture);
        if !src.produce(&ctx.env, index, hd)? {
            break;
        }
        ctx.count(0);
        in_flight.insert(i as u64 + 1, Instant::now());
        // The progress file lets a restarted capture resume; a full or failing disk must not stop
        // the frames (a restart would then replay from the last recorded frame).
        match std::fs::write(&progress, (i + 1).to_string()) {
            Ok(()) if progress_failing => {
                tracing::warn!(stage = "capture", "{} writable again", progress.display());
                progress_failing = false;
            }
            Err(e) if !progress_failing => {
                tracing::warn!(
                    stage = "capture",
                    "{}: {e} (frames go on; a restart would resume from the last recorded frame)",
                    progress.display()
                );
                progress_failing = true;
            }
            _ => {}
        }
        ctx.beat()?;
        i += 1;
    }
    // Wait for the frames still in the pipeline (or their timeout), then finish.
    while !in_flight.is_empty() {
        drain(&mut in_flight)?;
        ctx.beat()?;
        if crate::ipc::stop_requested(&ctx.node, Duration::from_millis(5)) {
            break;
        }
    }
    Ok(())
}
