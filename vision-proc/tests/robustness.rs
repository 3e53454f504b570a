//! Robustness of `Detector::detect` on any input: arbitrary bytes and sizes never panic and
//! give either a detection or the right `DetectError`; pathological frames are handled.

use proptest::prelude::*;
use sim::Rng;
use vision_proc::{Algorithm, CupStatus, DetectError, Detection, Detector, DetectorConfig, Polarity};

/// A small maximum frame so that frames larger than it are cheap to make.
const MAX_W: usize = 160;
const MAX_H: usize = 64;

fn detector(algorithm: Algorithm, polarity: Polarity, max_width: usize, max_height: usize) -> Detector {
    Detector::new(DetectorConfig {
        algorithm,
        polarity,
        max_width,
        max_height,
        ..Default::default()
    })
}

/// Errors that apply to a frame of `len` bytes claiming `width × height`.
fn applicable_errors(width: usize, height: usize, len: usize, max_w: usize, max_h: usize) -> Vec<DetectError> {
    let mut errs = Vec::new();
    if width == 0 || height == 0 {
        errs.push(DetectError::Empty { width, height });
    }
    if width > max_w || height > max_h {
        errs.push(DetectError::TooLarge {
            width,
            height,
            max_width: max_w,
            max_height: max_h,
        });
    }
    match width.checked_mul(height) {
        Some(expected) if expected == len => {}
        Some(expected) => errs.push(DetectError::FrameSize {
            width,
            height,
            expected,
            got: len,
        }),
        // The product does not even fit a usize: the frame is too large in any case.
        None => {}
    }
    errs
}

/// Invariants of any successful detection of a `width × height` frame.
fn check_detection(d: &Detection, width: usize, height: usize, what: &str) -> Result<(), TestCaseError> {
    prop_assert!(d.angle_rad.is_finite(), "{what}: angle {}", d.angle_rad);
    prop_assert!(d.contrast.is_finite(), "{what}: contrast {}", d.contrast);
    if !d.angle_measured {
        prop_assert_eq!(d.angle_rad, 0.0, "{}: unmeasured angle must be 0", what);
    }
    for c in &d.cups {
        prop_assert!(c.x.is_finite() && c.y.is_finite(), "{what}: cup {c:?}");
        prop_assert!(c.residual_px.is_finite(), "{what}: cup {c:?}");
        if let Some((col, row)) = c.cell {
            prop_assert!(
                (col as usize) < 3 && (row as usize) < 3,
                "{what}: cell outside the 3 × 3 window: {c:?}"
            );
        }
        match c.status {
            CupStatus::Measured => {
                prop_assert!(c.rejection.is_none(), "{what}: measured with a rejection: {c:?}");
                prop_assert!(
                    c.x >= -1.0 && c.x <= width as f64 && c.y >= -1.0 && c.y <= height as f64,
                    "{what}: measured centre outside the {width} × {height} frame: {c:?}"
                );
                let [x0, y0, x1, y1] = c.bbox.map(usize::from);
                prop_assert!(
                    x0 <= x1 && y0 <= y1 && x1 < width && y1 < height,
                    "{what}: bad box {c:?}"
                );
            }
            CupStatus::Filled => {
                prop_assert!(c.cell.is_some(), "{what}: filled without a cell: {c:?}");
                prop_assert!(c.rejection.is_none(), "{what}: filled with a rejection: {c:?}");
            }
            CupStatus::Rejected => prop_assert!(c.rejection.is_some(), "{what}: rejected without reason: {c:?}"),
        }
    }
    // One cup per cell of the window.
    let mut cells: Vec<(u8, u8)> = d
        .cups
        .iter()
        .filter(|c| c.status != CupStatus::Rejected)
        .filter_map(|c| c.cell)
        .collect();
    let n = cells.len();
    cells.sort_unstable();
    cells.dedup();
    prop_assert_eq!(cells.len(), n, "{}: two cups in one cell", what);
    Ok(())
}

