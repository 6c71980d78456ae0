//! Footprint of the chair + robot, referenced to the rear-axle centre O (the planned point).
//!
//! In the chair frame {W} (x forward from O): the chair is a rectangle from `chair_rear_x_m` = -0.35 m
//! (push handles at -0.15 m, the wheelchair crate's `handle_offset_m`, plus wheel/handle overhang) to
//! `chair_front_x_m` = +0.70 m (footrests), `chair_width_m` = 0.64 m wide; that is about 1.05 x 0.64 m.
//! The ballbot is a disc of radius 0.2 m centred `robot_offset_m` = 0.5 m behind O (it stands behind the
//! handles). All values are estimates: they are config.
//!
//! Two clearance computations:
//! - [`Footprint::clearance_lower_bound_m`]: fast and conservative, from the distance field; used by the
//!   planners, so that "lower bound > 0" guarantees no contact.
//! - [`Footprint::exact_clearance_m`]: exact distance between the footprint and the blocking cell squares;
//!   used for evaluation (collision counting, minimum clearance).

use crate::distance::DistanceField;
use crate::error::PlanError;
use crate::grid::{Grid, Pose2};
use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct FootprintConfig {
    /// Rear edge of the chair rectangle along x in {W} (negative: behind the axle).
    pub chair_rear_x_m: f64,
    /// Front edge of the chair rectangle (footrests).
    pub chair_front_x_m: f64,
    /// Chair width (rectangle is symmetric about the x axis).
    pub chair_width_m: f64,
    /// Distance D of the robot's centre behind O.
    pub robot_offset_m: f64,
    /// Radius of the robot disc.
    pub robot_radius_m: f64,
}

impl Default for FootprintConfig {
    fn default() -> Self {
        Self {
            chair_rear_x_m: -0.35,
            chair_front_x_m: 0.70,
            chair_width_m: 0.64,
            robot_offset_m: 0.5,
            robot_radius_m: 0.2,
        }
    }
}

impl FootprintConfig {
    pub fn validate(&self) -> Result<(), PlanError> {
        let all = [
            ("footprint.chair_rear_x_m", self.chair_rear_x_m),
            ("footprint.chair_front_x_m", self.chair_front_x_m),
            ("footprint.chair_width_m", self.chair_width_m),
            ("footprint.robot_offset_m", self.robot_offset_m),
            ("footprint.robot_radius_m", self.robot_radius_m),
        ];
        for (field, v) in all {
            if !v.is_finite() {
                return Err(PlanError::BadConfig {
                    field,
                    reason: format!("= {v} is not finite"),
                });
            }
        }
        if self.chair_front_x_m <= self.chair_rear_x_m {
            return Err(PlanError::BadConfig {
                field: "footprint.chair_front_x_m",
                reason: format!(
                    "= {} must be ahead of chair_rear_x_m = {}",
                    self.chair_front_x_m, self.chair_rear_x_m
                ),
            });
        }
        for (field, v) in [
            ("footprint.chair_width_m", self.chair_width_m),
            ("footprint.robot_radius_m", self.robot_radius_m),
        ] {
            if v <= 0.0 {
                return Err(PlanError::BadConfig {
                    field,
                    reason: format!("= {v} must be > 0"),
                });
            }
        }
        Ok(())
    }
}

/// A validated footprint with derived quantities.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Footprint {
    cfg: FootprintConfig,
}

/// Distance from point p to segment ab.
fn point_segment_distance(p: [f64; 2], a: [f64; 2], b: [f64; 2]) -> f64 {
    let (abx, aby) = (b[0] - a[0], b[1] - a[1]);
    let (apx, apy) = (p[0] - a[0], p[1] - a[1]);
    let len2 = abx * abx + aby * aby;
    let t = if len2 > 0.0 {
        ((apx * abx + apy * aby) / len2).clamp(0.0, 1.0)
    } else {
        0.0
    };
    (apx - t * abx).hypot(apy - t * aby)
}

/// Projection interval of a polygon onto an axis.
fn project(poly: &[[f64; 2]; 4], axis: [f64; 2]) -> (f64, f64) {
    let mut lo = f64::INFINITY;
    let mut hi = f64::NEG_INFINITY;
    for p in poly {
        let d = p[0] * axis[0] + p[1] * axis[1];
        lo = lo.min(d);
        hi = hi.max(d);
    }
    (lo, hi)
}

