//! Integration tests of the `vision-proc` binary: the `detect`, `calibrate`, `focus` and
//! `annotate` subcommands' JSON contracts and error handling, on frames rendered by the
//! simulator.
//!
//! Contract: `vision-proc detect [--algo bbox|ruler|cog|edgefit] [--polarity auto|bright|dark]
//! [--segmentation tiles|dog] [--repeat N] [--json OUT] IMAGE...` writes
//! `{"algo": A, "images": [{"file", "centres", "filled", "angle_deg", "time_ns"}, ...]}` and,
//! with `--repeat N`, `"timing": {"frames", "median_ns", "p99_ns", "max_ns"}`.

use serde_json::Value;
use sim::{io::write_frame, render_preset, FrameTruth, Preset, Renderer};
use std::collections::BTreeSet;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::sync::atomic::{AtomicUsize, Ordering};

const BIN: &str = env!("CARGO_BIN_EXE_vision-proc");

/// A fresh directory per test, removed when dropped (also when the test fails).
#[derive(Debug)]
struct TempDir(PathBuf);

impl TempDir {
    fn new(tag: &str) -> Self {
        static COUNTER: AtomicUsize = AtomicUsize::new(0);
        let n = COUNTER.fetch_add(1, Ordering::Relaxed);
        let path = std::env::temp_dir().join(format!("vision-proc-cli-{}-{n}-{tag}", std::process::id()));
        let _ = std::fs::remove_dir_all(&path);
        std::fs::create_dir_all(&path).expect("create temporary directory");
        Self(path)
    }

    fn path(&self) -> &Path {
        &self.0
    }

    fn join(&self, name: &str) -> PathBuf {
        self.0.join(name)
    }
}

impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

/// Renders `preset`/`seed` (noise seed = seed) as `dir/name` with its truth file beside it.
fn render(dir: &Path, name: &str, preset: Preset, seed: u64) -> (PathBuf, FrameTruth) {
    let mut renderer = Renderer::new();
    let f = render_preset(&mut renderer, preset, seed, seed);
    let path = dir.join(name);
    write_frame(&path, f.width, f.height, &f.pixels, &f.truth).expect("write frame");
    assert!(
        path.with_extension("json").is_file(),
        "truth file written beside the PNG"
    );
    (path, f.truth)
}

fn run(dir: &Path, args: &[&str]) -> Output {
    Command::new(BIN)
        .args(args)
        .current_dir(dir)
        // Plain error messages: no backtraces from anyhow, whatever the caller's environment.
        .env_remove("RUST_BACKTRACE")
        .env_remove("RUST_LIB_BACKTRACE")
        .output()
        .expect("start vision-proc")
}

fn text(bytes: &[u8]) -> String {
    String::from_utf8_lossy(bytes).into_owned()
}

/// Runs a command that must succeed and returns its parsed standard output.
fn run_json(dir: &Path, args: &[&str]) -> Value {
    let out = run(dir, args);
    let (stdout, stderr) = (text(&out.stdout), text(&out.stderr));
    assert!(
        out.status.success(),
        "vision-proc {args:?} failed ({}):\nstdout: {stdout}\nstderr: {stderr}",
        out.status
    );
    assert!(!stderr.contains("panicked"), "stderr: {stderr}");
    serde_json::from_str(&stdout).unwrap_or_else(|e| panic!("stdout is not JSON ({e}): {stdout}"))
}

/// Runs a command that must fail cleanly: non-zero exit, a message on stderr, no panic.
fn run_failing(dir: &Path, args: &[&str]) -> String {
    let out = run(dir, args);
    let (stdout, stderr) = (text(&out.stdout), text(&out.stderr));
    assert!(
        !out.status.success(),
        "vision-proc {args:?} should fail:\nstdout: {stdout}\nstderr: {stderr}"
    );
    assert!(out.status.code().is_some(), "killed by a signal: {}", out.status);
    assert!(!stderr.trim().is_empty(), "no message on stderr for {args:?}");
    assert!(!stderr.contains("panicked"), "vision-proc {args:?} panicked: {stderr}");
    assert!(
        !stderr.contains("RUST_BACKTRACE"),
        "vision-proc {args:?} panicked: {stderr}"
    );
    stderr
}

