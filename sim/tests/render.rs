//! Tests of the renderer against what the physics says a frame must hold: a noise-free cup's
//! grey-value centroid is its true centre and its summed intensity is contrast × area;
//! polarity, missing cups and motion blur behave; the ground truth round-trips as JSON.

use sim::io::write_frame;
use sim::{
    render_preset, DefectKind, FrameTruth, Lighting, Noise, Optics, Preset, Renderer, Rng, Scene, Substrate,
    SubstrateConfig, View,
};
use std::path::PathBuf;

const W: usize = 64;
const H: usize = 31;

/// A single cup with no reflectance variation, no shading and no noise.
fn one_cup_scene(bank: f64, cup: f64, sigma_px: f64, seed: u64) -> Scene {
    let config = SubstrateConfig {
        rows: 1,
        cols: 1,
        nonuniformity: 0.0,
        ..Default::default()
    };
    Scene {
        substrate: Substrate::random(&config, seed),
        optics: Optics {
            um_per_px: 6.0,
            sigma_px,
        },
        lighting: Lighting {
            bank_level: bank,
            cup_level: cup,
            shading: [0.0; 3],
        },
        noise: Noise { read: 0.0, shot: 0.0 },
    }
}

/// A view that puts the cup `offset_px` off the frame's centre.
fn view_of(scene: &Scene, offset_px: [f64; 2], angle_rad: f64, motion_px: [f64; 2]) -> View {
    let c = scene.substrate.cups[0].centre_um;
    let k = scene.optics.um_per_px;
    View {
        centre_um: [c[0] - offset_px[0] * k, c[1] - offset_px[1] * k],
        at_px: None,
        angle_rad,
        motion_px,
    }
}

fn render(scene: &Scene, view: &View, noise_seed: u64) -> (Vec<u8>, FrameTruth) {
    let mut renderer = Renderer::new();
    let mut pixels = vec![0u8; W * H];
    let mut rng = Rng::new(noise_seed);
    let truth = renderer.render(scene, view, W, H, &mut rng, &mut pixels);
    (pixels, truth)
}

/// Grey-value centroid and sum of sign·(pixel − bank) over the frame.
fn moments(pixels: &[u8], bank: f64, sign: f64) -> ([f64; 2], f64) {
    let (mut s, mut sx, mut sy) = (0.0, 0.0, 0.0);
    for (i, &p) in pixels.iter().enumerate() {
        let w = sign * (p as f64 - bank);
        s += w;
        sx += w * (i % W) as f64;
        sy += w * (i / W) as f64;
    }
    ([sx / s, sy / s], s)
}

/// Area of the cup's rounded rectangle, px².
fn rounded_area(scene: &Scene, truth: &FrameTruth) -> f64 {
    let t = &truth.cups[0];
    let r = (scene.substrate.config.geometry.corner_radius_um / scene.optics.um_per_px)
        .min(t.w / 2.0)
        .min(t.h / 2.0);
    t.w * t.h - (4.0 - std::f64::consts::PI) * r * r
}

