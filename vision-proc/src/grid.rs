//! Grid completion (the paper's §III.C): order the cups of a frame into the grid and fill
//! the positions that were not measured from their row and column neighbours.

/// One cup given to the grid: its centre and whether it was measured.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GridInput {
    pub x: f64,
    pub y: f64,
    pub measured: bool,
}

/// The nominal grid in pixels.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GridSpec {
    pub pitch_x_px: f64,
    pub pitch_y_px: f64,
    pub cols: usize,
    pub rows: usize,
}

/// The result of ordering: per input, its cell (col, row) in the window, or `None` when it
/// falls outside; and the filled positions of the window's cells without a measured cup.
#[derive(Debug, Clone, Default)]
pub struct GridLayout {
    /// Per input: (col, row) inside the window.
    pub cell_of: Vec<Option<(u8, u8)>>,
    /// Filled cells: (col, row, x, y).
    pub filled: Vec<(u8, u8, f64, f64)>,
    /// Pitch vectors along a row and across rows, px.
    pub along_row: [f64; 2],
    pub across_rows: [f64; 2],
    /// Whether the pitch vectors were fitted (≥ 2 rows and ≥ 2 columns measured) or nominal.
    pub fitted: bool,
}

/// `x.round() as i32` (halves away from zero, saturating) without the libm call that
/// `round` is on baseline x86-64.
#[inline]
fn round_i32(x: f64) -> i32 {
    // NaN and huge values: the library's rounding (and `as` saturation).
    if x.is_nan() || x.abs() >= 1e9 {
        return x.round() as i32;
    }
    let i = x as i64;
    // Exact: |x| < 2⁵², so x − i is computed without rounding.
    let frac = x - i as f64;
    (i + (frac >= 0.5) as i64 - (frac <= -0.5) as i64) as i32
}

