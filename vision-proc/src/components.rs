//! Connected components of a binary image, and boundary following.
//!
//! Components are found on runs (maximal horizontal stretches of foreground): each run is
//! joined to the 8-connected runs of the row above with union–find over provisional
//! labels (a run that touches a run above takes its label), the statistics (bounding box,
//! area) are gathered per label as the runs are found, and a second pass over the labels,
//! far fewer than the runs, adds them up per component. This is the run-based labelling of
//! Rosenfeld and Pfaltz (1966) in the form of He, Chao and Suzuki, "A run-based two-scan
//! labeling algorithm" (IEEE TIP 17, 2008), with its second scan over labels. Work is bounded
//! by `max_runs`: a frame with more runs (noise, a checkerboard) is reported as
//! overflowing instead of being labelled slowly.

use crate::binary::BitImage;

#[derive(Debug, Clone, Copy, Default)]
struct Run {
    y: u16,
    x0: u16,
    /// One past the last pixel.
    x1: u16,
    label: u32,
}

/// A connected component's statistics.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Blob {
    /// Bounding box, inclusive pixel indices.
    pub x0: u16,
    pub y0: u16,
    pub x1: u16,
    pub y1: u16,
    pub area: u32,
    /// Index into the run list of the component's first (top-left) run.
    pub first_run: u32,
    /// Left end of that run: with `y0`, the component's top-most, left-most pixel, where
    /// boundary following starts.
    pub first_x: u16,
}

impl Blob {
    pub fn width(&self) -> u32 {
        (self.x1 - self.x0) as u32 + 1
    }
    pub fn height(&self) -> u32 {
        (self.y1 - self.y0) as u32 + 1
    }
    pub fn touches_border(&self, width: usize, height: usize) -> bool {
        self.x0 == 0 || self.y0 == 0 || self.x1 as usize + 1 >= width || self.y1 as usize + 1 >= height
    }
    /// The centre of the bounding box in image coordinates (origin at a pixel's centre).
    pub fn box_centre(&self) -> [f64; 2] {
        [
            (self.x0 as f64 + self.x1 as f64) / 2.0,
            (self.y0 as f64 + self.y1 as f64) / 2.0,
        ]
    }
}

/// Labels components; owns its scratch buffers.
#[derive(Debug, Clone)]
pub struct Labeler {
    runs: Vec<Run>,
    /// The union–find forest of the provisional labels (one per run that joined nothing
    /// above it), and each label's statistics over its own runs.
    parent: Vec<u32>,
    stats: Vec<Blob>,
    root_blob: Vec<u32>,
    pub blobs: Vec<Blob>,
    pub max_runs: usize,
    pub max_blobs: usize,
    /// Set when the frame had more runs or components than the caps.
    pub overflow: bool,
}

/// A run's label before the sweep has joined it to the row above.
const NO_LABEL: u32 = u32::MAX;

impl Labeler {
    pub fn new(max_runs: usize, max_blobs: usize) -> Self {
        Self {
            runs: Vec::with_capacity(max_runs),
            parent: Vec::with_capacity(max_runs),
            stats: Vec::with_capacity(max_runs),
            root_blob: Vec::with_capacity(max_runs),
            blobs: Vec::with_capacity(max_blobs),
            max_runs,
            max_blobs,
            overflow: false,
        }
    }

    /// Labels the 8-connected components of `img`. Results are in `self.blobs`, in order of
    /// their first run (top to bottom, left to right).
    pub fn label(&mut self, img: &BitImage) {
        self.runs.clear();
        self.parent.clear();
        self.stats.clear();
        self.blobs.clear();
        self.overflow = !runs_of(img, self.max_runs, &mut self.runs, &mut self.parent, &mut self.stats);
        // Second pass, over the labels (far fewer than the runs): each label's statistics
        // into its root's blob. Parents never point forward (a union links the later root
        // under the earlier one; path halving only shortens), so once every label before l
        // points straight at its root, l's root is its parent's parent; and a component's
        // root is the label of its first run, whose blob is made before any other label's.
        let n = self.parent.len();
        if self.root_blob.len() < n {
            self.root_blob.resize(n, u32::MAX);
        }
        let (parent, stats, root_blob) = (&mut self.parent[..n], &self.stats[..n], &mut self.root_blob[..n]);
        let blobs = &mut self.blobs;
        for l in 0..n {
            let root = parent[parent[l] as usize];
            parent[l] = root;
            let s = stats[l];
            if root as usize == l {
                if blobs.len() >= self.max_blobs {
                    self.overflow = true;
                    root_blob[l] = u32::MAX;
                    continue;
                }
                root_blob[l] = blobs.len() as u32;
                blobs.push(s);
                continue;
            }
            let slot = root_blob[root as usize];
            if slot == u32::MAX {
                // The component's blob did not fit (the overflow is already flagged).
                continue;
            }
            let b = &mut blobs[slot as usize];
            b.x0 = b.x0.min(s.x0);
            b.x1 = b.x1.max(s.x1);
            b.y1 = b.y1.max(s.y1);
            b.area += s.area;
        }
    }
}