/// Exact distance between two convex quadrilaterals (0 if they overlap or touch).
fn quad_distance(a: &[[f64; 2]; 4], b: &[[f64; 2]; 4]) -> f64 {
    // Separating-axis test over the edge normals of both.
    let mut separated = false;
    for poly in [a, b] {
        for i in 0..4 {
            let (p, q) = (poly[i], poly[(i + 1) % 4]);
            let axis = [-(q[1] - p[1]), q[0] - p[0]];
            let (a0, a1) = project(a, axis);
            let (b0, b1) = project(b, axis);
            if a1 < b0 || b1 < a0 {
                separated = true;
            }
        }
    }
    if !separated {
        return 0.0;
    }
    let mut best = f64::INFINITY;
    for (p, q) in [(a, b), (b, a)] {
        for v in p {
            for i in 0..4 {
                best = best.min(point_segment_distance(*v, q[i], q[(i + 1) % 4]));
            }
        }
    }
    best
}

/// Pose2::transform with the heading's sin/cos computed once: the clearance bound runs ~1400 times
/// per planner tick with up to ~70 points each.
struct BodyToWorld {
    x_m: f64,
    y_m: f64,
    sin: f64,
    cos: f64,
}

impl BodyToWorld {
    fn new(pose: &Pose2) -> Self {
        let (sin, cos) = pose.heading_rad.sin_cos();
        Self {
            x_m: pose.x_m,
            y_m: pose.y_m,
            sin,
            cos,
        }
    }

    #[inline]
    fn apply(&self, bx: f64, by: f64) -> [f64; 2] {
        [
            self.x_m + self.cos * bx - self.sin * by,
            self.y_m + self.sin * bx + self.cos * by,
        ]
    }
}

/// The rectangle's edges (by their first corner), nearest an obstacle first with the distance bound
/// at their midpoints: the running minimum is then low early and the sample skipping has most effect.
fn edges_nearest_first(
    df: &DistanceField,
    to_world: &BodyToWorld,
    corners: &[(f64, f64); 4],
) -> [(f64, usize); 4] {
    let mut edges = [(0.0, 0usize); 4];
    for (i, e) in edges.iter_mut().enumerate() {
        let (ax, ay) = corners[i];
        let (bx, by) = corners[(i + 1) % 4];
        let m = to_world.apply(0.5 * (ax + bx), 0.5 * (ay + by));
        *e = (df.distance_lower_bound_m(m[0], m[1]), i);
    }
    edges.sort_unstable_by(|a, b| a.0.total_cmp(&b.0));
    edges
}

impl Footprint {
    pub fn new(cfg: FootprintConfig) -> Result<Self, PlanError> {
        cfg.validate()?;
        Ok(Self { cfg })
    }

    pub fn config(&self) -> &FootprintConfig {
        &self.cfg
    }

    /// Radius about O of the smallest disc containing the footprint (any heading fits inside it).
    pub fn circumscribed_radius_m(&self) -> f64 {
        let c = &self.cfg;
        let half_w = c.chair_width_m / 2.0;
        let rect = c
            .chair_rear_x_m
            .abs()
            .max(c.chair_front_x_m.abs())
            .hypot(half_w);
        rect.max(c.robot_offset_m.abs() + c.robot_radius_m)
    }

    /// Radius about O of the largest disc inside the chair rectangle (0 if O is outside it).
    pub fn inscribed_radius_m(&self) -> f64 {
        let c = &self.cfg;
        (-c.chair_rear_x_m)
            .min(c.chair_front_x_m)
            .min(c.chair_width_m / 2.0)
            .max(0.0)
    }

    /// Chair rectangle corners in the world, counter-clockwise.
    pub fn chair_corners(&self, pose: &Pose2) -> [[f64; 2]; 4] {
        self.chair_corners_body()
            .map(|(bx, by)| pose.transform(bx, by))
    }

    /// Robot disc centre in the world.
    pub fn robot_center(&self, pose: &Pose2) -> [f64; 2] {
        pose.transform(-self.cfg.robot_offset_m, 0.0)
    }

    /// Conservative clearance (m) of the footprint at `pose`: never above the true distance to the nearest
    /// blocking cell; <= 0 means possible contact. Values above `saturate_m` may be reported as any value
    /// >= `saturate_m` (a cheap early exit far from obstacles).
    pub fn clearance_lower_bound_m(
        &self,
        df: &DistanceField,
        pose: &Pose2,
        saturate_m: f64,
    ) -> f64 {
        let c = &self.cfg;
        let to_world = BodyToWorld::new(pose);
        let rc = to_world.apply(-c.robot_offset_m, 0.0);
        let disc = df.distance_lower_bound_m(rc[0], rc[1]) - c.robot_radius_m;
        let coarse = self.three_disc_bound(df, &to_world);
        if coarse >= saturate_m {
            return coarse.min(disc);
        }
        let rect = self.boundary_bound(df, &to_world, saturate_m);

        // An obstacle entirely inside the rectangle is within the inradius of its boundary: only then can
        // the boundary samples miss it, so only then look at the cells inside.
        let length = c.chair_front_x_m - c.chair_rear_x_m;
        let hw = c.chair_width_m / 2.0;
        if rect <= hw.min(length / 2.0)
            && df.blocking_centre_in_convex_polygon(&self.chair_corners(pose))
        {
            return -df.grid().resolution_m();
        }
        rect.min(disc)
    }