/// How the content of a frame of the right size is drawn: pure random bytes mostly find
/// nothing, so some frames hold cup-like rectangles to reach the later stages.
#[derive(Debug, Clone, Copy)]
enum Content {
    Random,
    Constant(u8),
    TwoLevel {
        lo: u8,
        hi: u8,
    },
    Cups {
        bank: u8,
        cup: u8,
        dx: i32,
        dy: i32,
        noise: u8,
    },
}

fn content() -> impl Strategy<Value = Content> {
    prop_oneof![
        2 => Just(Content::Random),
        1 => any::<u8>().prop_map(Content::Constant),
        1 => (any::<u8>(), any::<u8>()).prop_map(|(lo, hi)| Content::TwoLevel { lo, hi }),
        3 => (any::<u8>(), any::<u8>(), -40i32..40, -20i32..20, 0u8..40)
            .prop_map(|(bank, cup, dx, dy, noise)| Content::Cups { bank, cup, dx, dy, noise }),
    ]
}

fn fill(content: Content, width: usize, height: usize, seed: u64) -> Vec<u8> {
    let mut rng = Rng::new(seed);
    let n = width * height;
    match content {
        Content::Random => (0..n).map(|_| rng.next_u64() as u8).collect(),
        Content::Constant(v) => vec![v; n],
        Content::TwoLevel { lo, hi } => (0..n).map(|_| if rng.chance(0.5) { hi } else { lo }).collect(),
        Content::Cups {
            bank,
            cup,
            dx,
            dy,
            noise,
        } => {
            let mut px = vec![bank; n];
            // Nominal 36 × 11 cups on a 44 × 15 pitch, some cut by the frame's edges.
            for j in 0..height {
                for i in 0..width {
                    let (u, v) = ((i as i32 - dx).rem_euclid(44), (j as i32 - dy).rem_euclid(15));
                    let mut p = if u < 36 && v < 11 { cup as f64 } else { bank as f64 };
                    p += noise as f64 * (rng.uniform() - 0.5);
                    px[j * width + i] = p.round().clamp(0.0, 255.0) as u8;
                }
            }
            px
        }
    }
}

/// A frame as given to `detect`: claimed size and bytes (of the right length or not).
#[derive(Debug, Clone)]
struct Input {
    width: usize,
    height: usize,
    pixels: Vec<u8>,
}

fn side(max: usize) -> impl Strategy<Value = usize> {
    prop_oneof![
        1 => Just(0usize),
        1 => Just(1usize),
        1 => Just(max),
        1 => Just(max + 1),
        1 => Just(usize::MAX),
        1 => (max + 1)..(4 * max),
        6 => 0..=max,
    ]
}

fn input() -> impl Strategy<Value = Input> {
    (
        side(MAX_W),
        side(MAX_H),
        any::<bool>(),
        0usize..300,
        content(),
        any::<u64>(),
    )
        .prop_map(|(width, height, exact, len, content, seed)| {
            let pixels = match width.checked_mul(height) {
                // Frames that fit get their exact length most of the time.
                Some(n) if exact && n <= 4 * MAX_W * MAX_H => fill(content, width, height, seed),
                _ => {
                    let mut rng = Rng::new(seed);
                    (0..len).map(|_| rng.next_u64() as u8).collect()
                }
            };
            Input { width, height, pixels }
        })
}

fn polarity() -> impl Strategy<Value = Polarity> {
    prop_oneof![Just(Polarity::Auto), Just(Polarity::Bright), Just(Polarity::Dark)]
}

