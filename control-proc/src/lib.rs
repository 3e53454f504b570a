//! control-proc's pure library: the product as encoder ([`encoder`]), the steady-state
//! Kalman filter with delay compensation ([`kalman`]), trajectories through the job's cups
//! ([`trajectory`], [`job`]), calibration and homing on full frames ([`home`]), and the loop
//! with its modes and safety ([`controller`]).
//! No I/O, no clocks: time and inputs are arguments.

pub mod controller;
pub mod count;
pub mod drift;
pub mod encoder;
pub mod geometry;
pub mod home;
pub mod job;
pub mod kalman;
pub mod trajectory;

pub use controller::{ControlConfig, Controller, Output, Stop};
pub use geometry::Geometry;
pub use job::{JobConfig, JobMode};
