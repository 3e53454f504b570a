//! Golden-image regression of `edgefit`: four fixed rendered frames, their measured and filled
//! centres (rounded to 1e-3 px) and statuses, against `tests/golden/edgefit.json`.
//!
//! After an intended change of the results, regenerate the file and review its diff:
//!
//! ```text
//! UPDATE_GOLDEN=1 cargo test --release -p vision-proc --test golden
//! ```

use serde::{Deserialize, Serialize};
use sim::{render_preset, Preset, Renderer};
use std::path::{Path, PathBuf};
use vision_proc::{CupStatus, Detector, DetectorConfig};

/// Largest difference of a coordinate that still counts as equal, px: floating-point noise
/// across machines and compilers, not a change of the method.
const TOLERANCE_PX: f64 = 2e-3;

const REGENERATE: &str = "UPDATE_GOLDEN=1 cargo test --release -p vision-proc --test golden";

const FRAMES: [(Preset, u64); 4] = [
    (Preset::Clean, 11),
    (Preset::LowContrast, 12),
    (Preset::Dark, 13),
    (Preset::Defects, 14),
];

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
struct GoldenFile {
    algo: String,
    regenerate: String,
    frames: Vec<GoldenFrame>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
struct GoldenFrame {
    preset: String,
    seed: u64,
    cups: Vec<GoldenCup>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
struct GoldenCup {
    /// "measured" or "filled".
    status: String,
    /// (col, row) in the 3 × 3 window, if inside it.
    cell: Option<[u8; 2]>,
    x: f64,
    y: f64,
}

impl std::fmt::Display for GoldenCup {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let cell = self
            .cell
            .map_or("outside the window".to_string(), |[c, r]| format!("cell ({c}, {r})"));
        write!(f, "{:8} {cell:18} ({:.3}, {:.3})", self.status, self.x, self.y)
    }
}

fn golden_path() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/golden/edgefit.json")
}

fn round3(v: f64) -> f64 {
    let r = (v * 1000.0).round() / 1000.0;
    if r == 0.0 {
        0.0 // no "-0.0" in the file
    } else {
        r
    }
}

fn current() -> GoldenFile {
    let mut renderer = Renderer::new();
    let frames = FRAMES
        .iter()
        .map(|&(preset, seed)| {
            let f = render_preset(&mut renderer, preset, seed, seed);
            // A fresh detector per frame: the answer must not depend on the order of frames.
            let mut det = Detector::new(DetectorConfig::default());
            let d = det.detect(&f.pixels, f.width, f.height).expect("detect");
            let mut cups: Vec<GoldenCup> = d
                .cups
                .iter()
                .filter_map(|c| {
                    let status = match c.status {
                        CupStatus::Measured => "measured",
                        CupStatus::Filled => "filled",
                        CupStatus::Rejected => return None,
                    };
                    Some(GoldenCup {
                        status: status.to_string(),
                        cell: c.cell.map(|(col, row)| [col, row]),
                        x: round3(c.x),
                        y: round3(c.y),
                    })
                })
                .collect();
            // Independent of the order in which the detector reports them.
            cups.sort_by(|a, b| {
                (a.cell.map(|[c, r]| [r, c]), &a.status)
                    .cmp(&(b.cell.map(|[c, r]| [r, c]), &b.status))
                    .then(a.y.total_cmp(&b.y))
                    .then(a.x.total_cmp(&b.x))
            });
            GoldenFrame {
                preset: preset.name().to_string(),
                seed,
                cups,
            }
        })
        .collect();
    GoldenFile {
        algo: "edgefit".to_string(),
        regenerate: REGENERATE.to_string(),
        frames,
    }
}

fn same(a: &GoldenCup, b: &GoldenCup) -> bool {
    a.status == b.status && a.cell == b.cell && (a.x - b.x).abs() <= TOLERANCE_PX && (a.y - b.y).abs() <= TOLERANCE_PX
}

/// Lines describing how `now` differs from `golden`; empty when they agree.
fn diff(golden: &GoldenFile, now: &GoldenFile) -> Vec<String> {
    let mut out = Vec::new();
    if golden.algo != now.algo {
        out.push(format!("algo: golden {:?}, now {:?}", golden.algo, now.algo));
    }
    let key = |f: &GoldenFrame| (f.preset.clone(), f.seed);
    for g in &golden.frames {
        if !now.frames.iter().any(|n| key(n) == key(g)) {
            out.push(format!("frame {} seed {}: in the golden file only", g.preset, g.seed));
        }
    }
    for n in &now.frames {
        let Some(g) = golden.frames.iter().find(|g| key(g) == key(n)) else {
            out.push(format!("frame {} seed {}: not in the golden file", n.preset, n.seed));
            continue;
        };
        let mut lines = Vec::new();
        let mut used = vec![false; n.cups.len()];
        for gc in &g.cups {
            // The same status and cell, nearest position.
            let candidate = n
                .cups
                .iter()
                .enumerate()
                .filter(|(i, nc)| !used[*i] && nc.status == gc.status && nc.cell == gc.cell)
                .min_by(|(_, a), (_, b)| {
                    let da = (a.x - gc.x).hypot(a.y - gc.y);
                    let db = (b.x - gc.x).hypot(b.y - gc.y);
                    da.total_cmp(&db)
                });
            match candidate {
                Some((i, nc)) if same(gc, nc) => used[i] = true,
                Some((i, nc)) => {
                    used[i] = true;
                    lines.push(format!(
                        "  moved    {gc}  ->  ({:.3}, {:.3})  [dx {:+.4}, dy {:+.4}]",
                        nc.x,
                        nc.y,
                        nc.x - gc.x,
                        nc.y - gc.y
                    ));
                }
                None => lines.push(format!("  - golden {gc}")),
            }
        }
        for (i, nc) in n.cups.iter().enumerate() {
            if !used[i] {
                lines.push(format!("  + now    {nc}"));
            }
        }
        if !lines.is_empty() {
            out.push(format!("frame {} seed {}:", n.preset, n.seed));
            out.extend(lines);
        }
    }
    out
}

