//! The per-frame detector: threshold, morphology, components, a centre method per cup,
//! defect rejection and grid completion. It owns every buffer it uses, so `detect` does not
//! allocate once the detector has seen a frame of the largest size.

use crate::binary::{close3, open3, BitImage};
use crate::centres::{cog_centre, ruler_centre, MAX_TRACE};
use crate::components::{Blob, Labeler};
use crate::defects::{interior_anomaly, noise_scale};
use crate::edgefit::{
    collect_edges, edgefit_centre, measure_short_rows, rotation_trim, side_trims, CupSpans, EdgeContext, EdgeSlots,
};
use crate::edges::LnTable;
use crate::frame::FrameRef;
use crate::grid::{complete, GridInput, GridLayout, GridSpec};
use crate::otsu::{otsu, OtsuSplit};
use crate::rectfit::{FitScratch, SidePoints, BOTTOM, LEFT, RIGHT, TOP};
pub use crate::types::{
    Algorithm, CupResult, CupStatus, DetectError, Detection, DetectorConfig, PeakWidth, Polarity, Rejection,
    Segmentation,
};

/// Caps that bound the work on any input: at least these, more for frames larger than the
/// ROI (see [`Caps`]).
const MAX_RUNS: usize = 8192;
const MAX_BLOBS: usize = 256;
const MAX_CUPS: usize = 64;
/// The fine Gaussian of [`Segmentation::Dog`], px; the coarse one is half a cup high.
const DOG_SIGMA_FINE_PX: f64 = 1.0;
/// Its threshold, as a fraction of the contrast: D on a cup's interior is ≈ 15 % of it
/// with the coarse σ at half a cup's height; bare bank is noise about zero.
const DOG_THRESHOLD: f64 = 0.05;
/// Largest number of threshold tiles across and down.
const MAX_TILES: usize = 32;

/// Threshold tiles across and down for a frame: about one pitch each, at most
/// [`MAX_TILES`]. (Monotone in the frame's size, so a detector's buffers, sized for its
/// largest frame, hold any smaller frame's tiles.)
#[inline]
fn tile_counts(cfg: &DetectorConfig, width: usize, height: usize) -> (usize, usize) {
    (
        ((width as f64 / cfg.pitch_x_px).round() as usize).clamp(1, MAX_TILES),
        ((height as f64 / cfg.pitch_y_px).round() as usize).clamp(1, MAX_TILES),
    )
}

/// The work caps of a detector, from its largest frame: room for every cup position of a
/// full frame (with a pitch to spare around it), four blobs per cup, and a run per cup row
/// and frame row four times over.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct Caps {
    cups: usize,
    blobs: usize,
    runs: usize,
}

impl Caps {
    fn for_frame(cfg: &DetectorConfig, w: usize, h: usize) -> Self {
        let across = (w as f64 / cfg.pitch_x_px.max(1.0)).ceil() as usize + 2;
        let down = (h as f64 / cfg.pitch_y_px.max(1.0)).ceil() as usize + 2;
        let cups = (across * down).max(MAX_CUPS);
        Self {
            cups,
            blobs: (4 * cups).max(MAX_BLOBS),
            runs: (4 * across * h).max(MAX_RUNS),
        }
    }
}

/// A detector for frames up to `config.max_width × config.max_height`.
#[derive(Debug, Clone)]
pub struct Detector {
    pub config: DetectorConfig,
    caps: Caps,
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
    /// Class spreads of the tiles with a split.
    spread: Vec<f32>,
    grid_in: Vec<GridInput>,
    grid_out: GridLayout,
    candidates: Vec<CupResult>,
    candidate_blob: Vec<usize>,
    slots: EdgeSlots,
    spans: Vec<CupSpans>,
    /// Log-gradient curvatures of vertical (top, bottom) and horizontal (left, right) profiles.
    kappa: [Vec<f32>; 2],
    ln: LnTable,
    blob_scratch: Vec<Blob>,
    /// The second differences of [`noise_scale`].
    noise_scratch: Vec<u8>,
    spare_cups: Vec<CupResult>,
    /// The thresholded frame's outermost rows and columns, before morphology.
    border: FrameBorder,
    last_polarity: Polarity,
    detection: Detection,
    /// The band-pass of [`Segmentation::Dog`].
    dog: Option<crate::dog::Dog>,
}