fn check_input(det: &mut Detector, f: &Input, what: &str) -> Result<(), TestCaseError> {
    let (max_w, max_h) = (det.config.max_width, det.config.max_height);
    let want = applicable_errors(f.width, f.height, f.pixels.len(), max_w, max_h);
    match det.detect(&f.pixels, f.width, f.height) {
        Ok(d) => {
            prop_assert!(
                want.is_empty(),
                "{what}: Ok for {} × {} with {} bytes; expected one of {want:?}",
                f.width,
                f.height,
                f.pixels.len()
            );
            check_detection(d, f.width, f.height, what)?;
        }
        Err(e) => {
            prop_assert!(
                want.contains(&e),
                "{what}: got {e:?} for {} × {} with {} bytes; expected {}",
                f.width,
                f.height,
                f.pixels.len(),
                if want.is_empty() {
                    "Ok".to_string()
                } else {
                    format!("one of {want:?}")
                }
            );
            prop_assert!(!e.to_string().is_empty());
        }
    }
    Ok(())
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(256))]

    /// Several frames through one detector per algorithm (stale buffers from earlier frames
    /// of other sizes must not matter).
    #[test]
    fn arbitrary_frames_never_panic(frames in prop::collection::vec(input(), 1..4), pol in polarity()) {
        for algorithm in Algorithm::ALL {
            let mut det = detector(algorithm, pol, MAX_W, MAX_H);
            for (k, f) in frames.iter().enumerate() {
                check_input(&mut det, f, &format!("{} {pol:?} frame {k}", algorithm.name()))?;
            }
        }
    }

    /// Around the default detector's 1024 × 1024 limit, with lengths that mostly do not match.
    #[test]
    fn sizes_around_the_default_limit(
        width in prop_oneof![Just(0usize), 1usize..4, 1020usize..1030, Just(usize::MAX)],
        height in prop_oneof![Just(0usize), 1usize..4, 1020usize..1030, Just(usize::MAX)],
        len in 0usize..64,
        exact in any::<bool>(),
    ) {
        let mut det = Detector::new(DetectorConfig::default());
        let pixels = match width.checked_mul(height) {
            Some(n) if exact && n <= 4 * 1030 => vec![128u8; n],
            _ => vec![7u8; len],
        };
        check_input(&mut det, &Input { width, height, pixels }, "default config")?;
    }
}

#[test]
fn errors_are_the_documented_variants() {
    let mut det = detector(Algorithm::EdgeFit, Polarity::Auto, MAX_W, MAX_H);
    assert_eq!(
        det.detect(&[], 0, 0).err(),
        Some(DetectError::Empty { width: 0, height: 0 })
    );
    assert_eq!(
        det.detect(&[1, 2, 3], 0, 10).err(),
        Some(DetectError::Empty { width: 0, height: 10 })
    );
    assert_eq!(
        det.detect(&vec![0; (MAX_W + 1) * 2], MAX_W + 1, 2).err(),
        Some(DetectError::TooLarge {
            width: MAX_W + 1,
            height: 2,
            max_width: MAX_W,
            max_height: MAX_H
        })
    );
    assert_eq!(
        det.detect(&[0; 10], usize::MAX, usize::MAX).err(),
        Some(DetectError::TooLarge {
            width: usize::MAX,
            height: usize::MAX,
            max_width: MAX_W,
            max_height: MAX_H
        })
    );
    assert_eq!(
        det.detect(&[0; 10], 4, 3).err(),
        Some(DetectError::FrameSize {
            width: 4,
            height: 3,
            expected: 12,
            got: 10
        })
    );
    assert_eq!(
        det.detect(&[0; 13], 4, 3).err(),
        Some(DetectError::FrameSize {
            width: 4,
            height: 3,
            expected: 12,
            got: 13
        })
    );
    assert!(det.detect(&[0; 12], 4, 3).is_ok());
    // A failed call leaves the detector usable.
    let mut renderer = sim::Renderer::new();
    let f = sim::render_preset(&mut renderer, sim::Preset::Clean, 1, 1);
    let mut det = Detector::new(DetectorConfig::default());
    assert!(det.detect(&f.pixels[1..], f.width, f.height).is_err());
    let n = det
        .detect(&f.pixels, f.width, f.height)
        .expect("clean frame")
        .measured()
        .count();
    assert_eq!(n, 9);
}

