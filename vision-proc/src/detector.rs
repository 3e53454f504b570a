//! The per-frame detector: threshold, morphology, components, a centre method per cup,
//! defect rejection and grid completion. It owns every buffer it uses, so `detect` does not
//! allocate once the detector has seen a frame of the largest size.

use crate::binary::{close3, open3, BitImage};
use crate::components::{trace_boundary, Blob, Labeler};
use crate::edges::{
    fit_rect, long_side_peaks, FitScratch, LnTable, PeakSample, Profile, RectFit, SidePoints, BOTTOM, LEFT, RIGHT,
    SIDE_CHUNK, TOP,
};
use crate::grid::{complete, GridInput, GridLayout, GridSpec};
use crate::otsu::{otsu, OtsuSplit};

/// A centre method.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Algorithm {
    /// Centre of the bounding box (paper, table II).
    BBox,
    /// The paper's ruler method, eq. (3)–(7).
    Ruler,
    /// Boundary following and grey-value centre of gravity (the paper's reference [14]).
    Cog,
    /// Ours: sub-pixel edge points along all four sides, a robust rectangle fit.
    EdgeFit,
}

impl Algorithm {
    pub const ALL: [Algorithm; 4] = [Algorithm::BBox, Algorithm::Ruler, Algorithm::Cog, Algorithm::EdgeFit];

    pub fn name(self) -> &'static str {
        match self {
            Algorithm::BBox => "bbox",
            Algorithm::Ruler => "ruler",
            Algorithm::Cog => "cog",
            Algorithm::EdgeFit => "edgefit",
        }
    }

    pub fn parse(s: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|a| a.name() == s)
    }
}

/// Which grey levels are cups.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Polarity {
    /// Decide per frame: the polarity under which cup-shaped blobs appear.
    Auto,
    /// Cups brighter than the bank.
    Bright,
    /// Cups darker than the bank.
    Dark,
}

impl Polarity {
    pub fn parse(s: &str) -> Option<Self> {
        match s {
            "auto" => Some(Polarity::Auto),
            "bright" => Some(Polarity::Bright),
            "dark" => Some(Polarity::Dark),
            _ => None,
        }
    }
}

/// Detector settings; sizes in pixels.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DetectorConfig {
    pub algorithm: Algorithm,
    pub polarity: Polarity,
    /// Nominal cup size and pitch, px (DESIGN.md §3 at 6 µm/px: 36 × 11 on 44 × 15).
    pub cup_w_px: f64,
    pub cup_h_px: f64,
    pub pitch_x_px: f64,
    pub pitch_y_px: f64,
    /// Grid window reported per frame (the ROI's 3 × 3).
    pub grid_cols: usize,
    pub grid_rows: usize,
    /// Largest frame accepted; larger frames are refused, which bounds the work.
    pub max_width: usize,
    pub max_height: usize,
    /// Width of the gradient peak for `edgefit`: one per frame and direction (default), or
    /// fitted per profile.
    pub peak_width: PeakWidth,
}

impl Default for DetectorConfig {
    fn default() -> Self {
        Self {
            algorithm: Algorithm::EdgeFit,
            polarity: Polarity::Auto,
            cup_w_px: 36.0,
            cup_h_px: 11.0,
            pitch_x_px: 44.0,
            pitch_y_px: 15.0,
            grid_cols: 3,
            grid_rows: 3,
            max_width: 1024,
            max_height: 1024,
            peak_width: PeakWidth::PerFrame,
        }
    }
}

/// How `edgefit` knows the width of a gradient peak.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PeakWidth {
    /// The median over all edges of the frame, separately for vertical and horizontal
    /// profiles (motion blur widens one of them): the least noisy.
    PerFrame,
    /// Each profile's own three-point log-parabola.
    PerProfile,
}

/// What a cup position in a frame is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CupStatus {
    /// Measured by the centre method.
    Measured,
    /// Not measured: the position is completed from the grid. No drop may be fired here.
    Filled,
    /// Seen but refused; see the reason. Its cell, if in the grid window, is also filled.
    Rejected,
}

/// Why a blob was not measured.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Rejection {
    /// Cut by the frame's edge.
    TouchesBorder,
    /// Bounding box or fitted rectangle too far from the nominal cup size.
    Size,
    /// Not a filled rectangle (a bite, a hole, merged with something).
    Shape,
    /// The edges were not found where the blob says they are.
    EdgeFit,
    /// A side seen along less than three quarters of its length.
    FewEdgePoints,
    /// A side with edge points off its line (a bite, dust or a scratch on the edge).
    EdgeOutliers,
    /// Edge points scattered about the fitted sides more than a cup's edges are.
    EdgeResidual,
    /// Dark or bright spots inside the cup (dust, scratch).
    Intensity,
    /// One side's edge much fainter than the opposite one (a scratch or dust along it).
    EdgeContrast,
    /// A cup's fitted size differs from the frame's other cups beyond measurement noise.
    SizeAnomaly,
    /// A second blob in a grid cell that already has a better one.
    Duplicate,
}

impl Rejection {
    pub fn name(self) -> &'static str {
        match self {
            Rejection::TouchesBorder => "touches-border",
            Rejection::Size => "size",
            Rejection::Shape => "shape",
            Rejection::EdgeFit => "edge-fit",
            Rejection::FewEdgePoints => "few-edge-points",
            Rejection::EdgeOutliers => "edge-outliers",
            Rejection::EdgeResidual => "edge-residual",
            Rejection::EdgeContrast => "edge-contrast",
            Rejection::SizeAnomaly => "size-anomaly",
            Rejection::Intensity => "intensity",
            Rejection::Duplicate => "duplicate",
        }
    }
}