#[test]
fn noise_free_cup_centroid_and_intensity() {
    let cases = [
        ([0.0, 0.0], 0.0, 0.7),
        ([0.3, -0.2], 0.0, 0.5),
        ([0.47, 0.13], 0.0, 1.0),
        ([-0.25, 0.4], 0.5f64.to_radians(), 0.7),
        ([0.1, 0.35], (-0.9f64).to_radians(), 0.85),
    ];
    for (n, (offset, angle, sigma)) in cases.into_iter().enumerate() {
        let scene = one_cup_scene(50.0, 200.0, sigma, n as u64 + 1);
        let view = view_of(&scene, offset, angle, [0.0; 2]);
        let (pixels, truth) = render(&scene, &view, 1);
        assert_eq!(truth.cups.len(), 1);
        let t = truth.cups[0];
        assert!(
            t.inside(5.0),
            "the cup is well inside the frame: margin {}",
            t.margin_px
        );
        assert_eq!(t.defect, None);
        // The truth centre is where the view puts it: the offset, rotated with the substrate.
        let (sa, ca) = angle.sin_cos();
        let want = [
            (W as f64 - 1.0) / 2.0 + ca * offset[0] - sa * offset[1],
            (H as f64 - 1.0) / 2.0 + sa * offset[0] + ca * offset[1],
        ];
        assert!(
            (t.x - want[0]).abs() < 1e-9 && (t.y - want[1]).abs() < 1e-9,
            "truth ({}, {}) vs view ({}, {})",
            t.x,
            t.y,
            want[0],
            want[1]
        );
        let (c, sum) = moments(&pixels, 50.0, 1.0);
        let e = (c[0] - t.x).hypot(c[1] - t.y);
        assert!(
            e < 0.02,
            "case {n}: centroid ({:.4}, {:.4}) vs truth ({:.4}, {:.4}): {e:.4} px",
            c[0],
            c[1],
            t.x,
            t.y
        );
        let area = rounded_area(&scene, &truth);
        let want_sum = 150.0 * area;
        println!(
            "case {n}: centroid error {e:.5} px, Σ / (contrast × area) − 1 = {:+.5}",
            sum / want_sum - 1.0
        );
        assert!(
            (sum / want_sum - 1.0).abs() < 0.01,
            "case {n}: Σ(pixel − bank) = {sum:.1}, contrast × area = {want_sum:.1} (area {area:.2} px²)"
        );
        // The bank is the bank; the cup's middle is the cup level.
        assert_eq!(pixels[0], 50);
        assert_eq!(pixels[W * H - 1], 50);
        let mid = pixels[t.y.round() as usize * W + t.x.round() as usize];
        assert!((mid as i32 - 200).abs() <= 1, "cup level {mid}");
        assert!(
            pixels.iter().all(|&p| (49..=201).contains(&p)),
            "no over- or undershoot"
        );
    }
}

#[test]
fn truth_follows_the_view() {
    // Truth is the exact image of the substrate's cups: rotating the view about the cup
    // keeps it; moving it moves it by the offset.
    let scene = one_cup_scene(50.0, 200.0, 0.7, 3);
    let (_, a) = render(&scene, &view_of(&scene, [0.0, 0.0], 0.0, [0.0; 2]), 1);
    let (_, b) = render(&scene, &view_of(&scene, [0.0, 0.0], 0.8f64.to_radians(), [0.0; 2]), 1);
    let (_, c) = render(&scene, &view_of(&scene, [1.25, -0.5], 0.0, [0.0; 2]), 1);
    assert!((a.cups[0].x - b.cups[0].x).abs() < 1e-9 && (a.cups[0].y - b.cups[0].y).abs() < 1e-9);
    assert!((c.cups[0].x - a.cups[0].x - 1.25).abs() < 1e-9);
    assert!((c.cups[0].y - a.cups[0].y + 0.5).abs() < 1e-9);
    assert!((b.angle_rad - 0.8f64.to_radians()).abs() < 1e-15);
    // Size in px is the substrate's size in µm over the pixel size.
    let cup = &scene.substrate.cups[0];
    assert!((a.cups[0].w - cup.size_um[0] / 6.0).abs() < 1e-9);
    assert!((a.cups[0].h - cup.size_um[1] / 6.0).abs() < 1e-9);
    assert_eq!((a.width, a.height), (W, H));
    assert!((a.sigma_px - 0.7).abs() < 1e-12);
}