/// Orders `cups` into a `cols × rows` window around the frame centre and fills the cells
/// that have no measured cup. `angle_rad` (the grid's x axis is (cos a, sin a)) orients the
/// nominal pitch until enough cups are measured to fit it. Needs at least one measured cup;
/// otherwise nothing is filled.
pub fn complete(cups: &[GridInput], spec: &GridSpec, angle_rad: f64, frame_centre: [f64; 2], out: &mut GridLayout) {
    out.cell_of.clear();
    out.filled.clear();
    out.cell_of.resize(cups.len(), None);
    let (s, c) = angle_rad.sin_cos();
    let mut a = [c * spec.pitch_x_px, s * spec.pitch_x_px];
    let mut b = [-s * spec.pitch_y_px, c * spec.pitch_y_px];
    out.fitted = false;
    let Some(reference) = cups
        .iter()
        .filter(|q| q.measured)
        .min_by(|p, q| dist2([p.x, p.y], frame_centre).total_cmp(&dist2([q.x, q.y], frame_centre)))
        .copied()
    else {
        out.along_row = a;
        out.across_rows = b;
        return;
    };
    // Integer grid index of every cup relative to the reference, by the nominal grid.
    let index = |p: [f64; 2], a: [f64; 2], b: [f64; 2]| -> (i32, i32) {
        let d = [p[0] - reference.x, p[1] - reference.y];
        let det = a[0] * b[1] - a[1] * b[0];
        let u = (d[0] * b[1] - d[1] * b[0]) / det;
        let v = (a[0] * d[1] - a[1] * d[0]) / det;
        (round_i32(u), round_i32(v))
    };
    // Fit origin and pitch vectors p = o + u·a + v·b to the measured cups when they span
    // two rows and two columns (affine: follows rotation, scale and shear of the substrate).
    let mut m = [[0f64; 3]; 3];
    let mut rx = [0f64; 3];
    let mut ry = [0f64; 3];
    let (mut umin, mut umax, mut vmin, mut vmax) = (i32::MAX, i32::MIN, i32::MAX, i32::MIN);
    let mut n = 0;
    for q in cups.iter().filter(|q| q.measured) {
        let (u, v) = index([q.x, q.y], a, b);
        let f = [1.0, u as f64, v as f64];
        for i in 0..3 {
            for j in 0..3 {
                m[i][j] += f[i] * f[j];
            }
            rx[i] += f[i] * q.x;
            ry[i] += f[i] * q.y;
        }
        umin = umin.min(u);
        umax = umax.max(u);
        vmin = vmin.min(v);
        vmax = vmax.max(v);
        n += 1;
    }
    let mut origin = [reference.x, reference.y];
    if n >= 3 && umax > umin && vmax > vmin {
        if let (Some(sx), Some(sy)) = (solve3(m, rx), solve3(m, ry)) {
            origin = [sx[0], sy[0]];
            a = [sx[1], sy[1]];
            b = [sx[2], sy[2]];
            out.fitted = true;
        }
    } else if umax > umin {
        // One row: the direction along it is measured; keep the nominal pitch across.
        let (mut su, mut sxu, mut syu, mut suu) = (0.0, 0.0, 0.0, 0.0);
        let (mut sx, mut sy) = (0.0, 0.0);
        for q in cups.iter().filter(|q| q.measured) {
            let (u, _) = index([q.x, q.y], a, b);
            let u = u as f64;
            su += u;
            suu += u * u;
            sx += q.x;
            sy += q.y;
            sxu += q.x * u;
            syu += q.y * u;
        }
        let nn = n as f64;
        let d = nn * suu - su * su;
        a = [(nn * sxu - su * sx) / d, (nn * syu - su * sy) / d];
        origin = [(sx - a[0] * su) / nn, (sy - a[1] * su) / nn];
        let len = a[0].hypot(a[1]);
        b = [-a[1] / len * spec.pitch_y_px, a[0] / len * spec.pitch_y_px];
    }
    out.along_row = a;
    out.across_rows = b;
    // The window: the cells around the one under the frame centre.
    let (cu, cv) = index(frame_centre, a, b);
    let (u0, v0) = (cu - (spec.cols as i32 - 1) / 2, cv - (spec.rows as i32 - 1) / 2);
    let in_window = |u: i32, v: i32| u >= u0 && v >= v0 && u < u0 + spec.cols as i32 && v < v0 + spec.rows as i32;
    let mut occupied = [[false; 8]; 8];
    for (k, q) in cups.iter().enumerate() {
        let (u, v) = index([q.x, q.y], a, b);
        if in_window(u, v) {
            let (col, row) = ((u - u0) as u8, (v - v0) as u8);
            out.cell_of[k] = Some((col, row));
            if q.measured && (col as usize) < 8 && (row as usize) < 8 {
                occupied[row as usize][col as usize] = true;
            }
        }
    }
    for row in 0..spec.rows.min(8) {
        for col in 0..spec.cols.min(8) {
            if occupied[row][col] {
                continue;
            }
            let (u, v) = (u0 + col as i32, v0 + row as i32);
            let model = |u: i32, v: i32| {
                [
                    origin[0] + u as f64 * a[0] + v as f64 * b[0],
                    origin[1] + u as f64 * a[1] + v as f64 * b[1],
                ]
            };
            let want = model(u, v);
            // x from the same column, y from the same row (moved along the grid vectors),
            // the model where that row or column has no measured cup.
            let (mut sx, mut nx, mut sy, mut ny) = (0.0, 0, 0.0, 0);
            for q in cups.iter().filter(|q| q.measured) {
                let (qu, qv) = index([q.x, q.y], a, b);
                let shift = model(u, v);
                let at = model(qu, qv);
                if qu == u {
                    sx += q.x + shift[0] - at[0];
                    nx += 1;
                }
                if qv == v {
                    sy += q.y + shift[1] - at[1];
                    ny += 1;
                }
            }
            let x = if nx > 0 { sx / nx as f64 } else { want[0] };
            let y = if ny > 0 { sy / ny as f64 } else { want[1] };
            out.filled.push((col as u8, row as u8, x, y));
        }
    }
}

fn dist2(p: [f64; 2], q: [f64; 2]) -> f64 {
    (p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2)
}