/// One cup position of a frame, image pixels (origin at the centre of the top-left pixel).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CupResult {
    pub x: f64,
    pub y: f64,
    pub status: CupStatus,
    pub rejection: Option<Rejection>,
    /// RMS residual of the edge fit, px (edgefit only; 0 otherwise).
    pub residual_px: f32,
    /// Cell (col, row) in the grid window, if inside it.
    pub cell: Option<(u8, u8)>,
    /// Bounding box of the blob, inclusive (x0, y0, x1, y1); zero for filled positions.
    pub bbox: [u16; 4],
    /// Foreground pixels of the blob; zero for filled positions.
    pub area_px: u32,
    /// Fitted width and height (edgefit), px; zero otherwise.
    pub size_px: [f32; 2],
    /// Their standard error from the edge points' scatter, px.
    pub size_sigma_px: [f32; 2],
}

/// The detector's answer for one frame.
#[derive(Debug, Clone, Default)]
pub struct Detection {
    pub cups: Vec<CupResult>,
    /// Grid angle: the grid's x axis is (cos a, sin a) in image coordinates.
    pub angle_rad: f64,
    /// Whether `angle_rad` was measured (else 0).
    pub angle_measured: bool,
    /// The polarity used, `Bright` or `Dark`; `Auto` when no cups were found.
    pub polarity: Option<Polarity>,
    /// Mean grey-level difference between the cup and bank classes.
    pub contrast: f64,
    /// The frame had more structure than the work caps allow (noise, a checkerboard).
    pub overflow: bool,
}

impl Detection {
    pub fn measured(&self) -> impl Iterator<Item = &CupResult> {
        self.cups.iter().filter(|c| c.status == CupStatus::Measured)
    }
    pub fn filled(&self) -> impl Iterator<Item = &CupResult> {
        self.cups.iter().filter(|c| c.status == CupStatus::Filled)
    }
    pub fn rejected(&self) -> impl Iterator<Item = &CupResult> {
        self.cups.iter().filter(|c| c.status == CupStatus::Rejected)
    }
}

/// A frame that cannot be processed at all.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum DetectError {
    #[error("frame of {width} × {height} px needs {expected} bytes, got {got}")]
    FrameSize {
        width: usize,
        height: usize,
        expected: usize,
        got: usize,
    },
    #[error("empty frame ({width} × {height} px)")]
    Empty { width: usize, height: usize },
    #[error("frame of {width} × {height} px exceeds the detector's {max_width} × {max_height}")]
    TooLarge {
        width: usize,
        height: usize,
        max_width: usize,
        max_height: usize,
    },
}

/// Largest |ln| ratio of the mean gradient steps of opposite sides of a cup (a factor 1.5).
const MAX_SIDE_STEP_LN: f32 = 0.4;

/// Caps that bound the work on any input.
const MAX_RUNS: usize = 8192;
const MAX_BLOBS: usize = 256;
const MAX_CUPS: usize = 64;
const MAX_TRACE: usize = 1024;
/// Largest number of threshold tiles across and down.
const MAX_TILES: usize = 32;

/// A detector for frames up to `config.max_width × config.max_height`.
#[derive(Debug, Clone)]
pub struct Detector {
    pub config: DetectorConfig,
    bits: BitImage,
    tmp_a: BitImage,
    tmp_b: BitImage,
    labeler: Labeler,
    points: SidePoints,
    fit_scratch: FitScratch,
    trace: Vec<(u16, u16)>,
    hist: Vec<[u32; 64]>,
    col_threshold: Vec<u8>,
    row_tile: Vec<u8>,
    tile_split: Vec<Option<OtsuSplit>>,
    grid_in: Vec<GridInput>,
    grid_out: GridLayout,
    candidates: Vec<CupResult>,
    candidate_blob: Vec<usize>,
    edge_obs: Vec<EdgeObs>,
    obs_range: Vec<(usize, usize)>,
    /// Log-gradient curvatures of vertical (top, bottom) and horizontal (left, right) profiles.
    kappa: [Vec<f32>; 2],
    ln: LnTable,
    blob_scratch: Vec<Blob>,
    spare_cups: Vec<CupResult>,
    last_polarity: Polarity,
    detection: Detection,
}

/// The class levels of a frame. Thresholds come from Otsu per tile of about one cup pitch
/// (each tile holds cup and bank), so that shading across the frame does not move the
/// threshold off the cups' edges.
struct Levels {
    low: f64,
    high: f64,
    separability: f64,
}

impl Detector {
    pub fn new(config: DetectorConfig) -> Self {
        let (w, h) = (config.max_width.max(1), config.max_height.max(1));
        let side = (config.cup_w_px.max(config.cup_h_px) * 1.5) as usize + 8;
        Self {
            config,
            bits: BitImage::with_capacity(w, h),
            tmp_a: BitImage::with_capacity(w, h),
            tmp_b: BitImage::with_capacity(w, h),
            labeler: Labeler::new(MAX_RUNS, MAX_BLOBS),
            points: SidePoints::with_capacity(side),
            fit_scratch: FitScratch::with_capacity(4 * side),
            trace: Vec::with_capacity(MAX_TRACE),
            hist: vec![[0; 64]; MAX_TILES * MAX_TILES],
            col_threshold: vec![0; w * MAX_TILES],
            row_tile: vec![0; h],
            tile_split: vec![None; MAX_TILES * MAX_TILES],
            grid_in: Vec::with_capacity(MAX_CUPS),
            grid_out: GridLayout {
                cell_of: Vec::with_capacity(MAX_CUPS),
                filled: Vec::with_capacity(MAX_CUPS),
                ..Default::default()
            },
            candidates: Vec::with_capacity(MAX_CUPS),
            candidate_blob: Vec::with_capacity(MAX_CUPS),
            edge_obs: Vec::with_capacity(MAX_CUPS * 4 * side),
            obs_range: Vec::with_capacity(MAX_CUPS),
            kappa: [
                Vec::with_capacity(MAX_CUPS * 2 * side),
                Vec::with_capacity(MAX_CUPS * 2 * side),
            ],
            ln: LnTable::default(),
            blob_scratch: Vec::with_capacity(MAX_CUPS),
            spare_cups: Vec::with_capacity(MAX_CUPS * 2),
            last_polarity: Polarity::Bright,
            detection: Detection {
                cups: Vec::with_capacity(MAX_CUPS * 2),
                ..Default::default()
            },
        }
    }

    pub fn set_algorithm(&mut self, algorithm: Algorithm) {
        self.config.algorithm = algorithm;
    }