fn keys(v: &Value) -> BTreeSet<&str> {
    v.as_object()
        .unwrap_or_else(|| panic!("not an object: {v}"))
        .keys()
        .map(String::as_str)
        .collect()
}

fn set<'a>(names: &[&'a str]) -> BTreeSet<&'a str> {
    names.iter().copied().collect()
}

fn points(v: &Value) -> Vec<[f64; 2]> {
    v.as_array()
        .unwrap_or_else(|| panic!("not an array: {v}"))
        .iter()
        .map(|p| {
            let a = p.as_array().unwrap_or_else(|| panic!("point is not an array: {p}"));
            assert_eq!(a.len(), 2, "point is not [x, y]: {p}");
            let x = a[0].as_f64().unwrap_or_else(|| panic!("x is not a number: {p}"));
            let y = a[1].as_f64().unwrap_or_else(|| panic!("y is not a number: {p}"));
            assert!(x.is_finite() && y.is_finite(), "point not finite: {p}");
            [x, y]
        })
        .collect()
}

/// Checks the document's shape exactly and returns its images.
fn check_contract(doc: &Value, algo: &str, files: &[&str], repeat: Option<usize>) -> Vec<Value> {
    let want = if repeat.is_some() {
        set(&["algo", "images", "timing"])
    } else {
        set(&["algo", "images"])
    };
    assert_eq!(keys(doc), want, "top-level keys of {doc}");
    assert_eq!(doc["algo"], Value::from(algo), "algo");
    let images = doc["images"].as_array().expect("images is an array").clone();
    assert_eq!(images.len(), files.len(), "one entry per image");
    for (img, file) in images.iter().zip(files) {
        assert_eq!(
            keys(img),
            set(&["file", "centres", "filled", "angle_deg", "time_ns"]),
            "keys of {img}"
        );
        assert_eq!(img["file"], Value::from(*file), "file name without directories");
        points(&img["centres"]);
        points(&img["filled"]);
        let a = img["angle_deg"].as_f64().expect("angle_deg is a number");
        assert!(a.is_finite() && a.abs() < 45.0, "angle_deg {a}");
        assert!(
            img["time_ns"].is_u64(),
            "time_ns is an unsigned integer: {}",
            img["time_ns"]
        );
    }
    if let Some(n) = repeat {
        let t = &doc["timing"];
        assert_eq!(
            keys(t),
            set(&["frames", "median_ns", "p99_ns", "max_ns"]),
            "keys of {t}"
        );
        let get = |k: &str| {
            t[k].as_u64()
                .unwrap_or_else(|| panic!("timing.{k} is not an unsigned integer: {t}"))
        };
        assert_eq!(get("frames"), (n * files.len()) as u64, "frames = N × images");
        assert!(
            get("median_ns") <= get("p99_ns") && get("p99_ns") <= get("max_ns"),
            "{t}"
        );
        assert!(get("max_ns") > 0, "{t}");
    }
    images
}

/// Every truth cup with a 1 px margin is measured within `tol`, and every measured centre lies
/// within `tol` of some cup that is fully in the frame.
fn assert_centres_match(centres: &[[f64; 2]], truth: &FrameTruth, tol: f64, what: &str) {
    for t in truth.cups.iter().filter(|t| t.inside(1.0)) {
        let e = centres
            .iter()
            .map(|c| (c[0] - t.x).hypot(c[1] - t.y))
            .fold(f64::INFINITY, f64::min);
        assert!(
            e < tol,
            "{what}: cup (row {}, col {}) at ({:.3}, {:.3}): nearest centre {e:.3} px away (limit {tol}); centres {centres:?}",
            t.row,
            t.col,
            t.x,
            t.y
        );
    }
    for c in centres {
        let e = truth
            .cups
            .iter()
            .filter(|t| t.inside(0.0))
            .map(|t| (c[0] - t.x).hypot(c[1] - t.y))
            .fold(f64::INFINITY, f64::min);
        assert!(
            e < tol,
            "{what}: centre {c:?} is {e:.3} px from the nearest cup (limit {tol})"
        );
    }
}