#[test]
fn dark_polarity_puts_cups_below_the_bank() {
    let scene = one_cup_scene(200.0, 40.0, 0.7, 5);
    let view = view_of(&scene, [0.2, 0.1], 0.3f64.to_radians(), [0.0; 2]);
    let (pixels, truth) = render(&scene, &view, 1);
    assert_eq!(truth.polarity, "dark");
    assert!((truth.contrast - 160.0).abs() < 1e-9, "contrast {}", truth.contrast);
    let t = truth.cups[0];
    let mid = pixels[t.y.round() as usize * W + t.x.round() as usize];
    assert!((mid as i32 - 40).abs() <= 1, "cup level {mid}");
    assert!(pixels.iter().all(|&p| p <= 200), "nothing brighter than the bank");
    assert_eq!(pixels[0], 200);
    let (c, sum) = moments(&pixels, 200.0, -1.0);
    assert!(
        (c[0] - t.x).hypot(c[1] - t.y) < 0.02,
        "centroid {c:?} vs ({}, {})",
        t.x,
        t.y
    );
    let want = 160.0 * rounded_area(&scene, &truth);
    assert!((sum / want - 1.0).abs() < 0.01, "Σ(bank − pixel) {sum:.1} vs {want:.1}");
    // And the bright scene is the mirror image.
    let bright = one_cup_scene(40.0, 200.0, 0.7, 5);
    let (bp, bt) = render(&bright, &view, 1);
    assert_eq!(bt.polarity, "bright");
    assert!(bp.iter().all(|&p| p >= 40), "nothing darker than the bank");
    for (d, b) in pixels.iter().zip(&bp) {
        assert!((*d as i32 + *b as i32 - 240).abs() <= 1, "dark {d} + bright {b} ≠ 240");
    }
}

#[test]
fn missing_cup_renders_as_bank_only() {
    let config = SubstrateConfig {
        rows: 3,
        cols: 3,
        nonuniformity: 0.0,
        p_missing: 1.0,
        ..Default::default()
    };
    let mut scene = one_cup_scene(50.0, 200.0, 0.7, 1);
    scene.substrate = Substrate::random(&config, 9);
    assert!(scene.substrate.cups.iter().all(|c| c.missing));
    let view = View {
        centre_um: [264.0, 90.0],
        ..Default::default()
    };
    let (pixels, truth) = render(&scene, &view, 1);
    assert!(pixels.iter().all(|&p| p == 50), "a frame of missing cups is bank only");
    assert!(!truth.cups.is_empty(), "missing cups are still in the truth");
    assert!(
        truth.cups.iter().all(|t| t.defect == Some(DefectKind::Missing)),
        "{:?}",
        truth.cups
    );
    // With noise, still only the bank's statistics.
    scene.noise = Noise { read: 2.0, shot: 0.0 };
    let (noisy, _) = render(&scene, &view, 3);
    let mean = noisy.iter().map(|&p| p as f64).sum::<f64>() / noisy.len() as f64;
    assert!((mean - 50.0).abs() < 0.2, "mean {mean}");
}

#[test]
fn motion_blur_keeps_the_centre() {
    let scene = one_cup_scene(50.0, 200.0, 0.6, 7);
    for motion in [[2.0, 0.0], [0.0, 1.0], [1.5, -1.0]] {
        let still = view_of(&scene, [0.3, -0.15], 0.2f64.to_radians(), [0.0; 2]);
        let moving = View {
            motion_px: motion,
            ..still
        };
        let (sp, st) = render(&scene, &still, 1);
        let (mp, mt) = render(&scene, &moving, 1);
        assert_eq!(st.cups, mt.cups, "truth is the mid-exposure position");
        assert_ne!(sp, mp, "motion {motion:?} blurs the frame");
        let t = mt.cups[0];
        let (c, sum) = moments(&mp, 50.0, 1.0);
        let e = (c[0] - t.x).hypot(c[1] - t.y);
        assert!(
            e < 0.05,
            "motion {motion:?}: centroid ({:.4}, {:.4}) vs truth ({:.4}, {:.4}): {e:.4} px",
            c[0],
            c[1],
            t.x,
            t.y
        );
        let want = 150.0 * rounded_area(&scene, &mt);
        println!(
            "motion {motion:?}: centroid error {e:.5} px, Σ ratio − 1 = {:+.5}",
            sum / want - 1.0
        );
        assert!(
            (sum / want - 1.0).abs() < 0.01,
            "motion {motion:?}: Σ {sum:.1} vs {want:.1}"
        );
        // Blur along x widens the left and right edges: the row through the centre rises
        // more slowly.
        if motion == [2.0, 0.0] {
            let row = t.y.round() as usize * W;
            let x_edge = (t.x - t.w / 2.0).round() as usize;
            let steep = |p: &[u8]| p[row + x_edge + 1] as i32 - p[row + x_edge - 1] as i32;
            assert!(steep(&mp) < steep(&sp), "still {} vs moving {}", steep(&sp), steep(&mp));
        }
    }
}

