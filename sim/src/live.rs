//! The renderer for the live camera: the optics and sensor model of [`crate::render`] fast
//! enough for ROI frames at well over 1 kHz and full frames at 200 Hz on a shared 2-core
//! machine.
//!
//! [`Renderer::render`](crate::Renderer::render) evaluates every cup at every pixel of its
//! box with four (eight when moving) LUT interpolations per axis, loops over every cup of
//! the substrate, re-derives each cup's defect flag from the blemishes and draws each
//! pixel's noise by Box–Muller: exact to 1e-7, and about 0.35 ms per ROI frame.
//! [`LiveRenderer`] draws the same image (the same blurred, pixel-integrated rounded
//! rectangles, in-cup reflectance to first order, corners, notches, blemishes, motion blur,
//! shading, shot and read noise and 8-bit quantisation) and the same truth, with these
//! shortcuts, each far below a grey level (the tests below bound the difference):
//!
//! - A blurred, pixel-integrated box of half-width h is a difference of two edges,
//!   E(x + h) − E(x − h), where E depends on σ and the motion along the row only: tables of
//!   E and E′ at 1/64 px, rebuilt only when σ or the motion changes. Beyond
//!   `EDGE_TAIL_SIGMAS` PSF widths E is taken as exactly 0 or 1 (1e-5 of the contrast),
//!   so a box needs one look-up or none wherever only one edge is in reach.
//! - With a small rotation the profile across a cup's rows changes slowly along an image
//!   row, and the one along them slowly down an image column: each is looked up every
//!   `SMOOTH_STEP_PX` of its coordinate only (a few times per row, per column) and
//!   interpolated by cubic Hermite between.
//! - What is left per pixel (reflectance bumps, corner blobs, the first-order term, the
//!   blemishes) has no look-ups or branches and runs in f32 with a polynomial exp, so the
//!   compiler vectorises it; rows are padded to whole vectors.
//! - Cups are culled by a grid index built once per scene ([`LiveScene`]), which also keeps
//!   each cup's defect flag (finding the cups a scratch touches costs more than drawing
//!   them); blemishes and notches are evaluated only where they reach.
//! - The noise comes from [`FastNormal`] (quantiles of the normal indexed by 16 random bits).
//!
//! Nothing is allocated per frame once the buffers have grown to the frame size.

use crate::erf_lut::GaussLut;
use crate::render::{CupTruth, FrameGeometry, FrameTruth, Lighting, Noise, Optics, Scene, View, REACH_SIGMAS};
use crate::rng::FastNormal;
use crate::substrate::{Blemish, Cup, DefectKind, Substrate};

/// A scene prepared for live rendering: the scene, a grid index of its cups and each cup's
/// defect flag. Optics, lighting and noise may change between frames (neither the index nor
/// the flags depend on them); the substrate may not, so it is only readable.
#[derive(Debug, Clone)]
pub struct LiveScene {
    scene: Scene,
    defects: Vec<Option<DefectKind>>,
    grid: CupGrid,
    /// Largest distance from a cup's centre to its rectangle's corner, µm.
    cup_reach_um: f64,
}

impl LiveScene {
    pub fn new(scene: Scene) -> Self {
        let sub = &scene.substrate;
        let defects = sub.cups.iter().map(|c| sub.defect_of(c, 1.0)).collect();
        let cup_reach_um = sub
            .cups
            .iter()
            .map(|c| (c.size_um[0] / 2.0).hypot(c.size_um[1] / 2.0))
            .fold(0.0, f64::max);
        Self {
            grid: CupGrid::new(sub),
            scene,
            defects,
            cup_reach_um,
        }
    }

    pub fn scene(&self) -> &Scene {
        &self.scene
    }

    pub fn into_scene(self) -> Scene {
        self.scene
    }

    /// The lens and focus (e.g. a defocus sweep changes σ per frame).
    pub fn optics_mut(&mut self) -> &mut Optics {
        &mut self.scene.optics
    }

    pub fn lighting_mut(&mut self) -> &mut Lighting {
        &mut self.scene.lighting
    }

    pub fn noise_mut(&mut self) -> &mut Noise {
        &mut self.scene.noise
    }
}

/// Cups binned by their true centre into cells of one pitch, so that a frame visits only
/// the cups near it: on a 57 × 277-cup substrate a ROI frame visits about 80 of 15 789.
#[derive(Debug, Clone)]
struct CupGrid {
    origin_um: [f64; 2],
    cell_um: [f64; 2],
    dims: [usize; 2],
    /// The cups of cell (x, y) are `ids[start[y·dims[0] + x]..start[y·dims[0] + x + 1]]`.
    start: Vec<u32>,
    ids: Vec<u32>,
}

impl CupGrid {
    fn new(sub: &Substrate) -> Self {
        let cups = &sub.cups;
        let (mut lo, mut hi) = ([f64::INFINITY; 2], [f64::NEG_INFINITY; 2]);
        for c in cups {
            for a in 0..2 {
                lo[a] = lo[a].min(c.centre_um[a]);
                hi[a] = hi[a].max(c.centre_um[a]);
            }
        }
        if cups.is_empty() || !(lo[0].is_finite() && lo[1].is_finite() && hi[0].is_finite() && hi[1].is_finite()) {
            // No cups (or unusable positions): one cell holding every cup.
            return Self {
                origin_um: [0.0; 2],
                cell_um: [f64::INFINITY; 2],
                dims: [1, 1],
                start: vec![0, cups.len() as u32],
                ids: (0..cups.len() as u32).collect(),
            };
        }
        let g = sub.config.geometry;
        let span = [hi[0] - lo[0], hi[1] - lo[1]];
        let mut cell_um = [g.pitch_x_um, g.pitch_y_um];
        for a in 0..2 {
            if !(cell_um[a] > 0.0 && cell_um[a].is_finite()) {
                cell_um[a] = span[a].max(1.0);
            }
        }
        let dims_for = |cell: [f64; 2]| [0, 1].map(|a| (span[a] / cell[a]).floor() as usize + 1);
        // A scattered hand-made substrate could ask for far more cells than cups.
        while dims_for(cell_um)[0].saturating_mul(dims_for(cell_um)[1]) > 4 * cups.len() + 64 {
            cell_um = cell_um.map(|c| 2.0 * c);
        }
        let dims = dims_for(cell_um);
        let mut grid = Self {
            origin_um: lo,
            cell_um,
            dims,
            start: vec![0; dims[0] * dims[1] + 1],
            ids: vec![0; cups.len()],
        };
        // Counting sort by cell, stable, so each cell lists its cups in scene order.
        let cells: Vec<usize> = cups.iter().map(|c| grid.cell_of(c.centre_um)).collect();
        for &cell in &cells {
            grid.start[cell + 1] += 1;
        }
        for i in 0..dims[0] * dims[1] {
            grid.start[i + 1] += grid.start[i];
        }
        let mut fill = grid.start.clone();
        for (id, &cell) in cells.iter().enumerate() {
            grid.ids[fill[cell] as usize] = id as u32;
            fill[cell] += 1;
        }
        grid
    }

    /// Cell coordinate along axis `a` (clamped to the grid).
    fn coord(&self, a: usize, x: f64) -> usize {
        let t = ((x - self.origin_um[a]) / self.cell_um[a]).floor();
        t.clamp(0.0, (self.dims[a] - 1) as f64) as usize
    }

    fn cell_of(&self, p: [f64; 2]) -> usize {
        self.coord(1, p[1]) * self.dims[0] + self.coord(0, p[0])
    }

    /// Appends to `out`, in scene order, every cup whose centre lies in the box [lo, hi]
    /// (and a few near it).
    fn query(&self, lo: [f64; 2], hi: [f64; 2], out: &mut Vec<u32>) {
        out.clear();
        for a in 0..2 {
            let end = self.origin_um[a] + self.dims[a] as f64 * self.cell_um[a];
            if hi[a] < self.origin_um[a] || lo[a] > end || lo[a].is_nan() || hi[a].is_nan() {
                return;
            }
        }
        let (x0, x1) = (self.coord(0, lo[0]), self.coord(0, hi[0]));
        for y in self.coord(1, lo[1])..=self.coord(1, hi[1]) {
            let row = y * self.dims[0];
            let (a, b) = (self.start[row + x0] as usize, self.start[row + x1 + 1] as usize);
            out.extend_from_slice(&self.ids[a..b]);
        }
        out.sort_unstable();
    }
}

/// Steps of the edge tables per pixel: linear interpolation is then exact to 3e-5 of the
/// contrast at σ = 0.5 px (h²/8 · max|E″|), less for wider PSFs.
const EDGE_STEPS_PER_PX: f64 = 64.0;

/// The edge tables end this many PSF widths beyond the pixel's half-width and the half
/// motion, where E is within 1e-5 of 0 or 1 (σ·G(−4) = 8e-6 σ, 0.002 grey levels at
/// 200 levels of contrast).
const EDGE_TAIL_SIGMAS: f64 = 4.0;