#[test]
fn default_algo_is_edgefit_and_output_goes_to_stdout() {
    let dir = TempDir::new("default");
    let (png, truth) = render(dir.path(), "clean-1.png", Preset::Clean, 1);
    let doc = run_json(dir.path(), &["detect", png.to_str().expect("utf-8 path")]);
    let images = check_contract(&doc, "edgefit", &["clean-1.png"], None);
    let centres = points(&images[0]["centres"]);
    assert_eq!(centres.len(), 9, "a clean frame has 9 measured cups: {centres:?}");
    assert!(
        points(&images[0]["filled"]).is_empty(),
        "nothing to fill on a clean frame"
    );
    assert_centres_match(&centres, &truth, 0.1, "edgefit");
    let angle = images[0]["angle_deg"].as_f64().expect("angle");
    assert!(
        (angle - truth.angle_rad.to_degrees()).abs() < 0.1,
        "angle {angle}° vs truth {}°",
        truth.angle_rad.to_degrees()
    );
}

#[test]
fn edgefit_is_accurate_on_several_clean_frames() {
    let dir = TempDir::new("edgefit");
    let seeds = [2u64, 3, 4];
    let frames: Vec<(PathBuf, FrameTruth)> = seeds
        .iter()
        .map(|&s| render(dir.path(), &format!("clean-{s}.png"), Preset::Clean, s))
        .collect();
    let names: Vec<String> = seeds.iter().map(|s| format!("clean-{s}.png")).collect();
    let mut args = vec!["detect", "--algo", "edgefit"];
    args.extend(names.iter().map(String::as_str));
    let doc = run_json(dir.path(), &args);
    let files: Vec<&str> = names.iter().map(String::as_str).collect();
    let images = check_contract(&doc, "edgefit", &files, None);
    for ((img, (_, truth)), name) in images.iter().zip(&frames).zip(&names) {
        let centres = points(&img["centres"]);
        assert_eq!(centres.len(), 9, "{name}: {centres:?}");
        assert_centres_match(&centres, truth, 0.1, name);
    }
}

#[test]
fn all_four_algorithms_run() {
    let dir = TempDir::new("algos");
    let (_, t1) = render(dir.path(), "a.png", Preset::Clean, 5);
    let (_, t2) = render(dir.path(), "b.png", Preset::Clean, 6);
    for algo in ["bbox", "ruler", "cog", "edgefit"] {
        let doc = run_json(dir.path(), &["detect", "--algo", algo, "a.png", "b.png"]);
        let images = check_contract(&doc, algo, &["a.png", "b.png"], None);
        for (img, truth) in images.iter().zip([&t1, &t2]) {
            let centres = points(&img["centres"]);
            let filled = points(&img["filled"]);
            assert_eq!(centres.len(), 9, "{algo}: 9 cups measured: {img}");
            assert!(filled.is_empty(), "{algo}: nothing filled: {img}");
            assert_centres_match(&centres, truth, 1.2, algo);
        }
    }
}

