//! The detector's answer as the `vision/centres` message (shm-schema).

use crate::detector::{Algorithm, CupStatus, Detection, Polarity, Rejection};
use shm_schema::{centre_flags, CentreSet, CupCentre, CupState, NO_CELL};

/// Wire code of an algorithm in `CentreSet::algorithm`.
pub fn algorithm_code(a: Algorithm) -> u8 {
    match a {
        Algorithm::BBox => 0,
        Algorithm::Ruler => 1,
        Algorithm::Cog => 2,
        Algorithm::EdgeFit => 3,
    }
}

/// Wire code of a rejection in `CupCentre::reason` (0 = none).
pub fn rejection_code(r: Option<Rejection>) -> u8 {
    match r {
        None => 0,
        Some(Rejection::TouchesBorder) => 1,
        Some(Rejection::Size) => 2,
        Some(Rejection::Shape) => 3,
        Some(Rejection::EdgeFit) => 4,
        Some(Rejection::FewEdgePoints) => 5,
        Some(Rejection::EdgeOutliers) => 6,
        Some(Rejection::EdgeResidual) => 7,
        Some(Rejection::Intensity) => 8,
        Some(Rejection::Duplicate) => 9,
        Some(Rejection::EdgeContrast) => 10,
        Some(Rejection::SizeAnomaly) => 11,
    }
}

/// Fills `out` (frame stamps left to the caller) from a detection: measured cups first,
/// then filled positions, then rejected blobs, as many as fit.
pub fn fill_centre_set(d: &Detection, algorithm: Algorithm, out: &mut CentreSet) {
    out.count = 0;
    out.algorithm = algorithm_code(algorithm);
    out.polarity = match d.polarity {
        Some(Polarity::Bright) => 1,
        Some(Polarity::Dark) => 2,
        _ => 0,
    };
    out.angle_rad = d.angle_rad as f32;
    out.flags = if d.angle_measured {
        centre_flags::ANGLE_MEASURED
    } else {
        0
    } | if d.overflow { centre_flags::WORK_CAP_HIT } else { 0 };
    for status in [CupStatus::Measured, CupStatus::Filled, CupStatus::Rejected] {
        for c in d.cups.iter().filter(|c| c.status == status) {
            let (col, row) = c.cell.unwrap_or((NO_CELL, NO_CELL));
            let state = match status {
                CupStatus::Measured => CupState::Measured,
                CupStatus::Filled => CupState::Filled,
                CupStatus::Rejected => CupState::Rejected,
            };
            if !out.push(CupCentre {
                x_px: c.x as f32,
                y_px: c.y as f32,
                residual_px: c.residual_px,
                state: state as u8,
                col,
                row,
                reason: rejection_code(c.rejection),
            }) {
                return;
            }
        }
    }
}