/// The blurred, pixel-integrated (and, with motion, motion-averaged) unit step edge E(y)
/// and its slope E′(y): a box [−h, h] at pixel offset x is E(x + h) − E(x − h).
#[derive(Debug, Clone, Default)]
struct EdgeTable {
    /// (σ, motion) the table was built for, as bits.
    key: Option<(u64, u64)>,
    /// E = 0 below −reach and 1 above reach, px.
    reach: f64,
    /// Largest interpolation coordinate (just below the last sample).
    t_max: f64,
    /// At y = −reach + i / EDGE_STEPS_PER_PX: (E, E′, ΔE, ΔE′) with Δ to the next sample.
    data: Vec<[f64; 4]>,
}

impl EdgeTable {
    /// Builds the table for PSF width `sigma` and motion `motion` (px, 0 for none) unless
    /// it holds it already.
    fn prepare(&mut self, lut: &GaussLut, sigma: f64, motion: f64) {
        let key = (sigma.to_bits(), motion.to_bits());
        if self.key == Some(key) {
            return;
        }
        self.key = Some(key);
        let half_n = ((0.5 + 0.5 * motion + EDGE_TAIL_SIGMAS * sigma) * EDGE_STEPS_PER_PX).ceil() as usize;
        let n = 2 * half_n + 1;
        self.reach = half_n as f64 / EDGE_STEPS_PER_PX;
        self.t_max = (n - 1) as f64 - 1e-9;
        let inv = 1.0 / sigma;
        let hm = 0.5 * motion;
        // The samples (E, E′), then the differences to the next.
        self.data.clear();
        self.data.extend((0..n).map(|i| {
            if i == 0 {
                return [0.0; 4];
            }
            if i == n - 1 {
                return [1.0, 0.0, 0.0, 0.0];
            }
            let y = (i as f64 - half_n as f64) / EDGE_STEPS_PER_PX;
            if motion > 0.0 {
                // As `GaussLut::moving_pixel_box`, the terms of one edge.
                let (mut e, mut d) = (0.0, 0.0);
                for (sp, pe) in [(1.0, 0.5), (-1.0, -0.5)] {
                    for (sm, mo) in [(1.0, hm), (-1.0, -hm)] {
                        let [_, g, h] = lut.eval3((y + pe + mo) * inv);
                        e += sp * sm * h;
                        d += sp * sm * g;
                    }
                }
                [sigma * sigma * e / motion, sigma * d / motion, 0.0, 0.0]
            } else {
                let (g1, p1) = lut.eval((y + 0.5) * inv);
                let (g2, p2) = lut.eval((y - 0.5) * inv);
                [sigma * (g1 - g2), p1 - p2, 0.0, 0.0]
            }
        }));
        for i in 0..n - 1 {
            let next = self.data[i + 1];
            let d = &mut self.data[i];
            (d[2], d[3]) = (next[0] - d[0], next[1] - d[1]);
        }
    }

    /// (E(y), E′(y)).
    #[inline(always)]
    fn at(&self, y: f64) -> (f64, f64) {
        let t = ((y + self.reach) * EDGE_STEPS_PER_PX).clamp(0.0, self.t_max);
        let (i, f) = floor_frac(t);
        let d = self.data[i];
        (d[0] + f * d[2], d[1] + f * d[3])
    }

    /// The box [−half, half] at offset x: (value, d value / dx).
    #[inline(always)]
    fn boxed(&self, x: f64, half: f64) -> (f64, f64) {
        let (a, da) = self.at(x + half);
        let (b, db) = self.at(x - half);
        (a - b, da - db)
    }
}

/// Renders live frames; owns its tables and buffers and reuses them, so that a warm
/// renderer allocates nothing per frame.
#[derive(Debug, Clone)]
pub struct LiveRenderer {
    lut: GaussLut,
    /// The edge without motion (across the cups' rows, and along them when still).
    still: EdgeTable,
    /// The edge averaged over the motion along the cups' rows.
    moving: EdgeTable,
    /// Row buffers of the cup kernel.
    scratch: Scratch,
    /// Radiance, then expected signal, per pixel.
    acc: Vec<f32>,
    /// The shading's terms in x, per column.
    shade_x: Vec<f32>,
    /// One row of standard normal deviates.
    noise_row: Vec<f32>,
    /// Cups near the frame, scene indices.
    candidates: Vec<u32>,
}

impl Default for LiveRenderer {
    fn default() -> Self {
        Self::new()
    }
}

/// What [`add_cup`] needs of the frame.
#[derive(Clone, Copy)]
struct Frame<'a> {
    /// The profile along the cups' rows (u), with the motion.
    along: &'a EdgeTable,
    /// The profile across (v).
    across: &'a EdgeTable,
    ca: f64,
    sa: f64,
    k: f64,
    sigma: f64,
    motion_u: f64,
    corner_px: f64,
    width: usize,
    height: usize,
}

impl LiveRenderer {
    pub fn new() -> Self {
        Self {
            lut: GaussLut::new(),
            still: EdgeTable::default(),
            moving: EdgeTable::default(),
            scratch: Scratch::default(),
            acc: Vec::new(),
            shade_x: Vec::new(),
            noise_row: Vec::new(),
            candidates: Vec::new(),
        }
    }

    /// Renders `width × height` 8-bit pixels into `out` (row-major, stride = width) and
    /// writes the ground truth of every cup that reaches into the frame into `truth` (its
    /// cup list is reused), as [`Renderer::render`](crate::Renderer::render) does, with the
    /// noise drawn from `noise`. Without read and shot noise nothing is drawn.
    #[allow(clippy::too_many_arguments)]
    pub fn render_into(
        &mut self,
        scene: &LiveScene,
        view: &View,
        width: usize,
        height: usize,
        noise: &mut FastNormal,
        out: &mut [u8],
        truth: &mut FrameTruth,
    ) {
        assert!(out.len() >= width * height, "output buffer too small");
        self.expected(scene, view, width, height, truth);
        let n = scene.scene.noise;
        let (read2, shot) = ((n.read * n.read) as f32, n.shot as f32);
        let out = &mut out[..width * height];
        if width == 0 {
            return;
        }
        if read2 == 0.0 && shot == 0.0 {
            for (o, &s) in out.iter_mut().zip(&self.acc) {
                *o = quantise(s);
            }
            return;
        }
        self.noise_row.resize(width, 0.0);
        for (orow, srow) in out.chunks_exact_mut(width).zip(self.acc.chunks_exact(width)) {
            noise.fill(&mut self.noise_row);
            for ((o, &s), &z) in orow.iter_mut().zip(srow).zip(&self.noise_row) {
                *o = quantise(s + (read2 + shot * s).sqrt() * z);
            }
        }
    }

    /// The noise-free expected signal of every pixel (grey levels, row-major, before
    /// quantisation), with the frame's truth written into `truth`.
    pub fn render_expected(
        &mut self,
        scene: &LiveScene,
        view: &View,
        width: usize,
        height: usize,
        truth: &mut FrameTruth,
    ) -> &[f32] {
        self.expected(scene, view, width, height, truth);
        &self.acc[..width * height]
    }

