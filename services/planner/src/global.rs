//! Global planning for O: inflated costmap, 8-connected A* with the octile heuristic, shortcutting, and a
//! footprint check along the result.
//!
//! Inflation follows the ROS costmap idea: cells closer than the *lethal radius* to an obstacle are
//! forbidden, and cells up to the footprint's circumscribed radius (plus a margin) cost extra, so that the
//! path keeps away from obstacles where the chair could swing into them. The lethal radius defaults to the
//! footprint's inscribed radius plus a margin (a smaller radius would certainly collide); if the footprint
//! check along the resulting path fails, the planner retries with the conservative circumscribed radius.

use crate::distance::DistanceField;
use crate::error::PlanError;
use crate::footprint::Footprint;
use crate::grid::{Cell, Grid, Pose2};
use serde::{Deserialize, Serialize};
use std::cmp::Ordering;
use std::collections::BinaryHeap;

const SQRT2: f64 = std::f64::consts::SQRT_2;

/// Marks every free cell whose centre is within `radius_m` of a blocking cell centre as occupied.
pub fn inflate(df: &DistanceField, radius_m: f64) -> Grid {
    let g = df.grid();
    let mut out = g.clone();
    for iy in 0..g.height() {
        for ix in 0..g.width() {
            if df.cell_distance_m(ix as i64, iy as i64) <= radius_m + 1e-9 {
                out.set(ix, iy, Cell::Occupied);
            }
        }
    }
    out
}

/// Octile distance in cells: the exact shortest 8-connected path length on an empty grid.
pub fn octile_cells(dx: i64, dy: i64) -> f64 {
    let (a, b) = (dx.unsigned_abs(), dy.unsigned_abs());
    let (hi, lo) = (a.max(b) as f64, a.min(b) as f64);
    hi + (SQRT2 - 1.0) * lo
}

/// Traversal costs for A*: a per-cell factor >= 1 multiplying the step length, or lethal.
#[derive(Debug, Clone)]
pub struct Costmap {
    width: usize,
    height: usize,
    resolution_m: f64,
    /// `None` = lethal.
    factor: Vec<Option<f64>>,
}

impl Costmap {
    /// `penalty_weight * exp(-(d - lethal) / decay)` extra cost for `lethal < d < penalty_range_m`.
    pub fn new(
        df: &DistanceField,
        lethal_radius_m: f64,
        penalty_range_m: f64,
        penalty_weight: f64,
        penalty_decay_m: f64,
    ) -> Self {
        let g = df.grid();
        let mut factor = Vec::with_capacity(g.len());
        for iy in 0..g.height() {
            for ix in 0..g.width() {
                let d = df.cell_distance_m(ix as i64, iy as i64);
                factor.push(if d <= lethal_radius_m {
                    None
                } else if d < penalty_range_m {
                    Some(1.0 + penalty_weight * (-(d - lethal_radius_m) / penalty_decay_m).exp())
                } else {
                    Some(1.0)
                });
            }
        }
        Self {
            width: g.width(),
            height: g.height(),
            resolution_m: g.resolution_m(),
            factor,
        }
    }

    /// A costmap with unit cost on free cells and blocking cells lethal (for tests and plain grids).
    pub fn uniform(grid: &Grid) -> Self {
        Self {
            width: grid.width(),
            height: grid.height(),
            resolution_m: grid.resolution_m(),
            factor: grid
                .cells()
                .iter()
                .map(|c| (!c.is_blocking()).then_some(1.0))
                .collect(),
        }
    }

    pub fn width(&self) -> usize {
        self.width
    }
    pub fn height(&self) -> usize {
        self.height
    }

    /// Cost factor of a cell; `None` if lethal or outside.
    pub fn factor(&self, ix: i64, iy: i64) -> Option<f64> {
        if ix < 0 || iy < 0 || ix as usize >= self.width || iy as usize >= self.height {
            return None;
        }
        self.factor[iy as usize * self.width + ix as usize]
    }

