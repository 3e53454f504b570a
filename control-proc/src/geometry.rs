//! Where things are: the substrate, the stage and the image (DESIGN.md §3).
//!
//! The stage position p is the camera's position over the substrate in the stage's own axes
//! (µm; it grows as the substrate moves the other way under the camera), with p = 0 when
//! the upper-left cup's centre is at the image centre. The camera is aligned with the
//! stage's axes (the orientation calibration); the substrate lies on the chuck rotated by
//! `angle_rad`, so its x axis is (cos a, sin a) both in the image and in stage axes.
//!
//! - the substrate point under the image centre (the view position v): v = R(−a)·p;
//! - a cup measured at image offset d (µm, from the image centre) is centred under the
//!   camera when the stage is at p + d;
//! - cup (r, c) is nominally at s = (c·pitch_x, r·pitch_y), centred under the camera at
//!   p = R(a)·s, and under the nozzle at p = R(a)·s − nozzle.

use serde::{Deserialize, Serialize};

/// The sensor's centre, px (659 × 493 sensor): the image point of the view position.
pub const SENSOR_CENTRE_PX: [f64; 2] = [329.0, 246.0];

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Geometry {
    /// Nominal cup pitch along a row and across rows, µm.
    pub pitch_um: [f64; 2],
    /// Nominal cup size, µm.
    pub cup_size_um: [f64; 2],
    /// The ROI the camera servos with, px, and its origin (top-left pixel) on the sensor:
    /// centred by default, where homing puts it after homing.
    pub roi_px: [f64; 2],
    pub roi_offset_px: [f64; 2],
    /// Object-side pixel size, µm.
    pub um_per_px: f64,
    /// Substrate rotation in stage axes (and in the image), rad.
    pub angle_rad: f64,
    /// The nozzle's position relative to the image centre, µm, stage axes.
    pub nozzle_um: [f64; 2],
}

impl Default for Geometry {
    fn default() -> Self {
        Self {
            pitch_um: [264.0, 90.0],
            cup_size_um: [216.0, 66.0],
            roi_px: [132.0, 45.0],
            roi_offset_px: [263.0, 224.0],
            um_per_px: 6.0,
            angle_rad: 0.0,
            nozzle_um: [0.0; 2],
        }
    }
}

/// Rotates `v` by `a` (x axis to (cos a, sin a)).
pub fn rotate(v: [f64; 2], a: f64) -> [f64; 2] {
    let (s, c) = a.sin_cos();
    [c * v[0] - s * v[1], s * v[0] + c * v[1]]
}

impl Geometry {
    /// Nominal substrate position of cup (row, col), µm.
    pub fn cup_um(&self, row: i32, col: i32) -> [f64; 2] {
        [col as f64 * self.pitch_um[0], row as f64 * self.pitch_um[1]]
    }

    /// Substrate point → the stage position that puts it at the image centre.
    pub fn stage_of(&self, s: [f64; 2]) -> [f64; 2] {
        rotate(s, self.angle_rad)
    }

    /// Stage position → the substrate point at the image centre.
    pub fn substrate_of(&self, p: [f64; 2]) -> [f64; 2] {
        rotate(p, -self.angle_rad)
    }

    /// A stage-axes vector (velocity, acceleration) → substrate axes.
    pub fn to_substrate_axes(&self, v: [f64; 2]) -> [f64; 2] {
        rotate(v, -self.angle_rad)
    }

    /// Image offset of a sensor pixel from the image centre, µm (stage axes).
    pub fn offset_um(&self, sensor_px: [f64; 2]) -> [f64; 2] {
        [
            (sensor_px[0] - SENSOR_CENTRE_PX[0]) * self.um_per_px,
            (sensor_px[1] - SENSOR_CENTRE_PX[1]) * self.um_per_px,
        ]
    }

    /// The stage position at which the nozzle is over substrate point `s`.
    pub fn nozzle_stage_of(&self, s: [f64; 2]) -> [f64; 2] {
        let p = self.stage_of(s);
        [p[0] - self.nozzle_um[0], p[1] - self.nozzle_um[1]]
    }

    /// How far the view may go beyond the substrate's first (`[0]`) and last (`[1]`) cups
    /// with a whole column (x) or row (y) of them still inside the ROI, 2 px from its edge,
    /// µm, per axis. An ROI off the sensor's centre sees farther to one side.
    pub fn view_margin_um(&self) -> [[f64; 2]; 2] {
        let shift = self.offset_um([
            self.roi_offset_px[0] + 0.5 * (self.roi_px[0] - 1.0),
            self.roi_offset_px[1] + 0.5 * (self.roi_px[1] - 1.0),
        ]);
        let m: [f64; 2] = std::array::from_fn(|i| {
            (0.5 * self.roi_px[i] - 0.5 * self.cup_size_um[i] / self.um_per_px - 2.0).max(0.0) * self.um_per_px
        });
        [
            [(m[0] + shift[0]).max(0.0), (m[1] + shift[1]).max(0.0)],
            [(m[0] - shift[0]).max(0.0), (m[1] - shift[1]).max(0.0)],
        ]
    }

    /// The nearest cup (row, col) to substrate point `s`, and the remainder (s minus the
    /// cup's nominal position).
    pub fn nearest_cup(&self, s: [f64; 2]) -> ((i32, i32), [f64; 2]) {
        let c = (s[0] / self.pitch_um[0]).round();
        let r = (s[1] / self.pitch_um[1]).round();
        let rem = [s[0] - c * self.pitch_um[0], s[1] - r * self.pitch_um[1]];
        ((r as i32, c as i32), rem)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stage_and_substrate_are_inverse() {
        let g = Geometry {
            angle_rad: 0.8f64.to_radians(),
            ..Geometry::default()
        };
        let s = [1234.5, -678.9];
        let back = g.substrate_of(g.stage_of(s));
        assert!((back[0] - s[0]).abs() < 1e-9 && (back[1] - s[1]).abs() < 1e-9);
        assert_eq!(g.nearest_cup([530.0, 88.0]).0, (1, 2));
    }
}
