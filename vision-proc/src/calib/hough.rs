//! The paper's orientation measurement: the progressive probabilistic Hough transform
//! (PPHT, Matas, Galambos and Kittler 2000, as in OpenCV's `HoughLinesP`) on the first
//! derivative in x (Sobel).
//!
//! The Sobel-x response marks the cups' short sides. Stacked cups put those on long
//! dashed lines down the frame, along the grid's y axis (−sin a, cos a) for a grid angle
//! a. Edge pixels are the local maxima of |Sobel-x| along x above a fraction of the
//! frame's strongest responses (one pixel per edge and row). They vote in random order
//! into an accumulator over (ρ, θ) for lines near the vertical; a bin reaching the vote
//! threshold yields a line, which is followed from the voting pixel both ways through
//! gaps of up to `max_gap` px; a long enough segment is kept and its pixels withdraw their
//! votes. The angle is the length-weighted mean of the kept segments' angles, each from
//! its end points: what the paper reports as good to 0.15° ("the discrete nature of the
//! pixel grid"). Lines are searched within ±5° of the vertical (servoing needs ±1°), and the
//! transform stops after 32 segments. The grid fit ([`crate::calib::grid_fit`]) is the accurate measurement.

/// Settings of the transform.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HoughConfig {
    /// Lines are searched within ±this of the vertical, radians.
    pub max_angle_rad: f64,
    /// Accumulator resolution: angle, radians; distance, px.
    pub theta_step_rad: f64,
    pub rho_step_px: f64,
    /// Votes a bin needs to yield a line.
    pub vote_threshold: u32,
    /// Shortest kept segment, px.
    pub min_length_px: f64,
    /// Longest gap bridged while following a line, px (the gap between stacked cups).
    pub max_gap_px: f64,
    /// Edge pixels: |Sobel-x| above this fraction of its 99th percentile.
    pub edge_fraction: f32,
    /// The transform stops after this many segments (as OpenCV's `lines_max`).
    pub max_lines: usize,
    /// Seed of the voting order.
    pub seed: u64,
}

impl Default for HoughConfig {
    fn default() -> Self {
        Self {
            max_angle_rad: 5f64.to_radians(),
            theta_step_rad: 0.1f64.to_radians(),
            rho_step_px: 1.0,
            vote_threshold: 40,
            min_length_px: 100.0,
            max_gap_px: 8.0,
            edge_fraction: 0.4,
            max_lines: 32,
            seed: 0x4f0e_1234,
        }
    }
}

/// A kept segment, image pixels.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Segment {
    pub a: [f64; 2],
    pub b: [f64; 2],
}

impl Segment {
    pub fn length(&self) -> f64 {
        (self.b[0] - self.a[0]).hypot(self.b[1] - self.a[1])
    }
    /// The grid angle this segment gives, as a line along the grid's y axis: a with
    /// direction (−sin a, cos a).
    pub fn grid_angle(&self) -> f64 {
        let (mut dx, mut dy) = (self.b[0] - self.a[0], self.b[1] - self.a[1]);
        if dy < 0.0 {
            (dx, dy) = (-dx, -dy);
        }
        (-dx).atan2(dy)
    }
}

/// The answer.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct HoughResult {
    pub segments: Vec<Segment>,
    /// Length-weighted mean grid angle of the segments, radians; `None` without segments.
    pub angle_rad: Option<f64>,
    /// Edge pixels that voted.
    pub edge_pixels: usize,
}

/// The transform with its buffers.
#[derive(Debug, Clone)]
pub struct Hough {
    pub config: HoughConfig,
    grad: Vec<i16>,
    mask: Vec<bool>,
    points: Vec<(u16, u16)>,
    acc: Vec<u32>,
    cos_sin: Vec<(f32, f32)>,
}

impl Hough {
    pub fn new(config: HoughConfig) -> Self {
        let n_theta = (2.0 * config.max_angle_rad / config.theta_step_rad).round() as usize + 1;
        // θ is the angle of the line's normal from the x axis; a vertical line has θ = 0.
        let cos_sin = (0..n_theta)
            .map(|k| {
                let t = -config.max_angle_rad + k as f64 * config.theta_step_rad;
                (t.cos() as f32, t.sin() as f32)
            })
            .collect();
        Self {
            config,
            grad: Vec::new(),
            mask: Vec::new(),
            points: Vec::new(),
            acc: Vec::new(),
            cos_sin,
        }
    }