/// Pretty JSON with one cup per line, so that a regenerated file's diff is easy to review.
fn to_json(g: &GoldenFile) -> String {
    let s = |v: &str| serde_json::to_string(v).expect("string");
    let mut out = format!(
        "{{\n  \"algo\": {},\n  \"regenerate\": {},\n  \"frames\": [\n",
        s(&g.algo),
        s(&g.regenerate)
    );
    for (i, f) in g.frames.iter().enumerate() {
        out += &format!(
            "    {{\n      \"preset\": {},\n      \"seed\": {},\n      \"cups\": [\n",
            s(&f.preset),
            f.seed
        );
        for (j, c) in f.cups.iter().enumerate() {
            let line = serde_json::to_string(c).expect("cup");
            out += &format!("        {line}{}\n", if j + 1 < f.cups.len() { "," } else { "" });
        }
        out += &format!("      ]\n    }}{}\n", if i + 1 < g.frames.len() { "," } else { "" });
    }
    out + "  ]\n}\n"
}

#[test]
fn edgefit_matches_the_golden_file() {
    let path = golden_path();
    let now = current();
    if std::env::var("UPDATE_GOLDEN").is_ok_and(|v| v == "1") {
        std::fs::create_dir_all(path.parent().expect("parent")).expect("create tests/golden");
        let text = to_json(&now);
        let back: GoldenFile = serde_json::from_str(&text).expect("the written file parses");
        assert_eq!(back, now, "the written file round-trips");
        std::fs::write(&path, text).expect("write the golden file");
        println!("UPDATE_GOLDEN=1: wrote {}", path.display());
        return;
    }
    let text = std::fs::read_to_string(&path).unwrap_or_else(|e| {
        panic!(
            "cannot read the golden file {} ({e}).\nGenerate it with:\n    {REGENERATE}",
            path.display()
        )
    });
    let golden: GoldenFile = serde_json::from_str(&text).unwrap_or_else(|e| {
        panic!(
            "the golden file {} is not valid ({e}).\nRegenerate it with:\n    {REGENERATE}",
            path.display()
        )
    });
    let lines = diff(&golden, &now);
    assert!(
        lines.is_empty(),
        "edgefit results differ from the golden file {} (tolerance {TOLERANCE_PX} px):\n{}\n\n\
         If the change is intended, regenerate the file and review its diff:\n    {REGENERATE}",
        path.display(),
        lines.join("\n")
    );
}

#[test]
fn the_golden_frames_are_meaningful() {
    // The file is worth keeping only if the frames exercise what it guards: nine positions
    // each, measured on the clean and dark frames, and some filling on the defect frame.
    let now = current();
    for f in &now.frames {
        let in_window = f.cups.iter().filter(|c| c.cell.is_some()).count();
        assert_eq!(in_window, 9, "{} seed {}: {:?}", f.preset, f.seed, f.cups);
    }
    let count = |i: usize, status: &str| now.frames[i].cups.iter().filter(|c| c.status == status).count();
    assert_eq!(count(0, "measured"), 9, "clean");
    assert_eq!(count(2, "measured"), 9, "dark");
    assert!(count(3, "filled") >= 1, "defects: a refused cup filled from the grid");
}

#[test]
fn the_diff_reports_changes() {
    let golden = current();
    assert!(diff(&golden, &golden).is_empty());
    let mut now = golden.clone();
    now.frames[0].cups[0].x += 1.5 * TOLERANCE_PX;
    now.frames[1].cups[0].status = "filled".into();
    now.frames[2].cups.pop();
    let lines = diff(&golden, &now);
    let text = lines.join("\n");
    assert!(text.contains("moved"), "{text}");
    assert!(text.contains("- golden"), "{text}");
    assert!(text.contains("+ now"), "{text}");
    let mut within = golden.clone();
    within.frames[3].cups[0].y -= 0.5 * TOLERANCE_PX;
    assert!(diff(&golden, &within).is_empty());
}