#[test]
fn file_has_no_directory_part() {
    let dir = TempDir::new("names");
    std::fs::create_dir_all(dir.join("sub/deeper")).expect("mkdir");
    render(&dir.join("sub/deeper"), "frame one.png", Preset::Clean, 7);
    render(&dir.join("sub"), "f2.png", Preset::Clean, 8);
    let abs = dir.join("sub/deeper/frame one.png");
    let abs = abs.to_str().expect("utf-8 path");
    let doc = run_json(dir.path(), &["detect", abs, "sub/f2.png", "./sub/../sub/f2.png"]);
    let images = check_contract(&doc, "edgefit", &["frame one.png", "f2.png", "f2.png"], None);
    for img in &images {
        let file = img["file"].as_str().expect("file is a string");
        assert!(
            !file.contains('/') && !file.contains('\\'),
            "file {file:?} has a directory part"
        );
    }
    // The same image twice gives the same centres.
    assert_eq!(images[1]["centres"], images[2]["centres"]);
    assert_eq!(images[1]["filled"], images[2]["filled"]);
}

#[test]
fn json_option_writes_the_file_instead_of_stdout() {
    let dir = TempDir::new("json");
    let (_, truth) = render(dir.path(), "c.png", Preset::Clean, 9);
    let out = run(dir.path(), &["detect", "--json", "out.json", "c.png"]);
    assert!(out.status.success(), "stderr: {}", text(&out.stderr));
    assert!(
        text(&out.stdout).trim().is_empty(),
        "nothing on stdout with --json: {}",
        text(&out.stdout)
    );
    let written = std::fs::read_to_string(dir.join("out.json")).expect("--json file written");
    let doc: Value = serde_json::from_str(&written).expect("the file is JSON");
    let images = check_contract(&doc, "edgefit", &["c.png"], None);
    let centres = points(&images[0]["centres"]);
    assert_eq!(centres.len(), 9);
    assert_centres_match(&centres, &truth, 0.1, "--json");
    // Same answer as on stdout (apart from the timing).
    let stdout_doc = run_json(dir.path(), &["detect", "c.png"]);
    assert_eq!(stdout_doc["images"][0]["centres"], images[0]["centres"]);
    assert_eq!(stdout_doc["images"][0]["filled"], images[0]["filled"]);
    assert_eq!(stdout_doc["images"][0]["angle_deg"], images[0]["angle_deg"]);
    // An absolute path and a different algorithm.
    let abs = dir.join("ruler.json");
    let out = run(
        dir.path(),
        &[
            "detect",
            "--algo",
            "ruler",
            "--json",
            abs.to_str().expect("utf-8"),
            "c.png",
        ],
    );
    assert!(out.status.success(), "stderr: {}", text(&out.stderr));
    let doc: Value = serde_json::from_str(&std::fs::read_to_string(&abs).expect("written")).expect("JSON");
    check_contract(&doc, "ruler", &["c.png"], None);
}

#[test]
fn repeat_adds_timing() {
    let dir = TempDir::new("repeat");
    render(dir.path(), "a.png", Preset::Clean, 10);
    render(dir.path(), "b.png", Preset::LowContrast, 10);
    let plain = run_json(dir.path(), &["detect", "a.png", "b.png"]);
    check_contract(&plain, "edgefit", &["a.png", "b.png"], None);
    let doc = run_json(dir.path(), &["detect", "--repeat", "3", "a.png", "b.png"]);
    check_contract(&doc, "edgefit", &["a.png", "b.png"], Some(3));
    assert_eq!(
        doc["images"][0]["centres"], plain["images"][0]["centres"],
        "--repeat keeps the answer"
    );
    assert_eq!(
        doc["images"][1]["centres"], plain["images"][1]["centres"],
        "--repeat keeps the answer"
    );
    let doc = run_json(dir.path(), &["detect", "--algo", "cog", "--repeat", "1", "a.png"]);
    check_contract(&doc, "cog", &["a.png"], Some(1));
    let out = dir.join("t.json");
    let o = run(
        dir.path(),
        &[
            "detect",
            "--repeat",
            "5",
            "--json",
            out.to_str().expect("utf-8"),
            "b.png",
        ],
    );
    assert!(o.status.success(), "stderr: {}", text(&o.stderr));
    let doc: Value = serde_json::from_str(&std::fs::read_to_string(&out).expect("written")).expect("JSON");
    check_contract(&doc, "edgefit", &["b.png"], Some(5));
}

