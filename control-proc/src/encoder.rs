//! The product as encoder (DESIGN.md §6): a frame's measured cup centres give the stage
//! position modulo the pitch; the prediction picks the whole cups.
//!
//! Each measured cup at image offset d (µm) says: the stage is at p = R(a)·s_cup − d, where
//! s_cup is the nominal position of the cup the prediction p̂ puts there (the nearest grid
//! point to R(−a)·(p̂ + d)). That is right while the prediction is off by less than half a
//! pitch (132 µm along a row, 45 µm across); a measurement is refused when a cup's
//! remainder comes within `ambiguity` of half a pitch, and lock is lost after
//! `unlock_frames` refused or inconsistent frames in a row.
//!
//! Filled and rejected cups never measure (they are not seen, or not trusted).

use crate::geometry::Geometry;
use serde::{Deserialize, Serialize};
use shm_schema::{CentreSet, CupState};

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EncoderConfig {
    /// A cup whose position is this close (as a fraction of the pitch) to halfway between
    /// two grid points makes the frame ambiguous.
    pub ambiguity: f64,
    /// Cups that disagree with the frame's median by more than this are dropped, µm.
    pub outlier_um: f64,
    /// Frames in a row without an acceptable measurement before lock is lost.
    pub unlock_frames: u32,
}

impl Default for EncoderConfig {
    fn default() -> Self {
        Self {
            ambiguity: 0.15,
            outlier_um: 5.0,
            unlock_frames: 5,
        }
    }
}

/// What one frame says about the stage position.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Reading {
    /// Stage position at the frame's mid-exposure, µm.
    pub pos_um: [f64; 2],
    /// Cups that measured.
    pub cups: u32,
    /// The cup nearest the image centre (row, col).
    pub centre_cup: (i32, i32),
    /// RMS spread of the cups' positions about their mean, µm.
    pub spread_um: f64,
}

/// Why a frame gave no reading.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum NoReading {
    /// No measured cup.
    NoCups,
    /// The prediction is too far off to tell which cup is which.
    Ambiguous,
}

/// One measured cup of a frame: its cell (row, col), the stage position it says, and its
/// image offset d from the image centre (µm).
pub type CupReading = ((i32, i32), [f64; 2], [f64; 2]);

/// The stage position of every measured cup: (cup, position), with the cups' offsets d.
pub fn cup_positions(
    g: &Geometry,
    set: &CentreSet,
    predicted_um: [f64; 2],
    ambiguity: f64,
    out: &mut Vec<CupReading>,
) -> Result<(), NoReading> {
    out.clear();
    let mut ambiguous = false;
    for cup in set.cups() {
        if CupState::from_u8(cup.state) != Some(CupState::Measured) {
            continue;
        }
        let d = g.offset_um(set.sensor_px(cup.x_px, cup.y_px));
        let s_hat = g.substrate_of([predicted_um[0] + d[0], predicted_um[1] + d[1]]);
        let (cell, rem) = g.nearest_cup(s_hat);
        if (rem[0].abs() / g.pitch_um[0]) > 0.5 - ambiguity || (rem[1].abs() / g.pitch_um[1]) > 0.5 - ambiguity {
            ambiguous = true;
            continue;
        }
        let p_cup = g.stage_of(g.cup_um(cell.0, cell.1));
        out.push((cell, [p_cup[0] - d[0], p_cup[1] - d[1]], d));
    }
    if out.is_empty() {
        return Err(if ambiguous {
            NoReading::Ambiguous
        } else {
            NoReading::NoCups
        });
    }
    Ok(())
}