    fn expected(&mut self, live: &LiveScene, view: &View, width: usize, height: usize, truth: &mut FrameTruth) {
        let scene = &live.scene;
        self.acc.clear();
        self.acc.resize(width * height, scene.lighting.bank_level as f32);
        // The frame's geometry, derived as the offline renderer derives it.
        let g = FrameGeometry::new(scene, view, width, height);
        let FrameGeometry {
            k,
            sigma,
            at,
            sa,
            ca,
            contrast,
            corner_px,
            motion_u,
            motion_v,
            steps,
        } = g;
        let to_image = |s: [f64; 2]| g.to_image(view, s);
        self.still.prepare(&self.lut, sigma, 0.0);
        if motion_u > 0.0 {
            self.moving.prepare(&self.lut, sigma, motion_u);
        }
        truth.width = width;
        truth.height = height;
        truth.sigma_px = sigma;
        truth.angle_rad = view.angle_rad;
        truth.polarity.clear();
        truth.polarity.push_str(if contrast >= 0.0 { "bright" } else { "dark" });
        truth.contrast = contrast.abs();
        truth.cups.clear();

        // The cups `render` does not skip have their centre within `m` px of the frame
        // (margin ≥ −(2·extent + reach), extent ≤ the centre-to-corner distance): the
        // substrate box around that rectangle.
        let reach = REACH_SIGMAS * sigma + 1.0 + view.motion_px[0].abs().max(view.motion_px[1].abs());
        let m = 0.5 + 2.0 * live.cup_reach_um / k + reach + 1.0;
        let (mut lo, mut hi) = ([f64::INFINITY; 2], [f64::NEG_INFINITY; 2]);
        for (x, y) in [
            (-m, -m),
            (width as f64 + m, -m),
            (-m, height as f64 + m),
            (width as f64 + m, height as f64 + m),
        ] {
            let d = [x - at[0], y - at[1]];
            let s = [
                view.centre_um[0] + k * (ca * d[0] + sa * d[1]),
                view.centre_um[1] + k * (-sa * d[0] + ca * d[1]),
            ];
            for a in 0..2 {
                lo[a] = lo[a].min(s[a]);
                hi[a] = hi[a].max(s[a]);
            }
        }
        live.grid.query(lo, hi, &mut self.candidates);

        self.scratch.prepare(width);
        let frame = Frame {
            along: if motion_u > 0.0 { &self.moving } else { &self.still },
            across: &self.still,
            ca,
            sa,
            k,
            sigma,
            motion_u,
            corner_px,
            width,
            height,
        };
        for &id in &self.candidates {
            let cup = &scene.substrate.cups[id as usize];
            // Truth and culling exactly as `Renderer::render_expected`.
            let c = to_image(cup.centre_um);
            let (hw, hh) = (cup.size_um[0] / (2.0 * k), cup.size_um[1] / (2.0 * k));
            let ext_x = hw * ca.abs() + hh * sa.abs();
            let ext_y = hw * sa.abs() + hh * ca.abs();
            let margin_px = (c[0] - ext_x + 0.5)
                .min(width as f64 - 0.5 - (c[0] + ext_x))
                .min(c[1] - ext_y + 0.5)
                .min(height as f64 - 0.5 - (c[1] + ext_y));
            if margin_px < -(2.0 * ext_x.max(ext_y) + reach) {
                continue;
            }
            if margin_px > -(2.0 * ext_x.max(ext_y)) {
                truth.cups.push(CupTruth {
                    row: cup.row,
                    col: cup.col,
                    x: c[0],
                    y: c[1],
                    w: 2.0 * hw,
                    h: 2.0 * hh,
                    margin_px,
                    defect: live.defects[id as usize],
                });
            }
            if cup.missing {
                continue;
            }
            for s in 0..steps {
                let t = if steps > 1 {
                    (s as f64 + 0.5) / steps as f64 - 0.5
                } else {
                    0.0
                };
                let cc = [c[0] - t * sa * motion_v, c[1] + t * ca * motion_v];
                add_cup(
                    &frame,
                    &mut self.scratch,
                    &mut self.acc,
                    cup,
                    cc,
                    contrast / steps as f64,
                );
            }
        }

        let sd = (sigma * sigma + 1.0 / 12.0).sqrt();
        for b in &scene.substrate.blemishes {
            let (p, q) = match b {
                Blemish::Dust { at_um, .. } => (to_image(*at_um), [0.0; 2]),
                Blemish::Scratch { a_um, b_um, .. } => (to_image(*a_um), to_image(*b_um)),
            };
            let s = &self.scratch;
            apply_blemish(&mut self.acc, &s.ramp, &s.xs, b, p, q, k, sd, width, height);
        }

        // Shading 1 + sx·x̂ + sy·ŷ + sr·(x̂² + ŷ²) as a column term plus a row term.
        let sh = scene.lighting.shading;
        let (cx, cy) = ((width as f64 - 1.0) / 2.0, (height as f64 - 1.0) / 2.0);
        let (nx, ny) = (cx.max(0.5), cy.max(0.5));
        self.shade_x.clear();
        self.shade_x.extend((0..width).map(|i| {
            let xn = (i as f64 - cx) / nx;
            (sh[0] * xn + sh[2] * xn * xn) as f32
        }));
        if width == 0 {
            return;
        }
        for (j, row) in self.acc.chunks_exact_mut(width).enumerate() {
            let yn = (j as f64 - cy) / ny;
            let shade_y = (1.0 + sh[1] * yn + sh[2] * yn * yn) as f32;
            for (a, &sx) in row.iter_mut().zip(&self.shade_x) {
                *a = (*a * (shade_y + sx)).max(0.0);
            }
        }
    }
}

/// The sensor's 8 bits, rounded half up as `Renderer::render` does. The whole number in
/// [0, 255] is read from the low bits of its sum with 2²³ (exact), which vectorises where
/// the saturating float-to-integer cast does not.
#[inline(always)]
fn quantise(v: f32) -> u8 {
    ((v.clamp(0.0, 255.0) + 0.5).floor() + 8_388_608.0).to_bits() as u8
}

/// Multiplies the radiance by 1 − the blemish's cover wherever it is not zero (a dust
/// particle's box, a scratch's band row by row): `render`'s `blemish_cover` (the same
/// cut-offs), in f32 with Φ from [`normal_cdf_f32`], so that the rows vectorise.
#[allow(clippy::too_many_arguments)]
fn apply_blemish(
    acc: &mut [f32],
    ramp: &[f32],
    xs: &[f64],
    b: &Blemish,
    p: [f64; 2],
    q: [f64; 2],
    k: f64,
    sd: f64,
    width: usize,
    height: usize,
) {
    let clip_x = |x: f64| x.clamp(0.0, width as f64) as usize;
    let clip_y = |y: f64| y.clamp(0.0, height as f64) as usize;
    let inv_sd = (1.0 / sd) as f32;
    match *b {
        Blemish::Dust { radius_um, opacity, .. } => {
            let rad = radius_um / k;
            let r = rad + 6.0 * sd + 1.0;
            let (i0, i1) = (clip_x((p[0] - r).floor()), clip_x((p[0] + r).ceil() + 1.0));
            if i0 >= i1 {
                return;
            }
            let (dx0, cut, rad, opacity) = (
                (i0 as f64 - p[0]) as f32,
                (rad + 6.0 * sd) as f32,
                rad as f32,
                opacity as f32,
            );
            for j in clip_y((p[1] - r).floor())..clip_y((p[1] + r).ceil() + 1.0) {
                let dy = (j as f64 - p[1]) as f32;
                let row = &mut acc[j * width + i0..j * width + i1];
                for (a, &t) in row.iter_mut().zip(ramp) {
                    let dx = dx0 + t;
                    let r = (dx * dx + dy * dy).sqrt();
                    let cover = opacity * normal_cdf_f32((rad - r) * inv_sd);
                    *a *= 1.0 - if r > cut { 0.0 } else { cover };
                }
            }
        }
        Blemish::Scratch { width_um, depth, .. } => {
            let d = [q[0] - p[0], q[1] - p[1]];
            let len2 = d[0] * d[0] + d[1] * d[1];
            if len2 <= 0.0 {
                return;
            }
            let len = len2.sqrt();
            let half = width_um / (2.0 * k);
            let r = half + 6.0 * sd + 1.0;
            let (i0, i1) = (clip_x(p[0].min(q[0]) - r), clip_x(p[0].max(q[0]) + r + 1.0));
            let (cut, half, depth) = ((half + 6.0 * sd) as f32, half as f32, depth as f32);
            let (ax, ay) = (d[0] / len2, d[1] / len2);
            let (nx, ny) = ((d[1] / len) as f32, (-d[0] / len) as f32);
            for j in clip_y(p[1].min(q[1]) - r)..clip_y(p[1].max(q[1]) + r + 1.0) {
                let y = j as f64 - p[1];
                // Signed distance from the scratch's line, linear in the column.
                let dist0 = ((i0 as f64 - p[0]) * d[1] - y * d[0]) / len;
                let (a, b) = span(dist0, d[1] / len, len / d[1], r, i0, i1);
                if a >= b {
                    continue;
                }
                let dx0 = a as f64 - p[0];
                // Position along the scratch (0 to 1 between its ends; f64, as `render`
                // cuts the cover off there) and distance across.
                let (t0, n0) = (ax * dx0 + ay * y, nx * dx0 as f32 + ny * y as f32);
                let row = &mut acc[j * width + a..j * width + b];
                for ((v, &s), &x) in row.iter_mut().zip(ramp).zip(xs) {
                    let t = t0 + ax * x;
                    let dist = (n0 + nx * s).abs();
                    let cover =
                        depth * (normal_cdf_f32((dist + half) * inv_sd) - normal_cdf_f32((dist - half) * inv_sd));
                    let on = (0.0..=1.0).contains(&t) && dist <= cut;
                    *v *= 1.0 - if on { cover } else { 0.0 };
                }
            }
        }
    }
}

/// The standard normal CDF in f32 to 1e-6 (Abramowitz and Stegun 7.1.26 for erfc, 1.5e-7,
/// with [`exp_le0`]), in plain arithmetic so that loops using it vectorise.
#[inline(always)]
fn normal_cdf_f32(z: f32) -> f32 {
    let x = z.abs() * std::f32::consts::FRAC_1_SQRT_2;
    let t = 1.0 / (1.0 + 0.327_591_1 * x);
    let poly = t * (0.254_829_6 + t * (-0.284_496_74 + t * (1.421_413_8 + t * (-1.453_152 + t * 1.061_405_4))));
    // 0.5·erfc(|z|/√2) = Φ(−|z|).
    let tail = 0.5 * poly * exp_le0(-x * x);
    if z >= 0.0 {
        1.0 - tail
    } else {
        tail
    }
}

/// The pixels i in [lo, hi) with |f0 + slope·(i − lo)| < lim (`inv_slope` = 1/slope), as a range [a, b) (empty as
/// (hi, hi)). Rounding may add or drop a pixel at an end, where callers' profiles are 0 or
/// exactly at their plateau either way.
#[inline(always)]
fn span(f0: f64, slope: f64, inv_slope: f64, lim: f64, lo: usize, hi: usize) -> (usize, usize) {
    if lo >= hi || lim.is_nan() || lim <= 0.0 {
        return (hi, hi);
    }
    if slope.abs() < 1e-12 {
        return if f0.abs() < lim { (lo, hi) } else { (hi, hi) };
    }
    let (x1, x2) = ((-lim - f0) * inv_slope, (lim - f0) * inv_slope);
    let n = (hi - lo) as f64;
    let a = lo + x1.min(x2).ceil().clamp(0.0, n) as usize;
    let b = lo + (x1.max(x2).floor() + 1.0).clamp(0.0, n) as usize;
    if a >= b {
        (hi, hi)
    } else {
        (a, b)
    }
}