/// The root of `a` in the union–find forest, halving the path on the way.
#[inline(always)]
fn find(parent: &mut [u32], mut a: u32) -> u32 {
    while parent[a as usize] != a {
        let p = parent[a as usize];
        parent[a as usize] = parent[p as usize];
        a = p;
    }
    a
}

/// The first pass of [`Labeler::label`]: the runs of `img` row by row, each joined to the
/// 8-connected runs of the row above: it takes the label of the first it touches (uniting
/// the labels of the others with it); a run that touches none starts a label of its own
/// (`parent` the labels' union–find forest). Every run's pixels go to its label's
/// statistics (`stats`). False when there were more than `max_runs` runs (the runs so far
/// are kept; those of the row that overflowed are not joined).
fn runs_of(img: &BitImage, max_runs: usize, runs: &mut Vec<Run>, parent: &mut Vec<u32>, stats: &mut Vec<Blob>) -> bool {
    let mut prev = 0..0usize;
    let tail_mask = if img.width.is_multiple_of(64) {
        !0u64
    } else {
        (1u64 << (img.width % 64)) - 1
    };
    for y in 0..img.height {
        let start = runs.len();
        let row = img.row(y);
        // Run starts and ends from the bit transitions of each word: a start where a pixel
        // is set and its left neighbour is not, an end (one past) where a pixel is clear
        // and its left neighbour set. They alternate along the row.
        let last = row.len() - 1;
        let mut carry = 0u64;
        let mut open = usize::MAX;
        let mut full = false;
        let mut push = |x0: usize, x1: usize| -> bool {
            if runs.len() >= max_runs {
                return false;
            }
            runs.push(Run {
                y: y as u16,
                x0: x0 as u16,
                x1: x1 as u16,
                label: NO_LABEL,
            });
            true
        };
        'words: for (wi, &word) in row.iter().enumerate() {
            // Bits beyond the width count as background.
            let w = if wi == last { word & tail_mask } else { word };
            let left = (w << 1) | carry;
            carry = w >> 63;
            let (mut starts, mut ends) = (w & !left, !w & left);
            // The run open from the word before ends at this word's first end (or goes on
            // through it); then the k-th start here pairs with the k-th end; a start left
            // over opens a run into the next word.
            if open != usize::MAX && ends != 0 {
                let e = wi * 64 + ends.trailing_zeros() as usize;
                ends &= ends - 1;
                if !push(open, e) {
                    full = true;
                    break 'words;
                }
                open = usize::MAX;
            }
            while starts != 0 && ends != 0 {
                let (s, e) = (starts.trailing_zeros() as usize, ends.trailing_zeros() as usize);
                starts &= starts - 1;
                ends &= ends - 1;
                if !push(wi * 64 + s, wi * 64 + e) {
                    full = true;
                    break 'words;
                }
            }
            if starts != 0 {
                open = wi * 64 + starts.trailing_zeros() as usize;
            }
        }
        if !full && open != usize::MAX && !push(open, img.width) {
            full = true;
        }
        let cur = start..runs.len();
        if !full {
            // Join with 8-connected runs of the row above (two-pointer sweep).
            let (mut i, mut j) = (prev.start, cur.start);
            let parent = &mut parent[..];
            while i < prev.end && j < cur.end {
                let (p, c) = (runs[i], runs[j]);
                if p.x0 <= c.x1 && c.x0 <= p.x1 {
                    let rp = find(parent, p.label);
                    runs[j].label = if c.label == NO_LABEL {
                        rp
                    } else {
                        let rc = find(parent, c.label);
                        // Keep the smaller label (the earlier, upper-left run's) as root.
                        let (lo, hi) = if rp < rc { (rp, rc) } else { (rc, rp) };
                        parent[hi as usize] = lo;
                        lo
                    };
                }
                if p.x1 < c.x1 {
                    i += 1;
                } else {
                    j += 1;
                }
            }
        }
        // Labels for the runs that joined nothing; every run's pixels to its label.
        for (k, r) in runs[cur.clone()].iter_mut().enumerate() {
            let len = (r.x1 - r.x0) as u32;
            if r.label == NO_LABEL {
                r.label = parent.len() as u32;
                parent.push(r.label);
                stats.push(Blob {
                    x0: r.x0,
                    y0: r.y,
                    x1: r.x1 - 1,
                    y1: r.y,
                    area: len,
                    first_run: (cur.start + k) as u32,
                    first_x: r.x0,
                });
            } else {
                let s = &mut stats[r.label as usize];
                s.x0 = s.x0.min(r.x0);
                s.x1 = s.x1.max(r.x1 - 1);
                s.y1 = r.y;
                s.area += len;
            }
        }
        if full {
            return false;
        }
        prev = cur;
    }
    true
}