#[test]
fn dark_frames_with_dark_and_auto_polarity() {
    let dir = TempDir::new("dark");
    let (_, truth) = render(dir.path(), "dark.png", Preset::Dark, 3);
    assert_eq!(truth.polarity, "dark");
    for polarity in ["dark", "auto"] {
        let doc = run_json(dir.path(), &["detect", "--polarity", polarity, "dark.png"]);
        let images = check_contract(&doc, "edgefit", &["dark.png"], None);
        let centres = points(&images[0]["centres"]);
        assert_eq!(centres.len(), 9, "--polarity {polarity}: {centres:?}");
        assert_centres_match(&centres, &truth, 0.1, polarity);
    }
    // A bright frame after a dark one in one run, with auto.
    render(dir.path(), "bright.png", Preset::Clean, 3);
    let doc = run_json(dir.path(), &["detect", "dark.png", "bright.png", "dark.png"]);
    let images = check_contract(&doc, "edgefit", &["dark.png", "bright.png", "dark.png"], None);
    for img in &images {
        assert_eq!(points(&img["centres"]).len(), 9, "{img}");
    }
}

#[test]
fn nonexistent_file_is_an_error() {
    let dir = TempDir::new("missing");
    let stderr = run_failing(dir.path(), &["detect", "no-such-frame.png"]);
    assert!(stderr.contains("no-such-frame.png"), "message names the file: {stderr}");
    // Also when other, good images come first.
    render(dir.path(), "good.png", Preset::Clean, 1);
    let stderr = run_failing(dir.path(), &["detect", "good.png", "no-such-frame.png"]);
    assert!(stderr.contains("no-such-frame.png"), "message names the file: {stderr}");
}

#[test]
fn file_that_is_not_an_image_is_an_error() {
    let dir = TempDir::new("garbage");
    // Deterministic pseudo-random bytes (SplitMix64).
    let mut rng = sim::Rng::new(42);
    let bytes: Vec<u8> = (0..4096).map(|_| rng.next_u64() as u8).collect();
    assert_ne!(&bytes[..4], b"\x89PNG");
    std::fs::write(dir.join("garbage.png"), &bytes).expect("write");
    std::fs::write(dir.join("garbage.bin"), &bytes).expect("write");
    std::fs::write(dir.join("empty.png"), b"").expect("write");
    // A PNG cut short.
    render(dir.path(), "whole.png", Preset::Clean, 2);
    let whole = std::fs::read(dir.join("whole.png")).expect("read");
    std::fs::write(dir.join("truncated.png"), &whole[..whole.len() / 2]).expect("write");
    for name in ["garbage.png", "garbage.bin", "empty.png", "truncated.png"] {
        let stderr = run_failing(dir.path(), &["detect", name]);
        assert!(stderr.contains(name), "message names the file: {stderr}");
    }
}

#[test]
fn rgb_png_is_an_error() {
    let dir = TempDir::new("rgb");
    let mut img = image::RgbImage::new(132, 45);
    for (x, y, p) in img.enumerate_pixels_mut() {
        *p = image::Rgb([(x * 2) as u8, (y * 5) as u8, 100]);
    }
    img.save(dir.join("colour.png")).expect("save RGB PNG");
    let stderr = run_failing(dir.path(), &["detect", "colour.png"]);
    assert!(stderr.contains("colour.png"), "message names the file: {stderr}");
    // A 16-bit greyscale PNG is not an 8-bit one either.
    let img16 = image::ImageBuffer::<image::Luma<u16>, Vec<u16>>::from_pixel(132, 45, image::Luma([30000u16]));
    img16.save(dir.join("grey16.png")).expect("save 16-bit PNG");
    let stderr = run_failing(dir.path(), &["detect", "grey16.png"]);
    assert!(stderr.contains("grey16.png"), "message names the file: {stderr}");
}

