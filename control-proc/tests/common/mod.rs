//! What the controller's tests share: the centre set vision would give for a frame at the
//! true stage position.

use control_proc::Geometry;
use shm_schema::{centre_flags, CentreSet, CupCentre, CupState, FrameMode};

pub const UM_PER_PX: f64 = 6.0;
const CENTRE: [f64; 2] = [329.0, 246.0];

/// The centre set vision would give for a frame at true stage position `p` (µm): a full
/// frame's 16 measured cups nearest its upper-left cup, cells counted from it; or the
/// cups inside an ROI at `roi` (its offset).
pub fn frame(p: [f64; 2], angle: f64, roi: Option<[i32; 2]>, seq: u64, t_ns: u64) -> CentreSet {
    let (s, c) = angle.sin_cos();
    let g = Geometry::default();
    let mut cups = Vec::new();
    for r in 0..32 {
        for col in 0..64 {
            let sub = g.cup_um(r, col);
            let stage = [c * sub[0] - s * sub[1], s * sub[0] + c * sub[1]];
            let px = [
                CENTRE[0] + (stage[0] - p[0]) / UM_PER_PX,
                CENTRE[1] + (stage[1] - p[1]) / UM_PER_PX,
            ];
            let (ox, oy, w, h) = match roi {
                Some(o) => (f64::from(o[0]), f64::from(o[1]), 132.0, 45.0),
                None => (0.0, 0.0, 659.0, 493.0),
            };
            let q = [px[0] - ox, px[1] - oy];
            if q[0] >= 19.0 && q[0] <= w - 20.0 && q[1] >= 6.5 && q[1] <= h - 7.5 {
                cups.push((r, col, q));
            }
        }
    }
    let mut set = CentreSet {
        seq,
        t_exposure_ns: t_ns,
        mode: if roi.is_some() { FrameMode::Roi } else { FrameMode::Vga } as u8,
        angle_rad: angle as f32,
        flags: centre_flags::ANGLE_MEASURED,
        offset_x: roi.map_or(0, |o| o[0]),
        offset_y: roi.map_or(0, |o| o[1]),
        ..CentreSet::default()
    };
    let Some(&(r0, c0, ul)) = cups
        .iter()
        .min_by(|a, b| a.2[0].hypot(a.2[1]).total_cmp(&b.2[0].hypot(b.2[1])))
    else {
        return set;
    };
    if roi.is_none() {
        set.upper_left_px = [ul[0] as f32, ul[1] as f32];
        cups.sort_by(|a, b| {
            let da = (a.2[0] - ul[0]).hypot(a.2[1] - ul[1]);
            let db = (b.2[0] - ul[0]).hypot(b.2[1] - ul[1]);
            da.total_cmp(&db)
        });
    }
    for &(r, col, q) in cups.iter().take(16) {
        set.push(CupCentre {
            x_px: q[0] as f32,
            y_px: q[1] as f32,
            state: CupState::Measured as u8,
            col: if roi.is_none() { (col - c0) as u8 } else { 0 },
            row: if roi.is_none() { (r - r0) as u8 } else { 0 },
            ..CupCentre::default()
        });
    }
    set
}