/// Moore-neighbour tracing of the outer boundary of the component containing the
/// foreground pixel `start`, which must be its top-most, left-most pixel (as a component's
/// first run gives). Boundary pixels are appended to `out` in clockwise order, at most
/// `max_len` of them; returns false when the cap was hit. Jacob's stopping criterion
/// (re-entering the start pixel from the first direction) makes it terminate on any shape,
/// given that start pixel (a component's [`Blob::first_x`], [`Blob::y0`]); the cap bounds it
/// regardless.
pub fn trace_boundary(img: &BitImage, start: (usize, usize), out: &mut Vec<(u16, u16)>, max_len: usize) -> bool {
    // Neighbours clockwise starting west: W, NW, N, NE, E, SE, S, SW.
    const DX: [i32; 8] = [-1, -1, 0, 1, 1, 1, 0, -1];
    const DY: [i32; 8] = [0, -1, -1, -1, 0, 1, 1, 1];
    let fg = |x: i32, y: i32| x >= 0 && y >= 0 && img.get(x as usize, y as usize);
    let (sx, sy) = (start.0 as i32, start.1 as i32);
    out.push((start.0 as u16, start.1 as u16));
    // Coming into the start pixel from the west (its west neighbour is background).
    let (mut x, mut y) = (sx, sy);
    let mut dir = 0usize; // direction we look first: from the backtrack position
    let mut first_move: Option<usize> = None;
    loop {
        let mut found = None;
        for k in 0..8 {
            let d = (dir + k) % 8;
            if fg(x + DX[d], y + DY[d]) {
                found = Some(d);
                break;
            }
        }
        let Some(d) = found else {
            return true; // a single isolated pixel
        };
        if x == sx && y == sy {
            match first_move {
                None => first_move = Some(d),
                Some(f) if f == d => return true,
                _ => {}
            }
        }
        x += DX[d];
        y += DY[d];
        if x == sx && y == sy {
            // Continue: the stop test is made when leaving the start pixel.
        } else {
            if out.len() >= max_len {
                return false;
            }
            out.push((x as u16, y as u16));
        }
        // Backtrack: start the next search from the neighbour after the one we came from.
        dir = (d + 6) % 8;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::binary::threshold;

    fn image(rows: &[&str]) -> BitImage {
        let (w, h) = (rows[0].len(), rows.len());
        let px: Vec<u8> = rows
            .iter()
            .flat_map(|r| r.bytes().map(|b| if b == b'#' { 255 } else { 0 }))
            .collect();
        let mut img = BitImage::with_capacity(w, h);
        threshold(&px, w, h, 127, true, &mut img);
        img
    }

    #[test]
    fn labels_components_with_statistics() {
        let img = image(&["##....#.", "##...##.", "....#...", "........", ".###...."]);
        let mut l = Labeler::new(64, 16);
        l.label(&img);
        assert!(!l.overflow);
        assert_eq!(l.blobs.len(), 3);
        let a = l.blobs[0];
        assert_eq!((a.x0, a.y0, a.x1, a.y1, a.area), (0, 0, 1, 1, 4));
        assert_eq!(a.box_centre(), [0.5, 0.5]);
        let b = l.blobs[1]; // 8-connected diagonal chain
        assert_eq!((b.x0, b.y0, b.x1, b.y1, b.area), (4, 0, 6, 2, 4));
        let c = l.blobs[2];
        assert_eq!((c.x0, c.y0, c.x1, c.y1, c.area), (1, 4, 3, 4, 3));
        assert_eq!(c.first_run, l.runs.iter().position(|r| r.y == 4).expect("run") as u32);
    }

    #[test]
    fn runs_match_a_bit_by_bit_scan() {
        let mut state = 0x9e37_79b9_7f4a_7c15u64;
        for &w in &[1usize, 5, 63, 64, 65, 70, 127, 128, 132, 200] {
            for density in [1u64, 4, 7] {
                let h = 9;
                let px: Vec<u8> = (0..w * h)
                    .map(|_| {
                        state ^= state << 13;
                        state ^= state >> 7;
                        state ^= state << 17;
                        if state % 8 < density {
                            255
                        } else {
                            0
                        }
                    })
                    .collect();
                for above in [true, false] {
                    let mut img = BitImage::with_capacity(w, h);
                    threshold(&px, w, h, 127, above, &mut img);
                    let mut want = Vec::new();
                    for y in 0..h {
                        let mut x = 0;
                        while x < w {
                            if img.get(x, y) {
                                let s = x;
                                while x < w && img.get(x, y) {
                                    x += 1;
                                }
                                want.push((y as u16, s as u16, x as u16));
                            } else {
                                x += 1;
                            }
                        }
                    }
                    let mut l = Labeler::new(8192, 8192);
                    l.label(&img);
                    let got: Vec<_> = l.runs.iter().map(|r| (r.y, r.x0, r.x1)).collect();
                    assert_eq!(got, want, "w {w} density {density} above {above}");
                    let area: u32 = l.blobs.iter().map(|b| b.area).sum();
                    assert_eq!(area as usize, img.count_ones());
                }
            }
        }
    }

    /// Components by flood fill, 8-connected, in order of their first pixel (raster order).
    fn flood_blobs(img: &BitImage) -> Vec<(u16, u16, u16, u16, u32, u16)> {
        let (w, h) = (img.width, img.height);
        let mut seen = vec![false; w * h];
        let mut out = Vec::new();
        for y0 in 0..h {
            for x0 in 0..w {
                if !img.get(x0, y0) || seen[y0 * w + x0] {
                    continue;
                }
                let (mut bx0, mut bx1, mut by1, mut area) = (x0, x0, y0, 0u32);
                let mut stack = vec![(x0, y0)];
                seen[y0 * w + x0] = true;
                while let Some((x, y)) = stack.pop() {
                    area += 1;
                    (bx0, bx1, by1) = (bx0.min(x), bx1.max(x), by1.max(y));
                    for dy in -1i32..=1 {
                        for dx in -1i32..=1 {
                            let (nx, ny) = (x as i32 + dx, y as i32 + dy);
                            if nx < 0 || ny < 0 || nx >= w as i32 || ny >= h as i32 {
                                continue;
                            }
                            let (nx, ny) = (nx as usize, ny as usize);
                            if img.get(nx, ny) && !seen[ny * w + nx] {
                                seen[ny * w + nx] = true;
                                stack.push((nx, ny));
                            }
                        }
                    }
                }
                out.push((bx0 as u16, y0 as u16, bx1 as u16, by1 as u16, area, x0 as u16));
            }
        }
        out
    }

    #[test]
    fn components_match_a_flood_fill() {
        let mut state = 0x2545_f491_4f6c_dd1du64;
        for round in 0..400 {
            let (w, h) = (1 + (round * 7) % 140, 1 + (round * 3) % 40);
            let density = [2u64, 4, 5, 6][round % 4];
            let px: Vec<u8> = (0..w * h)
                .map(|_| {
                    state ^= state << 13;
                    state ^= state >> 7;
                    state ^= state << 17;
                    if state % 10 < density {
                        255
                    } else {
                        0
                    }
                })
                .collect();
            let mut img = BitImage::with_capacity(w, h);
            threshold(&px, w, h, 127, true, &mut img);
            let mut l = Labeler::new(1 << 16, 1 << 16);
            l.label(&img);
            assert!(!l.overflow);
            let got: Vec<_> = l
                .blobs
                .iter()
                .map(|b| (b.x0, b.y0, b.x1, b.y1, b.area, b.first_x))
                .collect();
            assert_eq!(got, flood_blobs(&img), "round {round} ({w} × {h})");
        }
    }

    #[test]
    fn u_shape_merges_late() {
        let img = image(&["#...#", "#...#", "#####"]);
        let mut l = Labeler::new(64, 16);
        l.label(&img);
        assert_eq!(l.blobs.len(), 1);
        assert_eq!(l.blobs[0].area, 9);
    }

    #[test]
    fn caps_bound_the_work() {
        let rows: Vec<String> = (0..8)
            .map(|y| (0..16).map(|x| if (x + y) % 2 == 0 { '#' } else { '.' }).collect())
            .collect();
        let refs: Vec<&str> = rows.iter().map(String::as_str).collect();
        let img = image(&refs);
        let mut l = Labeler::new(10, 4);
        l.label(&img);
        assert!(l.overflow);
        assert!(l.blobs.len() <= 4);
    }

    #[test]
    fn traces_a_rectangle_boundary() {
        let img = image(&["......", ".####.", ".####.", ".####.", "......"]);
        let mut out = Vec::new();
        assert!(trace_boundary(&img, (1, 1), &mut out, 100));
        assert_eq!(out.len(), 10); // perimeter pixels of a 4 × 3 block
        assert!(out.contains(&(4, 3)) && out.contains(&(1, 3)) && !out.contains(&(2, 2)));
    }

    #[test]
    fn traces_single_pixel_and_caps() {
        let img = image(&["...", ".#.", "..."]);
        let mut out = Vec::new();
        assert!(trace_boundary(&img, (1, 1), &mut out, 100));
        assert_eq!(out, vec![(1, 1)]);
        let big = image(&["########", "########", "########"]);
        let mut out = Vec::new();
        assert!(!trace_boundary(&big, (0, 0), &mut out, 5));
        assert_eq!(out.len(), 5);
    }
}