#[test]
fn missing_image_argument_is_an_error() {
    let dir = TempDir::new("noarg");
    run_failing(dir.path(), &["detect"]);
    run_failing(dir.path(), &["detect", "--algo", "cog"]);
    run_failing(dir.path(), &[]);
}

#[test]
fn unknown_algorithm_or_polarity_is_an_error() {
    let dir = TempDir::new("algo");
    render(dir.path(), "c.png", Preset::Clean, 1);
    let stderr = run_failing(dir.path(), &["detect", "--algo", "hough", "c.png"]);
    assert!(stderr.contains("hough"), "message names the algorithm: {stderr}");
    run_failing(dir.path(), &["detect", "--algo", "", "c.png"]);
    run_failing(dir.path(), &["detect", "--algo", "EdgeFit", "c.png"]);
    let stderr = run_failing(dir.path(), &["detect", "--polarity", "grey", "c.png"]);
    assert!(stderr.contains("grey"), "message names the polarity: {stderr}");
}

#[test]
fn repeat_zero_is_an_error() {
    let dir = TempDir::new("repeat0");
    render(dir.path(), "c.png", Preset::Clean, 1);
    let stderr = run_failing(dir.path(), &["detect", "--repeat", "0", "c.png"]);
    assert!(stderr.contains("repeat"), "message names the option: {stderr}");
    run_failing(dir.path(), &["detect", "--repeat", "-1", "c.png"]);
    run_failing(dir.path(), &["detect", "--repeat", "many", "c.png"]);
    // A failed run writes no output file.
    let out = dir.join("out.json");
    run_failing(
        dir.path(),
        &[
            "detect",
            "--repeat",
            "0",
            "--json",
            out.to_str().expect("utf-8"),
            "c.png",
        ],
    );
    assert!(!out.exists(), "no --json file after an error");
}

#[test]
fn annotate_draws_the_detection_enlarged() {
    let dir = TempDir::new("annotate");
    let (png, truth) = render(dir.path(), "clean.png", Preset::Clean, 21);
    let out = run(
        dir.path(),
        &[
            "annotate",
            "--scale",
            "4",
            "--out",
            "marked",
            png.to_str().expect("path"),
        ],
    );
    assert!(out.status.success(), "{}", text(&out.stderr));
    let marked = dir.join("marked").join("clean.annotated.png");
    let img = image::open(&marked).expect("annotated image").to_rgb8();
    assert_eq!((img.width(), img.height()), (132 * 4, 45 * 4));
    // A green mark at every intact, fully visible cup's centre.
    for t in truth.cups.iter().filter(|t| t.inside(1.0) && t.defect.is_none()) {
        let (x, y) = (((t.x + 0.5) * 4.0) as u32, ((t.y + 0.5) * 4.0) as u32);
        let near_green = (x.saturating_sub(2)..=x + 2)
            .flat_map(|x| (y.saturating_sub(2)..=y + 2).map(move |y| (x, y)))
            .any(|(x, y)| img.get_pixel(x, y).0 == [0, 230, 0]);
        assert!(near_green, "no measured mark at ({}, {})", t.x, t.y);
    }
    let err = run_failing(dir.path(), &["annotate", "--out", "marked", "missing.png"]);
    assert!(err.contains("missing.png"), "{err}");
}

/// Renders the VGA scenario of `seed` as `dir/name`, optionally turned to `angle_deg`.
fn render_vga_file(dir: &Path, name: &str, seed: u64, angle_deg: Option<f64>) -> (PathBuf, FrameTruth) {
    let (scene, mut view) = sim::vga_scenario(seed, 1.0);
    if let Some(a) = angle_deg {
        view.angle_rad = a.to_radians();
    }
    let f = sim::render_vga(&mut Renderer::new(), &scene, &view, seed);
    let path = dir.join(name);
    write_frame(&path, f.width, f.height, &f.pixels, &f.truth).expect("write frame");
    (path, f.truth)
}