#[test]
fn same_seed_same_bytes() {
    let mut r1 = Renderer::new();
    let mut r2 = Renderer::new();
    for preset in Preset::ALL {
        for seed in [1u64, 2, 99, u64::MAX] {
            let a = render_preset(&mut r1, preset, seed, seed);
            let b = render_preset(&mut r2, preset, seed, seed);
            let c = render_preset(&mut r1, preset, seed, seed);
            assert_eq!(a.pixels, b.pixels, "{preset:?} seed {seed}");
            assert_eq!(a.pixels, c.pixels, "{preset:?} seed {seed}: a used renderer");
            assert_eq!(a.truth, b.truth);
            assert_eq!(a.truth, c.truth);
        }
        let a = render_preset(&mut r1, preset, 1, 1);
        let b = render_preset(&mut r1, preset, 2, 2);
        let n = render_preset(&mut r1, preset, 1, 2);
        assert_ne!(a.pixels, b.pixels, "{preset:?}: seeds differ");
        assert_ne!(a.truth, b.truth, "{preset:?}: seeds differ");
        assert_ne!(a.pixels, n.pixels, "{preset:?}: noise seeds differ");
        assert_eq!(a.truth, n.truth, "{preset:?}: the noise seed does not change the truth");
    }
    // The scene description too.
    assert_eq!(sim::scenario(Preset::Defects, 5), sim::scenario(Preset::Defects, 5));
    // Directly through `Renderer::render`, with a renderer that rendered a larger frame before.
    let scene = one_cup_scene(50.0, 200.0, 0.7, 1);
    let mut noisy = scene.clone();
    noisy.noise = Noise { read: 3.0, shot: 0.05 };
    let view = view_of(&scene, [0.1, 0.2], 0.0, [0.0; 2]);
    let mut big = vec![0u8; 200 * 100];
    r1.render(&noisy, &view, 200, 100, &mut Rng::new(5), &mut big);
    let mut x = vec![0u8; W * H];
    let mut y = vec![0u8; W * H];
    let tx = r1.render(&noisy, &view, W, H, &mut Rng::new(5), &mut x);
    let ty = Renderer::new().render(&noisy, &view, W, H, &mut Rng::new(5), &mut y);
    assert_eq!(x, y);
    assert_eq!(tx, ty);
}

/// Field-by-field comparison of two truths; floats to 1e-12 relative (serde_json's default
/// float parser is not guaranteed to round-trip the last bit).
fn assert_truth_close(a: &FrameTruth, b: &FrameTruth) {
    let close = |x: f64, y: f64| (x - y).abs() <= 1e-12 * x.abs().max(1.0);
    assert_eq!((a.width, a.height), (b.width, b.height));
    assert_eq!(a.polarity, b.polarity);
    assert!(close(a.sigma_px, b.sigma_px) && close(a.angle_rad, b.angle_rad) && close(a.contrast, b.contrast));
    assert_eq!(a.cups.len(), b.cups.len());
    for (p, q) in a.cups.iter().zip(&b.cups) {
        assert_eq!((p.row, p.col, p.defect), (q.row, q.col, q.defect));
        for (u, v) in [
            (p.x, q.x),
            (p.y, q.y),
            (p.w, q.w),
            (p.h, q.h),
            (p.margin_px, q.margin_px),
        ] {
            assert!(close(u, v), "{p:?} vs {q:?}");
        }
    }
}