/// The frame's reading: the mean over the cups that agree with their median.
pub fn read(
    g: &Geometry,
    config: &EncoderConfig,
    set: &CentreSet,
    predicted_um: [f64; 2],
    scratch: &mut Vec<CupReading>,
) -> Result<Reading, NoReading> {
    cup_positions(g, set, predicted_um, config.ambiguity, scratch)?;
    let median = |axis: usize| {
        let mut v: [f64; 16] = [0.0; 16];
        let n = scratch.len().min(16);
        for (i, c) in scratch.iter().take(n).enumerate() {
            v[i] = c.1[axis];
        }
        let v = &mut v[..n];
        v.sort_by(f64::total_cmp);
        if n % 2 == 1 {
            v[n / 2]
        } else {
            0.5 * (v[n / 2 - 1] + v[n / 2])
        }
    };
    let m = [median(0), median(1)];
    let (mut sum, mut sq, mut n) = ([0.0; 2], 0.0, 0u32);
    let mut centre = (scratch[0].0, f64::INFINITY);
    for &(cell, p, d) in scratch.iter() {
        if (p[0] - m[0]).abs() > config.outlier_um || (p[1] - m[1]).abs() > config.outlier_um {
            continue;
        }
        sum[0] += p[0];
        sum[1] += p[1];
        n += 1;
        let r2 = d[0] * d[0] + d[1] * d[1];
        if r2 < centre.1 {
            centre = (cell, r2);
        }
    }
    if n == 0 {
        return Err(NoReading::NoCups);
    }
    let mean = [sum[0] / n as f64, sum[1] / n as f64];
    for &(_, p, _) in scratch.iter() {
        if (p[0] - m[0]).abs() <= config.outlier_um && (p[1] - m[1]).abs() <= config.outlier_um {
            sq += (p[0] - mean[0]).powi(2) + (p[1] - mean[1]).powi(2);
        }
    }
    Ok(Reading {
        pos_um: mean,
        cups: n,
        centre_cup: centre.0,
        spread_um: (sq / n as f64).sqrt(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use shm_schema::CupCentre;

    /// The frame a camera at stage position `p` sees: the cups of a 3 × 3 window around the
    /// image centre, at their nominal positions.
    fn frame(g: &Geometry, p: [f64; 2]) -> CentreSet {
        let mut set = CentreSet {
            offset_x: 263,
            offset_y: 224,
            ..CentreSet::default()
        };
        let s = g.substrate_of(p);
        let (c, _) = g.nearest_cup(s);
        for dr in -1..=1 {
            for dc in -1..=1 {
                let cup = g.stage_of(g.cup_um(c.0 + dr, c.1 + dc));
                let d = [cup[0] - p[0], cup[1] - p[1]];
                set.push(CupCentre {
                    x_px: (d[0] / g.um_per_px + 329.0 - 263.0) as f32,
                    y_px: (d[1] / g.um_per_px + 246.0 - 224.0) as f32,
                    state: CupState::Measured as u8,
                    ..CupCentre::default()
                });
            }
        }
        set
    }

    #[test]
    fn the_reading_unwraps_with_the_prediction_up_to_its_limit() {
        let g = Geometry {
            angle_rad: 0.8f64.to_radians(),
            ..Geometry::default()
        };
        let cfg = EncoderConfig::default();
        let mut scratch = Vec::new();
        let p = [5_000.3, 1_234.7];
        let set = frame(&g, p);
        // Any prediction error below (0.5 − ambiguity) of the pitch gives the true position
        // (to the f32 rounding of the pixel positions).
        let limit = [
            g.pitch_um[0] * (0.5 - cfg.ambiguity),
            g.pitch_um[1] * (0.5 - cfg.ambiguity),
        ];
        for &(ex, ey) in &[
            (0.0, 0.0),
            (0.9, 0.0),
            (-0.9, 0.0),
            (0.0, 0.9),
            (0.0, -0.9),
            (0.6, -0.6),
        ] {
            // Prediction errors along the substrate axes.
            let e = g.stage_of([ex * limit[0], ey * limit[1]]);
            let r = read(&g, &cfg, &set, [p[0] + e[0], p[1] + e[1]], &mut scratch).expect("reading");
            assert!(
                (r.pos_um[0] - p[0]).abs() < 0.01 && (r.pos_um[1] - p[1]).abs() < 0.01,
                "{r:?}"
            );
            assert_eq!(r.cups, 9);
        }
        // A prediction a whole pitch off reads a whole pitch off (that is what lock means);
        // one near half a pitch is refused.
        let e = g.stage_of([g.pitch_um[0], 0.0]);
        let r = read(&g, &cfg, &set, [p[0] + e[0], p[1] + e[1]], &mut scratch).expect("reading");
        assert!((r.pos_um[0] - p[0] - e[0]).abs() < 0.01);
        let e = g.stage_of([0.0, 0.48 * g.pitch_um[1]]);
        assert_eq!(
            read(&g, &cfg, &set, [p[0] + e[0], p[1] + e[1]], &mut scratch),
            Err(NoReading::Ambiguous)
        );
    }

    #[test]
    fn filled_and_rejected_cups_do_not_measure_and_outliers_are_dropped() {
        let g = Geometry::default();
        let cfg = EncoderConfig::default();
        let mut scratch = Vec::new();
        let p = [1_000.0, 500.0];
        let mut set = frame(&g, p);
        set.cups[0].state = CupState::Filled as u8;
        set.cups[1].state = CupState::Rejected as u8;
        set.cups[2].x_px += 3.0; // 18 µm off
        let r = read(&g, &cfg, &set, p, &mut scratch).expect("reading");
        assert_eq!(r.cups, 6);
        assert!((r.pos_um[0] - p[0]).abs() < 0.01, "{r:?}");
        for c in set.cups.iter_mut() {
            c.state = CupState::Filled as u8;
        }
        assert_eq!(read(&g, &cfg, &set, p, &mut scratch), Err(NoReading::NoCups));
    }
}