    /// Detects the cups of one 8-bit frame, row-major with stride = width.
    pub fn detect(&mut self, pixels: &[u8], width: usize, height: usize) -> Result<&Detection, DetectError> {
        if width == 0 || height == 0 {
            return Err(DetectError::Empty { width, height });
        }
        if width > self.config.max_width || height > self.config.max_height {
            return Err(DetectError::TooLarge {
                width,
                height,
                max_width: self.config.max_width,
                max_height: self.config.max_height,
            });
        }
        let expected = width * height;
        if pixels.len() != expected {
            return Err(DetectError::FrameSize {
                width,
                height,
                expected,
                got: pixels.len(),
            });
        }
        let det = &mut self.detection;
        det.cups.clear();
        det.angle_rad = 0.0;
        det.angle_measured = false;
        det.polarity = None;
        det.contrast = 0.0;
        det.overflow = false;
        let Some(levels) = self.tile_thresholds(pixels, width, height) else {
            return Ok(&self.detection);
        };
        if levels.separability < 0.3 {
            return Ok(&self.detection);
        }
        let first = match self.config.polarity {
            Polarity::Auto => self.last_polarity,
            p => p,
        };
        let contrast = levels.high - levels.low;
        let n_first = self.run_polarity(pixels, width, height, first, contrast);
        if self.config.polarity == Polarity::Auto {
            let want = (self.config.grid_cols * self.config.grid_rows).div_ceil(2).min(3);
            if n_first < want {
                let other = if first == Polarity::Bright {
                    Polarity::Dark
                } else {
                    Polarity::Bright
                };
                // Keep the first attempt in the spare buffer (no allocation: both buffers
                // keep their capacity).
                std::mem::swap(&mut self.detection.cups, &mut self.spare_cups);
                let kept_meta = (
                    self.detection.angle_rad,
                    self.detection.angle_measured,
                    self.detection.overflow,
                );
                let n_other = self.run_polarity(pixels, width, height, other, contrast);
                if n_other > n_first {
                    self.last_polarity = other;
                } else {
                    std::mem::swap(&mut self.detection.cups, &mut self.spare_cups);
                    (
                        self.detection.angle_rad,
                        self.detection.angle_measured,
                        self.detection.overflow,
                    ) = kept_meta;
                    self.detection.polarity = Some(first);
                }
            }
        }
        self.detection.contrast = contrast;
        Ok(&self.detection)
    }

    /// Otsu per tile; fills `col_threshold` (per tile row, per column) and `row_tile`.
    fn tile_thresholds(&mut self, pixels: &[u8], width: usize, height: usize) -> Option<Levels> {
        // Tiles take 64-bin histograms (4 grey levels a bin): the threshold only has to
        // separate cups from bank; sub-pixel positions come from the grey values.
        const SHIFT: u32 = 2;
        const BINS: usize = 256 >> SHIFT;
        let to_level = |bin: f64| bin * (1 << SHIFT) as f64 + ((1 << SHIFT) as f64 - 1.0) / 2.0;
        let ntx = ((width as f64 / self.config.pitch_x_px).round() as usize).clamp(1, MAX_TILES);
        let nty = ((height as f64 / self.config.pitch_y_px).round() as usize).clamp(1, MAX_TILES);
        let tiles = ntx * nty;
        for h in &mut self.hist[..tiles] {
            *h = [0; BINS];
        }
        let col_bounds: [usize; MAX_TILES + 1] = std::array::from_fn(|t| (t * width).div_ceil(ntx).min(width));
        for y in 0..height {
            let ty = (y * nty / height).min(nty - 1);
            self.row_tile[y] = ty as u8;
            // Every other row is a fair sample of a tile's two populations.
            if y % 2 == 1 && height > 1 {
                continue;
            }
            let row = &pixels[y * width..(y + 1) * width];
            for tx in 0..ntx {
                let seg = &row[col_bounds[tx]..col_bounds[tx + 1]];
                let hist = &mut self.hist[ty * ntx + tx];
                for &p in seg {
                    hist[(p >> SHIFT) as usize] += 1;
                }
            }
        }
        let mut global = [0u32; BINS];
        for h in &self.hist[..tiles] {
            for (g, &c) in global.iter_mut().zip(h.iter()) {
                *g += c;
            }
        }
        let g = otsu(&global)?;
        for t in 0..tiles {
            let s = otsu(&self.hist[t]);
            // A tile without two populations (all bank, all cup) takes the global split.
            self.tile_split[t] = match s {
                Some(s) if s.separability > 0.5 && s.mean_high - s.mean_low > 0.4 * (g.mean_high - g.mean_low) => {
                    Some(s)
                }
                _ => None,
            };
        }
        let level = |bin: u8| ((bin as u32) << SHIFT | ((1 << SHIFT) - 1)) as u8;
        for ty in 0..nty {
            for tx in 0..ntx {
                let t = level(self.tile_split[ty * ntx + tx].map_or(g.threshold, |s| s.threshold));
                self.col_threshold[ty * width + col_bounds[tx]..ty * width + col_bounds[tx + 1]].fill(t);
            }
        }
        let (mut low, mut high, mut n) = (0.0, 0.0, 0.0);
        for s in self.tile_split[..tiles].iter().flatten() {
            low += s.mean_low;
            high += s.mean_high;
            n += 1.0;
        }
        let (low, high) = if n > 0.0 {
            (low / n, high / n)
        } else {
            (g.mean_low, g.mean_high)
        };
        Some(Levels {
            low: to_level(low),
            high: to_level(high),
            separability: g.separability,
        })
    }