/// The outermost rows and columns of a thresholded frame (before morphology, which takes
/// the border row or column off a blob that reaches it), as bits: `top` and `bottom` a row
/// each (bit x of word x/64), `left` and `right` a column each (bit y of word y/64).
#[derive(Debug, Clone)]
struct FrameBorder {
    top: Vec<u64>,
    bottom: Vec<u64>,
    left: Vec<u64>,
    right: Vec<u64>,
}

impl FrameBorder {
    /// Takes the border of `img`.
    fn take(&mut self, img: &BitImage) {
        let (w, h) = (img.width, img.height);
        self.top.clear();
        self.top.extend_from_slice(img.row(0));
        self.bottom.clear();
        self.bottom.extend_from_slice(img.row(h - 1));
        for side in [&mut self.left, &mut self.right] {
            side.clear();
            side.resize(h.div_ceil(64), 0);
        }
        let (last_word, last_bit) = ((w - 1) / 64, (w - 1) % 64);
        for y in 0..h {
            let row = img.row(y);
            self.left[y / 64] |= (row[0] & 1) << (y % 64);
            self.right[y / 64] |= ((row[last_word] >> last_bit) & 1) << (y % 64);
        }
    }
}

/// Whether any of bits `lo ..= hi` of `words` is set.
fn any_bit(words: &[u64], lo: usize, hi: usize) -> bool {
    (lo / 64..=hi / 64).any(|k| {
        let from = if k == lo / 64 { lo % 64 } else { 0 };
        let to = if k == hi / 64 { hi % 64 } else { 63 };
        let mask = (u64::MAX >> (63 - to)) & (u64::MAX << from);
        words[k] & mask != 0
    })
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
    /// Sizes are clamped to what the detector represents: frames up to 65535 px a side
    /// (coordinates are u16) and grid windows up to 8 × 8.
    pub fn new(mut config: DetectorConfig) -> Self {
        config.max_width = config.max_width.clamp(1, u16::MAX as usize);
        config.max_height = config.max_height.clamp(1, u16::MAX as usize);
        config.grid_cols = config.grid_cols.clamp(1, 8);
        config.grid_rows = config.grid_rows.clamp(1, 8);
        let (w, h) = (config.max_width.max(1), config.max_height.max(1));
        let side = (config.cup_w_px.max(config.cup_h_px) * 1.5) as usize + 8;
        // The kernels' level is found here, once (reading `VISION_SIMD` allocates), not in
        // the first frame.
        let _ = crate::edges::simd();
        let caps = Caps::for_frame(&config, w, h);
        let max_cups = caps.cups;
        let tiles = {
            let (ntx, nty) = tile_counts(&config, w, h);
            ntx * nty
        };
        Self {
            config,
            caps,
            bits: BitImage::with_capacity(w, h),
            tmp_a: BitImage::with_capacity(w, h),
            tmp_b: BitImage::with_capacity(w, h),
            labeler: Labeler::new(caps.runs, caps.blobs),
            points: SidePoints::with_capacity(side),
            fit_scratch: FitScratch::with_capacity(4 * side),
            trace: Vec::with_capacity(MAX_TRACE),
            hist: vec![[0; 64]; tiles],
            col_threshold: vec![0; w * MAX_TILES],
            row_tile: vec![0; h],
            tile_split: vec![None; tiles],
            spread: Vec::with_capacity(tiles),
            grid_in: Vec::with_capacity(max_cups),
            grid_out: GridLayout {
                cell_of: Vec::with_capacity(max_cups),
                filled: Vec::with_capacity(max_cups),
                ..Default::default()
            },
            candidates: Vec::with_capacity(max_cups),
            candidate_blob: Vec::with_capacity(max_cups),
            slots: EdgeSlots::with_capacity(max_cups * 4 * side),
            spans: Vec::with_capacity(max_cups),
            kappa: [
                Vec::with_capacity(max_cups * 2 * side),
                Vec::with_capacity(max_cups * 2 * side),
            ],
            ln: LnTable::default(),
            blob_scratch: Vec::with_capacity(max_cups),
            noise_scratch: vec![0; max_cups * w],
            spare_cups: Vec::with_capacity(max_cups * 2),
            border: FrameBorder {
                top: Vec::with_capacity(w.div_ceil(64)),
                bottom: Vec::with_capacity(w.div_ceil(64)),
                left: Vec::with_capacity(h.div_ceil(64)),
                right: Vec::with_capacity(h.div_ceil(64)),
            },
            last_polarity: Polarity::Bright,
            dog: (config.segmentation == Segmentation::Dog)
                .then(|| crate::dog::Dog::new(DOG_SIGMA_FINE_PX, 0.5 * config.cup_h_px, w, h)),
            detection: Detection {
                cups: Vec::with_capacity(max_cups * 2),
                ..Default::default()
            },
        }
    }

    pub fn set_algorithm(&mut self, algorithm: Algorithm) {
        self.config.algorithm = algorithm;
    }

    /// Detects the cups of one 8-bit frame, row-major with stride = width.
    pub fn detect(&mut self, pixels: &[u8], width: usize, height: usize) -> Result<&Detection, DetectError> {
        self.check_frame(pixels, width, height)?;
        self.detect_checked(pixels, width, height)
    }

    /// Whether [`Detector::detect`] takes a frame of this size and length.
    pub fn check_frame(&self, pixels: &[u8], width: usize, height: usize) -> Result<(), DetectError> {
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
        Ok(())
    }

    #[inline(always)]
    fn detect_checked(&mut self, pixels: &[u8], width: usize, height: usize) -> Result<&Detection, DetectError> {
        let det = &mut self.detection;
        det.cups.clear();
        det.angle_rad = 0.0;
        det.angle_measured = false;
        det.polarity = None;
        det.contrast = 0.0;
        det.overflow = false;
        det.edge_width_px = None;
        let levels = match self.config.segmentation {
            Segmentation::Tiles => self.tile_thresholds(pixels, width, height),
            Segmentation::Dog => frame_levels(pixels, width, height),
        };
        let Some(levels) = levels else {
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
                    self.detection.edge_width_px,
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
                        self.detection.edge_width_px,
                    ) = kept_meta;
                    self.detection.polarity = Some(first);
                }
            }
        }
        self.detection.contrast = contrast;
        Ok(&self.detection)
    }

    /// Otsu per tile; fills `col_threshold` (per tile row, per column) and `row_tile`.
    ///
    /// For edgefit, whose sub-pixel positions come from the grey values, the threshold only
    /// has to separate cups from bank, in blobs whose boxes do not depend on its jitter:
    /// it is taken midway between the two classes' means (one Ridler–Calvard step from
    /// Otsu's split), not at Otsu's split itself. Means are averages, steady from a few
    /// dozen samples, where the best split of a sparse histogram wanders over the flat top
    /// of the criterion (and with it the blob boxes: a cup's box that grows by a pixel
    /// takes edge pixels into its interior check, one that joins the cup below fails the
    /// size test). So edgefit's histograms take a sixteenth of the pixels, in bins of 8
    /// grey levels; the methods that judge the binary shape keep Otsu's split from a
    /// quarter of the pixels in bins of 4 levels (their box edges follow the threshold:
    /// bbox's 3σ reproducibility 0.25 → 0.33 px with the coarser histogram).
    fn tile_thresholds(&mut self, pixels: &[u8], width: usize, height: usize) -> Option<Levels> {
        const BINS: usize = 64;
        // (Edgefit's sampling and threshold.)
        let sparse = self.config.algorithm == Algorithm::EdgeFit;
        let shift: u32 = if sparse { 3 } else { 2 };
        let to_level = |bin: f64| bin * (1 << shift) as f64 + ((1 << shift) as f64 - 1.0) / 2.0;
        let (ntx, nty) = tile_counts(&self.config, width, height);
        let tiles = ntx * nty;
        for h in &mut self.hist[..tiles] {
            *h = [0; BINS];
        }
        // (Bounds for the tiles there are only: a division each.)
        let mut col_bounds = [width; MAX_TILES + 1];
        for (t, b) in col_bounds.iter_mut().enumerate().take(ntx + 1) {
            *b = (t * width).div_ceil(ntx).min(width);
        }
        // Row y is in tile row ⌊y·nty/height⌋: the rows from ⌈ty·height/nty⌉ on, one
        // division per tile row rather than per row.
        for ty in 0..nty {
            let (y0, y1) = (
                (ty * height).div_ceil(nty),
                ((ty + 1) * height).div_ceil(nty).min(height),
            );
            self.row_tile[y0..y1].fill(ty as u8);
        }
        // Rows of a tile row form a contiguous band (the tile index is monotone in y).
        // (Every fourth row only where each band has four rows or more, so that each has
        // a sampled row.)
        let step = match (height, sparse) {
            (1, _) => 1,
            (_, true) if height / nty >= 4 => 4,
            _ => 2,
        };
        // Three more histograms for each tile's counts (see below).
        let mut more = [[0u32; BINS]; 3];
        let mut band_start = 0usize;
        for ty in 0..nty {
            let mut band_end = band_start;
            while band_end < height && self.row_tile[band_end] as usize == ty {
                band_end += 1;
            }
            // Sampled rows (y a multiple of the step) of the band.
            let first = band_start.next_multiple_of(step);
            for tx in 0..ntx {
                let (c0, c1) = (col_bounds[tx], col_bounds[tx + 1]);
                // Every other row, every pixel of it; for edgefit every fourth row and
                // every fourth pixel (see above). The methods that judge the binary shape
                // keep every pixel of their rows: with half of them, the threshold's jitter
                // from frame to frame moves their box edges more often (bbox's 3σ
                // reproducibility 0.25 → 0.33 px) and lets a dust-cut cup pass as a whole
                // one. Four interleaved counts, because runs of equal bins (a flat cup)
                // would otherwise wait on each other's store.
                let hist = &mut self.hist[ty * ntx + tx];
                for y in (first..band_end).step_by(step) {
                    let seg = &pixels[y * width + c0..y * width + c1];
                    if sparse {
                        count_bins::<4, 3>(seg, hist, &mut more);
                    } else {
                        count_bins::<1, 2>(seg, hist, &mut more);
                    }
                }
                // (Cleared here for the next tile, rather than made anew for each.)
                for (i, h) in hist.iter_mut().enumerate() {
                    *h += more[0][i] + more[1][i] + more[2][i];
                    (more[0][i], more[1][i], more[2][i]) = (0, 0, 0);
                }
            }
            band_start = band_end;
        }
        for t in 0..tiles {
            self.tile_split[t] = otsu(&self.hist[t]).filter(|s| s.separability > 0.5);
        }
        // A tile without two populations (all bank, all cup, a defect) takes the frame's
        // split; so does one whose populations are much closer than the frame's
        // best-separated tile's. (Against the median tile instead, a frame with one
        // column of cups beside bare bank, where a stop beyond the array's first column
        // parks the stage, had six tiles of bank noise set the measure: each kept its own
        // split of the noise, whose blobs joined the cups at the tile's edge into one
        // blob cut by the frame, and the frame gave no cup.)
        let spread = &mut self.spread;
        spread.clear();
        spread.extend(
            self.tile_split[..tiles]
                .iter()
                .flatten()
                .map(|s| (s.mean_high - s.mean_low) as f32),
        );
        let n_valid = spread.len();
        let best = spread.iter().copied().fold(0.0f32, f32::max) as f64;
        let mut any_invalid = n_valid < tiles;
        for s in &mut self.tile_split[..tiles] {
            if s.is_some_and(|s| s.mean_high - s.mean_low <= 0.4 * best) {
                *s = None;
                any_invalid = true;
            }
        }
        let global = if any_invalid {
            let mut sum = [0u32; BINS];
            for h in &self.hist[..tiles] {
                for (g, &c) in sum.iter_mut().zip(h.iter()) {
                    *g += c;
                }
            }
            Some(otsu(&sum)?)
        } else {
            None
        };
        let level = |bin: u8| ((bin as u32) << shift | ((1 << shift) - 1)) as u8;
        for ty in 0..nty {
            for tx in 0..ntx {
                let split = self.tile_split[ty * ntx + tx].or(global);
                let Some(split) = split else { continue };
                let t = if sparse {
                    // A pixel above the midpoint of the class means is nearer the upper class.
                    (0.5 * (to_level(split.mean_low) + to_level(split.mean_high)))
                        .floor()
                        .clamp(0.0, 254.0) as u8
                } else {
                    level(split.threshold)
                };
                self.col_threshold[ty * width + col_bounds[tx]..ty * width + col_bounds[tx + 1]].fill(t);
            }
        }
        let (mut low, mut high, mut sep, mut n) = (0.0, 0.0, 0.0, 0.0);
        for s in self.tile_split[..tiles].iter().flatten() {
            low += s.mean_low;
            high += s.mean_high;
            sep += s.separability;
            n += 1.0;
        }
        let (low, high, separability) = match global {
            Some(g) if n == 0.0 => (g.mean_low, g.mean_high, g.separability),
            _ => (low / n, high / n, sep / n),
        };
        Some(Levels {
            low: to_level(low),
            high: to_level(high),
            separability,
        })
    }

    /// One attempt with a fixed polarity; returns the number of measured cups.
    fn run_polarity(&mut self, pixels: &[u8], width: usize, height: usize, polarity: Polarity, contrast: f64) -> usize {
        let bright = polarity != Polarity::Dark;
        match self.dog.as_mut() {
            Some(dog) => {
                let sign = if bright { 1.0 } else { -1.0 };
                dog.threshold(
                    pixels,
                    width,
                    height,
                    sign,
                    (DOG_THRESHOLD * contrast) as f32,
                    &mut self.bits,
                );
            }
            None => crate::binary::threshold_by_column(
                pixels,
                width,
                height,
                &self.col_threshold,
                &self.row_tile,
                bright,
                &mut self.bits,
            ),
        }
        self.border.take(&self.bits);
        open3(&mut self.bits, &mut self.tmp_a, &mut self.tmp_b);
        // Pin-holes matter to the methods that judge the binary shape; edgefit judges the
        // outline from the grey values and only needs the blobs.
        if self.config.algorithm != Algorithm::EdgeFit {
            close3(&mut self.bits, &mut self.tmp_a, &mut self.tmp_b);
        }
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
        self.slots.clear();
        self.spans.clear();
        self.kappa[0].clear();
        self.kappa[1].clear();
        let nominal_area = cfg.cup_w_px * cfg.cup_h_px;
        // The bounding box of a cup turned by the hint.
        let (sa, ca) = if cfg.angle_hint_rad == 0.0 {
            (0.0, 1.0)
        } else {
            cfg.angle_hint_rad.sin_cos()
        };
        let (box_w, box_h) = (
            cfg.cup_w_px * ca.abs() + cfg.cup_h_px * sa.abs(),
            cfg.cup_w_px * sa.abs() + cfg.cup_h_px * ca.abs(),
        );
        let trim = rotation_trim(&cfg).0 as usize;
        // What the edge measurement of pass 1 shares (the noise and curvatures come later).
        let edges = EdgeContext {
            sign,
            contrast,
            noise: 0.0,
            kappa: [0.0; 2],
            cfg: &cfg,
            ln: &self.ln,
            trims: side_trims(&cfg),
        };
        for bi in 0..self.labeler.blobs.len() {
            let blob = self.labeler.blobs[bi];
            if (blob.area as f64) < 0.3 * nominal_area {
                continue; // specks: noise, dust on the bank
            }
            if self.candidates.len() >= self.caps.cups {
                self.detection.overflow = true;
                break;
            }
            let (bw, bh) = (blob.width() as f64, blob.height() as f64);
            let size_ok = (bw - box_w).abs() <= (0.12 * cfg.cup_w_px).max(3.0)
                && (bh - box_h).abs() <= (0.2 * cfg.cup_h_px).max(2.0);
            let border = touches_frame_edge(&blob, width, height, &self.border);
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
            let mut spans = CupSpans::default();
            if rejection.is_none() && cfg.algorithm == Algorithm::EdgeFit {
                spans = collect_edges(&frame, &blob, &edges, &mut self.slots, &mut self.kappa);
            }
            self.spans.push(spans);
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
                angle_rad: 0.0,
            });
            self.candidate_blob.push(bi);
        }
        if cfg.algorithm == Algorithm::EdgeFit {
            measure_short_rows(&frame, &edges, &mut self.slots, &mut self.kappa[1]);
        }
        let kappa = [
            histogram_median(&self.kappa[0], -1.0),
            histogram_median(&self.kappa[1], -1.0),
        ];
        self.detection.edge_width_px =
            (cfg.algorithm == Algorithm::EdgeFit && !self.kappa[0].is_empty() && !self.kappa[1].is_empty())
                .then(|| kappa.map(|k| (-1.0 / k.min(-1e-3)).sqrt()));
        // The noise scale feeds the defect checks, which the bounding-box method skips.
        let noise = if cfg.algorithm == Algorithm::BBox {
            0.0
        } else {
            self.blob_scratch.clear();
            self.blob_scratch.extend(
                self.candidates
                    .iter()
                    .zip(&self.candidate_blob)
                    .filter(|(c, _)| c.rejection.is_none())
                    .map(|(_, &bi)| self.labeler.blobs[bi]),
            );
            noise_scale(&frame, &self.blob_scratch, &mut self.noise_scratch)
        };
        // Pass 2: a centre per candidate.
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
                    let ctx = EdgeContext {
                        sign,
                        contrast,
                        noise,
                        kappa,
                        cfg: &cfg,
                        ln: &self.ln,
                        trims: edges.trims,
                    };
                    edgefit_centre(
                        &blob,
                        &self.slots,
                        &self.spans[ci],
                        &ctx,
                        &mut self.points,
                        &mut self.fit_scratch,
                    )
                    .map(|(c, fit)| {
                        let size = fit.size();
                        let n = fit.inliers.map(|k| k.max(1) as f64);
                        let cand = &mut self.candidates[ci];
                        cand.angle_rad = fit.slope.atan() as f32;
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
                    if cfg.algorithm != Algorithm::BBox
                        && interior_anomaly(&frame, &blob, sign as f32, contrast, noise, trim)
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
        // The grid angle from the cups still measured after every check (edgefit).
        let mean_angle = |cups: &[CupResult]| -> Option<f64> {
            let (mut sum, mut n) = (0.0, 0usize);
            for c in cups.iter().filter(|c| c.status == CupStatus::Measured) {
                sum += c.angle_rad as f64;
                n += 1;
            }
            (cfg.algorithm == Algorithm::EdgeFit && n > 0).then(|| sum / n as f64)
        };
        let angle_guess = mean_angle(&self.candidates).unwrap_or(0.0);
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
                angle_rad: 0.0,
            });
        }
        if let Some(a) = mean_angle(&det.cups) {
            det.angle_rad = a;
            det.angle_measured = true;
        } else if self.grid_out.fitted {
            let a = self.grid_out.along_row;
            det.angle_rad = a[1].atan2(a[0]);
            det.angle_measured = true;
        }
        n_measured
    }
}