/// Pathological frames of the ROI's size and of others.
fn pathological(width: usize, height: usize) -> Vec<(&'static str, bool, Vec<u8>)> {
    let at = |f: &dyn Fn(usize, usize) -> u8| -> Vec<u8> {
        (0..height)
            .flat_map(|y| (0..width).map(move |x| (x, y)))
            .map(|(x, y)| f(x, y))
            .collect()
    };
    let mut rng = Rng::new(0xdead_beef ^ (width * 1000 + height) as u64);
    let noise: Vec<u8> = (0..width * height).map(|_| rng.next_u64() as u8).collect();
    let mut rng = Rng::new(7);
    let noise_mid: Vec<u8> = (0..width * height).map(|_| 100 + rng.below(60) as u8).collect();
    // (name, must have no measured cups, pixels)
    vec![
        ("blank", true, vec![0u8; width * height]),
        ("saturated", true, vec![255u8; width * height]),
        ("noise", true, noise),
        ("noise 100..160", true, noise_mid),
        (
            "checkerboard 1 px",
            true,
            at(&|x, y| if (x + y) % 2 == 0 { 255 } else { 0 }),
        ),
        (
            "checkerboard 3 px",
            true,
            at(&|x, y| if (x / 3 + y / 3) % 2 == 0 { 230 } else { 20 }),
        ),
        (
            "checkerboard 3 px inverted",
            true,
            at(&|x, y| if (x / 3 + y / 3) % 2 == 0 { 20 } else { 230 }),
        ),
        (
            "horizontal stripes",
            false,
            at(&|_, y| if y % 15 < 11 { 200 } else { 50 }),
        ),
        (
            "vertical stripes",
            false,
            at(&|x, _| if x % 44 < 36 { 200 } else { 50 }),
        ),
        ("1 px stripes", false, at(&|_, y| if y % 2 == 0 { 200 } else { 50 })),
        (
            "bright rectangle on the border",
            false,
            at(&|x, y| if x < 36 && (3..14).contains(&y) { 200 } else { 50 }),
        ),
        (
            "cup-sized rectangle in the corner",
            false,
            at(&|x, y| if x + 36 >= width && y + 11 >= height { 200 } else { 50 }),
        ),
        ("half and half", false, at(&|x, _| if x < width / 2 { 200 } else { 50 })),
        ("ramp", false, at(&|x, y| ((x * 255) / width.max(1) + y) as u8)),
    ]
}

#[test]
fn pathological_frames_are_handled() {
    let sizes = [
        (132, 45),
        (1, 1),
        (2, 2),
        (1, 45),
        (132, 1),
        (3, 200),
        (37, 12),
        (44, 15),
        (300, 120),
    ];
    let mut failures = Vec::new();
    for algorithm in Algorithm::ALL {
        for polarity in [Polarity::Auto, Polarity::Bright, Polarity::Dark] {
            let mut det = detector(algorithm, polarity, 1024, 1024);
            for &(w, h) in &sizes {
                for (name, expect_none, px) in pathological(w, h) {
                    let what = format!("{} {polarity:?} {name} {w} × {h}", algorithm.name());
                    match det.detect(&px, w, h) {
                        Ok(d) => {
                            if let Err(e) = check_detection(d, w, h, &what) {
                                failures.push(e.to_string());
                            }
                            let n = d.measured().count();
                            if expect_none && n > 0 {
                                failures.push(format!("{what}: {n} measured cups, expected none"));
                            }
                        }
                        Err(e) => failures.push(format!("{what}: {e}")),
                    }
                }
            }
        }
    }
    assert!(
        failures.is_empty(),
        "{} failures:\n{}",
        failures.len(),
        failures.join("\n")
    );
}

#[test]
fn a_real_frame_after_pathological_ones_is_unchanged() {
    let mut renderer = sim::Renderer::new();
    let f = sim::render_preset(&mut renderer, sim::Preset::Clean, 3, 3);
    for algorithm in Algorithm::ALL {
        let reference = Detector::new(DetectorConfig {
            algorithm,
            ..Default::default()
        })
        .detect(&f.pixels, f.width, f.height)
        .expect("clean frame")
        .cups
        .clone();
        let mut det = detector(algorithm, Polarity::Auto, 1024, 1024);
        for (w, h) in [(300, 120), (132, 45), (1, 1)] {
            for (_, _, px) in pathological(w, h) {
                det.detect(&px, w, h).expect("pathological frame");
            }
        }
        let after = det.detect(&f.pixels, f.width, f.height).expect("clean frame");
        assert_eq!(
            after.cups,
            reference,
            "{}: history changed the answer",
            algorithm.name()
        );
    }
}