    /// Cheap bound first: the chair rectangle is covered by three discs along its axis.
    fn three_disc_bound(&self, df: &DistanceField, to_world: &BodyToWorld) -> f64 {
        let c = &self.cfg;
        let length = c.chair_front_x_m - c.chair_rear_x_m;
        let hw = c.chair_width_m / 2.0;
        let third = length / 3.0;
        let cover_r = ((third / 2.0).powi(2) + hw * hw).sqrt();
        let mut coarse = f64::INFINITY;
        for k in 0..3 {
            let p = to_world.apply(c.chair_rear_x_m + third * (k as f64 + 0.5), 0.0);
            coarse = coarse.min(df.distance_lower_bound_m(p[0], p[1]) - cover_r);
        }
        coarse
    }

    /// The chair rectangle's corners in the body frame, counter-clockwise from rear right.
    fn chair_corners_body(&self) -> [(f64, f64); 4] {
        let c = &self.cfg;
        let hw = c.chair_width_m / 2.0;
        [
            (c.chair_rear_x_m, -hw),
            (c.chair_front_x_m, -hw),
            (c.chair_front_x_m, hw),
            (c.chair_rear_x_m, hw),
        ]
    }

    /// Bound from samples of the rectangle's boundary at spacing <= one cell; between samples the
    /// distance can drop by at most s/2.
    fn boundary_bound(&self, df: &DistanceField, to_world: &BodyToWorld, saturate_m: f64) -> f64 {
        let res = df.grid().resolution_m();
        let mut rect = f64::INFINITY;
        let mut spacing: f64 = 0.0;
        let corners = self.chair_corners_body();
        for (mid_bound, i) in edges_nearest_first(df, to_world, &corners) {
            let (ax, ay) = corners[i];
            let (bx, by) = corners[(i + 1) % 4];
            let len = ((bx - ax).powi(2) + (by - ay).powi(2)).sqrt();
            let n = (len / res).ceil().max(1.0) as usize;
            let step = len / n as f64;
            spacing = spacing.max(step);
            // An edge whose midpoint is far from everything cannot set the minimum: skip its samples.
            let edge_bound = mid_bound - 0.5 * len;
            if edge_bound >= saturate_m {
                // Compensates the spacing correction below, so the edge contributes exactly its bound.
                rect = rect.min(edge_bound + 0.5 * step);
                continue;
            }
            let mut k = 0;
            while k < n {
                let t = k as f64 / n as f64;
                let p = to_world.apply(ax + t * (bx - ax), ay + t * (by - ay));
                let d = df.distance_lower_bound_m(p[0], p[1]);
                rect = rect.min(d);
                // The true distance is 1-Lipschitz, so d - j * step bounds it at the sample j steps on:
                // the samples whose bound that cannot bring below the running minimum (or the saturation)
                // are skipped, and the smallest such bound still counts.
                let skip = ((d - rect.min(saturate_m)) / step).floor();
                if skip >= 1.0 {
                    let j = (skip as usize).min(n - 1 - k);
                    rect = rect.min(d - j as f64 * step);
                    k += j;
                }
                k += 1;
            }
        }
        rect - spacing / 2.0
    }

    /// True if a blocking cell's centre lies inside the chair rectangle: the cell-by-cell reference for
    /// `DistanceField::blocking_centre_in_convex_polygon`.
    #[cfg(test)]
    fn blocking_cell_inside_rect(&self, grid: &Grid, pose: &Pose2) -> bool {
        let c = &self.cfg;
        let hw = c.chair_width_m / 2.0;
        let corners = self.chair_corners(pose);
        let (mut lo, mut hi) = ((i64::MAX, i64::MAX), (i64::MIN, i64::MIN));
        for p in corners {
            let (ix, iy) = grid.world_to_cell(p[0], p[1]);
            lo = (lo.0.min(ix), lo.1.min(iy));
            hi = (hi.0.max(ix), hi.1.max(iy));
        }
        let (s, co) = pose.heading_rad.sin_cos();
        for iy in lo.1..=hi.1 {
            for ix in lo.0..=hi.0 {
                if !grid.is_blocking(ix, iy) {
                    continue;
                }
                let [x, y] = grid.cell_center(ix, iy);
                let (dx, dy) = (x - pose.x_m, y - pose.y_m);
                let bx = co * dx + s * dy;
                let by = -s * dx + co * dy;
                if bx >= c.chair_rear_x_m && bx <= c.chair_front_x_m && by.abs() <= hw {
                    return true;
                }
            }
        }
        false
    }