    /// Sobel-x edge pixels of the frame, thinned along x.
    fn edges(&mut self, px: &[u8], w: usize, h: usize) {
        self.grad.clear();
        self.grad.resize(w * h, 0);
        for y in 1..h.saturating_sub(1) {
            let (u, m, d) = (
                &px[(y - 1) * w..y * w],
                &px[y * w..(y + 1) * w],
                &px[(y + 1) * w..(y + 2) * w],
            );
            let g = &mut self.grad[y * w..(y + 1) * w];
            for x in 1..w - 1 {
                let r = u[x + 1] as i16 + 2 * m[x + 1] as i16 + d[x + 1] as i16;
                let l = u[x - 1] as i16 + 2 * m[x - 1] as i16 + d[x - 1] as i16;
                g[x] = (r - l).abs();
            }
        }
        // The threshold from the strongest responses: a histogram of |g| (≤ 1020).
        let mut hist = vec![0u32; 1021];
        for &g in &self.grad {
            hist[g as usize] += 1;
        }
        let total: u64 = hist.iter().map(|&c| c as u64).sum();
        let mut above = 0u64;
        let mut p99 = 0usize;
        for v in (0..hist.len()).rev() {
            above += hist[v] as u64;
            if above * 100 >= total {
                p99 = v;
                break;
            }
        }
        let t = ((self.config.edge_fraction * p99 as f32) as i16).max(8);
        self.mask.clear();
        self.mask.resize(w * h, false);
        self.points.clear();
        for y in 1..h.saturating_sub(1) {
            let g = &self.grad[y * w..(y + 1) * w];
            for x in 1..w - 1 {
                if g[x] > t && g[x] >= g[x - 1] && g[x] > g[x + 1] {
                    self.mask[y * w + x] = true;
                    self.points.push((x as u16, y as u16));
                }
            }
        }
    }

