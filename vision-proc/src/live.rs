//! The live vision step, one frame at a time: a frame's header and pixels in, its
//! `vision/centres` message out. ROI frames go through the [`Detector`] with the selected
//! centre method; full (VGA) frames through [`Calibrator::measure_into`], the per-frame work
//! of homing. Pure like the rest of the library: no I/O, no clocks, no iceoryx2, and no
//! allocation per frame once each kind of frame has been seen (the process around it,
//! `vision-proc run`, owns the shared memory, the stamps and the health counters).
//!
//! Bad input is answered, never a panic: a frame whose header and payload disagree, of
//! zero or more than the sensor's size, or of an unknown mode gives a set flagged
//! [`centre_flags::BAD_FRAME`] without cups and a [`FrameError`] naming what was wrong
//! (DESIGN.md §7). A blank or saturated frame is not bad input: it simply has no cups.

use crate::calib::grid_fit::GridFitConfig;
use crate::calib::{CalibConfig, CalibError, Calibration, Calibrator};
use crate::detector::{Algorithm, DetectError, Detector, DetectorConfig};
use crate::message::{algorithm_code, fill_centre_set};
use shm_schema::{
    calib_refusal, centre_flags, CentreSet, CupCentre, CupState, FrameHeader, FrameMode, MAX_CUPS, NO_CELL,
};

/// The paper's camera: 659 × 493 px, the largest frame of either mode.
pub const SENSOR_WIDTH: usize = 659;
pub const SENSOR_HEIGHT: usize = 493;

/// Settings of a [`Worker`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct WorkerConfig {
    /// ROI frames: the detector's settings. Its `algorithm` is the one at start, its
    /// `max_width × max_height` the largest ROI accepted (the sensor by default, so that any
    /// window the camera may be set to is taken).
    pub detector: DetectorConfig,
    /// Full frames (homing); always measured by edgefit, whatever the ROI's method.
    pub calib: CalibConfig,
    /// The grid angle assumed for the first full frame, radians (from calibration, or 0).
    /// Later full frames start from the previous one's measured angle.
    pub angle_hint_rad: f64,
}

impl Default for WorkerConfig {
    fn default() -> Self {
        Self {
            detector: DetectorConfig {
                max_width: SENSOR_WIDTH,
                max_height: SENSOR_HEIGHT,
                ..Default::default()
            },
            calib: CalibConfig {
                max_width: SENSOR_WIDTH,
                max_height: SENSOR_HEIGHT,
                ..Default::default()
            },
            angle_hint_rad: 0.0,
        }
    }
}

impl WorkerConfig {
    /// The default with `algorithm` for ROI frames.
    pub fn with_algorithm(algorithm: Algorithm) -> Self {
        let mut c = Self::default();
        c.detector.algorithm = algorithm;
        c
    }
}

/// Why a frame was refused; the set sent for it carries [`centre_flags::BAD_FRAME`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum FrameError {
    #[error("frame {seq}: mode {mode} is neither ROI (0) nor VGA (1)")]
    UnknownMode { seq: u64, mode: u32 },
    #[error("frame {seq}: empty ({width} × {height} px)")]
    Empty { seq: u64, width: u32, height: u32 },
    #[error("frame {seq}: {width} × {height} px exceeds the {max_width} × {max_height} px accepted")]
    TooLarge {
        seq: u64,
        width: u32,
        height: u32,
        max_width: usize,
        max_height: usize,
    },
    #[error("frame {seq}: header says {width} × {height} px = {expected} bytes, payload has {got}")]
    Length {
        seq: u64,
        width: u32,
        height: u32,
        expected: usize,
        got: usize,
    },
    /// The detector's own check refused it (not expected after the checks above).
    #[error("frame {seq}: {source}")]
    Detect { seq: u64, source: DetectError },
}

/// An algorithm code that names no centre method.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
#[error("algorithm code {code} is none of 0 bbox, 1 ruler, 2 cog, 3 edgefit")]
pub struct AlgorithmCodeError {
    pub code: u8,
}

/// The centre method of a wire code (`CentreSet::algorithm`, `VisionCommand::algorithm`).
pub fn algorithm_from_code(code: u8) -> Option<Algorithm> {
    Algorithm::ALL.into_iter().find(|&a| algorithm_code(a) == code)
}

/// The per-frame work of a vision process; owns every buffer it needs.
#[derive(Debug, Clone)]
pub struct Worker {
    roi: Detector,
    calib: Calibrator,
    calibration: Calibration,
    angle_hint_rad: f64,
}

/// Full-frame cups a frame can hold (about 17 × 35 on the sensor at the nominal pitch),
/// reserved at once so that the first full frames do not grow the lists.
const VGA_CUPS: usize = 1024;

