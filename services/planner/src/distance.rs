//! Exact Euclidean distance transform of the blocking cells (Felzenszwalb and Huttenlocher 2012).
//!
//! `DistanceField` stores, for every cell centre, the distance to the nearest blocking cell centre. Queries
//! at arbitrary points return a *lower bound* on the distance from the point to the nearest blocking cell
//! square, so that a clearance computed from it is conservative (obstacles are treated as squares).

use crate::grid::Grid;

/// Distances larger than any map; used where the grid has no blocking cell at all.
const FAR: f64 = 1.0e9;

#[derive(Debug, Clone)]
pub struct DistanceField {
    width: usize,
    height: usize,
    resolution_m: f64,
    /// Distance (m) from each cell centre to the nearest blocking cell centre, 0 on blocking cells, in
    /// a one-cell frame of zeros (outside the map is blocking), (width + 2) x (height + 2): the point
    /// query reads the neighbours of an in-map cell without a bounds test each.
    framed_dist_m: Vec<f64>,
    grid: Grid,
    /// The grid's origin and its rotation, cached: the local planner queries the field about a hundred
    /// thousand times per tick, and `Grid::world_to_map` recomputes the sin/cos.
    origin_xy_m: [f64; 2],
    origin_sin_cos: (f64, f64),
    /// Per row, the number of blocking cells left of each column (width + 1 entries per row): a row
    /// interval is checked for blocking cells in O(1).
    blocking_prefix: Vec<u32>,
}

/// 1-D squared-distance transform of `f` (lower envelope of parabolas), written into `d`.
fn edt_1d(f: &[f64], d: &mut [f64], v: &mut [usize], z: &mut [f64]) {
    let n = f.len();
    if n == 0 {
        return;
    }
    let mut k = 0usize;
    v[0] = 0;
    z[0] = f64::NEG_INFINITY;
    z[1] = f64::INFINITY;
    for q in 1..n {
        loop {
            let p = v[k];
            let s =
                ((f[q] + (q * q) as f64) - (f[p] + (p * p) as f64)) / (2.0 * (q as f64 - p as f64));
            if s <= z[k] && k > 0 {
                k -= 1;
            } else {
                k += 1;
                v[k] = q;
                z[k] = s;
                z[k + 1] = f64::INFINITY;
                break;
            }
        }
    }
    k = 0;
    for (q, dq) in d.iter_mut().enumerate() {
        while z[k + 1] < q as f64 {
            k += 1;
        }
        let p = v[k];
        let dx = q as f64 - p as f64;
        *dq = dx * dx + f[p];
    }
}

/// `x.floor() as i64` without the libm call (no SSE4.1 `roundsd` in the baseline x86-64 target), for
/// finite |x| < 2^63; NaN gives 0 as the cast does.
#[inline]
fn floor_i64(x: f64) -> i64 {
    let t = x as i64;
    t - i64::from((t as f64) > x)
}