/// The pixels i in [lo, hi) with |f_a(i)| < lim_a for both a, f_a(i) = f0_a + slope_a·(i − lo)
/// (`inv` = 1/slope): as [`span`] for two conditions at once.
#[inline(always)]
fn support(f0: [f64; 2], slope: [f64; 2], inv: [f64; 2], lim: [f64; 2], lo: usize, hi: usize) -> (usize, usize) {
    if lo >= hi {
        return (hi, hi);
    }
    let n = (hi - lo) as f64;
    let (mut xa, mut xb) = (0.0f64, n - 1.0);
    for a in 0..2 {
        if slope[a].abs() < 1e-12 {
            if f0[a].abs() >= lim[a] {
                return (hi, hi);
            }
        } else {
            let (x1, x2) = ((-lim[a] - f0[a]) * inv[a], (lim[a] - f0[a]) * inv[a]);
            xa = xa.max(x1.min(x2));
            xb = xb.min(x1.max(x2));
        }
    }
    // (Also empty when a bound is NaN.)
    if xa.partial_cmp(&xb).is_none_or(|o| o == std::cmp::Ordering::Greater) {
        return (hi, hi);
    }
    let a = lo + xa.ceil().clamp(0.0, n) as usize;
    let b = lo + (xb.floor() + 1.0).clamp(0.0, n) as usize;
    if a >= b {
        (hi, hi)
    } else {
        (a, b)
    }
}

/// Which edges of a box profile E(x + h) − E(x − h) vary over a range of x: where the rising
/// edge is past its reach it is exactly 1, where the falling one is short of it exactly 0,
/// so one table look-up (or none) gives the profile exactly as two would.
#[derive(Clone, Copy, PartialEq, Eq)]
enum Edges {
    /// Both at their plateaus: (1, 0).
    None,
    /// Only the rising edge: E(x + h).
    Rise,
    /// Only the falling edge: 1 − E(x − h).
    Fall,
    Both,
}

impl Edges {
    /// The edges that vary for x in [lo, hi] (box half-width `half`, edge reach `reach`).
    fn over(lo: f64, hi: f64, half: f64, reach: f64) -> Self {
        match (lo + half >= reach, hi - half <= -reach) {
            (true, true) => Edges::None,
            (false, true) => Edges::Rise,
            (true, false) => Edges::Fall,
            (false, false) => Edges::Both,
        }
    }

    /// (profile, slope) at x.
    #[inline(always)]
    fn eval(self, t: &EdgeTable, x: f64, half: f64) -> (f64, f64) {
        match self {
            Edges::None => (1.0, 0.0),
            Edges::Rise => t.at(x + half),
            Edges::Fall => {
                let (e, d) = t.at(x - half);
                (1.0 - e, -d)
            }
            Edges::Both => t.boxed(x, half),
        }
    }
}

/// Profiles are evaluated exactly (table look-ups) at points at most this far apart in
/// their own coordinate, along a row for the profile across and down a column for the one
/// along, and by cubic Hermite interpolation between: error ≤ h⁴/384 · max|P⁗| = 2.7e-4 of
/// the contrast at σ = 0.5 px (0.05 grey levels at 200 levels), 4e-5 at σ = 0.75. With a
/// small rotation this costs a few look-ups per row and per column instead of one or two
/// per pixel; beyond 17° of rotation the kernel looks up every pixel.
const SMOOTH_STEP_PX: f64 = 0.3;

/// Row and column buffers of the cup kernel, reused across cups and frames. The pixel
/// passes run in f32 (coordinates relative to the cup, values of order 1: rounding 1e-7 of
/// the contrast), twice as many lanes per vector as f64.
#[derive(Debug, Clone, Default)]
struct Scratch {
    /// Column coordinates (0, 1, 2, ...), so that the pixel loops convert nothing.
    xs: Vec<f64>,
    ramp: Vec<f32>,
    /// The profiles along (u) and across (v) and their slopes, per pixel of a row's run.
    pu: Vec<f32>,
    dpu: Vec<f32>,
    pv: Vec<f32>,
    dpv: Vec<f32>,
    /// What the corner blobs and a broken cup's notch take from the box profile, per
    /// pixel of a run.
    cut: Vec<f32>,
    /// Per column, the profile along on the current segment of rows.
    col: ColumnCubics,
}

impl Scratch {
    fn prepare(&mut self, width: usize) {
        if self.xs.len() != width {
            self.xs.clear();
            self.xs.extend((0..width).map(|i| i as f64));
            self.ramp.clear();
            self.ramp.extend((0..width).map(|i| i as f32));
        }
        for v in [&mut self.pu, &mut self.dpu, &mut self.pv, &mut self.dpv, &mut self.cut] {
            v.resize(width, 0.0);
        }
        self.col.resize(width);
    }
}

/// Per column, a profile on a segment of rows t ∈ [0, h]: p(t) = p0 + t·(d0 + t·(c2 + t·c3))
/// (cubic Hermite between the ends' values and slopes), its slope in the profile's own
/// coordinate interpolated linearly from g0 to g1; p1 is the value at the segment's end.
#[derive(Debug, Clone, Default)]
struct ColumnCubics {
    p0: Vec<f32>,
    d0: Vec<f32>,
    c2: Vec<f32>,
    c3: Vec<f32>,
    g0: Vec<f32>,
    g1: Vec<f32>,
    /// The end's value and slope, f64 (the next segment starts from them).
    p1: Vec<f64>,
    s1: Vec<f64>,
}

impl ColumnCubics {
    fn resize(&mut self, width: usize) {
        for v in [
            &mut self.p0,
            &mut self.d0,
            &mut self.c2,
            &mut self.c3,
            &mut self.g0,
            &mut self.g1,
        ] {
            v.resize(width, 0.0);
        }
        self.p1.resize(width, 0.0);
        self.s1.resize(width, 0.0);
    }
}

/// The cubic Hermite coefficients (c2, c3) on [0, h] from the ends' values and slopes per
/// unit of t (`inv_h` = 1/h).
#[inline(always)]
fn hermite(p0: f64, d0: f64, p1: f64, d1: f64, inv_h: f64) -> (f64, f64) {
    let s = (p1 - p0) * inv_h;
    ((3.0 * s - 2.0 * d0 - d1) * inv_h, (d0 + d1 - 2.0 * s) * (inv_h * inv_h))
}

/// Adds `amp` × (blurred, pixel-integrated cup with its reflectance) centred at image
/// point `c` into `acc`: the model of `Renderer::add_cup` (up to four bumps).
fn add_cup(f: &Frame, scratch: &mut Scratch, acc: &mut [f32], cup: &Cup, c: [f64; 2], amp: f64) {
    match cup.reflectance.bumps.len() {
        0 => add_cup_n::<0>(f, scratch, acc, cup, c, amp),
        1 => add_cup_n::<1>(f, scratch, acc, cup, c, amp),
        2 => add_cup_n::<2>(f, scratch, acc, cup, c, amp),
        3 => add_cup_n::<3>(f, scratch, acc, cup, c, amp),
        _ => add_cup_n::<4>(f, scratch, acc, cup, c, amp),
    }
}

/// One cup's constants for the pixel passes (f32, coordinates relative to the centre).
struct CupPx<const NB: usize> {
    ca: f32,
    sa: f32,
    k: f32,
    amp: f32,
    /// `Renderer::add_cup` applies a corner blob where |u| > corner_u and |v| > corner_v.
    corner_u: f32,
    corner_v: f32,
    /// The corner blobs' centres, |u| and |v|.
    corner_at: [f32; 2],
    corner_norm: f32,
    corner_reach2: f32,
    /// −1 / (2σc²).
    corner_exp: f32,
    g: [f32; 2],
    s2: f32,
    /// Bumps: centre (µm), amplitude, −1/(2σ²) and k/σ².
    b_at: [[f32; 2]; NB],
    b_amp: [f32; NB],
    b_exp: [f32; NB],
    b_inv_k: [f32; NB],
}

impl<const NB: usize> CupPx<NB> {
    /// How far from the corners' |u| a corner blob reaches on a row whose v spans
    /// [vlo, vhi] (the blob is cut at d² = 25 σc², and applied only where
    /// |v| > corner_v), or `None` if nowhere.
    fn corner_reach_u(&self, vlo: f64, vhi: f64) -> Option<f64> {
        if self.corner_norm <= 0.0 {
            return None;
        }
        let (alo, ahi) = if vlo <= 0.0 && vhi >= 0.0 {
            (0.0, (-vlo).max(vhi))
        } else {
            (vlo.abs().min(vhi.abs()), vlo.abs().max(vhi.abs()))
        };
        let at = self.corner_at[1] as f64;
        let qv = if at < alo {
            alo - at
        } else if at > ahi {
            at - ahi
        } else {
            0.0
        };
        let room = self.corner_reach2 as f64 * (1.0 + 1e-5) - qv * qv;
        (ahi > self.corner_v as f64 && room > 0.0).then(|| room.sqrt() + 1e-3)
    }

