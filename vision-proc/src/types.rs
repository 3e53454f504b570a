//! Detector settings and the per-frame answer.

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
    /// The substrate's expected rotation in the image, radians (the grid's x axis is
    /// (cos a, sin a)): known from calibration, or a first look at a full frame. The size
    /// test, the sides' profiles and the interior check allow for the tilted outline it
    /// gives a cup's bounding box. 0 = axis-aligned, the ROI's default (cups within ±1°).
    pub angle_hint_rad: f64,
    /// How cups are told from the bank before they are measured.
    pub segmentation: Segmentation,
}

/// How the detector separates cups from the bank.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Segmentation {
    /// Otsu's threshold per tile of about one pitch (the on-line step): every tile of an
    /// ROI frame holds cup and bank.
    Tiles,
    /// A Difference of Gaussians thresholded just above zero (the homing step on full
    /// frames, where whole regions are bare bank or the substrate's edge): see `dog`.
    Dog,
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
            angle_hint_rad: 0.0,
            segmentation: Segmentation::Tiles,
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
    /// A side seen along less than three fifths of its length.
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
    /// The cup's own angle from its fitted sides (edgefit), radians; zero otherwise.
    pub angle_rad: f32,
}

/// The detector's answer for one frame.
#[derive(Debug, Clone, Default)]
pub struct Detection {
    pub cups: Vec<CupResult>,
    /// Grid angle: the grid's x axis is (cos a, sin a) in image coordinates.
    pub angle_rad: f64,
    /// Whether `angle_rad` was measured (else 0).
    pub angle_measured: bool,
    /// The polarity used, `Bright` or `Dark`; `None` when the frame had no two grey-level
    /// populations to threshold.
    pub polarity: Option<Polarity>,
    /// Mean grey-level difference between the cup and bank classes.
    pub contrast: f64,
    /// The frame had more structure than the work caps allow (noise, a checkerboard).
    pub overflow: bool,
    /// The frame's gradient-peak widths (1σ, px) across horizontal and vertical edges, from
    /// the median log-curvature of their profiles (edgefit only; `None` otherwise or without
    /// edges): the PSF and pixel blur together, so defocus shows here.
    pub edge_width_px: Option<[f32; 2]>,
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
