//! The count check: which cups a frame shows, told from the cups' own scatter.
//!
//! The encoder counts the cups from the prediction: after a stretch without readings (a
//! camera restart, a stop, a controller taking over) a prediction off by more than half a
//! pitch counts them from a neighbour, and the reading is then as consistent as a right
//! one: every cup sits on the grid, a pitch or a row from where it is. What tells them
//! apart is the cups themselves. No two are made at exactly their nominal place (the
//! banks' scatter, a fraction of a micrometre); the loop learns each cup's place against
//! the estimate as it passes ([`CupMap`]), and a frame's cups, compared with the places
//! learned for the cells a count gives them, fit the right count to within the
//! measurement's noise and any other count to within the scatter of two cups.
//!
//! [`candidates`] are the counts the prediction allows (the reading within the bound of
//! how far the prediction can have gone, `drift`); [`check`] says which of them the cups
//! fit, or that they cannot tell (too few learned in view, or a substrate whose cups are
//! placed more exactly than they are measured): then no count is taken.

use std::collections::HashMap;

/// Each cup's learned place: the mean of (estimate − the position its view says) over the
/// frames that measured it, stage axes, µm; with the spread of those frames about it.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct CupMap {
    cells: HashMap<(i32, i32), Cell>,
}

#[derive(Debug, Clone, Copy, Default, PartialEq)]
struct Cell {
    sum: [f64; 2],
    sq: f64,
    n: u32,
}

impl CupMap {
    /// One frame's measurement of cup `cell`: the estimate minus the position it says.
    pub fn add(&mut self, cell: (i32, i32), e: [f64; 2]) {
        let c = self.cells.entry(cell).or_default();
        c.sum[0] += e[0];
        c.sum[1] += e[1];
        c.sq += e[0] * e[0] + e[1] * e[1];
        c.n += 1;
    }

    /// The learned place of `cell`, if measured at all.
    pub fn mean(&self, cell: (i32, i32)) -> Option<[f64; 2]> {
        self.cells
            .get(&cell)
            .filter(|c| c.n > 0)
            .map(|c| [c.sum[0] / f64::from(c.n), c.sum[1] / f64::from(c.n)])
    }

    /// Frames that measured `cell`.
    pub fn frames(&self, cell: (i32, i32)) -> u32 {
        self.cells.get(&cell).map_or(0, |c| c.n)
    }

    /// One frame's noise about a cup's learned place, per axis, µm: pooled over the cups
    /// measured at least `min_frames` times (`None` before there are any).
    pub fn frame_noise_um(&self, min_frames: u32) -> Option<f64> {
        let (mut ss, mut dof) = (0.0, 0.0);
        for c in self.cells.values().filter(|c| c.n >= min_frames.max(2)) {
            let n = f64::from(c.n);
            let m2 = (c.sum[0] * c.sum[0] + c.sum[1] * c.sum[1]) / n;
            ss += (c.sq - m2).max(0.0);
            dof += 2.0 * (n - 1.0);
        }
        (dof > 0.0).then(|| (ss / dof).sqrt())
    }
}

/// The check's settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CheckConfig {
    /// A cup counts once its place is learned from this many frames.
    pub min_frames: u32,
    /// Cups with learned places each count tried must match.
    pub min_cups: usize,
    /// The best count fits if every other's residual is at least this many times its own
    /// ...
    pub margin: f64,
    /// ... and this many times one frame's noise (the cups scatter more than they are
    /// measured).
    pub scatter_sigmas: f64,
}

impl Default for CheckConfig {
    fn default() -> Self {
        Self {
            min_frames: 4,
            min_cups: 5,
            margin: 3.0,
            scatter_sigmas: 5.0,
        }
    }
}

/// How one count fits.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Fit {
    /// The count's shift from the frame's own: cells (rows, cols).
    pub shift: (i32, i32),
    /// RMS of the cups' places against the learned ones (their common part removed),
    /// per axis, µm.
    pub rms_um: f64,
    /// Cups compared.
    pub cups: usize,
}

/// What the cups say about the frame's count.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Verdict {
    /// The prediction allows one count only: the frame's own shifted by this.
    Only((i32, i32)),
    /// Of the counts the prediction allows, one fits the cups and no other does: its
    /// shift from the frame's; the best other for the record.
    Fits { best: Fit, next: Fit },
    /// The prediction allows several counts and the cups cannot tell them apart (too
    /// few learned in view, or cups placed more exactly than they are measured).
    Unknown { best: Option<Fit>, next: Option<Fit> },
    /// The prediction allows none: the reading is farther from it than it can have gone.
    Beyond,
}