    /// The corner blobs over a run into `cut`; `ramp` counts the run's pixels, the first
    /// at (dx0, dy) from the centre.
    fn corners(&self, dx0: f32, dy: f32, ramp: &[f32], cut: &mut [f32]) {
        let (ca, sa) = (self.ca, self.sa);
        let (u0, v0) = (ca * dx0 + sa * dy, -sa * dx0 + ca * dy);
        for (&r, cut) in ramp.iter().zip(cut) {
            let (au, av) = ((u0 + ca * r).abs(), (v0 - sa * r).abs());
            let (qu, qv) = (au - self.corner_at[0], av - self.corner_at[1]);
            let d2 = qu * qu + qv * qv;
            let blob = self.corner_norm * exp_le0(self.corner_exp * d2);
            // Where `Renderer::add_cup` applies the blob.
            let on = au > self.corner_u && av > self.corner_v && d2 < self.corner_reach2;
            *cut = if on { blob } else { 0.0 };
        }
    }

    /// Adds a run of a row whose profiles and cut are in the slices: the reflectance and
    /// its first-order term. No look-ups, calls or branches, so the compiler vectorises it.
    #[allow(clippy::too_many_arguments)]
    fn shade(
        &self,
        dx0: f32,
        dy: f32,
        ramp: &[f32],
        pu: &[f32],
        dpu: &[f32],
        pv: &[f32],
        dpv: &[f32],
        cut: &[f32],
        row: &mut [f32],
    ) {
        let (ca, sa, k) = (self.ca, self.sa, self.k);
        let n = row.len();
        let (ramp, pu, dpu, pv, dpv, cut) = (&ramp[..n], &pu[..n], &dpu[..n], &pv[..n], &dpv[..n], &cut[..n]);
        let (u0, v0) = ((ca * dx0 + sa * dy) * k, (-sa * dx0 + ca * dy) * k);
        let (su, sv) = (ca * k, -sa * k);
        for i in 0..n {
            let (uu, vu) = (u0 + su * ramp[i], v0 + sv * ramp[i]);
            let mut cval = 1.0 + self.g[0] * uu + self.g[1] * vu;
            let mut gu = self.g[0] * k;
            let mut gv = self.g[1] * k;
            for q in 0..NB {
                let (du, dv) = (uu - self.b_at[q][0], vu - self.b_at[q][1]);
                let e = self.b_amp[q] * exp_le0(self.b_exp[q] * (du * du + dv * dv));
                cval += e;
                gu -= e * du * self.b_inv_k[q];
                gv -= e * dv * self.b_inv_k[q];
            }
            let m = pu[i] * pv[i] - cut[i];
            let value = cval * m + self.s2 * (gu * dpu[i] * pv[i] + gv * pu[i] * dpv[i]);
            row[i] += self.amp * value;
        }
    }
}

/// Fills a run's profile and slope by a look-up per pixel; `x(k)` is the offset of the
/// run's k-th pixel.
#[inline(always)]
fn fill(edges: Edges, t: &EdgeTable, half: f64, p: &mut [f32], d: &mut [f32], x: impl Fn(usize) -> f64) {
    for (k, (p, d)) in p.iter_mut().zip(d.iter_mut()).enumerate() {
        let (pk, dk) = edges.eval(t, x(k), half);
        (*p, *d) = (pk as f32, dk as f32);
    }
}

/// As [`fill`] for x(k) = x0 + slope·k, with look-ups every `seg` pixels only and cubic
/// Hermite interpolation between (`ramp` counts 0, 1, 2, ...).
#[allow(clippy::too_many_arguments)]
#[inline(always)]
fn fill_smooth(
    edges: Edges,
    t: &EdgeTable,
    half: f64,
    x0: f64,
    slope: f64,
    seg: usize,
    ramp: &[f32],
    p: &mut [f32],
    d: &mut [f32],
) {
    let n = p.len();
    let eval = |x: f64| edges.eval(t, x, half);
    let (mut pa, mut ga) = eval(x0);
    if edges == Edges::None {
        p.fill(1.0);
        d.fill(0.0);
        return;
    }
    let mut a = 0;
    while a + 1 < n {
        let b = (a + seg).min(n - 1);
        let (pb, gb) = eval(x0 + slope * b as f64);
        let inv_h = 1.0 / (b - a) as f64;
        let (c2, c3) = hermite(pa, ga * slope, pb, gb * slope, inv_h);
        let (p0, d0, c2, c3) = (pa as f32, (ga * slope) as f32, c2 as f32, c3 as f32);
        let (g0, dg) = (ga as f32, ((gb - ga) * inv_h) as f32);
        for ((p, d), &r) in p[a..b].iter_mut().zip(&mut d[a..b]).zip(&ramp[..b - a]) {
            *p = p0 + r * (d0 + r * (c2 + r * c3));
            *d = g0 + dg * r;
        }
        (a, pa, ga) = (b, pb, gb);
    }
    p[n - 1] = pa as f32;
    d[n - 1] = ga as f32;
}

/// ⌊t⌋ and t − ⌊t⌋ for 0 ≤ t < 2³¹ by rounding t − ½ at 2⁵²·1.5 (cheaper than a saturating
/// float-to-integer cast; at a tie the neighbour with fraction 0 or 1 is as good).
#[inline(always)]
fn floor_frac(t: f64) -> (usize, f64) {
    const MAGIC: f64 = 6_755_399_441_055_744.0;
    let r = (t - 0.5) + MAGIC;
    (r.to_bits() as u32 as usize, t - (r - MAGIC))
}

/// e^x for x ≤ 0 (below −80 as e^−80), relative error < 4e-6: a degree-5 polynomial on the
/// remainder after powers of two, in plain arithmetic so that loops using it vectorise.
/// The bumps and corner blobs it serves are below 0.15 of the contrast (so within 1e-3
/// grey levels); Φ's tail in the blemishes is below 0.5.
#[inline(always)]
fn exp_le0(x: f32) -> f32 {
    const MAGIC: f32 = 12_582_912.0;
    // ln 2 in two parts (Cody–Waite), so that n·ln 2 is exact to f32 rounding of r.
    const LN2_HI: f32 = 0.693_359_4;
    const LN2_LO: f32 = -2.121_944_4e-4;
    let x = x.max(-80.0);
    // x = n·ln 2 + r, |r| ≤ ln 2 / 2; the magic sum holds n in its low bits.
    let kk = x * std::f32::consts::LOG2_E + MAGIC;
    let n = kk - MAGIC;
    let r = (x - n * LN2_HI) - n * LN2_LO;
    let p = 1.0 + r * (1.0 + r * (1.0 / 2.0 + r * (1.0 / 6.0 + r * (1.0 / 24.0 + r * (1.0 / 120.0)))));
    let scale = f32::from_bits((kk.to_bits() << 23).wrapping_add(1f32.to_bits()));
    p * scale
}

