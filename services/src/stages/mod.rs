//! The onboard stages, one file per stage, named like its service, its process (`geoloc-<stage>`)
//! and its module in `geoloc_core::localize`. Each is its transform ([`crate::runtime::Transform`]
//! or [`crate::runtime::FrameSource`]); the runtime owns the loop. The sink, the mavlink bridge and
//! the live view consume the fixes.

pub mod capture;
pub mod global_encode;
pub mod local_match;
pub mod mavlink;
pub mod pnp;
pub mod retrieve;
pub mod sink;
pub mod view;

use geoloc_ipc_types::Stage;

use crate::runtime::{run_source, run_transform, Ctx, StageError};

/// Runs the stage of `ctx` until shutdown.
pub fn run(ctx: Ctx) -> Result<(), StageError> {
    match ctx.stage {
        Stage::Capture => run_source::<capture::Capture>(ctx),
        Stage::GlobalEncode => run_transform::<global_encode::GlobalEncode>(ctx),
        Stage::Retrieve => run_transform::<retrieve::Retrieve>(ctx),
        Stage::LocalMatch => run_transform::<local_match::LocalMatch>(ctx),
        Stage::Pnp => run_transform::<pnp::Pnp>(ctx),
        Stage::Sink => sink::sink(ctx),
        Stage::Mavlink => mavlink::mavlink_stage(ctx),
        Stage::View => view::view_stage(ctx),
    }
}