impl Worker {
    pub fn new(config: WorkerConfig) -> Self {
        let calibration = Calibration {
            centres: Vec::with_capacity(VGA_CUPS),
            filled: Vec::with_capacity(VGA_CUPS),
            ..Default::default()
        };
        Self {
            roi: Detector::new(config.detector),
            calib: Calibrator::new(config.calib),
            calibration,
            angle_hint_rad: config.angle_hint_rad,
        }
    }

    /// The centre method for ROI frames.
    pub fn algorithm(&self) -> Algorithm {
        self.roi.config.algorithm
    }

    /// Switches the ROI frames' centre method from the next frame on; an unknown code
    /// leaves it as it was.
    pub fn set_algorithm(&mut self, code: u8) -> Result<Algorithm, AlgorithmCodeError> {
        let a = algorithm_from_code(code).ok_or(AlgorithmCodeError { code })?;
        self.roi.set_algorithm(a);
        Ok(a)
    }

    /// The grid angle the next full frame starts from, radians.
    pub fn angle_hint_rad(&self) -> f64 {
        self.angle_hint_rad
    }

    pub fn set_angle_hint(&mut self, angle_rad: f64) {
        self.angle_hint_rad = angle_rad;
    }

    /// The last full frame's calibration result (cups, grid, upper-left cup), for a caller
    /// that needs more than the 16 cups of the message.
    pub fn last_calibration(&self) -> &Calibration {
        &self.calibration
    }

    /// The centre set of one frame into `out`, overwritten entirely: the frame's stamps,
    /// sequence number, offset and mode from `header`, the cups from `pixels` (row-major,
    /// stride = width). Left at 0 for the caller: `t_frame_received_ns`, `t_published_ns`,
    /// `processing_ns`, `instance` (they need a clock and the process's identity).
    ///
    /// On `Err` the set is still a valid message for the frame: no cups, flagged
    /// [`centre_flags::BAD_FRAME`].
    pub fn process(&mut self, header: &FrameHeader, pixels: &[u8], out: &mut CentreSet) -> Result<(), FrameError> {
        *out = CentreSet {
            seq: header.seq,
            t_exposure_ns: header.t_exposure_ns,
            t_frame_published_ns: header.t_published_ns,
            offset_x: header.offset_x,
            offset_y: header.offset_y,
            mode: header.mode.min(u8::MAX as u32) as u8,
            algorithm: algorithm_code(self.algorithm()),
            ..CentreSet::default()
        };
        let r = self.check(header, pixels).and_then(|mode| {
            let (w, h) = (header.width as usize, header.height as usize);
            let r = match mode {
                FrameMode::Roi => self.roi(pixels, w, h, out),
                FrameMode::Vga => self.vga(pixels, w, h, out),
            };
            r.map_err(|source| FrameError::Detect {
                seq: header.seq,
                source,
            })
        });
        if r.is_err() {
            out.count = 0;
            out.flags = centre_flags::BAD_FRAME;
        }
        r
    }

    /// The frame's mode, if the header describes a frame this worker takes and the payload
    /// matches it.
    fn check(&self, header: &FrameHeader, pixels: &[u8]) -> Result<FrameMode, FrameError> {
        let seq = header.seq;
        let (width, height) = (header.width, header.height);
        let (mode, max_width, max_height) = match header.mode {
            m if m == FrameMode::Roi as u32 => (FrameMode::Roi, self.roi.config.max_width, self.roi.config.max_height),
            m if m == FrameMode::Vga as u32 => (
                FrameMode::Vga,
                self.calib.config.max_width,
                self.calib.config.max_height,
            ),
            mode => return Err(FrameError::UnknownMode { seq, mode }),
        };
        if width == 0 || height == 0 {
            return Err(FrameError::Empty { seq, width, height });
        }
        let max_width = max_width.min(SENSOR_WIDTH);
        let max_height = max_height.min(SENSOR_HEIGHT);
        if width as usize > max_width || height as usize > max_height {
            return Err(FrameError::TooLarge {
                seq,
                width,
                height,
                max_width,
                max_height,
            });
        }
        // Both at most the sensor's size here: the product cannot overflow.
        let expected = width as usize * height as usize;
        if pixels.len() != expected {
            return Err(FrameError::Length {
                seq,
                width,
                height,
                expected,
                got: pixels.len(),
            });
        }
        Ok(mode)
    }

    fn roi(&mut self, pixels: &[u8], w: usize, h: usize, out: &mut CentreSet) -> Result<(), DetectError> {
        let algorithm = self.algorithm();
        let d = self.roi.detect(pixels, w, h)?;
        fill_centre_set(d, algorithm, out);
        Ok(())
    }