/// The class levels from Otsu's split of the whole frame (every other pixel of every
/// other row, bins of 4 levels): for [`Segmentation::Dog`], where tiles of bare bank have
/// no two classes.
fn frame_levels(pixels: &[u8], width: usize, height: usize) -> Option<Levels> {
    let mut hist = [0u32; 64];
    let step_y = if height > 1 { 2 } else { 1 };
    for y in (0..height).step_by(step_y) {
        for &p in pixels[y * width..(y + 1) * width].iter().step_by(2) {
            hist[(p >> 2) as usize] += 1;
        }
    }
    let s = otsu(&hist)?;
    let to_level = |bin: f64| bin * 4.0 + 1.5;
    Some(Levels {
        low: to_level(s.mean_low),
        high: to_level(s.mean_high),
        separability: s.separability,
    })
}

/// Adds every `STRIDE`-th pixel of `seg`, in bins of 2^`SHIFT` grey levels (`SHIFT` ≥ 2),
/// to a histogram, counted round-robin into `hist` and the three `more` (summed by the
/// caller): runs of equal bins (a flat cup) would otherwise wait on each other's store.
#[inline(always)]
fn count_bins<const STRIDE: usize, const SHIFT: u32>(seg: &[u8], hist: &mut [u32; 64], more: &mut [[u32; 64]; 3]) {
    let mut it = seg.chunks_exact(4 * STRIDE);
    for c in &mut it {
        hist[(c[0] >> SHIFT) as usize] += 1;
        more[0][(c[STRIDE] >> SHIFT) as usize] += 1;
        more[1][(c[2 * STRIDE] >> SHIFT) as usize] += 1;
        more[2][(c[3 * STRIDE] >> SHIFT) as usize] += 1;
    }
    for &p in it.remainder().iter().step_by(STRIDE) {
        hist[(p >> SHIFT) as usize] += 1;
    }
}

