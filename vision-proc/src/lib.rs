//! Sub-pixel OLED cup centres from 8-bit frames.
//!
//! A pure library: slices in, values out, no I/O, no clocks, no allocation per frame once a
//! [`Detector`] has been built. The stages follow the paper's §III.B–C (Otsu's threshold,
//! morphology, components, a centre per cup, grid completion); see each module.

pub mod binary;
pub mod calib;
mod centres;
pub mod components;
mod defects;
pub mod detector;
pub mod dog;
mod edgefit;
pub mod edges;
mod frame;
pub mod grid;
pub mod live;
pub mod message;
pub mod otsu;
pub mod rectfit;
mod types;

pub use detector::{
    Algorithm, CupResult, CupStatus, DetectError, Detection, Detector, DetectorConfig, PeakWidth, Polarity, Rejection,
    Segmentation,
};