    /// Cost (m) of the step from a cell to an 8-neighbour; `None` if not allowed. Diagonal steps may not
    /// cut a lethal corner.
    pub fn step_cost(&self, from: (i64, i64), to: (i64, i64)) -> Option<f64> {
        let (dx, dy) = (to.0 - from.0, to.1 - from.1);
        if dx.abs() > 1 || dy.abs() > 1 || (dx == 0 && dy == 0) {
            return None;
        }
        let fa = self.factor(from.0, from.1)?;
        let fb = self.factor(to.0, to.1)?;
        if dx != 0 && dy != 0 {
            self.factor(from.0 + dx, from.1)?;
            self.factor(from.0, from.1 + dy)?;
        }
        let len = if dx != 0 && dy != 0 { SQRT2 } else { 1.0 };
        Some(len * self.resolution_m * 0.5 * (fa + fb))
    }

    /// Admissible and consistent heuristic (m): every factor is >= 1.
    pub fn heuristic(&self, a: (i64, i64), b: (i64, i64)) -> f64 {
        octile_cells(b.0 - a.0, b.1 - a.1) * self.resolution_m
    }
}

#[derive(Clone, Copy, PartialEq)]
struct Open {
    f: f64,
    g: f64,
    idx: usize,
}
impl Eq for Open {}
impl Ord for Open {
    fn cmp(&self, other: &Self) -> Ordering {
        // Min-heap on f; ties prefer larger g (deeper nodes), which expands fewer nodes.
        other
            .f
            .total_cmp(&self.f)
            .then_with(|| self.g.total_cmp(&other.g))
    }
}
impl PartialOrd for Open {
    fn partial_cmp(&self, other: &Self) -> Option<Ordering> {
        Some(self.cmp(other))
    }
}

/// Result of a grid search.
#[derive(Debug, Clone, PartialEq)]
pub struct GridPath {
    pub cells: Vec<(i64, i64)>,
    /// Sum of step costs (m).
    pub cost_m: f64,
    /// Nodes expanded (for comparing heuristics).
    pub expanded: usize,
}

/// A* from `start` to `goal`; `use_heuristic = false` gives Dijkstra. `None` if unreachable or if either
/// end is lethal.
pub fn astar(
    cm: &Costmap,
    start: (i64, i64),
    goal: (i64, i64),
    use_heuristic: bool,
) -> Option<GridPath> {
    cm.factor(start.0, start.1)?;
    cm.factor(goal.0, goal.1)?;
    let w = cm.width;
    let n = cm.width * cm.height;
    let idx = |c: (i64, i64)| c.1 as usize * w + c.0 as usize;
    let cell = |i: usize| ((i % w) as i64, (i / w) as i64);
    let h = |c: (i64, i64)| {
        if use_heuristic {
            cm.heuristic(c, goal)
        } else {
            0.0
        }
    };
    let mut g = vec![f64::INFINITY; n];
    let mut parent = vec![usize::MAX; n];
    let mut closed = vec![false; n];
    let mut open = BinaryHeap::new();
    let (si, gi) = (idx(start), idx(goal));
    g[si] = 0.0;
    open.push(Open {
        f: h(start),
        g: 0.0,
        idx: si,
    });
    let mut expanded = 0;
    while let Some(Open { g: gc, idx: i, .. }) = open.pop() {
        if closed[i] || gc > g[i] {
            continue;
        }
        closed[i] = true;
        expanded += 1;
        if i == gi {
            let mut cells = vec![cell(i)];
            let mut k = i;
            while parent[k] != usize::MAX {
                k = parent[k];
                cells.push(cell(k));
            }
            cells.reverse();
            return Some(GridPath {
                cells,
                cost_m: g[gi],
                expanded,
            });
        }
        let c = cell(i);
        for dy in -1..=1 {
            for dx in -1..=1 {
                let nb = (c.0 + dx, c.1 + dy);
                let Some(step) = cm.step_cost(c, nb) else {
                    continue;
                };
                let j = idx(nb);
                let ng = gc + step;
                if ng < g[j] {
                    g[j] = ng;
                    parent[j] = i;
                    open.push(Open {
                        f: ng + h(nb),
                        g: ng,
                        idx: j,
                    });
                }
            }
        }
    }
    None
}

/// Polyline length (m).
pub fn path_length_m(points: &[[f64; 2]]) -> f64 {
    points
        .windows(2)
        .map(|w| (w[1][0] - w[0][0]).hypot(w[1][1] - w[0][1]))
        .sum()
}