    /// One attempt with a fixed polarity; returns the number of measured cups.
    fn run_polarity(&mut self, pixels: &[u8], width: usize, height: usize, polarity: Polarity, contrast: f64) -> usize {
        let bright = polarity != Polarity::Dark;
        crate::binary::threshold_by_column(
            pixels,
            width,
            height,
            &self.col_threshold,
            &self.row_tile,
            bright,
            &mut self.bits,
        );
        open3(&mut self.bits, &mut self.tmp_a, &mut self.tmp_b);
        close3(&mut self.bits, &mut self.tmp_a, &mut self.tmp_b);
        self.labeler.label(&self.bits);
        self.detection.cups.clear();
        self.detection.overflow = self.labeler.overflow;
        self.detection.polarity = Some(polarity);
        if self.labeler.overflow {
            return 0;
        }
        let cfg = self.config;
        let frame = FrameRef {
            px: pixels,
            width,
            height,
        };
        let sign = if bright { 1i32 } else { -1 };
        // Pass 1: blobs that could be cups; for edgefit, the gradient peaks along their sides.
        self.candidates.clear();
        self.edge_obs.clear();
        self.obs_range.clear();
        self.kappa[0].clear();
        self.kappa[1].clear();
        let nominal_area = cfg.cup_w_px * cfg.cup_h_px;
        for bi in 0..self.labeler.blobs.len() {
            let blob = self.labeler.blobs[bi];
            if (blob.area as f64) < 0.3 * nominal_area {
                continue; // specks: noise, dust on the bank
            }
            if self.candidates.len() >= MAX_CUPS {
                self.detection.overflow = true;
                break;
            }
            let (bw, bh) = (blob.width() as f64, blob.height() as f64);
            let size_ok = (bw - cfg.cup_w_px).abs() <= (0.12 * cfg.cup_w_px).max(3.0)
                && (bh - cfg.cup_h_px).abs() <= (0.2 * cfg.cup_h_px).max(2.0);
            let border = blob.touches_border(width, height);
            let fill = blob.area as f64 / (bw * bh);
            let rejection = if border && (cfg.algorithm != Algorithm::EdgeFit || !size_ok) {
                Some(Rejection::TouchesBorder)
            } else if !size_ok {
                Some(Rejection::Size)
            } else if fill < if cfg.algorithm == Algorithm::EdgeFit { 0.6 } else { 0.85 } {
                // The edge fit judges the outline itself; the fill of a noisy
                // binarisation only screens out what is plainly not a cup.
                Some(Rejection::Shape)
            } else {
                None
            };
            let start = self.edge_obs.len();
            if rejection.is_none() && cfg.algorithm == Algorithm::EdgeFit {
                let ctx = EdgeContext {
                    sign,
                    contrast,
                    noise: 0.0,
                    kappa: [0.0; 2],
                    cfg: &cfg,
                    ln: &self.ln,
                };
                collect_edges(&frame, &blob, &ctx, &mut self.edge_obs, &mut self.kappa);
            }
            self.obs_range.push((start, self.edge_obs.len()));
            let c = blob.box_centre();
            self.candidates.push(CupResult {
                x: c[0],
                y: c[1],
                status: CupStatus::Rejected,
                rejection,
                residual_px: 0.0,
                cell: None,
                bbox: [blob.x0, blob.y0, blob.x1, blob.y1],
                area_px: blob.area,
                size_px: [0.0; 2],
                size_sigma_px: [0.0; 2],
            });
            self.candidate_blob.push(bi);
        }
        let kappa = [
            histogram_median(&self.kappa[0], -1.0),
            histogram_median(&self.kappa[1], -1.0),
        ];
        self.blob_scratch.clear();
        self.blob_scratch.extend(
            self.candidates
                .iter()
                .zip(&self.candidate_blob)
                .filter(|(c, _)| c.rejection.is_none())
                .map(|(_, &bi)| self.labeler.blobs[bi]),
        );
        let noise = noise_scale(&frame, &self.blob_scratch);
        // Pass 2: a centre per candidate.
        let mut slope_sum = 0.0;
        let mut slope_weight = 0.0;
        for ci in 0..self.candidates.len() {
            if self.candidates[ci].rejection.is_some() {
                continue;
            }
            let blob = self.labeler.blobs[self.candidate_blob[ci]];
            let measured = match cfg.algorithm {
                Algorithm::BBox => Ok((blob.box_centre(), 0.0)),
                Algorithm::Ruler => ruler_centre(&frame, &blob).ok_or(Rejection::EdgeFit),
                Algorithm::Cog => cog_centre(&frame, &self.bits, &blob, sign as f32, contrast, &cfg, &mut self.trace),
                Algorithm::EdgeFit => {
                    let (a, b) = self.obs_range[ci];
                    let ctx = EdgeContext {
                        sign,
                        contrast,
                        noise,
                        kappa,
                        cfg: &cfg,
                        ln: &self.ln,
                    };
                    edgefit_centre(
                        &blob,
                        &self.edge_obs[a..b],
                        &ctx,
                        &mut self.points,
                        &mut self.fit_scratch,
                    )
                    .map(|(c, fit)| {
                        let w = (fit.inliers[TOP] + fit.inliers[BOTTOM]) as f64;
                        slope_sum += fit.slope.atan() * w;
                        slope_weight += w;
                        let size = fit.size();
                        let n = fit.inliers.map(|k| k.max(1) as f64);
                        let cand = &mut self.candidates[ci];
                        cand.size_px = [size[0] as f32, size[1] as f32];
                        cand.size_sigma_px = [
                            (fit.rms * (1.0 / n[LEFT] + 1.0 / n[RIGHT]).sqrt()) as f32,
                            (fit.rms * (1.0 / n[TOP] + 1.0 / n[BOTTOM]).sqrt()) as f32,
                        ];
                        (c, fit.rms)
                    })
                }
            };
            let cand = &mut self.candidates[ci];
            match measured {
                Ok((c, rms)) => {
                    cand.x = c[0];
                    cand.y = c[1];
                    cand.residual_px = rms as f32;
                    cand.status = CupStatus::Measured;
                    if cfg.algorithm != Algorithm::BBox && interior_anomaly(&frame, &blob, sign as f32, contrast, noise)
                    {
                        cand.status = CupStatus::Rejected;
                        cand.rejection = Some(Rejection::Intensity);
                    }
                }
                Err(r) => cand.rejection = Some(r),
            }
        }
        self.candidate_blob.clear();
        if cfg.algorithm == Algorithm::EdgeFit {
            // Edge points scattered far more than those of the frame's other cups.
            self.kappa[0].clear();
            self.kappa[0].extend(
                self.candidates
                    .iter()
                    .filter(|c| c.status == CupStatus::Measured)
                    .map(|c| c.residual_px),
            );
            let typical = median_or(&mut self.kappa[0], 0.0);
            let limit = (2.5 * typical).max(0.25);
            for c in self.candidates.iter_mut().filter(|c| c.status == CupStatus::Measured) {
                if c.residual_px > limit {
                    c.status = CupStatus::Rejected;
                    c.rejection = Some(Rejection::EdgeResidual);
                }
            }
            // Cups of one substrate have one size: a cup whose fitted width or height is off
            // the frame's median by more than its own measurement noise has a side displaced
            // by something lying along it.
            let n = self
                .candidates
                .iter()
                .filter(|c| c.status == CupStatus::Measured)
                .count();
            if n >= 4 {
                let mut med = [0f32; 2];
                for (a, m) in med.iter_mut().enumerate() {
                    self.kappa[0].clear();
                    self.kappa[0].extend(
                        self.candidates
                            .iter()
                            .filter(|c| c.status == CupStatus::Measured)
                            .map(|c| c.size_px[a]),
                    );
                    *m = median_or(&mut self.kappa[0], 0.0);
                }
                for c in self.candidates.iter_mut().filter(|c| c.status == CupStatus::Measured) {
                    let off = (0..2).any(|a| (c.size_px[a] - med[a]).abs() > (3.5 * c.size_sigma_px[a]).max(0.4));
                    if off {
                        c.status = CupStatus::Rejected;
                        c.rejection = Some(Rejection::SizeAnomaly);
                    }
                }
            }
        }
        // Grid: cells for every candidate, filled positions for empty cells.
        self.grid_in.clear();
        self.grid_in.extend(self.candidates.iter().map(|c| GridInput {
            x: c.x,
            y: c.y,
            measured: c.status == CupStatus::Measured,
        }));
        let spec = GridSpec {
            pitch_x_px: cfg.pitch_x_px,
            pitch_y_px: cfg.pitch_y_px,
            cols: cfg.grid_cols,
            rows: cfg.grid_rows,
        };
        let angle_guess = if slope_weight > 0.0 {
            slope_sum / slope_weight
        } else {
            0.0
        };
        let centre = [(width as f64 - 1.0) / 2.0, (height as f64 - 1.0) / 2.0];
        complete(&self.grid_in, &spec, angle_guess, centre, &mut self.grid_out);
        let det = &mut self.detection;
        let mut n_measured = 0;
        for (k, c) in self.candidates.iter().enumerate() {
            let mut c = *c;
            c.cell = self.grid_out.cell_of[k];
            if c.status == CupStatus::Measured {
                // Two measured cups in one cell: keep the better fit.
                if let Some(cell) = c.cell {
                    if let Some(other) = det
                        .cups
                        .iter_mut()
                        .find(|o| o.status == CupStatus::Measured && o.cell == Some(cell))
                    {
                        if other.residual_px <= c.residual_px {
                            c.status = CupStatus::Rejected;
                            c.rejection = Some(Rejection::Duplicate);
                        } else {
                            other.status = CupStatus::Rejected;
                            other.rejection = Some(Rejection::Duplicate);
                            n_measured -= 1;
                        }
                    }
                }
                if c.status == CupStatus::Measured {
                    n_measured += 1;
                }
            }
            det.cups.push(c);
        }
        for &(col, row, x, y) in &self.grid_out.filled {
            det.cups.push(CupResult {
                x,
                y,
                status: CupStatus::Filled,
                rejection: None,
                residual_px: 0.0,
                cell: Some((col, row)),
                bbox: [0; 4],
                area_px: 0,
                size_px: [0.0; 2],
                size_sigma_px: [0.0; 2],
            });
        }
        if slope_weight > 0.0 {
            det.angle_rad = angle_guess;
            det.angle_measured = true;
        } else if self.grid_out.fitted {
            let a = self.grid_out.along_row;
            det.angle_rad = a[1].atan2(a[0]);
            det.angle_measured = true;
        }
        n_measured
    }
}