    /// A full frame: the measured cups nearest the upper-left cup, nearest first, with their
    /// grid cells counted from it (its own cell is (0, 0), whether it was measured or only
    /// filled from the grid).
    fn vga(&mut self, pixels: &[u8], w: usize, h: usize, out: &mut CentreSet) -> Result<(), DetectError> {
        self.calib
            .measure_into(pixels, w, h, self.angle_hint_rad, &mut self.calibration)?;
        let c = &self.calibration;
        out.algorithm = algorithm_code(Algorithm::EdgeFit);
        out.calib = match self.calib.check(c) {
            Ok(()) => calib_refusal::NONE,
            Err(CalibError::NoGrid) => calib_refusal::NO_GRID,
            Err(CalibError::OutOfFocus { .. }) => calib_refusal::OUT_OF_FOCUS,
            Err(CalibError::AngleTooLarge { .. }) => calib_refusal::ANGLE_TOO_LARGE,
        };
        if let Some(a) = c.angle_rad {
            out.angle_rad = a as f32;
            out.flags |= centre_flags::ANGLE_MEASURED;
            // Homing's frames follow one another at the same rotation: starting from the last
            // angle spares the detector its second pass when the substrate is turned more
            // than a quarter degree (see `Calibrator::measure_into`).
            self.angle_hint_rad = a;
        }
        let Some(ul) = c.upper_left else {
            return Ok(());
        };
        out.upper_left_px = [ul[0] as f32, ul[1] as f32];
        let nearest = nearest_k(&c.centres, ul);
        let max_residual = GridFitConfig::default().max_residual_px;
        let home = c.grid.and_then(|g| g.node_of(ul)).map(|(n, _)| n);
        for &(_, k) in nearest.as_slice() {
            let p = c.centres[k as usize];
            let cell = match (c.grid, home) {
                (Some(g), Some((i0, j0))) => g
                    .node_of(p)
                    .filter(|&(_, r)| r <= max_residual)
                    .map(|((i, j), _)| (cell_u8(i - i0), cell_u8(j - j0))),
                _ => None,
            };
            let (col, row) = match cell {
                Some((Some(col), Some(row))) => (col, row),
                _ => (NO_CELL, NO_CELL),
            };
            out.push(CupCentre {
                x_px: p[0] as f32,
                y_px: p[1] as f32,
                residual_px: 0.0,
                state: CupState::Measured as u8,
                col,
                row,
                reason: 0,
            });
        }
        Ok(())
    }
}

/// A cell index counted from the upper-left cup as u8; `None` where it does not fit
/// (negative, or 255, which is [`NO_CELL`]). Negative cells occur only for a cup left of
/// or above the upper-left one that is nevertheless among the 16 nearest, which a grid
/// under 1° of rotation does not give.
fn cell_u8(d: i32) -> Option<u8> {
    u8::try_from(d).ok().filter(|&v| v != NO_CELL)
}

/// The up to [`MAX_CUPS`] nearest points to `to` as (squared distance, index), nearest
/// first; a fixed array, so no allocation.
#[derive(Debug, Clone, Copy)]
struct Nearest {
    items: [(f64, u32); MAX_CUPS],
    len: usize,
}

impl Nearest {
    fn as_slice(&self) -> &[(f64, u32)] {
        &self.items[..self.len]
    }
}

fn nearest_k(points: &[[f64; 2]], to: [f64; 2]) -> Nearest {
    let mut n = Nearest {
        items: [(f64::INFINITY, 0); MAX_CUPS],
        len: 0,
    };
    for (k, p) in points.iter().enumerate() {
        let d2 = (p[0] - to[0]).powi(2) + (p[1] - to[1]).powi(2);
        if n.len == MAX_CUPS && d2 >= n.items[MAX_CUPS - 1].0 {
            continue;
        }
        // Insertion into the sorted prefix; equal distances keep the detector's order.
        let mut i = n.len.min(MAX_CUPS - 1);
        while i > 0 && n.items[i - 1].0 > d2 {
            n.items[i] = n.items[i - 1];
            i -= 1;
        }
        n.items[i] = (d2, k as u32);
        n.len = (n.len + 1).min(MAX_CUPS);
    }
    n
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nearest_keeps_the_sixteen_closest_in_order() {
        let pts: Vec<[f64; 2]> = (0..40).rev().map(|i| [i as f64, 0.0]).collect();
        let n = nearest_k(&pts, [0.0, 0.0]);
        let got: Vec<f64> = n.as_slice().iter().map(|&(_, k)| pts[k as usize][0]).collect();
        assert_eq!(got, (0..16).map(|i| i as f64).collect::<Vec<_>>());
        let few = nearest_k(&pts[..3], [100.0, 0.0]);
        assert_eq!(few.len, 3);
        assert_eq!(pts[few.as_slice()[0].1 as usize][0], 39.0);
    }

    #[test]
    fn codes_round_trip() {
        for a in Algorithm::ALL {
            assert_eq!(algorithm_from_code(algorithm_code(a)), Some(a));
        }
        assert_eq!(algorithm_from_code(4), None);
        assert_eq!(cell_u8(-1), None);
        assert_eq!(cell_u8(255), None);
        assert_eq!(cell_u8(3), Some(3));
    }
}
