//! The only crate that defines what crosses a process boundary in the onboard pipeline.
//!
//! Status: the multi-process pipeline (issue 4) is not built yet. This crate holds the frame header
//! that every message will carry, so its layout is fixed early; the iceoryx2 services, their
//! `ZeroCopySend` payloads and the service-name constants arrive with the pipeline.

/// Pipeline stages, in data-flow order.
#[repr(u8)]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Stage {
    Capture = 0,
    GlobalEncode = 1,
    Retrieve = 2,
    LocalMatch = 3,
    Pnp = 4,
    Sink = 5,
}

/// Number of stages a frame can pass.
pub const STAGES: usize = 6;

/// Per-frame header: sequence number, capture time and a start/end stamp per stage (monotonic
/// nanoseconds, 0 = not passed). Plain data: no heap, no pointers.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct FrameHeader {
    pub sequence: u64,
    pub capture_ns: u64,
    pub stage_start_ns: [u64; STAGES],
    pub stage_end_ns: [u64; STAGES],
}

impl FrameHeader {
    /// Time a stage took, if it ran.
    pub fn stage_ns(&self, s: Stage) -> Option<u64> {
        let (a, b) = (
            self.stage_start_ns[s as usize],
            self.stage_end_ns[s as usize],
        );
        (a != 0 && b >= a).then(|| b - a)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn header_is_fixed_size_plain_data() {
        assert_eq!(std::mem::size_of::<FrameHeader>(), 8 * (2 + 2 * STAGES));
        let mut h = FrameHeader {
            sequence: 7,
            ..Default::default()
        };
        assert_eq!(h.stage_ns(Stage::Retrieve), None);
        h.stage_start_ns[Stage::Retrieve as usize] = 100;
        h.stage_end_ns[Stage::Retrieve as usize] = 350;
        assert_eq!(h.stage_ns(Stage::Retrieve), Some(250));
    }
}