/// Median of curvatures in [−4, 0) from a 512-bin histogram (resolution 1/128), or
/// `default` when there are none.
fn histogram_median(v: &[f32], default: f32) -> f32 {
    const BINS: usize = 512;
    const PER_UNIT: f32 = 128.0;
    let mut h = [0u16; BINS];
    let mut n = 0usize;
    for &k in v {
        if k < 0.0 && k > -4.0 {
            h[((-k * PER_UNIT) as usize).min(BINS - 1)] += 1;
            n += 1;
        }
    }
    if n == 0 {
        return default;
    }
    let half = n.div_ceil(2);
    let mut acc = 0usize;
    for (i, &c) in h.iter().enumerate() {
        acc += c as usize;
        if acc >= half {
            return -((i as f32 + 0.5) / PER_UNIT);
        }
    }
    default
}

/// Median of `v` (reordered), or `default` when empty.
fn median_or(v: &mut [f32], default: f32) -> f32 {
    if v.is_empty() {
        return default;
    }
    let mid = v.len() / 2;
    let (_, m, _) = v.select_nth_unstable_by(mid, f32::total_cmp);
    *m
}

/// A gradient peak on one side of a cup, in coordinates local to the cup's box centre:
/// `along` is the position along the side, `peak.k` across it.
#[derive(Debug, Clone, Copy)]
struct EdgeObs {
    side: u8,
    along: f32,
    peak: PeakSample,
}

/// A frame borrowed for measurement.
struct FrameRef<'a> {
    px: &'a [u8],
    width: usize,
    height: usize,
}

impl FrameRef<'_> {
    fn column(&self, x: usize) -> Profile<'_> {
        Profile {
            px: self.px,
            base: x,
            step: self.width,
            len: self.height,
        }
    }
    fn row(&self, y: usize) -> Profile<'_> {
        Profile {
            px: self.px,
            base: y * self.width,
            step: 1,
            len: self.width,
        }
    }
}