/// Resamples a polyline at (at most) `spacing_m`, keeping both ends.
pub fn resample(points: &[[f64; 2]], spacing_m: f64) -> Vec<[f64; 2]> {
    let mut out = Vec::new();
    let Some(first) = points.first() else {
        return out;
    };
    out.push(*first);
    for w in points.windows(2) {
        let len = (w[1][0] - w[0][0]).hypot(w[1][1] - w[0][1]);
        let n = (len / spacing_m).ceil().max(1.0) as usize;
        for k in 1..=n {
            let t = k as f64 / n as f64;
            out.push([
                w[0][0] + t * (w[1][0] - w[0][0]),
                w[0][1] + t * (w[1][1] - w[0][1]),
            ]);
        }
    }
    out
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct GlobalConfig {
    /// Added to the footprint's inscribed radius to give the lethal inflation radius.
    pub lethal_margin_m: f64,
    /// Extra cost weight near obstacles (0 = shortest path regardless of clearance).
    pub penalty_weight: f64,
    /// Decay length of the extra cost.
    pub penalty_decay_m: f64,
    /// The extra cost applies up to circumscribed radius + this margin.
    pub penalty_margin_m: f64,
    /// Shortcut the grid path where a straight segment is free and not costlier.
    pub shortcut: bool,
    /// Spacing of the output path's points.
    pub path_spacing_m: f64,
    /// Distance ahead along the path used for the tangent heading of the footprint check.
    pub heading_lookahead_m: f64,
}

impl Default for GlobalConfig {
    fn default() -> Self {
        Self {
            lethal_margin_m: 0.05,
            penalty_weight: 3.0,
            penalty_decay_m: 0.25,
            penalty_margin_m: 0.3,
            shortcut: true,
            path_spacing_m: 0.05,
            heading_lookahead_m: 0.3,
        }
    }
}

impl GlobalConfig {
    pub fn validate(&self) -> Result<(), PlanError> {
        let pos = [
            ("global.penalty_decay_m", self.penalty_decay_m),
            ("global.path_spacing_m", self.path_spacing_m),
            ("global.heading_lookahead_m", self.heading_lookahead_m),
        ];
        for (field, v) in pos {
            if !(v.is_finite() && v > 0.0) {
                return Err(PlanError::BadConfig {
                    field,
                    reason: format!("= {v} must be a positive number"),
                });
            }
        }
        let nonneg = [
            ("global.lethal_margin_m", self.lethal_margin_m),
            ("global.penalty_weight", self.penalty_weight),
            ("global.penalty_margin_m", self.penalty_margin_m),
        ];
        for (field, v) in nonneg {
            if !(v.is_finite() && v >= 0.0) {
                return Err(PlanError::BadConfig {
                    field,
                    reason: format!("= {v} must be a number >= 0"),
                });
            }
        }
        Ok(())
    }
}

/// A planned path for O.
#[derive(Debug, Clone, PartialEq)]
pub struct GlobalPlan {
    /// World points from the start to the goal, spaced at most `path_spacing_m`.
    pub points: Vec<[f64; 2]>,
    pub length_m: f64,
    /// Length of the raw A* grid path (before shortcutting), m.
    pub astar_length_m: f64,
    /// Lethal inflation radius used.
    pub lethal_radius_m: f64,
    /// Minimum conservative footprint clearance along the path with tangent headings (m).
    pub min_clearance_m: f64,
    /// True if the footprint with tangent headings is clear everywhere on the path.
    pub footprint_ok: bool,
}

/// Global planner over a static map.
#[derive(Debug, Clone)]
pub struct GlobalPlanner {
    df: DistanceField,
    footprint: Footprint,
    cfg: GlobalConfig,
}

impl GlobalPlanner {
    pub fn new(grid: &Grid, footprint: Footprint, cfg: GlobalConfig) -> Result<Self, PlanError> {
        cfg.validate()?;
        Ok(Self {
            df: DistanceField::new(grid),
            footprint,
            cfg,
        })
    }

    pub fn distance_field(&self) -> &DistanceField {
        &self.df
    }
    pub fn footprint(&self) -> &Footprint {
        &self.footprint
    }
    pub fn config(&self) -> &GlobalConfig {
        &self.cfg
    }

    /// Default lethal radius: inscribed radius + margin.
    pub fn lethal_radius_m(&self) -> f64 {
        self.footprint.inscribed_radius_m() + self.cfg.lethal_margin_m
    }

    fn costmap(&self, lethal_m: f64) -> Costmap {
        Costmap::new(
            &self.df,
            lethal_m,
            self.footprint.circumscribed_radius_m() + self.cfg.penalty_margin_m,
            self.cfg.penalty_weight,
            self.cfg.penalty_decay_m,
        )
    }

    /// Plans from `start` to `goal`: first with the default lethal radius, then, if the footprint check
    /// along that path fails, with the circumscribed radius (kept only if it succeeds).
    pub fn plan(&self, start: &Pose2, goal: &Pose2) -> Result<GlobalPlan, PlanError> {
        if !start.is_finite() {
            return Err(PlanError::NonFinite { what: "start pose" });
        }
        if !goal.is_finite() {
            return Err(PlanError::NonFinite { what: "goal pose" });
        }
        let grid = self.df.grid();
        let sc = grid.world_to_cell(start.x_m, start.y_m);
        let gc = grid.world_to_cell(goal.x_m, goal.y_m);
        if grid.get(sc.0, sc.1).is_none() {
            return Err(PlanError::StartInvalid {
                reason: format!("({:.2}, {:.2}) is outside the map", start.x_m, start.y_m),
            });
        }
        if grid.get(gc.0, gc.1).is_none() {
            return Err(PlanError::GoalInvalid {
                reason: format!("({:.2}, {:.2}) is outside the map", goal.x_m, goal.y_m),
            });
        }
        let goal_clear = self.footprint.clearance_lower_bound_m(&self.df, goal, 0.1);
        if goal_clear <= 0.0 {
            return Err(PlanError::GoalInvalid {
                reason: format!(
                    "footprint at ({:.2}, {:.2}, {:.2} rad) touches an obstacle",
                    goal.x_m, goal.y_m, goal.heading_rad
                ),
            });
        }
        // Near an obstacle the start (or goal) cell itself may lie in the lethal band; shrink the radius
        // just enough to let the search leave (or reach) it, but never below half the inscribed radius.
        let d_start = self.df.cell_distance_m(sc.0, sc.1);
        let d_goal = self.df.cell_distance_m(gc.0, gc.1);
        let floor = 0.5 * self.footprint.inscribed_radius_m();
        if d_start <= floor {
            return Err(PlanError::StartInvalid {
                reason: format!(
                    "({:.2}, {:.2}) is {d_start:.2} m from an obstacle (footprint collides)",
                    start.x_m, start.y_m
                ),
            });
        }
        if d_goal <= floor {
            return Err(PlanError::GoalInvalid {
                reason: format!(
                    "({:.2}, {:.2}) is {d_goal:.2} m from an obstacle",
                    goal.x_m, goal.y_m
                ),
            });
        }
        let shrink = |r: f64| r.min(d_start - 1e-6).min(d_goal - 1e-6);
        let first = self.plan_with(start, goal, shrink(self.lethal_radius_m()))?;
        if first.footprint_ok {
            return Ok(first);
        }
        match self.plan_with(start, goal, shrink(self.footprint.circumscribed_radius_m())) {
            Ok(p) if p.footprint_ok => Ok(p),
            _ => Ok(first),
        }
    }

    fn plan_with(
        &self,
        start: &Pose2,
        goal: &Pose2,
        lethal_m: f64,
    ) -> Result<GlobalPlan, PlanError> {
        let grid = self.df.grid();
        let cm = self.costmap(lethal_m);
        let sc = grid.world_to_cell(start.x_m, start.y_m);
        let gc = grid.world_to_cell(goal.x_m, goal.y_m);
        let gp = astar(&cm, sc, gc, true).ok_or(PlanError::NoPath)?;
        let mut pts: Vec<[f64; 2]> = gp
            .cells
            .iter()
            .map(|&(ix, iy)| grid.cell_center(ix, iy))
            .collect();
        // Exact ends instead of cell centres.
        pts[0] = [start.x_m, start.y_m];
        let last = pts.len() - 1;
        if last == 0 {
            pts.push([goal.x_m, goal.y_m]);
        } else {
            pts[last] = [goal.x_m, goal.y_m];
        }
        let astar_length_m = path_length_m(&pts);
        if self.cfg.shortcut {
            pts = shortcut(&cm, grid, &pts);
        }
        let points = resample(&pts, self.cfg.path_spacing_m);
        let length_m = path_length_m(&points);
        let (min_clearance_m, footprint_ok) = self.check_footprint_along(&points, goal);
        Ok(GlobalPlan {
            points,
            length_m,
            astar_length_m,
            lethal_radius_m: lethal_m,
            min_clearance_m,
            footprint_ok,
        })
    }

    /// Conservative footprint clearance along a path, heading = direction to a point a little ahead (the
    /// goal heading at the end). The start point is skipped: the robot is already there.
    pub fn check_footprint_along(&self, points: &[[f64; 2]], goal: &Pose2) -> (f64, bool) {
        let step = self.cfg.path_spacing_m;
        let ahead = ((self.cfg.heading_lookahead_m / step).round() as usize).max(1);
        let mut min_c = f64::INFINITY;
        for i in 1..points.len() {
            let j = (i + ahead).min(points.len() - 1);
            let heading = if j > i {
                (points[j][1] - points[i][1]).atan2(points[j][0] - points[i][0])
            } else {
                goal.heading_rad
            };
            let pose = Pose2::new(points[i][0], points[i][1], heading);
            min_c = min_c.min(self.footprint.clearance_lower_bound_m(&self.df, &pose, 1.0));
        }
        (min_c, min_c > 0.0)
    }
}

/// Cost (m) of a straight segment through the costmap, or `None` if it touches a lethal cell.
fn segment_cost(cm: &Costmap, grid: &Grid, a: [f64; 2], b: [f64; 2]) -> Option<f64> {
    let len = (b[0] - a[0]).hypot(b[1] - a[1]);
    let ds = grid.resolution_m() * 0.25;
    let n = (len / ds).ceil().max(1.0) as usize;
    let mut cost = 0.0;
    for k in 0..=n {
        let t = k as f64 / n as f64;
        let (ix, iy) = grid.world_to_cell(a[0] + t * (b[0] - a[0]), a[1] + t * (b[1] - a[1]));
        let f = cm.factor(ix, iy)?;
        let w = if k == 0 || k == n { 0.5 } else { 1.0 };
        cost += w * f * len / n as f64;
    }
    Some(cost)
}

/// Greedy shortcutting: from each kept point, jump to the farthest later point whose straight segment is
/// free and no costlier than the path it replaces (so shortcuts never trade clearance for length).
fn shortcut(cm: &Costmap, grid: &Grid, pts: &[[f64; 2]]) -> Vec<[f64; 2]> {
    if pts.len() < 3 {
        return pts.to_vec();
    }
    // Prefix sums of the original path's segment costs.
    let mut prefix = vec![0.0; pts.len()];
    for i in 1..pts.len() {
        let c = segment_cost(cm, grid, pts[i - 1], pts[i]).unwrap_or(f64::INFINITY);
        prefix[i] = prefix[i - 1] + c;
    }
    let mut out = vec![pts[0]];
    let mut i = 0;
    while i < pts.len() - 1 {
        let mut best = i + 1;
        for j in i + 2..pts.len() {
            match segment_cost(cm, grid, pts[i], pts[j]) {
                Some(c) if c <= prefix[j] - prefix[i] + 1e-9 => best = j,
                Some(_) => {}
                None => break,
            }
        }
        out.push(pts[best]);
        i = best;
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rng(seed: u64) -> impl FnMut() -> f64 {
        let mut s = seed;
        move || {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (s >> 11) as f64 / (1u64 << 53) as f64
        }
    }

    /// Bellman-Ford over all cells: an implementation independent of the heap-based search.
    fn brute_force_costs(cm: &Costmap, from: (i64, i64)) -> Vec<f64> {
        let (w, h) = (cm.width() as i64, cm.height() as i64);
        let mut d = vec![f64::INFINITY; (w * h) as usize];
        d[(from.1 * w + from.0) as usize] = 0.0;
        loop {
            let mut changed = false;
            for y in 0..h {
                for x in 0..w {
                    let here = d[(y * w + x) as usize];
                    if !here.is_finite() {
                        continue;
                    }
                    for dy in -1..=1 {
                        for dx in -1..=1 {
                            if let Some(c) = cm.step_cost((x, y), (x + dx, y + dy)) {
                                let j = ((y + dy) * w + x + dx) as usize;
                                if here + c < d[j] - 1e-12 {
                                    d[j] = here + c;
                                    changed = true;
                                }
                            }
                        }
                    }
                }
            }
            if !changed {
                return d;
            }
        }
    }

    fn random_costmap(seed: u64, w: usize, h: usize) -> (Grid, Costmap) {
        let mut r = rng(seed);
        let mut g = Grid::new(w, h, 0.1, [0.0; 3], Cell::Free).unwrap();
        for iy in 0..h {
            for ix in 0..w {
                if r() < 0.25 {
                    g.set(ix, iy, Cell::Occupied);
                }
            }
        }
        g.set(0, 0, Cell::Free);
        g.set(w - 1, h - 1, Cell::Free);
        let df = DistanceField::new(&g);
        // Non-uniform costs exercise the weighted case, lethal radius 0 keeps it a plain grid.
        let cm = Costmap::new(&df, 0.0, 0.35, 2.0, 0.1);
        (g, cm)
    }

    #[test]
    fn astar_is_optimal_against_brute_force_and_dijkstra() {
        let mut found = 0;
        for seed in 0..30 {
            let (_, cm) = random_costmap(seed, 14, 11);
            let truth = brute_force_costs(&cm, (0, 0));
            let goal = (13, 10);
            let t = truth[10 * 14 + 13];
            let a = astar(&cm, (0, 0), goal, true);
            let d = astar(&cm, (0, 0), goal, false);
            match (a, d) {
                (Some(a), Some(d)) => {
                    found += 1;
                    assert!(
                        (a.cost_m - t).abs() < 1e-9,
                        "seed {seed}: A* {} vs {t}",
                        a.cost_m
                    );
                    assert!((d.cost_m - t).abs() < 1e-9);
                    assert!(a.expanded <= d.expanded);
                    // The returned cell sequence really has the reported cost.
                    let sum: f64 = a
                        .cells
                        .windows(2)
                        .map(|w| cm.step_cost(w[0], w[1]).unwrap())
                        .sum();
                    assert!((sum - a.cost_m).abs() < 1e-9);
                }
                (None, None) => assert!(!t.is_finite(), "seed {seed}"),
                _ => panic!("seed {seed}: A* and Dijkstra disagree on reachability"),
            }
        }
        assert!(found >= 10, "too few solvable instances ({found})");
    }

    #[test]
    fn octile_heuristic_is_admissible_and_consistent() {
        for seed in 0..5 {
            let (_, cm) = random_costmap(100 + seed, 12, 12);
            let goal = (11, 11);
            let to_goal = brute_force_costs(&cm, goal);
            for y in 0..12 {
                for x in 0..12 {
                    let h = cm.heuristic((x, y), goal);
                    let t = to_goal[(y * 12 + x) as usize];
                    assert!(h <= t + 1e-9, "h {h} > true {t} at ({x},{y})");
                    for (dx, dy) in [(1, 0), (0, 1), (1, 1), (-1, 1)] {
                        if let Some(c) = cm.step_cost((x, y), (x + dx, y + dy)) {
                            assert!(h <= c + cm.heuristic((x + dx, y + dy), goal) + 1e-9);
                        }
                    }
                }
            }
        }
        // On an empty grid octile is exact.
        let g = Grid::new(9, 6, 0.1, [0.0; 3], Cell::Free).unwrap();
        let cm = Costmap::uniform(&g);
        let p = astar(&cm, (0, 0), (8, 3), true).unwrap();
        assert!((p.cost_m - cm.heuristic((0, 0), (8, 3))).abs() < 1e-12);
    }

    #[test]
    fn known_grid_path_goes_around_the_wall() {
        // 7 x 5 grid, wall at x = 3 for y = 0..=3: the path must pass through (3, 4).
        let mut g = Grid::new(7, 5, 1.0, [0.0; 3], Cell::Free).unwrap();
        for y in 0..4 {
            g.set(3, y, Cell::Occupied);
        }
        let cm = Costmap::uniform(&g);
        let p = astar(&cm, (0, 0), (6, 0), true).unwrap();
        assert!(
            p.cells.contains(&(2, 4)) && p.cells.contains(&(3, 4)) && p.cells.contains(&(4, 4))
        );
        // No corner cutting past (3, 3): (0,0) -> (2,4) octile, two straight steps, (4,4) -> (6,0).
        let expected = 2.0 * (2.0 * SQRT2 + 2.0) + 2.0;
        assert!((p.cost_m - expected).abs() < 1e-12, "{}", p.cost_m);
        // Independent check of the optimum.
        let t = brute_force_costs(&cm, (0, 0))[6];
        assert!((p.cost_m - t).abs() < 1e-12);
        assert!(
            astar(&cm, (0, 0), (3, 0), true).is_none(),
            "goal inside the wall"
        );
    }

    #[test]
    fn inflation_marks_the_disc_around_an_obstacle() {
        let mut g = Grid::new(21, 21, 0.05, [0.0; 3], Cell::Free).unwrap();
        g.set(10, 10, Cell::Occupied);
        let df = DistanceField::new(&g);
        let inflated = inflate(&df, 0.1);
        // Lattice points with dx^2 + dy^2 <= 2^2: 13 (away from the map edge, which inflates too).
        let mut inner = 0;
        for iy in 3..18 {
            for ix in 3..18 {
                inner += usize::from(inflated.is_blocking(ix, iy));
            }
        }
        assert_eq!(inner, 13);
        assert!(inflated.is_blocking(12, 10) && !inflated.is_blocking(12, 11));
        let edge = inflate(&df, 0.05);
        assert!(edge.is_blocking(0, 5), "the map edge inflates too");
    }

    #[test]
    fn shortcut_never_increases_cost_and_stays_free() {
        let mut g = Grid::new(60, 40, 0.05, [0.0; 3], Cell::Free).unwrap();
        g.add_border(1);
        g.fill_box_m(1.2, 0.0, 1.6, 1.4, Cell::Occupied);
        let fp = Footprint::new(crate::footprint::FootprintConfig {
            chair_rear_x_m: -0.1,
            chair_front_x_m: 0.1,
            chair_width_m: 0.2,
            robot_offset_m: 0.0,
            robot_radius_m: 0.05,
        })
        .unwrap();
        let gp = GlobalPlanner::new(&g, fp, GlobalConfig::default()).unwrap();
        let plan = gp
            .plan(&Pose2::new(0.4, 0.4, 0.0), &Pose2::new(2.5, 0.4, 0.0))
            .unwrap();
        assert!(plan.length_m <= plan.astar_length_m + 1e-9);
        assert!(plan.footprint_ok);
        let cm = gp.costmap(plan.lethal_radius_m);
        for w in plan.points.windows(2) {
            assert!(segment_cost(&cm, &g, w[0], w[1]).is_some());
        }
        // Straight-line distance is a lower bound.
        assert!(plan.length_m > 2.1);
    }

    #[test]
    fn planner_rejects_bad_goals() {
        let mut g = Grid::new(100, 40, 0.05, [0.0; 3], Cell::Free).unwrap();
        g.add_border(1);
        g.fill_box_m(2.4, 0.0, 2.6, 2.0, Cell::Occupied); // full-height wall: disconnected halves
        let gp = GlobalPlanner::new(
            &g,
            Footprint::new(Default::default()).unwrap(),
            GlobalConfig::default(),
        )
        .unwrap();
        let s = Pose2::new(0.9, 1.0, 0.0);
        assert_eq!(
            gp.plan(&s, &Pose2::new(3.8, 1.0, 0.0)),
            Err(PlanError::NoPath)
        );
        assert!(gp.plan(&s, &Pose2::new(1.5, 1.0, 0.0)).is_ok());
        assert!(matches!(
            gp.plan(&s, &Pose2::new(9.0, 1.0, 0.0)),
            Err(PlanError::GoalInvalid { .. })
        ));
        assert!(matches!(
            gp.plan(&s, &Pose2::new(2.5, 1.0, 0.0)),
            Err(PlanError::GoalInvalid { .. })
        ));
        assert!(matches!(
            gp.plan(&Pose2::new(f64::NAN, 0.0, 0.0), &s),
            Err(PlanError::NonFinite { .. })
        ));
    }
}