fn add_cup_n<const NB: usize>(f: &Frame, s: &mut Scratch, acc: &mut [f32], cup: &Cup, c: [f64; 2], amp: f64) {
    let (ca, sa, k, sigma, motion_u) = (f.ca, f.sa, f.k, f.sigma, f.motion_u);
    let (hw, hh) = (cup.size_um[0] / (2.0 * k), cup.size_um[1] / (2.0 * k));
    let r = f.corner_px.min(hw).min(hh);
    // `Renderer::add_cup`'s box.
    let reach = REACH_SIGMAS * sigma + 1.0;
    let ext_x = (hw + 0.5 * motion_u) * ca.abs() + hh * sa.abs() + reach;
    let ext_y = (hw + 0.5 * motion_u) * sa.abs() + hh * ca.abs() + reach;
    let i0 = (c[0] - ext_x).floor().max(0.0) as usize;
    let i1 = ((c[0] + ext_x).ceil().max(0.0) as usize).min(f.width);
    let j0 = (c[1] - ext_y).floor().max(0.0) as usize;
    let j1 = ((c[1] + ext_y).ceil().max(0.0) as usize).min(f.height);
    if i0 >= i1 || j0 >= j1 {
        return;
    }
    // Of those rows, the ones the profile across reaches: |v| < hh + reach for some column
    // of the box.
    let (j0, j1) = if ca > 0.5 {
        let dx_max = (i0 as f64 - c[0]).abs().max(((i1 - 1) as f64 - c[0]).abs());
        let dy_max = (hh + f.across.reach + sa.abs() * dx_max) / ca;
        let lo = (c[1] - dy_max).floor().max(0.0) as usize;
        let hi = ((c[1] + dy_max).ceil() + 1.0).max(0.0) as usize;
        (j0.max(lo), j1.min(hi))
    } else {
        (j0, j1)
    };
    if j0 >= j1 {
        return;
    }
    let corner_area = r * r * (1.0 - std::f64::consts::FRAC_PI_4);
    let corner_in = 0.2234 * r;
    let sc2 = sigma * sigma + 1.0 / 12.0 + (0.15 * r) * (0.15 * r);
    let notch = cup.notch.map(|n| {
        // Clipped to the cup, as `Renderer::add_cup` does.
        let lo = [
            (n.at_um[0] - n.half_size_um[0]).max(-cup.size_um[0] / 2.0) / k,
            (n.at_um[1] - n.half_size_um[1]).max(-cup.size_um[1] / 2.0) / k,
        ];
        let hi = [
            (n.at_um[0] + n.half_size_um[0]).min(cup.size_um[0] / 2.0) / k,
            (n.at_um[1] + n.half_size_um[1]).min(cup.size_um[1] / 2.0) / k,
        ];
        (
            [(lo[0] + hi[0]) / 2.0, (lo[1] + hi[1]) / 2.0],
            [(hi[0] - lo[0]) / 2.0, (hi[1] - lo[1]) / 2.0],
        )
    });
    let bumps = &cup.reflectance.bumps;
    let corner_norm = if r > 0.0 {
        corner_area / (2.0 * std::f64::consts::PI * sc2)
    } else {
        0.0
    };
    let px = CupPx::<NB> {
        ca: ca as f32,
        sa: sa as f32,
        k: k as f32,
        amp: amp as f32,
        corner_u: (hw - r - 6.0 * sigma) as f32,
        corner_v: (hh - r - 6.0 * sigma) as f32,
        corner_at: [(hw - corner_in) as f32, (hh - corner_in) as f32],
        corner_norm: corner_norm as f32,
        corner_reach2: (25.0 * sc2) as f32,
        corner_exp: (-0.5 / sc2) as f32,
        g: cup.reflectance.gradient_per_um.map(|g| g as f32),
        s2: (sigma * sigma) as f32,
        b_at: std::array::from_fn(|q| bumps[q].at_um.map(|a| a as f32)),
        b_amp: std::array::from_fn(|q| bumps[q].amplitude as f32),
        b_exp: std::array::from_fn(|q| (-0.5 / (bumps[q].sigma_um * bumps[q].sigma_um)) as f32),
        b_inv_k: std::array::from_fn(|q| (k / (bumps[q].sigma_um * bumps[q].sigma_um)) as f32),
    };
    let (u_sup, v_sup) = (hw + f.along.reach, hh + f.across.reach);
    let u_at = |i: usize, j: usize| ca * (i as f64 - c[0]) + sa * (j as f64 - c[1]);
    let v_at = |i: usize, j: usize| -sa * (i as f64 - c[0]) + ca * (j as f64 - c[1]);

    // Segments of the smooth profiles: `seg` pixels (rows) change their coordinate by at
    // most SMOOTH_STEP_PX; one if a row or column of the box stays within one step; none
    // (a look-up per pixel) at large rotations.
    let rot = sa.abs();
    let box_px = (i1 - i0).max(j1 - j0) as f64;
    let seg = if rot * box_px <= SMOOTH_STEP_PX {
        Some(box_px as usize + 1)
    } else if rot <= SMOOTH_STEP_PX {
        // Whole vectors per segment where they fit.
        let seg = (SMOOTH_STEP_PX / rot).floor() as usize;
        Some(if seg >= 8 { seg / 8 * 8 } else { seg })
    } else {
        None
    };
    // The columns where the profile along leaves its plateau in some row ([.., flat0),
    // [flat1, ..)), whose cubics are refreshed; between them it is exactly 1 on every row.
    // (`u` grows with the column below 60° of rotation; beyond, every column varies.)
    let dys = [j0 as f64 - c[1], (j1 - 1) as f64 - c[1]];
    let (sady_lo, sady_hi) = ((sa * dys[0]).min(sa * dys[1]), (sa * dys[0]).max(sa * dys[1]));
    let u_plateau = hw - f.along.reach;
    let (flat0, flat1) = if ca > 0.5 && u_plateau > 0.0 {
        let a = (c[0] + (-u_plateau - sady_lo) / ca).floor() + 2.0;
        let b = (c[0] + (u_plateau - sady_hi) / ca).ceil() - 2.0;
        (a.max(0.0) as usize, b.max(0.0) as usize)
    } else {
        (usize::MAX, 0)
    };
    // Runs are padded to whole vectors (LANES pixels) where the frame allows: the pixels
    // beyond the support get exact zeros from the profiles, and the column cubics cover
    // the padding too.
    const LANES: usize = 8;
    // (Padding goes to the right; to the left only at the frame's right edge, and then
    // within the box.)
    let (cl, cr) = (i0, (i1 + LANES).min(f.width));
    // The columns whose profile changes down the rows.
    let varying = [
        (cl, flat0.clamp(cl, cr)),
        (flat1.clamp(cl, cr).max(flat0.clamp(cl, cr)), cr),
    ];
    let pad = |s0: usize, s1: usize| {
        let n8 = (s1 - s0).div_ceil(LANES) * LANES;
        if s0 + n8 <= cr {
            (s0, s0 + n8)
        } else if s1 >= cl + n8 {
            (s1 - n8, s1)
        } else {
            (s0, s1)
        }
    };
    // The edges that vary down a column over the cup's rows.
    let col_edges = |i: usize| {
        let u = ca * (i as f64 - c[0]);
        Edges::over(u + sady_lo, u + sady_hi, hw, f.along.reach)
    };

    // The column cubics, refreshed at the start of each segment of rows from the ends of
    // the last; constant until the first refresh (a box of one row has none).
    if seg.is_some() {
        let col = &mut s.col;
        for i in cl..cr {
            let plateau = i >= varying[0].1 && i < varying[1].0;
            let (p, g) = if plateau {
                (1.0, 0.0)
            } else {
                col_edges(i).eval(f.along, u_at(i, j0), hw)
            };
            (col.p1[i], col.s1[i]) = (p, g);
            (col.p0[i], col.d0[i], col.c2[i], col.c3[i]) = (p as f32, 0.0, 0.0, 0.0);
            (col.g0[i], col.g1[i]) = (g as f32, g as f32);
        }
    }
    let mut seg_start = j0;
    let mut seg_end = j0;
    let mut inv_h = 0f32;

    let width = f.width;
    let (inv_ca, inv_msa) = (1.0 / ca, -1.0 / sa);
    for j in j0..j1 {
        let dy = j as f64 - c[1];
        if let Some(seg) = seg {
            if j == seg_end && j + 1 < j1 {
                // New segment [j, jb] of rows: from where the last ended.
                let jb = (j + seg).min(j1 - 1);
                let inv = 1.0 / (jb - j) as f64;
                let col = &mut s.col;
                for i in varying.into_iter().flat_map(|(a, b)| a..b) {
                    let (p0, g0) = (col.p1[i], col.s1[i]);
                    let (p1, g1) = col_edges(i).eval(f.along, u_at(i, jb), hw);
                    let (c2, c3) = hermite(p0, g0 * sa, p1, g1 * sa, inv);
                    col.p0[i] = p0 as f32;
                    col.d0[i] = (g0 * sa) as f32;
                    col.c2[i] = c2 as f32;
                    col.c3[i] = c3 as f32;
                    col.g0[i] = g0 as f32;
                    col.g1[i] = g1 as f32;
                    col.p1[i] = p1;
                    col.s1[i] = g1;
                }
                (seg_start, seg_end, inv_h) = (j, jb, inv as f32);
            }
        }
        let (s0, s1) = support(
            [u_at(i0, j), v_at(i0, j)],
            [ca, -sa],
            [inv_ca, inv_msa],
            [u_sup, v_sup],
            i0,
            i1,
        );
        if s0 >= s1 {
            continue;
        }
        let (s0, s1) = pad(s0, s1);
        let n = s1 - s0;
        let (va, vb) = (v_at(s0, j), v_at(s1 - 1, j));
        let across = Edges::over(va.min(vb), va.max(vb), hh, f.across.reach);
        let xs = &s.xs[s0..s1];
        let cx = c[0];
        match seg {
            Some(seg) => fill_smooth(
                across,
                f.across,
                hh,
                va,
                -sa,
                seg,
                &s.ramp,
                &mut s.pv[..n],
                &mut s.dpv[..n],
            ),
            None => fill(across, f.across, hh, &mut s.pv[..n], &mut s.dpv[..n], |q| {
                -sa * (xs[q] - cx) + ca * dy
            }),
        }
        // The profile along from the column cubics (or looked up).
        let (pu, dpu) = (&mut s.pu[..n], &mut s.dpu[..n]);
        match seg {
            Some(_) => {
                let t = (j - seg_start) as f32;
                let col = &s.col;
                let coef = col.p0[s0..s1]
                    .iter()
                    .zip(&col.d0[s0..s1])
                    .zip(&col.c2[s0..s1])
                    .zip(&col.c3[s0..s1])
                    .zip(col.g0[s0..s1].iter().zip(&col.g1[s0..s1]));
                for ((p, d), ((((&p0, &d0), &c2), &c3), (&g0, &g1))) in pu.iter_mut().zip(dpu.iter_mut()).zip(coef) {
                    *p = p0 + t * (d0 + t * (c2 + t * c3));
                    *d = g0 + (g1 - g0) * (t * inv_h);
                }
            }
            None => fill(Edges::Both, f.along, hw, pu, dpu, |q| ca * (xs[q] - cx) + sa * dy),
        }
        // Corner blobs where they reach on this row: |qu| < √(25σc² − qv²) about the
        // corners' |u|, in whole vectors of pixels; nothing elsewhere.
        let cut = &mut s.cut[..n];
        cut.fill(0.0);
        if let Some(reach_u) = px.corner_reach_u(va.min(vb), va.max(vb)) {
            let ua = u_at(s0, j);
            let whole = |(a, b): (usize, usize)| {
                let n8 = (b - a).div_ceil(LANES) * LANES;
                if a + n8 <= n {
                    (a, a + n8)
                } else if n >= n8 {
                    (n - n8, n)
                } else {
                    (0, n)
                }
            };
            let at = px.corner_at[0] as f64;
            let left = span(ua + at, ca, inv_ca, reach_u, 0, n);
            let right = span(ua - at, ca, inv_ca, reach_u, 0, n);
            let parts = match (left.0 < left.1, right.0 < right.1) {
                (true, true) => {
                    let (l, r) = (whole(left), whole(right));
                    if l.1 >= r.0 && r.1 >= l.0 {
                        [(l.0.min(r.0), l.1.max(r.1)), (n, n)]
                    } else {
                        [l, r]
                    }
                }
                (true, false) => [whole(left), (n, n)],
                (false, true) => [whole(right), (n, n)],
                (false, false) => [(n, n); 2],
            };
            for (a, b) in parts {
                if a < b {
                    px.corners(((s0 + a) as f64 - cx) as f32, dy as f32, &s.ramp, &mut cut[a..b]);
                }
            }
        }
        if let Some((nc, nh)) = notch {
            // Where the notch's own profiles are not zero.
            let (a, b) = support(
                [u_at(s0, j) - nc[0], v_at(s0, j) - nc[1]],
                [ca, -sa],
                [inv_ca, inv_msa],
                [nh[0] + f.along.reach, nh[1] + f.across.reach],
                s0,
                s1,
            );
            for i in a..b {
                let dx = s.xs[i] - cx;
                let (u, v) = (ca * dx + sa * dy, -sa * dx + ca * dy);
                s.cut[i - s0] += (f.along.boxed(u - nc[0], nh[0]).0 * f.across.boxed(v - nc[1], nh[1]).0) as f32;
            }
        }
        px.shade(
            (s0 as f64 - cx) as f32,
            dy as f32,
            &s.ramp,
            &s.pu,
            &s.dpu,
            &s.pv,
            &s.dpv,
            &s.cut,
            &mut acc[j * width + s0..j * width + s1],
        );
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::render::Renderer;
    use crate::scene::{scenario, Preset, ROI_HEIGHT, ROI_WIDTH};
    use crate::substrate::SubstrateConfig;
    use crate::vga::{vga_scenario, vga_scene, VGA_HEIGHT, VGA_WIDTH};

    /// Renders the noise-free expected image both ways; checks the truth is identical and
    /// returns (max, mean) |live − exact| in grey levels.
    fn compare(scene: &Scene, view: &View, width: usize, height: usize) -> (f64, f64) {
        let mut exact = Renderer::new();
        let (want_truth, want) = exact.render_expected(scene, view, width, height);
        let live = LiveScene::new(scene.clone());
        let mut r = LiveRenderer::new();
        let mut truth = FrameTruth::default();
        let got = r.render_expected(&live, view, width, height, &mut truth);
        assert_eq!(truth, want_truth);
        let (mut max, mut sum) = (0f64, 0.0);
        for (&g, &w) in got.iter().zip(want) {
            let d = (g as f64 - w).abs();
            max = max.max(d);
            sum += d;
        }
        (max, sum / want.len() as f64)
    }

    fn silent(mut scene: Scene) -> Scene {
        scene.noise = Noise { read: 0.0, shot: 0.0 };
        scene
    }

    #[test]
    fn expected_image_matches_render() {
        let mut worst = (0f64, 0f64);
        for preset in Preset::ALL {
            for seed in 0..6 {
                let (scene, view) = scenario(preset, seed);
                let scene = silent(scene);
                let mut views = vec![view];
                // Rotation 0.5°, motion along the row (closed form along u), and a diagonal
                // motion (sub-exposures across).
                views.push(View {
                    angle_rad: 0.5f64.to_radians(),
                    motion_px: [1.5, 0.0],
                    ..view
                });
                views.push(View {
                    angle_rad: -0.7f64.to_radians(),
                    motion_px: [0.8, 0.6],
                    ..view
                });
                for v in &views {
                    let (max, mean) = compare(&scene, v, ROI_WIDTH, ROI_HEIGHT);
                    assert!(
                        max <= 0.6 && mean <= 0.1,
                        "{} seed {seed} {v:?}: max {max:.4}, mean {mean:.5}",
                        preset.name()
                    );
                    worst = (worst.0.max(max), worst.1.max(mean));
                }
            }
        }
        println!(
            "ROI frames: max |Δ| {:.4}, mean |Δ| {:.5} grey levels (worst frame)",
            worst.0, worst.1
        );
        // Defects must have been drawn: missing, broken, dust and scratch all occur.
        let mut kinds = Vec::new();
        for seed in 0..6 {
            let (scene, view) = scenario(Preset::Defects, seed);
            let f = Renderer::new().render_expected(&scene, &view, ROI_WIDTH, ROI_HEIGHT).0;
            kinds.extend(f.cups.iter().filter_map(|c| c.defect));
        }
        for k in [
            DefectKind::Missing,
            DefectKind::Broken,
            DefectKind::Dust,
            DefectKind::Scratch,
        ] {
            assert!(kinds.contains(&k), "no {k:?} among the compared frames");
        }
    }

    #[test]
    fn expected_image_matches_render_off_the_usual_geometry() {
        // Large rotations (the per-pixel look-up path beyond 17°, no plateau beyond 60°),
        // wide and narrow PSFs (defocus), frames narrower than a vector and one row high
        // (no room to pad; cups cut to a row), a view at a given point.
        let (scene, view) = scenario(Preset::Defects, 2);
        let scene = silent(scene);
        let mut worst = (0f64, 0f64);
        for (deg, sigma, w, h, motion) in [
            (20.0, 0.7, ROI_WIDTH, ROI_HEIGHT, [1.5, 0.0]),
            (75.0, 0.7, ROI_WIDTH, ROI_HEIGHT, [0.0, 0.0]),
            (-130.0, 0.9, ROI_WIDTH, ROI_HEIGHT, [0.5, 0.5]),
            (0.0, 0.7, ROI_WIDTH, ROI_HEIGHT, [0.0, 0.0]),
            (0.3, 2.5, ROI_WIDTH, ROI_HEIGHT, [1.5, 0.0]),
            (-0.8, 0.3, ROI_WIDTH, ROI_HEIGHT, [0.0, 0.0]),
            (0.6, 0.7, 7, 3, [0.0, 0.0]),
            (0.6, 0.7, 200, 1, [1.5, 0.0]),
            (0.6, 0.7, 1, 1, [0.0, 0.0]),
            (0.6, 0.7, 13, 45, [0.0, 0.0]),
        ] {
            let mut scene = scene.clone();
            scene.optics.sigma_px = sigma;
            let v = View {
                angle_rad: f64::to_radians(deg),
                motion_px: motion,
                at_px: Some([w as f64 * 0.4, h as f64 * 0.6]),
                ..view
            };
            let (max, mean) = compare(&scene, &v, w, h);
            assert!(
                max <= 0.6 && mean <= 0.1,
                "{deg}°, σ {sigma}, {w} × {h}: max {max:.4}, mean {mean:.5}"
            );
            worst = (worst.0.max(max), worst.1.max(mean));
        }
        println!(
            "other geometry: max |Δ| {:.4}, mean |Δ| {:.5} grey levels (worst frame)",
            worst.0, worst.1
        );
    }

    #[test]
    fn vectorisable_helpers_are_accurate() {
        let mut x = 0.0f32;
        while x > -85.0 {
            let (got, want) = (exp_le0(x) as f64, (x as f64).max(-80.0).exp());
            assert!((got / want - 1.0).abs() < 4e-6, "exp({x}): {got} vs {want}");
            x -= 0.0137;
        }
        let mut z = -7.0f32;
        while z < 7.0 {
            let (got, want) = (normal_cdf_f32(z) as f64, crate::erf_lut::normal_cdf(z as f64));
            assert!((got - want).abs() < 1e-6, "Φ({z}): {got} vs {want}");
            z += 0.0113;
        }
        // ⌊t⌋ and the fraction; at a whole number possibly t − 1 and 1.
        for t in [0.0, 0.25, 3.0, 3.999, 17.75, 1e6 + 0.5, 2e9 + 0.75] {
            let (i, frac) = floor_frac(t);
            let exact = i as f64 == t.floor() && (0.0..1.0).contains(&frac);
            let tie = t.fract() == 0.0 && i as f64 == t - 1.0 && frac == 1.0;
            assert!((exact || tie) && i as f64 + frac == t, "{t}: {i} + {frac}");
        }
    }

    #[test]
    fn expected_vga_frame_matches_render() {
        let (scene, view) = vga_scenario(2, 3.0);
        let mut scene = silent(scene);
        scene.optics.sigma_px = view.sigma_px;
        let v = View {
            centre_um: view.view_um,
            at_px: None,
            angle_rad: view.angle_rad,
            motion_px: [0.0; 2],
        };
        let (max, mean) = compare(&scene, &v, VGA_WIDTH, VGA_HEIGHT);
        println!("VGA frame: max |Δ| {max:.4}, mean |Δ| {mean:.5} grey levels");
        assert!(max <= 0.6 && mean <= 0.1, "max {max}, mean {mean}");
    }

    #[test]
    fn truth_matches_render_on_a_large_substrate() {
        // 57 columns × 277 rows: the grid index must find exactly the cups `render` finds,
        // in its order, wherever the frame is, including off and across the substrate's edge.
        let mut scene = vga_scene(4, 0.8);
        scene.substrate = Substrate::random(
            &SubstrateConfig {
                rows: 277,
                cols: 57,
                ..scene.substrate.config
            },
            9,
        );
        let scene = silent(scene);
        let live = LiveScene::new(scene.clone());
        let (mut exact, mut r) = (Renderer::new(), LiveRenderer::new());
        let mut truth = FrameTruth::default();
        let views = [
            ([0.0, 0.0], 0.0, ROI_WIDTH, ROI_HEIGHT),
            ([7000.0, 12_000.0], 0.8, ROI_WIDTH, ROI_HEIGHT),
            ([14_800.0, 24_900.0], -1.0, ROI_WIDTH, ROI_HEIGHT),
            ([-300.0, 5000.0], 2.0, ROI_WIDTH, ROI_HEIGHT),
            ([-5000.0, -5000.0], 0.0, ROI_WIDTH, ROI_HEIGHT),
            ([3000.0, 20_000.0], 45.0, ROI_WIDTH, ROI_HEIGHT),
            ([0.0, 0.0], -3.0, VGA_WIDTH, VGA_HEIGHT),
            ([9000.0, 16_000.0], 1.5, VGA_WIDTH, VGA_HEIGHT),
        ];
        for (centre_um, deg, w, h) in views {
            let view = View {
                centre_um,
                at_px: None,
                angle_rad: f64::to_radians(deg),
                motion_px: [1.2, 0.3],
            };
            let (want, signal) = exact.render_expected(&scene, &view, w, h);
            let got = r.render_expected(&live, &view, w, h, &mut truth);
            assert_eq!(truth, want, "view at {centre_um:?}, {deg}°");
            let max = got
                .iter()
                .zip(signal)
                .map(|(&g, &s)| (g as f64 - s).abs())
                .fold(0.0, f64::max);
            assert!(max <= 0.6, "view at {centre_um:?}, {deg}°: max |Δ| {max}");
            assert!(candidates_are_few(&r, &live), "{} candidates", r.candidates.len());
        }
    }

    /// The index hands the frame a small neighbourhood, not the substrate.
    fn candidates_are_few(r: &LiveRenderer, live: &LiveScene) -> bool {
        r.candidates.len() < 2000 && r.candidates.len() * 5 < live.scene.substrate.cups.len()
    }

    #[test]
    fn output_noise_has_the_sensor_model_statistics() {
        // A bare bank (the view off the substrate) with no shading: every pixel's value
        // minus the level is the noise, quantised.
        for (bank, noise) in [
            (60.0, Noise { read: 2.0, shot: 0.0 }),
            (100.0, Noise { read: 1.0, shot: 0.05 }),
        ] {
            let (mut scene, _) = scenario(Preset::Clean, 1);
            scene.lighting.bank_level = bank;
            scene.lighting.shading = [0.0; 3];
            scene.noise = noise;
            let view = View {
                centre_um: [-50_000.0, 0.0],
                ..View::default()
            };
            let live = LiveScene::new(scene.clone());
            let mut r = LiveRenderer::new();
            let mut src = FastNormal::new(3);
            let mut truth = FrameTruth::default();
            let mut out = vec![0u8; VGA_WIDTH * VGA_HEIGHT];
            r.render_into(&live, &view, VGA_WIDTH, VGA_HEIGHT, &mut src, &mut out, &mut truth);
            assert!(truth.cups.is_empty());
            let n = out.len() as f64;
            let mean = out.iter().map(|&p| p as f64 - bank).sum::<f64>() / n;
            let var = out.iter().map(|&p| (p as f64 - bank - mean).powi(2)).sum::<f64>() / n;
            // Variance read² + shot·I, plus 1/12 from the rounding.
            let want = noise.read * noise.read + noise.shot * bank + 1.0 / 12.0;
            assert!(mean.abs() < 0.02, "bank {bank}: mean {mean}");
            assert!((var / want - 1.0).abs() < 0.02, "bank {bank}: var {var}, want {want}");
            // Neighbours along a row and down a column are uncorrelated.
            for lag in [1, VGA_WIDTH] {
                let c = (0..out.len() - lag)
                    .map(|i| (out[i] as f64 - bank - mean) * (out[i + lag] as f64 - bank - mean))
                    .sum::<f64>()
                    / (n - lag as f64)
                    / var;
                assert!(c.abs() < 0.01, "bank {bank}, lag {lag}: correlation {c}");
            }
            // The next frame's noise is new.
            let mut next = vec![0u8; out.len()];
            r.render_into(&live, &view, VGA_WIDTH, VGA_HEIGHT, &mut src, &mut next, &mut truth);
            let same = out.iter().zip(&next).filter(|(a, b)| a == b).count() as f64 / n;
            assert!(same < 0.6, "{same} of the pixels repeat");
        }
    }

    #[test]
    fn quantised_noise_free_frames_agree_with_render() {
        // The 8-bit frames differ only where the expected value is within the tiny
        // difference of a rounding boundary.
        let mut r = LiveRenderer::new();
        let mut exact = Renderer::new();
        let mut truth = FrameTruth::default();
        let (mut differ, mut total) = (0usize, 0usize);
        for preset in [Preset::Clean, Preset::Defects, Preset::Scan] {
            for seed in 0..4 {
                let (scene, view) = scenario(preset, seed);
                let scene = silent(scene);
                let mut want = vec![0u8; ROI_WIDTH * ROI_HEIGHT];
                exact.render(&scene, &view, ROI_WIDTH, ROI_HEIGHT, &mut crate::Rng::new(1), &mut want);
                let mut got = vec![0u8; want.len()];
                let live = LiveScene::new(scene);
                r.render_into(
                    &live,
                    &view,
                    ROI_WIDTH,
                    ROI_HEIGHT,
                    &mut FastNormal::new(1),
                    &mut got,
                    &mut truth,
                );
                for (a, b) in got.iter().zip(&want) {
                    assert!(a.abs_diff(*b) <= 1);
                    differ += (a != b) as usize;
                }
                total += want.len();
            }
        }
        assert!(
            (differ as f64) < 0.02 * total as f64,
            "{differ} of {total} pixels differ"
        );
    }

    #[test]
    fn warm_renderer_does_not_allocate() {
        let (scene, view) = scenario(Preset::Defects, 3);
        let live = LiveScene::new(scene);
        let mut r = LiveRenderer::new();
        let mut src = FastNormal::new(1);
        let mut truth = FrameTruth::default();
        let mut out = vec![0u8; ROI_WIDTH * ROI_HEIGHT];
        let mut moving = view;
        moving.motion_px = [1.5, 0.0];
        r.render_into(&live, &moving, ROI_WIDTH, ROI_HEIGHT, &mut src, &mut out, &mut truth);
        r.render_into(&live, &view, ROI_WIDTH, ROI_HEIGHT, &mut src, &mut out, &mut truth);
        let before = alloc_count::get();
        for n in 0..20 {
            let v = if n % 2 == 0 { &view } else { &moving };
            r.render_into(&live, v, ROI_WIDTH, ROI_HEIGHT, &mut src, &mut out, &mut truth);
        }
        assert_eq!(alloc_count::get(), before, "allocations in 20 warm frames");
        assert!(!truth.cups.is_empty());
        // A focus sweep: σ (so the edge tables) changes every frame, within the widest
        // table built so far.
        let mut live = live;
        let sigma = live.scene().optics.sigma_px;
        live.optics_mut().sigma_px = sigma + 0.2;
        r.render_into(&live, &moving, ROI_WIDTH, ROI_HEIGHT, &mut src, &mut out, &mut truth);
        let before = alloc_count::get();
        for n in 0..20 {
            live.optics_mut().sigma_px = sigma + 0.01 * n as f64;
            r.render_into(&live, &moving, ROI_WIDTH, ROI_HEIGHT, &mut src, &mut out, &mut truth);
        }
        assert_eq!(alloc_count::get(), before, "allocations in 20 frames of a focus sweep");
    }

    /// Counts this thread's heap allocations (the tests run on several threads).
    mod alloc_count {
        use std::alloc::{GlobalAlloc, Layout, System};
        use std::cell::Cell;

        thread_local! {
            static COUNT: Cell<usize> = const { Cell::new(0) };
        }

        pub fn get() -> usize {
            COUNT.with(|c| c.get())
        }

        struct Counting;

        // SAFETY: forwards to the system allocator; only counts.
        unsafe impl GlobalAlloc for Counting {
            unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
                let _ = COUNT.try_with(|c| c.set(c.get() + 1));
                // SAFETY: the caller's contract is the system allocator's.
                unsafe { System.alloc(layout) }
            }

            unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
                // SAFETY: `ptr` came from `alloc` above, i.e. from the system allocator.
                unsafe { System.dealloc(ptr, layout) }
            }

            unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
                let _ = COUNT.try_with(|c| c.set(c.get() + 1));
                // SAFETY: as for `alloc` and `dealloc`.
                unsafe { System.realloc(ptr, layout, new_size) }
            }
        }

        #[global_allocator]
        static GLOBAL: Counting = Counting;
    }
}