    /// Exact distance (m) from the footprint at `pose` to the nearest blocking cell square (cells outside
    /// the map count as blocking), capped at `search_m`; 0 means contact or overlap.
    pub fn exact_clearance_m(&self, grid: &Grid, pose: &Pose2, search_m: f64) -> f64 {
        let res = grid.resolution_m();
        // Work in the map frame, where cells are axis-aligned squares.
        let to_map = |p: [f64; 2]| grid.world_to_map(p[0], p[1]);
        let rect = self.chair_corners(pose).map(to_map);
        let rc = to_map(self.robot_center(pose));
        let r = self.cfg.robot_radius_m;
        let (mut x0, mut y0, mut x1, mut y1) = (rc[0] - r, rc[1] - r, rc[0] + r, rc[1] + r);
        for p in &rect {
            x0 = x0.min(p[0]);
            y0 = y0.min(p[1]);
            x1 = x1.max(p[0]);
            y1 = y1.max(p[1]);
        }
        let cell = |v: f64| (v / res).floor() as i64;
        let mut best = search_m;
        for iy in cell(y0 - search_m)..=cell(y1 + search_m) {
            for ix in cell(x0 - search_m)..=cell(x1 + search_m) {
                if !grid.is_blocking(ix, iy) {
                    continue;
                }
                let (sx0, sy0) = (ix as f64 * res, iy as f64 * res);
                let (sx1, sy1) = (sx0 + res, sy0 + res);
                let dx = (sx0 - rc[0]).max(rc[0] - sx1).max(0.0);
                let dy = (sy0 - rc[1]).max(rc[1] - sy1).max(0.0);
                let disc = (dx.hypot(dy) - r).max(0.0);
                let sq = [[sx0, sy0], [sx1, sy0], [sx1, sy1], [sx0, sy1]];
                best = best.min(disc).min(quad_distance(&rect, &sq));
                if best <= 0.0 {
                    return 0.0;
                }
            }
        }
        best
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::grid::Cell;

    fn open_grid() -> Grid {
        let mut g = Grid::new(80, 60, 0.05, [0.0; 3], Cell::Free).unwrap();
        g.add_border(2);
        g
    }

    #[test]
    fn default_geometry_and_radii() {
        let f = Footprint::new(FootprintConfig::default()).unwrap();
        // Chair rectangle about 1.05 x 0.64 m, robot disc 0.5 m behind O.
        let c = f.config();
        assert!((c.chair_front_x_m - c.chair_rear_x_m - 1.05).abs() < 1e-12);
        // The handles (wheelchair crate: d = 0.15 m behind the axle) lie inside the chair rectangle, and the
        // robot disc reaches them.
        let d = wheelchair::ChairGeometry::default().handle_offset_m;
        assert!(-d > c.chair_rear_x_m && -d < c.chair_front_x_m);
        assert!(c.robot_offset_m - c.robot_radius_m <= d + 0.15);
        assert!((f.inscribed_radius_m() - 0.32).abs() < 1e-12);
        assert!((f.circumscribed_radius_m() - 0.70f64.hypot(0.32)).abs() < 1e-12);
    }

    #[test]
    fn bad_config_is_rejected() {
        let mut c = FootprintConfig {
            chair_front_x_m: -0.5,
            ..Default::default()
        };
        assert!(Footprint::new(c).is_err());
        c = FootprintConfig {
            robot_radius_m: f64::NAN,
            ..Default::default()
        };
        assert!(Footprint::new(c).is_err());
    }

    #[test]
    fn front_contact_detected_by_both_methods() {
        let mut g = open_grid();
        // One obstacle cell just ahead of the chair's front edge (front at x = 2.0 + 0.7 = 2.7).
        g.set(55, 30, Cell::Occupied); // square [2.75, 2.80] x [1.50, 1.55]
        let df = DistanceField::new(&g);
        let f = Footprint::new(FootprintConfig::default()).unwrap();
        let clear = Pose2::new(2.0, 1.5, 0.0);
        let exact = f.exact_clearance_m(&g, &clear, 1.0);
        assert!((exact - 0.05).abs() < 1e-9, "{exact}");
        let lb = f.clearance_lower_bound_m(&df, &clear, 1.0);
        assert!(lb <= exact && lb > -0.06, "{lb}");
        let touching = Pose2::new(2.06, 1.5, 0.0);
        assert_eq!(f.exact_clearance_m(&g, &touching, 1.0), 0.0);
        assert!(f.clearance_lower_bound_m(&df, &touching, 1.0) <= 0.0);
    }

    #[test]
    fn obstacle_fully_inside_the_rectangle_is_a_collision() {
        let mut g = open_grid();
        g.set(45, 30, Cell::Occupied); // centre (2.275, 1.525): inside the chair at O = (2.0, 1.5)
        let df = DistanceField::new(&g);
        let f = Footprint::new(FootprintConfig::default()).unwrap();
        let pose = Pose2::new(2.0, 1.5, 0.0);
        assert_eq!(f.exact_clearance_m(&g, &pose, 1.0), 0.0);
        assert!(f.clearance_lower_bound_m(&df, &pose, 1.0) <= 0.0);
    }

    #[test]
    fn robot_disc_behind_is_part_of_the_footprint() {
        let mut g = open_grid();
        // Robot centre at x = 2.0 - 0.5 = 1.5; an obstacle 0.25 m behind it hits the disc only.
        g.set(25, 30, Cell::Occupied); // square [1.25, 1.30]: 0.2 m from the centre -> touches r = 0.2
        let f = Footprint::new(FootprintConfig::default()).unwrap();
        let pose = Pose2::new(2.0, 1.525, 0.0);
        assert!(f.exact_clearance_m(&g, &pose, 1.0) < 1e-9);
        let rotated = Pose2::new(2.0, 1.525, std::f64::consts::FRAC_PI_2);
        assert!(f.exact_clearance_m(&g, &rotated, 1.0) > 0.3);
    }

    /// Seeded uniform numbers in [0, 1), from the crate's generator.
    fn uniform(seed: u64) -> impl FnMut() -> f64 {
        let mut rng = crate::maps::SplitMix64::new(seed);
        move || rng.uniform(0.0, 1.0)
    }

    #[test]
    fn row_interval_check_agrees_with_the_cell_by_cell_scan() {
        // A rotated, offset map with scattered obstacles; poses reach over the map's edge too.
        let mut g = Grid::new(60, 50, 0.05, [0.2, -0.1, 0.4], Cell::Free).unwrap();
        let mut next = uniform(11);
        for _ in 0..8 {
            let (ix, iy) = ((next() * 60.0) as usize, (next() * 50.0) as usize);
            g.set(ix, iy, Cell::Occupied);
        }
        let df = DistanceField::new(&g);
        let f = Footprint::new(FootprintConfig::default()).unwrap();
        let (mut hits, mut misses) = (0, 0);
        for _ in 0..3000 {
            let [x, y] = g.map_to_world(0.3 + 2.4 * next(), 0.3 + 1.9 * next());
            let pose = Pose2::new(x, y, 6.3 * next());
            let fast = df.blocking_centre_in_convex_polygon(&f.chair_corners(&pose));
            assert_eq!(fast, f.blocking_cell_inside_rect(&g, &pose), "{pose:?}");
            if fast {
                hits += 1;
            } else {
                misses += 1;
            }
        }
        assert!(hits > 200 && misses > 200, "{hits} hits, {misses} misses");
    }

    #[test]
    fn lower_bound_is_conservative_over_random_poses() {
        let mut g = open_grid();
        g.fill_box_m(1.5, 1.0, 2.2, 1.6, Cell::Occupied);
        g.set(60, 12, Cell::Unknown);
        let df = DistanceField::new(&g);
        let f = Footprint::new(FootprintConfig::default()).unwrap();
        let mut next = uniform(7);
        let mut max_gap: f64 = 0.0;
        for _ in 0..400 {
            let pose = Pose2::new(0.2 + 3.6 * next(), 0.2 + 2.6 * next(), 6.3 * next());
            let exact = f.exact_clearance_m(&g, &pose, 2.0);
            let lb = f.clearance_lower_bound_m(&df, &pose, 2.0);
            assert!(lb <= exact + 1e-9, "{pose:?}: lb {lb} exact {exact}");
            if exact > 0.0 && exact < 1.0 {
                max_gap = max_gap.max(exact - lb);
            }
        }
        assert!(max_gap < 0.15, "lower bound too loose: {max_gap}");
    }
}