/// Whether a blob is cut by the frame: a pixel of the frame's outermost rows or columns,
/// next to the blob, is foreground in the thresholded image. Judged before morphology,
/// because erosion takes the border row or column off a blob that reaches it.
fn touches_frame_edge(b: &Blob, width: usize, height: usize, border: &FrameBorder) -> bool {
    let (x0, x1) = ((b.x0 as usize).saturating_sub(1), (b.x1 as usize + 1).min(width - 1));
    let (y0, y1) = ((b.y0 as usize).saturating_sub(1), (b.y1 as usize + 1).min(height - 1));
    (y0 == 0 && any_bit(&border.top, x0, x1))
        || (y1 + 1 == height && any_bit(&border.bottom, x0, x1))
        || (x0 == 0 && any_bit(&border.left, y0, y1))
        || (x1 + 1 == width && any_bit(&border.right, y0, y1))
}

/// Median of curvatures in [−4, 0) in bins of 1/128 (the bin where the count of values in
/// it and the bins below reaches half), or `default` when there are none.
///
/// Found by bisection over counts rather than from a histogram: a frame's curvatures
/// cluster in a few bins, and incrementing the same counter over and over chains every
/// sample on the last one's store. Each count is one branch-free pass that vectorises.
#[inline(always)]
fn histogram_median(v: &[f32], default: f32) -> f32 {
    #[cfg(target_arch = "x86_64")]
    {
        if crate::edges::wide_lanes() {
            // SAFETY: AVX2 is present (checked just now).
            return unsafe { median_bin_avx2(v, default) };
        }
    }
    median_bin(v, default, |bound| {
        v.iter().filter(|&&k| (k < 0.0) & (k > bound)).count()
    })
}