impl DistanceField {
    pub fn new(grid: &Grid) -> Self {
        let (w, h) = (grid.width(), grid.height());
        // A one-cell blocking frame around the map: outside the map counts as an obstacle.
        let (pw, ph) = (w + 2, h + 2);
        let big = FAR * FAR;
        // Squared distances in cells; a huge but finite value where there is no obstacle keeps the
        // parabola intersections well defined.
        let mut sq = vec![0.0; pw * ph];
        for iy in 0..h {
            for ix in 0..w {
                if !grid.cells()[iy * w + ix].is_blocking() {
                    sq[(iy + 1) * pw + ix + 1] = big;
                }
            }
        }
        let n = pw.max(ph);
        let (mut f, mut d, mut v, mut z) = (
            vec![0.0; n],
            vec![0.0; n],
            vec![0usize; n],
            vec![0.0; n + 1],
        );
        for ix in 0..pw {
            for iy in 0..ph {
                f[iy] = sq[iy * pw + ix];
            }
            edt_1d(&f[..ph], &mut d[..ph], &mut v, &mut z);
            for iy in 0..ph {
                sq[iy * pw + ix] = d[iy];
            }
        }
        for iy in 0..ph {
            f[..pw].copy_from_slice(&sq[iy * pw..(iy + 1) * pw]);
            edt_1d(&f[..pw], &mut d[..pw], &mut v, &mut z);
            sq[iy * pw..(iy + 1) * pw].copy_from_slice(&d[..pw]);
        }
        let r = grid.resolution_m();
        // `sq` has the blocking frame already (squared distance 0 there).
        let framed_dist_m = sq
            .iter()
            .map(|&s| if s >= big * 0.5 { FAR } else { s.sqrt() * r })
            .collect();
        let origin = grid.origin();
        let mut blocking_prefix = vec![0u32; (w + 1) * h];
        for iy in 0..h {
            let row = &mut blocking_prefix[iy * (w + 1)..(iy + 1) * (w + 1)];
            for ix in 0..w {
                row[ix + 1] = row[ix] + u32::from(grid.cells()[iy * w + ix].is_blocking());
            }
        }
        Self {
            width: w,
            height: h,
            resolution_m: r,
            framed_dist_m,
            grid: grid.clone(),
            origin_xy_m: [origin[0], origin[1]],
            origin_sin_cos: origin[2].sin_cos(),
            blocking_prefix,
        }
    }

    pub fn grid(&self) -> &Grid {
        &self.grid
    }

    /// Distance (m) from the centre of cell (ix, iy) to the nearest blocking cell centre; 0 outside the map.
    pub fn cell_distance_m(&self, ix: i64, iy: i64) -> f64 {
        if ix < 0 || iy < 0 || ix as usize >= self.width || iy as usize >= self.height {
            return 0.0;
        }
        self.framed_dist_m[(iy as usize + 1) * (self.width + 2) + ix as usize + 1]
    }