/// `vision-proc calibrate [--json OUT] IMAGE...`: `{"images": [{"file", "focus",
/// "angle_deg", "angle_hough_deg", "upper_left", "centres", "time_ns"}]}`.
#[test]
fn calibrate_contract() {
    let dir = TempDir::new("calibrate");
    let (_, ta) = render_vga_file(dir.path(), "a.png", 4000, Some(0.6));
    let (_, tb) = render_vga_file(dir.path(), "b.png", 4001, Some(-0.3));
    let doc = run_json(dir.path(), &["calibrate", "a.png", "b.png"]);
    assert_eq!(keys(&doc), set(&["images"]));
    let images = doc["images"].as_array().expect("images");
    assert_eq!(images.len(), 2);
    for (im, (name, truth)) in images.iter().zip([("a.png", &ta), ("b.png", &tb)]) {
        assert_eq!(
            keys(im),
            set(&[
                "file",
                "focus",
                "angle_deg",
                "angle_hough_deg",
                "upper_left",
                "centres",
                "time_ns"
            ])
        );
        assert_eq!(im["file"], name);
        assert!(im["focus"].as_f64().expect("focus") > 1.0);
        assert!(im["time_ns"].as_u64().expect("time") > 0);
        let a = im["angle_deg"].as_f64().expect("angle");
        let h = im["angle_hough_deg"].as_f64().expect("hough angle");
        assert!((a - truth.angle_rad.to_degrees()).abs() < 0.01, "{name}: {a}");
        assert!((h - truth.angle_rad.to_degrees()).abs() < 0.3, "{name}: {h}");
        let centres = points(&im["centres"]);
        assert_centres_match(&centres, truth, 0.1, name);
        let ul: Vec<f64> = im["upper_left"]
            .as_array()
            .expect("upper_left")
            .iter()
            .map(|v| v.as_f64().expect("number"))
            .collect();
        let corner = truth.cups.iter().find(|c| (c.row, c.col) == (0, 0)).expect("corner");
        assert!((ul[0] - corner.x).hypot(ul[1] - corner.y) < 0.1, "{name}: {ul:?}");
    }
    // --json writes the file; --repeat adds timing.
    let out = run(
        dir.path(),
        &["calibrate", "--repeat", "2", "--json", "out.json", "a.png"],
    );
    assert!(out.status.success(), "{}", text(&out.stderr));
    let doc: Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("out.json")).expect("out.json")).expect("JSON");
    assert_eq!(keys(&doc), set(&["images", "timing"]));
    assert_eq!(doc["timing"]["frames"], 2);
}

#[test]
fn calibrate_refuses_a_turned_or_blank_substrate_after_writing_the_json() {
    let dir = TempDir::new("calibrate-refuse");
    render_vga_file(dir.path(), "turned.png", 4002, Some(1.8));
    let stderr = run_failing(dir.path(), &["calibrate", "--json", "out.json", "turned.png"]);
    assert!(
        stderr.contains("turned.png") && stderr.contains("beyond the 1.000°"),
        "{stderr}"
    );
    let doc: Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("out.json")).expect("out.json")).expect("JSON");
    let a = doc["images"][0]["angle_deg"].as_f64().expect("angle");
    assert!((a - 1.8).abs() < 0.01, "{a}");
    // The limit is configurable.
    let doc = run_json(dir.path(), &["calibrate", "--max-angle-deg", "2", "turned.png"]);
    assert!(doc["images"][0]["angle_deg"].is_number());
    // A blank frame: no grid; null angles and upper-left, and a refusal.
    let blank = dir.join("blank.png");
    image::save_buffer(&blank, &vec![120u8; 659 * 493], 659, 493, image::ExtendedColorType::L8).expect("png");
    let stderr = run_failing(dir.path(), &["calibrate", "--json", "blank.json", "blank.png"]);
    assert!(
        stderr.contains("blank.png") && stderr.contains("no cup grid"),
        "{stderr}"
    );
    let doc: Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("blank.json")).expect("json")).expect("JSON");
    assert!(doc["images"][0]["angle_deg"].is_null() && doc["images"][0]["upper_left"].is_null());
    // The errors of `detect`.
    let stderr = run_failing(dir.path(), &["calibrate", "missing.png"]);
    assert!(stderr.contains("missing.png"), "{stderr}");
    let stderr = run_failing(dir.path(), &["calibrate", "--polarity", "grey", "turned.png"]);
    assert!(stderr.contains("grey"), "{stderr}");
}