/// The paper's ruler (eq. 3–7): at hx₁ = box.x + 0.2·w and hx₂ = box.x + 0.8·w, the
/// sub-pixel top and bottom edges (parabola through the gradient norm, averaged over the
/// columns hx − 1, hx, hx + 1); the centre is where the lines through opposite points cross.
fn ruler_centre(f: &FrameRef, b: &Blob) -> Option<([f64; 2], f64)> {
    // box.x is the box's left edge, half a pixel left of its first pixel centre.
    let (bx, w) = (b.x0 as f64 - 0.5, b.width() as f64);
    let hx = [bx + 0.2 * w, bx + 0.8 * w];
    let mut pts = [[0f64; 2]; 4]; // top₁, top₂, bottom₁, bottom₂
    for (k, &x) in hx.iter().enumerate() {
        let col = x.round() as isize;
        let (mut top, mut bottom) = (0.0, 0.0);
        for dx in [-1isize, 0, 1] {
            let column = f.column((col + dx).clamp(0, f.width as isize - 1) as usize);
            top += column.ruler_step(b.y0 as usize)? as f64;
            bottom += column.ruler_step(b.y1 as usize + 1)? as f64;
        }
        pts[k] = [x, top / 3.0];
        pts[2 + k] = [x, bottom / 3.0];
    }
    // Lines top₁–bottom₂ and top₂–bottom₁.
    let c = intersect(pts[0], pts[3], pts[1], pts[2])?;
    Some((c, 0.0))
}

fn intersect(p1: [f64; 2], p2: [f64; 2], q1: [f64; 2], q2: [f64; 2]) -> Option<[f64; 2]> {
    let d1 = [p2[0] - p1[0], p2[1] - p1[1]];
    let d2 = [q2[0] - q1[0], q2[1] - q1[1]];
    let den = d1[0] * d2[1] - d1[1] * d2[0];
    if den.abs() < 1e-9 {
        return None;
    }
    let t = ((q1[0] - p1[0]) * d2[1] - (q1[1] - p1[1]) * d2[0]) / den;
    Some([p1[0] + t * d1[0], p1[1] + t * d1[1]])
}

/// Boundary following and centre of gravity: the outer boundary is traced (and must be
/// that of a compact rectangle), then the grey-value centre of gravity of the cup above the
/// bank level is taken over the boundary's box grown by the blur reach.
fn cog_centre(
    f: &FrameRef,
    bits: &BitImage,
    b: &Blob,
    sign: f32,
    contrast: f64,
    cfg: &DetectorConfig,
    trace: &mut Vec<(u16, u16)>,
) -> Result<([f64; 2], f64), Rejection> {
    trace.clear();
    let start = (b.x0_of_first_run(bits), b.y0 as usize);
    if !trace_boundary(bits, start, trace, MAX_TRACE) {
        return Err(Rejection::Shape);
    }
    // A rectangle's 8-connected boundary has 2(w + h) − 4 pixels; a bite or a hole-free
    // ragged outline has more.
    let nominal = 2.0 * (cfg.cup_w_px + cfg.cup_h_px) - 4.0;
    if trace.len() as f64 > 1.15 * nominal + 4.0 {
        return Err(Rejection::Shape);
    }
    let (mut x0, mut y0, mut x1, mut y1) = (u16::MAX, u16::MAX, 0u16, 0u16);
    for &(x, y) in trace.iter() {
        x0 = x0.min(x);
        y0 = y0.min(y);
        x1 = x1.max(x);
        y1 = y1.max(y);
    }
    let m = 2usize;
    let (xa, ya) = ((x0 as usize).saturating_sub(m), (y0 as usize).saturating_sub(m));
    let (xb, yb) = ((x1 as usize + m).min(f.width - 1), (y1 as usize + m).min(f.height - 1));
    // Bank level: the mean of the window's outer ring, which lies on the bank around the
    // cup; falls back to the cup level minus the contrast when the ring is cut by the frame.
    let (mut ring, mut nr) = (0.0, 0usize);
    for y in ya..=yb {
        for x in xa..=xb {
            if y == ya || y == yb || x == xa || x == xb {
                ring += f.px[y * f.width + x] as f64;
                nr += 1;
            }
        }
    }
    let cut = xa + m > x0 as usize || ya + m > y0 as usize || xb < x1 as usize + m || yb < y1 as usize + m;
    let bank = if cut || nr == 0 {
        sample_median(f, b) as f64 - sign as f64 * contrast
    } else {
        ring / nr as f64
    };
    let (mut sw, mut sx, mut sy) = (0.0, 0.0, 0.0);
    for y in ya..=yb {
        let row = &f.px[y * f.width..(y + 1) * f.width];
        for (x, &p) in row.iter().enumerate().take(xb + 1).skip(xa) {
            let w = (sign as f64 * (p as f64 - bank)).max(0.0);
            sw += w;
            sx += w * x as f64;
            sy += w * y as f64;
        }
    }
    if sw <= 0.0 {
        return Err(Rejection::Shape);
    }
    Ok(([sx / sw, sy / sw], 0.0))
}

impl Blob {
    fn x0_of_first_run(&self, bits: &BitImage) -> usize {
        // The first run starts at the left-most set pixel of the top row within the box.
        (self.x0 as usize..=self.x1 as usize)
            .find(|&x| bits.get(x, self.y0 as usize))
            .unwrap_or(self.x0 as usize)
    }
}

/// Median grey level of the cup's interior from a 4 × 4 grid of samples at least 3 px
/// inside the box (robust to a particle covering fewer than half of them).
fn sample_median(f: &FrameRef, b: &Blob) -> u8 {
    let (ya, yb) = (
        b.y0 as usize + 3,
        (b.y1 as usize).saturating_sub(3).max(b.y0 as usize + 3),
    );
    let (xa, xb) = (
        b.x0 as usize + 3,
        (b.x1 as usize).saturating_sub(3).max(b.x0 as usize + 3),
    );
    let (ya, yb) = (ya.min(f.height - 1), yb.min(f.height - 1));
    let (xa, xb) = (xa.min(f.width - 1), xb.min(f.width - 1));
    let mut v = [0u8; 16];
    for (i, s) in v.iter_mut().enumerate() {
        let y = ya + (yb - ya) * (i / 4) / 3;
        let x = xa + (xb - xa) * (i % 4) / 3;
        *s = f.px[y * f.width + x];
    }
    v.sort_unstable();
    v[8]
}

