//! Occupancy grid with ROS map_server conventions.
//!
//! Cell (ix, iy) covers `[ix * res, (ix + 1) * res) x [iy * res, (iy + 1) * res)` in the map frame, whose
//! origin (the lower-left corner of the lower-left cell) sits at `origin` = (x, y, yaw) in the world frame.
//! `iy = 0` is the bottom row; in the PGM image it is the last row (images are stored top row first).

use crate::error::MapError;
use serde::{Deserialize, Serialize};

/// Occupancy of one cell (ROS "trinary" interpretation).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum Cell {
    Free,
    Occupied,
    /// Never observed; planners treat it as occupied.
    Unknown,
}

impl Cell {
    /// True for cells a robot must not enter (occupied or unknown).
    pub fn is_blocking(self) -> bool {
        !matches!(self, Cell::Free)
    }
}

/// A planar pose in the world frame.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Pose2 {
    pub x_m: f64,
    pub y_m: f64,
    pub heading_rad: f64,
}

impl Pose2 {
    pub fn new(x_m: f64, y_m: f64, heading_rad: f64) -> Self {
        Self {
            x_m,
            y_m,
            heading_rad,
        }
    }

    pub fn is_finite(&self) -> bool {
        self.x_m.is_finite() && self.y_m.is_finite() && self.heading_rad.is_finite()
    }

    /// Maps a point given in this pose's body frame to the world frame.
    pub fn transform(&self, bx_m: f64, by_m: f64) -> [f64; 2] {
        let (s, c) = self.heading_rad.sin_cos();
        [
            self.x_m + c * bx_m - s * by_m,
            self.y_m + s * bx_m + c * by_m,
        ]
    }

    /// Unicycle motion at constant (v, omega) for `dt_s`, integrated exactly along the arc.
    pub fn integrate(&self, v_mps: f64, omega_radps: f64, dt_s: f64) -> Pose2 {
        let th0 = self.heading_rad;
        let dth = omega_radps * dt_s;
        let (dx, dy) = if dth.abs() > 1e-9 {
            let r = v_mps / omega_radps;
            (
                r * ((th0 + dth).sin() - th0.sin()),
                -r * ((th0 + dth).cos() - th0.cos()),
            )
        } else {
            let th = th0 + 0.5 * dth;
            (v_mps * dt_s * th.cos(), v_mps * dt_s * th.sin())
        };
        Pose2::new(self.x_m + dx, self.y_m + dy, wrap_angle(th0 + dth))
    }

    pub fn distance_to(&self, other: &Pose2) -> f64 {
        (self.x_m - other.x_m).hypot(self.y_m - other.y_m)
    }
}

/// Wraps an angle to (-pi, pi].
pub fn wrap_angle(a_rad: f64) -> f64 {
    let two_pi = std::f64::consts::TAU;
    let mut a = a_rad.rem_euclid(two_pi);
    if a > std::f64::consts::PI {
        a -= two_pi;
    }
    a
}

/// Occupancy grid.
#[derive(Debug, Clone, PartialEq)]
pub struct Grid {
    width: usize,
    height: usize,
    resolution_m: f64,
    /// World pose (x, y, yaw) of the lower-left corner of cell (0, 0).
    origin: [f64; 3],
    cells: Vec<Cell>,
}

impl Grid {
    /// A grid of `width x height` cells, all `fill`.
    pub fn new(
        width: usize,
        height: usize,
        resolution_m: f64,
        origin: [f64; 3],
        fill: Cell,
    ) -> Result<Self, MapError> {
        Self::from_cells(
            width,
            height,
            resolution_m,
            origin,
            vec![fill; width.saturating_mul(height)],
        )
    }

    /// A grid from row-major cells, `cells[iy * width + ix]`, `iy = 0` at the bottom.
    pub fn from_cells(
        width: usize,
        height: usize,
        resolution_m: f64,
        origin: [f64; 3],
        cells: Vec<Cell>,
    ) -> Result<Self, MapError> {
        if width == 0 || height == 0 {
            return Err(MapError::InvalidGrid {
                reason: format!("size {width} x {height} has no cells"),
            });
        }
        if !(resolution_m.is_finite() && resolution_m > 0.0) {
            return Err(MapError::InvalidGrid {
                reason: format!("resolution {resolution_m} m is not a positive number"),
            });
        }
        if origin.iter().any(|v| !v.is_finite()) {
            return Err(MapError::InvalidGrid {
                reason: format!("origin {origin:?} is not finite"),
            });
        }
        if width.checked_mul(height) != Some(cells.len()) {
            return Err(MapError::InvalidGrid {
                reason: format!("{} cells given for a {width} x {height} grid", cells.len()),
            });
        }
        Ok(Self {
            width,
            height,
            resolution_m,
            origin,
            cells,
        })
    }

    pub fn width(&self) -> usize {
        self.width
    }
    pub fn height(&self) -> usize {
        self.height
    }
    pub fn resolution_m(&self) -> f64 {
        self.resolution_m
    }
    pub fn origin(&self) -> [f64; 3] {
        self.origin
    }
    pub fn cells(&self) -> &[Cell] {
        &self.cells
    }
    pub fn len(&self) -> usize {
        self.cells.len()
    }
    pub fn is_empty(&self) -> bool {
        self.cells.is_empty()
    }

    pub fn index(&self, ix: usize, iy: usize) -> usize {
        iy * self.width + ix
    }

    /// Cell at (ix, iy); `None` outside the grid.
    pub fn get(&self, ix: i64, iy: i64) -> Option<Cell> {
        if ix < 0 || iy < 0 || ix as usize >= self.width || iy as usize >= self.height {
            return None;
        }
        Some(self.cells[self.index(ix as usize, iy as usize)])
    }