impl Verdict {
    /// The count to take, if the frame tells one.
    pub fn shift(&self) -> Option<(i32, i32)> {
        match self {
            Verdict::Only(s) => Some(*s),
            Verdict::Fits { best, .. } => Some(best.shift),
            _ => None,
        }
    }
}

/// The shifts of a frame's count (rows, cols) that put the stage within `bound_um` of the
/// prediction, per axis, with the frame's reading `read_um` from it (stage axes along the
/// grid: a rotation of a few milliradians is within the slack).
pub fn candidates(read_um: [f64; 2], bound_um: [f64; 2], pitch_um: [f64; 2], slack_um: f64) -> Vec<(i32, i32)> {
    let axis = |i: usize| -> Vec<i32> {
        let b = bound_um[i] + slack_um;
        let lo = ((-b - read_um[i]) / pitch_um[i]).ceil() as i32;
        let hi = ((b - read_um[i]) / pitch_um[i]).floor() as i32;
        (lo..=hi).collect()
    };
    let (cols, rows) = (axis(0), axis(1));
    let mut v = Vec::with_capacity(cols.len() * rows.len());
    for &dr in &rows {
        for &dc in &cols {
            v.push((dr, dc));
        }
    }
    v
}

/// Checks a frame's count among `shifts` (from [`candidates`]): `cups` are its measured
/// cups as counted, each with the estimate minus the position it says (µm, stage axes).
pub fn check(map: &CupMap, cups: &[((i32, i32), [f64; 2])], shifts: &[(i32, i32)], cfg: &CheckConfig) -> Verdict {
    match shifts {
        [] => return Verdict::Beyond,
        [only] => return Verdict::Only(*only),
        _ => {}
    }
    let mut fits: Vec<Fit> = Vec::new();
    let mut d: Vec<[f64; 2]> = Vec::with_capacity(cups.len());
    let mut all = true;
    for &(dr, dc) in shifts {
        d.clear();
        for &(cell, e) in cups {
            let c = (cell.0 + dr, cell.1 + dc);
            if map.frames(c) < cfg.min_frames {
                continue;
            }
            if let Some(m) = map.mean(c) {
                d.push([e[0] - m[0], e[1] - m[1]]);
            }
        }
        if d.len() < cfg.min_cups.max(2) {
            all = false;
            continue;
        }
        let n = d.len() as f64;
        let mean = [
            d.iter().map(|v| v[0]).sum::<f64>() / n,
            d.iter().map(|v| v[1]).sum::<f64>() / n,
        ];
        let ss: f64 = d
            .iter()
            .map(|v| (v[0] - mean[0]).powi(2) + (v[1] - mean[1]).powi(2))
            .sum();
        fits.push(Fit {
            shift: (dr, dc),
            rms_um: (ss / (2.0 * (n - 1.0))).sqrt(),
            cups: d.len(),
        });
    }
    fits.sort_by(|a, b| a.rms_um.total_cmp(&b.rms_um));
    let best = fits.first().copied();
    let next = fits.get(1).copied();
    let noise = map.frame_noise_um(cfg.min_frames);
    match (best, next, noise) {
        // Every count allowed was compared (the right one among them), the best clearly
        // better than any other, and the others off by more than noise can make them.
        (Some(b), Some(n), Some(noise))
            if all && n.rms_um >= cfg.margin * b.rms_um && n.rms_um >= cfg.scatter_sigmas * noise =>
        {
            Verdict::Fits { best: b, next: n }
        }
        _ => Verdict::Unknown { best, next },
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A substrate whose cups scatter by `jitter` µm, learned over 10 frames with `noise`
    /// µm of measurement noise (a fixed pseudo-random sequence).
    fn learned(jitter: f64, noise: f64, rows: i32, cols: i32) -> (CupMap, impl Fn((i32, i32)) -> [f64; 2]) {
        let place = move |(r, c): (i32, i32)| {
            let h = |k: i32| ((k as f64 * 12.9898).sin() * 43758.5453).fract();
            [
                jitter * (h(r * 131 + c) - 0.5) * 3.4,
                jitter * (h(r * 71 + c * 17 + 5) - 0.5) * 3.4,
            ]
        };
        let mut map = CupMap::default();
        let mut k = 0;
        for _ in 0..10 {
            for r in 0..rows {
                for c in 0..cols {
                    k += 1;
                    let n = |j: i32| noise * (((k * 7 + j) as f64 * 78.233).sin() * 12345.678).fract();
                    let p = place((r, c));
                    map.add((r, c), [p[0] + n(0), p[1] + n(1)]);
                }
            }
        }
        (map, place)
    }

    fn frame(
        place: &impl Fn((i32, i32)) -> [f64; 2],
        at: (i32, i32),
        counted: (i32, i32),
        common: [f64; 2],
    ) -> Vec<((i32, i32), [f64; 2])> {
        let mut v = Vec::new();
        for r in -1..=1 {
            for c in -1..=1 {
                let truth = (at.0 + r, at.1 + c);
                let p = place(truth);
                v.push(((counted.0 + r, counted.1 + c), [p[0] + common[0], p[1] + common[1]]));
            }
        }
        v
    }

    /// Every count within two columns and three rows.
    fn wide() -> Vec<(i32, i32)> {
        candidates([0.0; 2], [600.0, 300.0], [264.0, 90.0], 0.0)
    }

    #[test]
    fn the_counts_allowed_are_those_within_the_bound() {
        assert_eq!(wide().len(), 5 * 7);
        // Read 20 µm ahead, within 40 µm: only the frame's own count.
        assert_eq!(candidates([20.0, 0.0], [40.0, 10.0], [264.0, 90.0], 2.0), vec![(0, 0)]);
        // Read 60 µm ahead, within 250 µm: the stage 60 ahead, or 204 behind.
        assert_eq!(
            candidates([60.0, 0.0], [250.0, 10.0], [264.0, 90.0], 2.0),
            vec![(0, -1), (0, 0)]
        );
        // Read 30 µm across the rows, within 20: no count at all.
        assert!(candidates([0.0, 30.0], [10.0, 20.0], [264.0, 90.0], 2.0).is_empty());
        let map = CupMap::default();
        assert_eq!(
            check(&map, &[], &[(0, 0)], &CheckConfig::default()),
            Verdict::Only((0, 0))
        );
        assert_eq!(check(&map, &[], &[], &CheckConfig::default()), Verdict::Beyond);
    }

    #[test]
    fn the_right_count_fits_and_a_shifted_one_is_told_by_how_far() {
        let (map, place) = learned(0.5, 0.05, 10, 20);
        let cfg = CheckConfig::default();
        // Counted right, with the estimate a micrometre off (the common part).
        match check(&map, &frame(&place, (4, 8), (4, 8), [1.0, -0.7]), &wide(), &cfg) {
            Verdict::Fits { best, .. } => assert_eq!(best.shift, (0, 0)),
            v => panic!("{v:?}"),
        }
        // Counted a column too far, a row and a column short, three rows and two columns
        // too far.
        for (truth, counted) in [((4, 8), (4, 9)), ((5, 7), (4, 8)), ((2, 3), (5, 5))] {
            match check(&map, &frame(&place, truth, counted, [0.3, 0.2]), &wide(), &cfg) {
                Verdict::Fits { best, .. } => {
                    assert_eq!(
                        best.shift,
                        (truth.0 - counted.0, truth.1 - counted.1),
                        "{truth:?} {counted:?}"
                    )
                }
                v => panic!("{truth:?} {counted:?}: {v:?}"),
            }
        }
    }

    #[test]
    fn cups_placed_more_exactly_than_measured_cannot_tell() {
        let (map, place) = learned(0.01, 0.1, 10, 20);
        let v = check(
            &map,
            &frame(&place, (4, 8), (4, 9), [0.0; 2]),
            &wide(),
            &CheckConfig::default(),
        );
        assert!(matches!(v, Verdict::Unknown { .. }), "{v:?}");
    }

    #[test]
    fn a_count_allowed_whose_cups_were_never_seen_cannot_be_ruled_out() {
        let (map, place) = learned(0.5, 0.05, 6, 20);
        // At row 4: the counts three rows on (rows 6–8) were never passed.
        let v = check(
            &map,
            &frame(&place, (4, 8), (4, 8), [0.0; 2]),
            &wide(),
            &CheckConfig::default(),
        );
        assert!(matches!(v, Verdict::Unknown { best: Some(_), .. }), "{v:?}");
        // Within one row either way they all were.
        let near = candidates([0.0; 2], [600.0, 100.0], [264.0, 90.0], 0.0);
        let v = check(
            &map,
            &frame(&place, (3, 8), (3, 8), [0.0; 2]),
            &near,
            &CheckConfig::default(),
        );
        assert!(
            matches!(
                v,
                Verdict::Fits {
                    best: Fit { shift: (0, 0), .. },
                    ..
                }
            ),
            "{v:?}"
        );
        let v = check(
            &CupMap::default(),
            &frame(&place, (3, 8), (3, 8), [0.0; 2]),
            &near,
            &CheckConfig::default(),
        );
        assert!(matches!(v, Verdict::Unknown { best: None, .. }), "{v:?}");
    }
}
