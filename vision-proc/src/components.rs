//! Connected components of a binary image, and boundary following.
//!
//! Components are found on runs (maximal horizontal stretches of foreground): each run is
//! joined to the 8-connected runs of the row above with union–find, and per-component
//! statistics (bounding box, area) are accumulated in a second pass over the runs. This
//! is the run-based labelling of Rosenfeld and Pfaltz (1966) in the form of He, Chao and
//! Suzuki, "A run-based two-scan labeling algorithm" (IEEE TIP 17, 2008). Work is bounded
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
    parent: Vec<u32>,
    root_blob: Vec<u32>,
    pub blobs: Vec<Blob>,
    pub max_runs: usize,
    pub max_blobs: usize,
    /// Set when the frame had more runs or components than the caps.
    pub overflow: bool,
}

impl Labeler {
    pub fn new(max_runs: usize, max_blobs: usize) -> Self {
        Self {
            runs: Vec::with_capacity(max_runs),
            parent: Vec::with_capacity(max_runs),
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
        self.blobs.clear();
        self.overflow = !runs_of(img, self.max_runs, &mut self.runs, &mut self.parent);
        // Second pass: statistics per root. Parents never point forward (a union links the
        // later root under the earlier one; path halving only shortens), so once every run
        // before k points straight at its root, k's root is its parent's parent; and a
        // component's root is its first run, whose blob is made before any other run's.
        let n = self.runs.len();
        if self.root_blob.len() < n {
            self.root_blob.resize(n, u32::MAX);
        }
        let (runs, parent, root_blob) = (&mut self.runs[..n], &mut self.parent[..n], &mut self.root_blob[..n]);
        let blobs = &mut self.blobs;
        for k in 0..n {
            let root = parent[parent[k] as usize];
            parent[k] = root;
            let r = runs[k];
            runs[k].label = root;
            let bi = if root as usize == k {
                if blobs.len() >= self.max_blobs {
                    self.overflow = true;
                    root_blob[k] = u32::MAX;
                    continue;
                }
                root_blob[k] = blobs.len() as u32;
                blobs.push(Blob {
                    x0: r.x0,
                    y0: r.y,
                    x1: r.x1 - 1,
                    y1: r.y,
                    first_run: k as u32,
                    first_x: r.x0,
                    ..Default::default()
                });
                blobs.len() - 1
            } else {
                let slot = root_blob[root as usize];
                if slot == u32::MAX {
                    // The component's blob did not fit (the overflow is already flagged).
                    continue;
                }
                slot as usize
            };
            let b = &mut blobs[bi];
            let len = (r.x1 - r.x0) as u32;
            b.x0 = b.x0.min(r.x0);
            b.x1 = b.x1.max(r.x1 - 1);
            b.y1 = r.y;
            b.area += len;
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

/// The first pass of [`Labeler::label`]: the runs of `img` row by row (as their own
/// components, `parent` their union–find forest), each joined to the 8-connected runs of
/// the row above. False when there were more than `max_runs` (the runs so far are kept).
fn runs_of(img: &BitImage, max_runs: usize, runs: &mut Vec<Run>, parent: &mut Vec<u32>) -> bool {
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
        let mut push = |x0: usize, x1: usize| -> bool {
            if runs.len() >= max_runs {
                return false;
            }
            let id = runs.len() as u32;
            runs.push(Run {
                y: y as u16,
                x0: x0 as u16,
                x1: x1 as u16,
                label: id,
            });
            parent.push(id);
            true
        };
        for (wi, &word) in row.iter().enumerate() {
            // Bits beyond the width count as background.
            let w = if wi == last { word & tail_mask } else { word };
            let left = (w << 1) | carry;
            carry = w >> 63;
            let (mut starts, mut ends) = (w & !left, !w & left);
            loop {
                if open == usize::MAX {
                    if starts == 0 {
                        break;
                    }
                    open = wi * 64 + starts.trailing_zeros() as usize;
                    starts &= starts - 1;
                } else {
                    if ends == 0 {
                        break;
                    }
                    let e = wi * 64 + ends.trailing_zeros() as usize;
                    ends &= ends - 1;
                    if !push(open, e) {
                        return false;
                    }
                    open = usize::MAX;
                }
            }
        }
        if open != usize::MAX && !push(open, img.width) {
            return false;
        }
        // Join with 8-connected runs of the row above (two-pointer sweep).
        let cur = start..runs.len();
        let (mut i, mut j) = (prev.start, cur.start);
        let parent = &mut parent[..];
        while i < prev.end && j < cur.end {
            let (p, c) = (runs[i], runs[j]);
            if p.x0 <= c.x1 && c.x0 <= p.x1 {
                let (ra, rb) = (find(parent, i as u32), find(parent, j as u32));
                if ra != rb {
                    // Keep the smaller label (the earlier, upper-left run) as root.
                    let (lo, hi) = if ra < rb { (ra, rb) } else { (rb, ra) };
                    parent[hi as usize] = lo;
                }
            }
            if p.x1 < c.x1 {
                i += 1;
            } else {
                j += 1;
            }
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