/// Robust noise scale of the frame, grey levels: the median absolute second difference
/// 2·l(x) − l(x−2) − l(x+2) along the middle row of each candidate cup, over 0.6745·√6.
/// Smooth reflectance changes contribute little to it; noise does.
fn noise_scale(f: &FrameRef, blobs: &[Blob]) -> f64 {
    let mut hist = [0u16; 256];
    let mut n = 0usize;
    for b in blobs {
        let y = (b.y0 as usize + b.y1 as usize) / 2;
        let row = &f.px[y * f.width..(y + 1) * f.width];
        let (xa, xb) = (b.x0 as usize + 3, (b.x1 as usize).saturating_sub(3));
        for x in xa..=xb {
            let d = 2 * row[x] as i32 - row[x - 2] as i32 - row[x + 2] as i32;
            hist[d.unsigned_abs().min(255) as usize] += 1;
            n += 1;
        }
    }
    if n == 0 {
        return 0.0;
    }
    let half = n.div_ceil(2);
    let mut acc = 0usize;
    for (v, &c) in hist.iter().enumerate() {
        acc += c as usize;
        if acc >= half {
            return v as f64 / (0.6745 * 6f64.sqrt());
        }
    }
    255.0 / (0.6745 * 6f64.sqrt())
}

/// Dust or a scratch inside the cup: at least three interior pixels that are either a
/// local dip or peak (second difference over ±2 px, across or along the cup, beyond 20 %
/// of the contrast and five noise widths), or further than 35 % of the contrast plus three
/// noise widths from the interior's median toward the bank (a large dark patch).
fn interior_anomaly(f: &FrameRef, b: &Blob, sign: f32, contrast: f64, noise: f64) -> bool {
    if b.height() < 7 || b.width() < 9 {
        return false;
    }
    let med = sample_median(f, b) as i32;
    let patch = (0.35 * contrast + 3.0 * noise) as i32;
    let dip = (0.2 * contrast).max(5.0 * noise * 6f64.sqrt()) as i32;
    let s = sign as i32;
    // Second differences over ±2 px keep their support 3 px inside the edges, where the
    // blurred edge no longer curves the profile (vertical ones only on the middle rows);
    // the ends of each row, 3 to 5 px from the short sides, use ±1 px.
    let (ya, yb) = (b.y0 as usize + 1, b.y1 as usize - 1);
    let (xa, xb) = (b.x0 as usize + 5, b.x1 as usize - 5);
    let mid = (b.y0 as usize + b.y1 as usize) / 2;
    let w = f.width;
    let n = xb + 1 - xa;
    let mut bad = 0u32;
    for y in ya..=yb {
        let row = |yy: usize| &f.px[yy * w + xa - 2..yy * w + xb + 3];
        let r = row(y);
        let vertical = y + 1 >= mid && y <= mid + 1 && y >= b.y0 as usize + 5 && y + 5 <= b.y1 as usize;
        let (up, down) = if vertical { (row(y - 2), row(y + 2)) } else { (r, r) };
        // The rows next to the long sides are dimmed by their blur: no level test there.
        let patch_here = if y > ya && y < yb { patch } else { i32::MAX };
        // Branch-free over equal-length slices, in i16, so that it vectorises.
        let (dip16, patch16) = (dip.min(i16::MAX as i32) as i16, patch_here.min(i16::MAX as i32) as i16);
        let (s16, med16) = (s as i16, med as i16);
        let row_bad: u16 = r[..n]
            .iter()
            .zip(&r[2..n + 2])
            .zip(&r[4..n + 4])
            .zip(&up[2..n + 2])
            .zip(&down[2..n + 2])
            .map(|((((&a, &p), &e), &u), &dn)| {
                let p = p as i16;
                let dh = 2 * p - a as i16 - e as i16;
                let dv = 2 * p - u as i16 - dn as i16;
                ((dh.abs() > dip16) | (dv.abs() > dip16) | (s16 * (med16 - p) > patch16)) as u16
            })
            .sum();
        bad += row_bad as u32;
        if y == ya || y == yb {
            continue; // the ends of these rows are in the rounded corners
        }
        let full = &f.px[y * w..(y + 1) * w];
        for x in (b.x0 as usize + 3..xa).chain(xb + 1..=b.x1 as usize - 3) {
            let p = full[x] as i32;
            let d1 = 2 * p - full[x - 1] as i32 - full[x + 1] as i32;
            bad += ((d1.abs() > dip) | (s * (med - p) > patch_here)) as u32;
        }
    }
    bad >= 3
}

/// What the edge measurement of one frame shares.
struct EdgeContext<'a> {
    /// +1 for bright cups, −1 for dark ones.
    sign: i32,
    contrast: f64,
    /// Robust noise scale, grey levels.
    noise: f64,
    /// Log-gradient curvature of vertical and horizontal profiles.
    kappa: [f32; 2],
    cfg: &'a DetectorConfig,
    ln: &'a LnTable,
}