#[test]
fn focus_command_finds_the_sharpest_frame() {
    let dir = TempDir::new("focus");
    let (scene, view) = sim::vga_scenario(4003, 1.0);
    let focus = sim::Focus::default();
    let mut names = Vec::new();
    let mut zs = Vec::new();
    for k in -3i32..=3 {
        let z = 15.0 * k as f64;
        let v = sim::VgaView {
            sigma_px: focus.sigma_px(z),
            ..view
        };
        let f = sim::render_vga(&mut Renderer::new(), &scene, &v, 10 + k as u64);
        let name = format!("z{k}.png");
        write_frame(&dir.join(&name), f.width, f.height, &f.pixels, &f.truth).expect("write");
        names.push(name);
        zs.push(format!("{z}"));
    }
    let z_arg = zs.join(",");
    let mut args = vec!["focus", "--z-um", z_arg.as_str()];
    args.extend(names.iter().map(|s| s.as_str()));
    let doc = run_json(dir.path(), &args);
    assert_eq!(keys(&doc), set(&["frames", "best"]));
    assert_eq!(doc["frames"].as_array().expect("frames").len(), 7);
    assert_eq!(doc["best"]["file"], "z0.png");
    assert_eq!(doc["best"]["z_um"], 0.0);
    let stderr = run_failing(dir.path(), &["focus", "--z-um", "0,1", "z0.png"]);
    assert!(stderr.contains("2 heights for 1 images"), "{stderr}");
}

#[test]
fn annotate_calibrate_marks_every_cup_and_the_corner() {
    let dir = TempDir::new("annotate-calibrate");
    let (png, truth) = render_vga_file(dir.path(), "full.png", 4004, Some(0.4));
    let out = run(
        dir.path(),
        &[
            "annotate",
            "--calibrate",
            "--scale",
            "1",
            "--out",
            "marked",
            png.to_str().expect("path"),
        ],
    );
    assert!(out.status.success(), "{}", text(&out.stderr));
    let img = image::open(dir.join("marked").join("full.annotated.png"))
        .expect("image")
        .to_rgb8();
    assert_eq!((img.width(), img.height()), (659, 493));
    let mark = |x: f64, y: f64, colour: [u8; 3]| img.get_pixel((x + 0.5) as u32, (y + 0.5) as u32).0 == colour;
    let corner = truth.cups.iter().find(|c| (c.row, c.col) == (0, 0)).expect("corner");
    assert!(
        mark(corner.x, corner.y, [40, 120, 255]),
        "the corner cup is marked blue"
    );
    for t in truth.cups.iter().filter(|t| t.inside(1.0) && (t.row, t.col) != (0, 0)) {
        assert!(mark(t.x, t.y, [0, 230, 0]), "no green mark at ({:.1}, {:.1})", t.x, t.y);
    }
}

#[test]
fn detect_with_dog_segmentation_on_a_full_frame() {
    let dir = TempDir::new("detect-dog");
    let (_, truth) = render_vga_file(dir.path(), "full.png", 4005, Some(0.5));
    let doc = run_json(dir.path(), &["detect", "--segmentation", "dog", "full.png"]);
    let images = check_contract(&doc, "edgefit", &["full.png"], None);
    assert_centres_match(&points(&images[0]["centres"]), &truth, 0.1, "full.png");
    let stderr = run_failing(dir.path(), &["detect", "--segmentation", "grey", "full.png"]);
    assert!(stderr.contains("grey"), "{stderr}");
}