    /// True if the centre of a blocking cell (cells outside the map count as blocking) lies inside or on
    /// the convex polygon with the given world-frame corners (in order around it). One row interval per
    /// map row, checked with the prefix counts, instead of every cell of the bounding box.
    pub fn blocking_centre_in_convex_polygon<const N: usize>(
        &self,
        corners: &[[f64; 2]; N],
    ) -> bool {
        let r = self.resolution_m;
        let (s, c) = self.origin_sin_cos;
        // On the stack: this runs inside the local planner's rollouts.
        let map: [[f64; 2]; N] = corners.map(|p| {
            let dx = p[0] - self.origin_xy_m[0];
            let dy = p[1] - self.origin_xy_m[1];
            [c * dx + s * dy, -s * dx + c * dy]
        });
        let (lo_y, hi_y) = map
            .iter()
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), p| {
                (lo.min(p[1]), hi.max(p[1]))
            });
        // Rows whose centre (iy + 0.5) r lies in [lo_y, hi_y].
        let iy_lo = (lo_y / r - 0.5).ceil() as i64;
        let iy_hi = (hi_y / r - 0.5).floor() as i64;
        for iy in iy_lo..=iy_hi {
            let y = (iy as f64 + 0.5) * r;
            let (mut xl, mut xr) = (f64::INFINITY, f64::NEG_INFINITY);
            for i in 0..N {
                let (a, b) = (map[i], map[(i + 1) % N]);
                if (a[1] - y) * (b[1] - y) > 0.0 {
                    continue; // the edge does not reach this row
                }
                if a[1] == b[1] {
                    xl = xl.min(a[0].min(b[0]));
                    xr = xr.max(a[0].max(b[0]));
                } else {
                    let x = a[0] + (y - a[1]) * (b[0] - a[0]) / (b[1] - a[1]);
                    xl = xl.min(x);
                    xr = xr.max(x);
                }
            }
            // Columns whose centre (ix + 0.5) r lies in [xl, xr].
            let ix_lo = (xl / r - 0.5).ceil() as i64;
            let ix_hi = (xr / r - 0.5).floor() as i64;
            if ix_lo > ix_hi {
                continue;
            }
            if iy < 0 || iy as usize >= self.height || ix_lo < 0 || ix_hi as usize >= self.width {
                return true; // part of the interval is outside the map
            }
            let row = &self.blocking_prefix[iy as usize * (self.width + 1)..];
            if row[ix_hi as usize + 1] > row[ix_lo as usize] {
                return true;
            }
        }
        false
    }

    /// Lower bound on the distance (m) from a world point to the nearest blocking cell *square*;
    /// 0 or negative means the point may touch an obstacle. Points outside the map return a negative value.
    ///
    /// For each of the 4 surrounding cell centres c: d(p) >= d(c) - |p - c| (1-Lipschitz), and a square's
    /// points lie within half a diagonal of its centre.
    pub fn distance_lower_bound_m(&self, x_m: f64, y_m: f64) -> f64 {
        let r = self.resolution_m;
        // Grid::world_to_map, with the rotation cached.
        let (s, c) = self.origin_sin_cos;
        let dx = x_m - self.origin_xy_m[0];
        let dy = y_m - self.origin_xy_m[1];
        // Divide (not multiply by 1/r) so that points on cell edges fall in the same cell as in Grid.
        let gx_cell = (c * dx + s * dy) / r;
        let gy_cell = (-s * dx + c * dy) / r;
        let (ix, iy) = (floor_i64(gx_cell), floor_i64(gy_cell));
        // Outside the map counts as blocking.
        if ix < 0 || iy < 0 || ix as usize >= self.width || iy as usize >= self.height {
            return -r * 0.5;
        }
        let stride = self.width + 2;
        let framed =
            |cx: i64, cy: i64| self.framed_dist_m[(cy + 1) as usize * stride + (cx + 1) as usize];
        // A cell is blocking exactly where its distance to the nearest blocking centre is 0.
        if framed(ix, iy) <= 0.0 {
            return -r * 0.5;
        }
        // The four centres around the point are within one cell of (ix, iy): inside the frame.
        let gx = gx_cell - 0.5;
        let gy = gy_cell - 0.5;
        let (x0, y0) = (floor_i64(gx), floor_i64(gy));
        let mut best = f64::NEG_INFINITY;
        for (cx, cy) in [(x0, y0), (x0 + 1, y0), (x0, y0 + 1), (x0 + 1, y0 + 1)] {
            let (ox, oy) = (gx - cx as f64, gy - cy as f64);
            // sqrt, not hypot: the offsets are below 2 cells, nothing to overflow, and glibc's hypot was
            // the planner's largest cost.
            let off = (ox * ox + oy * oy).sqrt() * r;
            best = best.max(framed(cx, cy) - off);
        }
        best - r * std::f64::consts::FRAC_1_SQRT_2
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::grid::Cell;

    /// Includes the frame of cells just outside the map, which counts as blocking.
    fn brute_force(grid: &Grid, ix: i64, iy: i64) -> f64 {
        let mut best = FAR;
        for jy in -1..=grid.height() as i64 {
            for jx in -1..=grid.width() as i64 {
                if grid.is_blocking(jx, jy) {
                    let d = ((ix - jx) as f64).hypot((iy - jy) as f64) * grid.resolution_m();
                    best = best.min(d);
                }
            }
        }
        best
    }

    #[test]
    fn matches_brute_force_on_random_grid() {
        let mut g = Grid::new(23, 17, 0.05, [0.0; 3], Cell::Free).unwrap();
        let mut s = 99u64;
        for iy in 0..17 {
            for ix in 0..23 {
                s = s.wrapping_mul(6364136223846793005).wrapping_add(1);
                if (s >> 60) == 0 {
                    g.set(ix, iy, Cell::Occupied);
                }
            }
        }
        let df = DistanceField::new(&g);
        for iy in 0..17 {
            for ix in 0..23 {
                let a = df.cell_distance_m(ix, iy);
                let b = brute_force(&g, ix, iy);
                assert!((a - b).abs() < 1e-9, "({ix},{iy}): {a} vs {b}");
            }
        }
    }

    #[test]
    fn lower_bound_never_exceeds_true_distance_to_squares() {
        let mut g = Grid::new(30, 30, 0.1, [0.0; 3], Cell::Free).unwrap();
        g.set(10, 12, Cell::Occupied);
        g.set(20, 5, Cell::Unknown);
        let df = DistanceField::new(&g);
        let square_dist = |px: f64, py: f64, ix: f64, iy: f64| {
            let dx = (px - (ix + 0.5) * 0.1).abs() - 0.05;
            let dy = (py - (iy + 0.5) * 0.1).abs() - 0.05;
            dx.max(0.0).hypot(dy.max(0.0))
        };
        let mut worst_gap: f64 = 0.0;
        for k in 0..900 {
            let px = 0.05 + (k % 30) as f64 * 0.0987;
            let py = 0.07 + (k / 30) as f64 * 0.0951;
            let edge = px.min(py).min(3.0 - px).min(3.0 - py);
            let truth = square_dist(px, py, 10.0, 12.0)
                .min(square_dist(px, py, 20.0, 5.0))
                .min(edge);
            let lb = df.distance_lower_bound_m(px, py);
            assert!(lb <= truth + 1e-9, "({px},{py}) lb {lb} > truth {truth}");
            worst_gap = worst_gap.max(truth - lb);
        }
        // Conservative, but not uselessly so: within about two cells.
        assert!(worst_gap < 0.2, "gap {worst_gap}");
    }

    /// The bound as first written, through `Grid`: the cached rotation and the blocking test by distance
    /// must give the same values on a rotated, offset map.
    fn reference_bound(df: &DistanceField, g: &Grid, x_m: f64, y_m: f64) -> f64 {
        let r = g.resolution_m();
        let [mx, my] = g.world_to_map(x_m, y_m);
        let (ix, iy) = ((mx / r).floor() as i64, (my / r).floor() as i64);
        if g.is_blocking(ix, iy) {
            return -r * 0.5;
        }
        let (gx, gy) = (mx / r - 0.5, my / r - 0.5);
        let (x0, y0) = (gx.floor() as i64, gy.floor() as i64);
        let mut best = f64::NEG_INFINITY;
        for (cx, cy) in [(x0, y0), (x0 + 1, y0), (x0, y0 + 1), (x0 + 1, y0 + 1)] {
            let off = (gx - cx as f64).hypot(gy - cy as f64) * r;
            best = best.max(df.cell_distance_m(cx, cy) - off);
        }
        best - r * std::f64::consts::FRAC_1_SQRT_2
    }

    #[test]
    fn fast_bound_matches_the_grid_based_reference_on_a_rotated_map() {
        let mut g = Grid::new(40, 25, 0.05, [0.3, -0.2, 0.7], Cell::Free).unwrap();
        g.set(10, 12, Cell::Occupied);
        g.set(30, 3, Cell::Unknown);
        g.set(31, 3, Cell::Occupied);
        let df = DistanceField::new(&g);
        let mut blocked = 0;
        for k in 0..4000 {
            // Points over the map and a margin around it.
            let u = -0.3 + 2.6 * ((k * 37) % 4000) as f64 / 4000.0;
            let w = -0.3 + 1.85 * ((k * 91) % 4000) as f64 / 4000.0;
            let [x, y] = g.map_to_world(u, w);
            let (a, b) = (
                df.distance_lower_bound_m(x, y),
                reference_bound(&df, &g, x, y),
            );
            assert!((a - b).abs() < 1e-12, "({x},{y}): {a} vs {b}");
            if b < 0.0 {
                blocked += 1;
            }
        }
        assert!(
            blocked > 100,
            "the sample must reach obstacles and the edge ({blocked})"
        );
    }

    #[test]
    fn map_edge_counts_as_obstacle() {
        let g = Grid::new(5, 5, 0.1, [0.0; 3], Cell::Free).unwrap();
        let df = DistanceField::new(&g);
        assert!((df.cell_distance_m(2, 2) - 0.3).abs() < 1e-12);
        assert!(df.distance_lower_bound_m(-1.0, 0.2) < 0.0);
    }
}