/// [`histogram_median`]'s bisection, with `count(bound)` the number of values in
/// (bound, 0).
#[inline(always)]
fn median_bin(v: &[f32], default: f32, count: impl Fn(f32) -> usize) -> f32 {
    const PER_UNIT: f32 = 128.0;
    // Bin b holds the k with ⌊−k·128⌋ = b; so bins 0 ..= b hold −(b + 1)/128 < k < 0 (the
    // bound is exact in f32, and −k·128 only scales the exponent). Bin 511 ends at −4.
    let in_bins_to = |b: u32| count(-((b + 1) as f32) / PER_UNIT);
    let n = in_bins_to(511);
    if v.is_empty() || n == 0 {
        return default; // (the methods other than edgefit have no curvatures)
    }
    let half = n.div_ceil(2);
    // The smallest bin whose count reaches half (bin 511's, n, does).
    let (mut lo, mut hi) = (0u32, 511u32);
    while lo < hi {
        let mid = (lo + hi) / 2;
        if in_bins_to(mid) >= half {
            hi = mid;
        } else {
            lo = mid + 1;
        }
    }
    -((lo as f32 + 0.5) / PER_UNIT)
}

/// [`histogram_median`] with its counts eight values at a time (the last group by a masked
/// load, whose other lanes read as +0: in no interval).
///
/// # Safety
/// AVX2 must be present.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,bmi1,bmi2,lzcnt,popcnt")]
unsafe fn median_bin_avx2(v: &[f32], default: f32) -> f32 {
    use std::arch::x86_64::*;
    let chunks = v.chunks_exact(8);
    let rest = chunks.remainder();
    let lane = _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7);
    let rest_mask = _mm256_cmpgt_epi32(_mm256_set1_epi32(rest.len() as i32), lane);
    let zero = _mm256_setzero_ps();
    median_bin(v, default, |bound| {
        let lo = _mm256_set1_ps(bound);
        // Lanes inside (bound, 0) are all ones: −1 per value, in i32 lanes.
        let inside = |x: __m256| {
            _mm256_castps_si256(_mm256_and_ps(
                _mm256_cmp_ps::<_CMP_LT_OQ>(x, zero),
                _mm256_cmp_ps::<_CMP_GT_OQ>(x, lo),
            ))
        };
        let mut acc = _mm256_setzero_si256();
        for c in chunks.clone() {
            // SAFETY: eight f32 from a chunk of eight.
            acc = _mm256_add_epi32(acc, inside(unsafe { _mm256_loadu_ps(c.as_ptr()) }));
        }
        if !rest.is_empty() {
            // SAFETY: the mask loads lanes 0 .. rest.len() only, all inside `rest`.
            acc = _mm256_add_epi32(acc, inside(unsafe { _mm256_maskload_ps(rest.as_ptr(), rest_mask) }));
        }
        let mut lanes = [0i32; 8];
        // SAFETY: eight i32 into an array of eight.
        unsafe { _mm256_storeu_si256(lanes.as_mut_ptr() as *mut __m256i, acc) };
        // (A lane counts at most ⌈len/8⌉ values: no overflow below 2³¹·8 values.)
        lanes.iter().map(|&c| c.unsigned_abs() as usize).sum()
    })
}

