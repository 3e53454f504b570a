//! camera-proc's pure parts: the frame schedule (absolute slots, lost and late frames
//! counted), the stage-truth history that places each exposure, the frame sources, and
//! the replay of a recording.
//! The process around them (`main.rs`) only sleeps, receives and publishes.

#[cfg(feature = "gige")]
pub mod gige;
#[cfg(feature = "gige")]
pub mod gige_sim;
pub mod grab;
pub mod replay;
pub mod schedule;
pub mod source;
pub mod truth;
