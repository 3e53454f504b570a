//! camera-proc's pure parts: the frame schedule (absolute slots, lost and late frames
//! counted), the stage-truth history that places each exposure, and the frame sources.
//! The process around them (`main.rs`) only sleeps, receives and publishes.

pub mod schedule;
pub mod source;
pub mod truth;
