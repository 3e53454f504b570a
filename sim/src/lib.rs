//! The simulated world. Only this crate knows the ground truth.
//!
//! - [`substrate`]: the cup grid with scatter, reflectance variation and defects;
//! - [`render`]: optics and sensor, a frame renderer with exact ground truth;
//! - [`live`]: the same model fast enough for the live camera (ROI frames at > 1 kHz);
//! - [`scene`]: seeded scene families for tests, benchmarks and the accuracy report;
//! - [`vga`]: full-frame views of a large substrate (calibration, homing, focus);
//! - [`stage`]: the x-y stage's dynamics and its drive (watchdog, internal servo, profiles);
//! - [`io`]: PNG plus JSON ground truth.

pub mod erf_lut;
pub mod io;
pub mod live;
pub mod printhead;
pub mod render;
pub mod rng;
pub mod scene;
pub mod stage;
pub mod substrate;
pub mod vga;

pub use live::{LiveRenderer, LiveScene};
pub use render::{CupTruth, FrameTruth, Lighting, Noise, Optics, Renderer, Scene, View};
pub use rng::{FastNormal, Rng};
pub use scene::{render_preset, render_scene, scenario, Preset, RenderedFrame, ROI_HEIGHT, ROI_WIDTH};
pub use stage::{
    Drive, DriveMode, InternalServo, Motion, Reference, Scan, ScanPhase, ServoConfig, Stage, StageConfig,
    StageConfigError, StageTruth, Vibration, VibrationConfig,
};
pub use substrate::{DefectKind, Geometry, Substrate, SubstrateConfig};
pub use vga::{render_vga, vga_scenario, vga_scene, Focus, VgaView, VGA_HEIGHT, VGA_WIDTH};