/// Gradient peaks along the four sides of a blob (away from the rounded corners): columns
/// for the top and bottom, rows for the left and right.
fn collect_edges(f: &FrameRef, b: &Blob, e: &EdgeContext, out: &mut Vec<EdgeObs>, kappa: &mut [Vec<f32>; 2]) {
    let EdgeContext {
        sign,
        contrast,
        cfg,
        ln,
        ..
    } = *e;
    let c = b.box_centre();
    let min_g = (0.25 * contrast) as i32;
    let (x0, x1, y0, y1) = (b.x0 as i32, b.x1 as i32, b.y0 as i32, b.y1 as i32);
    let (mx, my) = (3, 1);
    let max_drift = 2.0f32;
    // Differences two samples from the peak reach 3 px out: only where the gap to the
    // neighbouring cup leaves 3 px on each side.
    let reach = [
        if cfg.pitch_y_px - cfg.cup_h_px >= 6.0 { 2 } else { 1 },
        if cfg.pitch_x_px - cfg.cup_w_px >= 6.0 { 2 } else { 1 },
    ];
    let sides = [
        (TOP, y0 as f32 - 0.5, sign, true),
        (BOTTOM, y1 as f32 + 0.5, -sign, true),
        (LEFT, x0 as f32 - 0.5, sign, false),
        (RIGHT, x1 as f32 + 0.5, -sign, false),
    ];
    let mut batch = [None; SIDE_CHUNK];
    for (side, start, s, vertical) in sides {
        // Every profile searches ±2 px around the box edge (enough for the drift of a side
        // rotated by a few degrees), so profiles do not depend on each other.
        let near = start;
        let (from, to) = if vertical {
            (x0 + mx, x1 - mx)
        } else {
            (y0 + my, y1 - my)
        };
        let (along0, across0) = if vertical { (c[0], c[1]) } else { (c[1], c[0]) };
        let r = reach[usize::from(!vertical)] as usize;
        let mut push = |t: i32, mut p: PeakSample, out: &mut Vec<EdgeObs>| {
            if (p.k - start).abs() > max_drift {
                return;
            }
            // Every fourth profile is plenty for the frame's median curvature.
            if t % 4 == 0 && p.curvature.is_finite() {
                kappa[usize::from(!vertical)].push(p.curvature);
            }
            p.k -= across0 as f32;
            out.push(EdgeObs {
                side: side as u8,
                along: (t as f64 - along0) as f32,
                peak: p,
            });
        };
        if vertical && r == 1 && from >= 0 && to >= from {
            // Whole row segments at a time.
            let mut t0 = from;
            while t0 <= to {
                let n = ((to - t0 + 1) as usize).min(SIDE_CHUNK);
                let c0 = (near + 0.5).max(0.0) as isize;
                long_side_peaks(f.px, f.width, f.height, t0 as usize, n, c0, s, min_g, ln, &mut batch);
                for (i, p) in batch[..n].iter().enumerate() {
                    if let Some(p) = *p {
                        push(t0 + i as i32, p, out);
                    }
                }
                t0 += n as i32;
            }
            continue;
        }
        for t in from..=to {
            let profile = if vertical {
                f.column(t as usize)
            } else {
                f.row(t as usize)
            };
            if let Some(p) = profile.peak_sample(near, s, min_g, r, ln) {
                push(t, p, out);
            }
        }
    }
}

/// Ours: sub-pixel edge points along the whole length of each side, a robust rectangle fit
/// with one slope, the centre where the mid-lines cross.
fn edgefit_centre(
    b: &Blob,
    obs: &[EdgeObs],
    e: &EdgeContext,
    pts: &mut SidePoints,
    scratch: &mut FitScratch,
) -> Result<([f64; 2], RectFit), Rejection> {
    let (kappa, width, noise, cfg) = (e.kappa, e.cfg.peak_width, e.noise, e.cfg);
    pts.clear();
    let mut step = [0f32; 4];
    for o in obs {
        let side = o.side as usize;
        let k = kappa[usize::from(side >= LEFT)];
        let own = o.peak.curvature;
        let k = if width == PeakWidth::PerProfile && own < -1e-3 {
            own
        } else {
            k
        };
        if let Some(e) = o.peak.position(k) {
            pts.sides[side].push([o.along, e]);
            step[side] += o.peak.lb;
        }
    }
    // Opposite sides of a cup see the same step (shading and reflectance change little
    // across one cup); a side whose step is much fainter has something lying along it.
    for s in 0..4 {
        step[s] /= pts.sides[s].len().max(1) as f32;
    }
    if (step[TOP] - step[BOTTOM]).abs() > MAX_SIDE_STEP_LN || (step[LEFT] - step[RIGHT]).abs() > MAX_SIDE_STEP_LN {
        return Err(Rejection::EdgeContrast);
    }
    // A scratch or a particle crossing a side dims the step over a few profiles: two or
    // more profiles fainter than the side's mean by 26 % (ln 0.3) and four noise widths.
    let sigma_g = (noise * std::f64::consts::SQRT_2) as f32;
    let mut dips = [0u32; 4];
    for o in obs {
        let s = o.side as usize;
        let tol = (4.0 * sigma_g / o.peak.g).max(0.3);
        if o.peak.lb < step[s] - tol {
            dips[s] += 1;
        }
    }
    if dips.iter().any(|&n| n >= 2) {
        return Err(Rejection::EdgeContrast);
    }
    let c = b.box_centre();
    let (mx, my) = (3i32, 1i32);
    // Every side must be seen along most of its length.
    let long = ((b.width() as i32 - 2 * mx).max(1)) as usize;
    let short = ((b.height() as i32 - 2 * my).max(1)) as usize;
    let need = [
        long * 3 / 5,
        long * 3 / 5,
        (short * 3 / 5).max(2),
        (short * 3 / 5).max(2),
    ];
    for s in 0..4 {
        if pts.sides[s].len() < need[s] {
            return Err(Rejection::FewEdgePoints);
        }
    }
    let rect = fit_rect(pts, [need[0].max(2), need[1].max(2), 2, 2], 0.5, scratch).ok_or(Rejection::FewEdgePoints)?;
    // Outliers mean a bite, dust or a scratch on that side.
    for s in 0..4 {
        let n = pts.sides[s].len() as u32;
        if rect.outliers[s] >= 2 && rect.outliers[s] * 12 > n {
            return Err(Rejection::EdgeOutliers);
        }
    }
    let size = rect.size();
    if (size[0] - cfg.cup_w_px).abs() > (0.08 * cfg.cup_w_px).max(2.0)
        || (size[1] - cfg.cup_h_px).abs() > (0.12 * cfg.cup_h_px).max(1.2)
    {
        return Err(Rejection::Size);
    }
    let lc = rect.centre();
    Ok(([c[0] + lc[0], c[1] + lc[1]], rect))
}