/// Solves the 3 × 3 system m·x = r by Cramer's rule; `None` when it is singular.
fn solve3(m: [[f64; 3]; 3], r: [f64; 3]) -> Option<[f64; 3]> {
    let det = |m: &[[f64; 3]; 3]| {
        m[0][0] * (m[1][1] * m[2][2] - m[1][2] * m[2][1]) - m[0][1] * (m[1][0] * m[2][2] - m[1][2] * m[2][0])
            + m[0][2] * (m[1][0] * m[2][1] - m[1][1] * m[2][0])
    };
    let d = det(&m);
    if d.abs() < 1e-9 {
        return None;
    }
    let mut x = [0.0; 3];
    for (k, xk) in x.iter_mut().enumerate() {
        let mut mk = m;
        for i in 0..3 {
            mk[i][k] = r[i];
        }
        *xk = det(&mk) / d;
    }
    Some(x)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_i32_is_round() {
        let mut x = -7.25f64;
        while x < 7.3 {
            for y in [
                x,
                x + 1e-12,
                x - 1e-12,
                0.49999999999999994,
                -0.49999999999999994,
                2.5,
                -2.5,
            ] {
                assert_eq!(round_i32(y), y.round() as i32, "{y}");
            }
            x += 0.125;
        }
        for y in [f64::NAN, 1e300, -1e300, 3e9] {
            assert_eq!(round_i32(y), y.round() as i32, "{y}");
        }
    }

    const SPEC: GridSpec = GridSpec {
        pitch_x_px: 44.0,
        pitch_y_px: 15.0,
        cols: 3,
        rows: 3,
    };

    fn grid(skip: &[(usize, usize)], angle: f64) -> Vec<GridInput> {
        let (s, c) = angle.sin_cos();
        let mut v = Vec::new();
        for r in 0..3 {
            for col in 0..3 {
                let (u, w) = (col as f64 - 1.0, r as f64 - 1.0);
                let p = [65.5 + c * 44.0 * u - s * 15.0 * w, 22.0 + s * 44.0 * u + c * 15.0 * w];
                v.push(GridInput {
                    x: p[0],
                    y: p[1],
                    measured: !skip.contains(&(col, r)),
                });
            }
        }
        v
    }

    #[test]
    fn fills_missing_cells_from_neighbours() {
        let angle = 0.8f64.to_radians();
        let cups = grid(&[(0, 0), (2, 1), (1, 2)], angle);
        let mut out = GridLayout::default();
        complete(&cups, &SPEC, 0.0, [65.5, 22.0], &mut out);
        assert!(out.fitted);
        assert_eq!(out.filled.len(), 3);
        for &(col, row, x, y) in &out.filled {
            let truth = cups[row as usize * 3 + col as usize];
            assert!((x - truth.x).abs() < 1e-6 && (y - truth.y).abs() < 1e-6, "{col},{row}");
        }
        for (k, cell) in out.cell_of.iter().enumerate() {
            assert_eq!(*cell, Some(((k % 3) as u8, (k / 3) as u8)));
        }
    }

    #[test]
    fn three_cups_on_a_diagonal_are_enough() {
        let cups: Vec<_> = grid(&[], 0.0)
            .into_iter()
            .enumerate()
            .map(|(k, mut q)| {
                q.measured = k % 4 == 0;
                q
            })
            .collect();
        let mut out = GridLayout::default();
        complete(&cups, &SPEC, 0.0, [65.5, 22.0], &mut out);
        assert_eq!(out.filled.len(), 6);
        for &(col, row, x, y) in &out.filled {
            let truth = cups[row as usize * 3 + col as usize];
            assert!((x - truth.x).abs() < 1e-6 && (y - truth.y).abs() < 1e-6);
        }
    }

    #[test]
    fn nothing_measured_fills_nothing() {
        let cups = grid(
            &[(0, 0), (1, 0), (2, 0), (0, 1), (1, 1), (2, 1), (0, 2), (1, 2), (2, 2)],
            0.0,
        );
        let mut out = GridLayout::default();
        complete(&cups, &SPEC, 0.0, [65.5, 22.0], &mut out);
        assert!(out.filled.is_empty());
    }
}