#[test]
fn ground_truth_round_trips_through_json() {
    let mut renderer = Renderer::new();
    let mut kinds = std::collections::BTreeSet::new();
    for preset in Preset::ALL {
        for seed in 1..=20u64 {
            let f = render_preset(&mut renderer, preset, seed, seed);
            let text = serde_json::to_string(&f.truth).expect("serialise");
            let back: FrameTruth = serde_json::from_str(&text).expect("deserialise");
            assert_truth_close(&f.truth, &back);
            let pretty = serde_json::to_string_pretty(&f.truth).expect("serialise");
            let back: FrameTruth = serde_json::from_str(&pretty).expect("deserialise");
            assert_truth_close(&f.truth, &back);
            kinds.extend(f.truth.cups.iter().filter_map(|c| c.defect).map(|d| format!("{d:?}")));
        }
    }
    assert!(kinds.len() >= 3, "the defect set covers several kinds: {kinds:?}");
    // The field names and the defect spelling are part of the file format.
    let f = render_preset(&mut renderer, Preset::Defects, 3, 3);
    let v: serde_json::Value = serde_json::to_value(&f.truth).expect("value");
    for key in [
        "width",
        "height",
        "sigma_px",
        "angle_rad",
        "polarity",
        "contrast",
        "cups",
    ] {
        assert!(v.get(key).is_some(), "truth has {key}: {v}");
    }
    for key in ["row", "col", "x", "y", "w", "h", "margin_px", "defect"] {
        assert!(v["cups"][0].get(key).is_some(), "a cup has {key}: {}", v["cups"][0]);
    }
    let missing: sim::CupTruth = serde_json::from_str(
        r#"{"row": 1, "col": 2, "x": 3.5, "y": 4.25, "w": 36.0, "h": 11.0, "margin_px": -1.5, "defect": "missing"}"#,
    )
    .expect("a hand-written cup");
    assert_eq!(missing.defect, Some(DefectKind::Missing));
    assert!(!missing.inside(0.0));
    // Scenes round-trip too.
    let (scene, view) = sim::scenario(Preset::Defects, 4);
    let back: Scene = serde_json::from_str(&serde_json::to_string(&scene).expect("scene")).expect("scene");
    assert_eq!(back.substrate.cups.len(), scene.substrate.cups.len());
    let back_view: View = serde_json::from_str(&serde_json::to_string(&view).expect("view")).expect("view");
    assert!((back_view.angle_rad - view.angle_rad).abs() < 1e-15);
}

#[test]
fn write_frame_writes_png_and_truth() {
    let dir = std::env::temp_dir().join(format!("sim-render-test-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("temporary directory");
    let mut renderer = Renderer::new();
    let f = render_preset(&mut renderer, Preset::Defects, 8, 8);
    let png: PathBuf = dir.join("frame.png");
    write_frame(&png, f.width, f.height, &f.pixels, &f.truth).expect("write");
    let img = image::open(&png).expect("read the PNG back");
    let grey = img.as_luma8().expect("8-bit greyscale");
    assert_eq!((grey.width() as usize, grey.height() as usize), (f.width, f.height));
    assert_eq!(grey.as_raw(), &f.pixels);
    let text = std::fs::read_to_string(dir.join("frame.json")).expect("truth beside the PNG");
    let back: FrameTruth = serde_json::from_str(&text).expect("truth JSON");
    assert_truth_close(&f.truth, &back);
    let err = write_frame(&dir.join("no-such-dir/x.png"), f.width, f.height, &f.pixels, &f.truth);
    assert!(err.is_err(), "writing into a missing directory fails");
    let _ = std::fs::remove_dir_all(&dir);
}