/// [`histogram_median`] in one histogram, bin by bin (the reference for the tests).
#[cfg(test)]
fn histogram_median_one(v: &[f32], default: f32) -> f32 {
    let mut h = vec![0u32; 512];
    let mut n = 0usize;
    for &k in v {
        if k < 0.0 && k > -4.0 {
            h[((-k * 128.0) as usize).min(511)] += 1;
            n += 1;
        }
    }
    let half = n.div_ceil(2);
    let mut acc = 0usize;
    for (i, &c) in h.iter().enumerate() {
        acc += c as usize;
        if n > 0 && acc >= half {
            return -((i as f32 + 0.5) / 128.0);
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
    if v.len() <= 24 {
        // A frame's few cups: insertion sort (the same order statistic, without the
        // general selection's set-up).
        for i in 1..v.len() {
            let x = v[i];
            let mut j = i;
            while j > 0 && v[j - 1].total_cmp(&x).is_gt() {
                v[j] = v[j - 1];
                j -= 1;
            }
            v[j] = x;
        }
        return v[mid];
    }
    let (_, m, _) = v.select_nth_unstable_by(mid, f32::total_cmp);
    *m
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn median_or_is_the_middle_order_statistic() {
        let mut state = 0x2545_f491u32;
        for n in 0..60usize {
            for _ in 0..20 {
                let v: Vec<f32> = (0..n)
                    .map(|_| {
                        state = state.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
                        ((state >> 20) % 17) as f32 * 0.25 - 2.0
                    })
                    .collect();
                let mut sorted = v.clone();
                sorted.sort_by(f32::total_cmp);
                let want = if n == 0 { -9.0 } else { sorted[n / 2] };
                assert_eq!(median_or(&mut v.clone(), -9.0), want, "{v:?}");
            }
        }
    }

    #[test]
    fn histogram_median_is_the_median_bin() {
        let mut state = 0x9e37_79b9u32;
        for round in 0..500 {
            let n = if round == 7 {
                4 * u16::MAX as usize + 5
            } else {
                round % 300
            };
            let v: Vec<f32> = (0..n)
                .map(|_| {
                    state = state.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
                    // Mostly in (−4, 0), some outside (ignored), some NaN.
                    match state >> 28 {
                        // One round with most samples in one bin, more than a u16 holds.
                        _ if round == 7 && !state.is_multiple_of(8) => -2.0,
                        0 => f32::NAN,
                        1 => 0.5,
                        2 => -4.5,
                        _ => -(((state >> 8) % 4096) as f32) / 1024.0 - 1e-4,
                    }
                })
                .collect();
            // The median of the kept values, in bins of 1/128: the bin where the count
            // reaches half (the upper median for an even count).
            let mut kept: Vec<usize> = v
                .iter()
                .filter(|&&k| k < 0.0 && k > -4.0)
                .map(|&k| ((-k * 128.0) as usize).min(511))
                .collect();
            kept.sort_unstable();
            let want = if kept.is_empty() {
                -1.0
            } else {
                -((kept[kept.len().div_ceil(2) - 1] as f32 + 0.5) / 128.0)
            };
            assert_eq!(histogram_median(&v, -1.0), want, "round {round}");
            let one_by_one = |bound: f32| v.iter().filter(|&&k| (k < 0.0) & (k > bound)).count();
            assert_eq!(median_bin(&v, -1.0, one_by_one), want, "round {round} (one by one)");
            assert_eq!(histogram_median_one(&v, -1.0), want, "round {round}");
        }
    }
}