    /// Cells outside the grid count as blocking: the map's border is a wall.
    pub fn is_blocking(&self, ix: i64, iy: i64) -> bool {
        self.get(ix, iy).is_none_or(Cell::is_blocking)
    }

    pub fn set(&mut self, ix: usize, iy: usize, cell: Cell) {
        if ix < self.width && iy < self.height {
            let i = self.index(ix, iy);
            self.cells[i] = cell;
        }
    }

    /// World point -> map-frame point (metres from the origin corner, map axes).
    pub fn world_to_map(&self, x_m: f64, y_m: f64) -> [f64; 2] {
        let (s, c) = self.origin[2].sin_cos();
        let dx = x_m - self.origin[0];
        let dy = y_m - self.origin[1];
        [c * dx + s * dy, -s * dx + c * dy]
    }

    /// Map-frame point -> world point.
    pub fn map_to_world(&self, mx_m: f64, my_m: f64) -> [f64; 2] {
        let (s, c) = self.origin[2].sin_cos();
        [
            self.origin[0] + c * mx_m - s * my_m,
            self.origin[1] + s * mx_m + c * my_m,
        ]
    }

    /// Cell containing a world point (may be outside the grid).
    pub fn world_to_cell(&self, x_m: f64, y_m: f64) -> (i64, i64) {
        let [mx, my] = self.world_to_map(x_m, y_m);
        (
            (mx / self.resolution_m).floor() as i64,
            (my / self.resolution_m).floor() as i64,
        )
    }

    /// World coordinates of a cell's centre.
    pub fn cell_center(&self, ix: i64, iy: i64) -> [f64; 2] {
        self.map_to_world(
            (ix as f64 + 0.5) * self.resolution_m,
            (iy as f64 + 0.5) * self.resolution_m,
        )
    }

    /// Marks every cell whose centre lies in the axis-aligned world box (min inclusive, max exclusive).
    /// Meant for maps with yaw = 0; with a rotated origin the box is taken in map axes.
    pub fn fill_box_m(&mut self, x0_m: f64, y0_m: f64, x1_m: f64, y1_m: f64, cell: Cell) {
        let o = self.origin;
        let r = self.resolution_m;
        let to_ix = |v: f64, o: f64| ((v - o) / r - 0.5).ceil().max(0.0) as usize;
        let (ix0, ix1) = (to_ix(x0_m.min(x1_m), o[0]), to_ix(x0_m.max(x1_m), o[0]));
        let (iy0, iy1) = (to_ix(y0_m.min(y1_m), o[1]), to_ix(y0_m.max(y1_m), o[1]));
        for iy in iy0..iy1.min(self.height) {
            for ix in ix0..ix1.min(self.width) {
                self.set(ix, iy, cell);
            }
        }
    }

    /// Sets the outermost `thickness` rings of cells to `Occupied`.
    pub fn add_border(&mut self, thickness: usize) {
        for iy in 0..self.height {
            for ix in 0..self.width {
                let edge = ix < thickness
                    || iy < thickness
                    || ix + thickness >= self.width
                    || iy + thickness >= self.height;
                if edge {
                    self.set(ix, iy, Cell::Occupied);
                }
            }
        }
    }

    /// Number of blocking cells.
    pub fn count_blocking(&self) -> usize {
        self.cells.iter().filter(|c| c.is_blocking()).count()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn world_cell_roundtrip_with_rotated_origin() {
        let g = Grid::new(10, 8, 0.1, [1.0, -2.0, 0.5], Cell::Free).unwrap();
        for (ix, iy) in [(0, 0), (3, 5), (9, 7)] {
            let [x, y] = g.cell_center(ix, iy);
            assert_eq!(g.world_to_cell(x, y), (ix, iy));
        }
        let [x, y] = g.map_to_world(0.3, 0.7);
        let [mx, my] = g.world_to_map(x, y);
        assert!((mx - 0.3).abs() < 1e-12 && (my - 0.7).abs() < 1e-12);
    }

    #[test]
    fn outside_is_blocking_and_invalid_grids_rejected() {
        let g = Grid::new(4, 3, 0.05, [0.0; 3], Cell::Free).unwrap();
        assert!(g.is_blocking(-1, 0));
        assert!(g.is_blocking(4, 0));
        assert!(!g.is_blocking(3, 2));
        assert!(Grid::new(0, 3, 0.05, [0.0; 3], Cell::Free).is_err());
        assert!(Grid::new(2, 3, -0.05, [0.0; 3], Cell::Free).is_err());
        assert!(Grid::from_cells(2, 2, 0.05, [0.0; 3], vec![Cell::Free; 3]).is_err());
    }

    #[test]
    fn fill_box_covers_cells_whose_centres_are_inside() {
        let mut g = Grid::new(20, 20, 0.1, [0.0; 3], Cell::Free).unwrap();
        g.fill_box_m(0.5, 0.5, 1.0, 0.8, Cell::Occupied);
        // x centres 0.55..0.95 -> 5 cells, y centres 0.55, 0.65, 0.75 -> 3 cells.
        assert_eq!(g.count_blocking(), 15);
        assert!(g.is_blocking(5, 5) && g.is_blocking(9, 7) && !g.is_blocking(10, 7));
    }

    #[test]
    fn wrap_angle_range() {
        for a in [-10.0, -3.2, 0.0, 3.2, 7.0, std::f64::consts::PI] {
            let w = wrap_angle(a);
            assert!(w > -std::f64::consts::PI - 1e-12 && w <= std::f64::consts::PI);
            assert!(((a - w) / std::f64::consts::TAU).fract().abs() < 1e-9);
        }
    }
}