    /// Runs the transform on an 8-bit frame.
    pub fn run(&mut self, px: &[u8], w: usize, h: usize) -> HoughResult {
        let mut out = HoughResult::default();
        if w < 3 || h < 3 || px.len() < w * h || w > u16::MAX as usize || h > u16::MAX as usize {
            return out;
        }
        self.edges(px, w, h);
        out.edge_pixels = self.points.len();
        let cfg = self.config;
        let n_theta = self.cos_sin.len();
        let rho_max = (w as f64).hypot(h as f64);
        let n_rho = (2.0 * rho_max / cfg.rho_step_px).ceil() as usize + 1;
        self.acc.clear();
        self.acc.resize(n_theta * n_rho, 0);
        let (inv_step, off) = ((1.0 / cfg.rho_step_px) as f32, (rho_max / cfg.rho_step_px) as f32 + 0.5);
        // (Non-negative before the truncation: |x·c + y·s| ≤ ρ_max.)
        let rho_bin = |x: f32, y: f32, (c, s): (f32, f32)| -> usize { ((x * c + y * s) * inv_step + off) as usize };
        // A seeded shuffle of the points (the transform's random order, reproducible).
        let mut state = cfg.seed | 1;
        let mut rand = move || {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            state
        };
        let n = self.points.len();
        for i in (1..n).rev() {
            let j = (rand() % (i as u64 + 1)) as usize;
            self.points.swap(i, j);
        }
        let points = std::mem::take(&mut self.points);
        let mut weighted = (0.0, 0.0);
        for &(px0, py0) in &points {
            if out.segments.len() >= cfg.max_lines {
                break;
            }
            let idx = py0 as usize * w + px0 as usize;
            if !self.mask[idx] {
                continue; // taken by a segment already
            }
            let (x, y) = (px0 as f32, py0 as f32);
            // Vote, remembering the best bin.
            let (mut best, mut best_t) = (0u32, 0usize);
            for (t, &cs) in self.cos_sin.iter().enumerate() {
                let r = rho_bin(x, y, cs);
                let a = &mut self.acc[t * n_rho + r];
                *a += 1;
                if *a > best {
                    (best, best_t) = (*a, t);
                }
            }
            if best < cfg.vote_threshold {
                continue;
            }
            // Follow the line through this pixel along its direction (−sin θ, cos θ),
            // both ways, bridging gaps up to max_gap; a pixel counts when it or a
            // neighbour across the line is an edge pixel.
            let (c, s) = self.cos_sin[best_t];
            let dir = [-s as f64, c as f64];
            let mut ends = [[x as f64, y as f64]; 2];
            for (e, sign) in [1.0f64, -1.0].into_iter().enumerate() {
                let mut gap = 0.0;
                let mut k = 1.0;
                loop {
                    let p = [x as f64 + sign * k * dir[0], y as f64 + sign * k * dir[1]];
                    let (xi, yi) = (p[0].round() as isize, p[1].round() as isize);
                    if xi < 1 || yi < 1 || xi >= w as isize - 1 || yi >= h as isize - 1 {
                        break;
                    }
                    let hit = (-1..=1).any(|d| self.mask[yi as usize * w + (xi + d) as usize]);
                    if hit {
                        ends[e] = p;
                        gap = 0.0;
                    } else {
                        gap += 1.0;
                        if gap > cfg.max_gap_px {
                            break;
                        }
                    }
                    k += 1.0;
                }
            }
            let seg = Segment { a: ends[1], b: ends[0] };
            let long = seg.length() >= cfg.min_length_px;
            // Withdraw the segment's pixels (and, if it is kept, their votes).
            let len = seg.length().ceil() as usize;
            for step in 0..=len {
                let t = step as f64 / len.max(1) as f64;
                let p = [
                    seg.a[0] + t * (seg.b[0] - seg.a[0]),
                    seg.a[1] + t * (seg.b[1] - seg.a[1]),
                ];
                let (xi, yi) = (p[0].round() as isize, p[1].round() as isize);
                for d in -1..=1 {
                    let xx = xi + d;
                    if xx < 0 || xx >= w as isize || yi < 0 || yi >= h as isize {
                        continue;
                    }
                    let i = yi as usize * w + xx as usize;
                    if !self.mask[i] {
                        continue;
                    }
                    self.mask[i] = false;
                    if long {
                        for (tt, &cs) in self.cos_sin.iter().enumerate() {
                            let r = rho_bin(xx as f32, yi as f32, cs);
                            let a = &mut self.acc[tt * n_rho + r];
                            *a = a.saturating_sub(1);
                        }
                    }
                }
            }
            if long {
                let l = seg.length();
                weighted.0 += l * seg.grid_angle();
                weighted.1 += l;
                out.segments.push(seg);
            }
        }
        self.points = points;
        if weighted.1 > 0.0 {
            out.angle_rad = Some(weighted.0 / weighted.1);
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Dashed vertical bars (11 px on, 4 off) tilted so that the grid angle is `a`.
    fn bars(w: usize, h: usize, a: f64) -> Vec<u8> {
        let (s, c) = a.sin_cos();
        (0..w * h)
            .map(|i| {
                let (x, y) = ((i % w) as f64 - w as f64 / 2.0, (i / w) as f64 - h as f64 / 2.0);
                // Substrate coordinates of the pixel.
                let (u, v) = (c * x + s * y, -s * x + c * y);
                let on = u.rem_euclid(44.0) < 36.0 && v.rem_euclid(15.0) < 11.0;
                if on {
                    200
                } else {
                    50
                }
            })
            .collect()
    }

    #[test]
    fn finds_the_angle_of_dashed_lines() {
        let (w, h) = (400, 300);
        for deg in [-3.0f64, -0.5, 0.0, 1.2, 2.5] {
            let img = bars(w, h, deg.to_radians());
            let mut hough = Hough::new(HoughConfig::default());
            let r = hough.run(&img, w, h);
            let a = r.angle_rad.expect("an angle").to_degrees();
            assert!(r.segments.len() >= 4, "{deg}°: {} segments", r.segments.len());
            assert!((a - deg).abs() < 0.3, "{deg}°: measured {a}°");
        }
    }

    #[test]
    fn a_blank_frame_has_no_angle() {
        let mut hough = Hough::new(HoughConfig::default());
        let r = hough.run(&vec![90u8; 200 * 100], 200, 100);
        assert_eq!(r.angle_rad, None);
        assert!(r.segments.is_empty());
        assert_eq!(hough.run(&[1, 2], 2, 1).angle_rad, None);
    }
}
