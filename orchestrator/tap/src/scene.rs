//! The 3D scene of `tap serve`: Foxglove's `foxglove.SceneUpdate` and `foxglove.FrameTransforms`
//! (JSON) built from the pipeline's own topics. Pure functions of the latest messages, so that
//! what the viewer shows is tested without sockets or processes.
//!
//! Frames (Foxglove frame ids):
//! - `map`: the planner's map frame (the occupancy map, `nav/path`, the goal);
//! - `odom`: the frame of `chair/odom` and of the robot's own ball position ({I}); its pose in the
//!   map is the planner's odometry origin (by default the scenario's start pose);
//! - `chair`: the rear-axle centre O with the chair's heading ({W});
//! - `ball`: the ball centre, turned by the body yaw;
//! - `body_lean`: the ball centre with the body's lean and yaw (the body cylinder stands on its z);
//! - `body`: {B}, the shoulder centre, yaw-aligned with z vertical (hand positions and forces).
//!
//! Nothing non-finite reaches the JSON (serde would write `null`, which the viewer rejects): an
//! entity or transform whose inputs are not finite is left out of that update.

use planner::{Cell, FootprintConfig, Grid};
use serde_json::{Value, json};
use shared_types::{
    ArmState, BallbotState, ChairOdometry, ChairParams, HandleWrench, NavPath, NavStatus,
};

/// Topic names of the scene's two channels (bridge-only: never published on shared memory).
pub const SCENE_TOPIC: &str = "viz/scene";
pub const TF_TOPIC: &str = "viz/tf";
pub const SCENE_SCHEMA: &str = "foxglove.SceneUpdate";
pub const TF_SCHEMA: &str = "foxglove.FrameTransforms";

/// Geometry the scene is drawn with: the robot's and the chair's nominal dimensions.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SceneGeometry {
    pub ball_radius_m: f64,
    /// Shoulder centre above the ball centre, along the body axis.
    pub shoulder_height_m: f64,
    /// Each shoulder from the body axis (left +y in {B}).
    pub shoulder_lateral_m: f64,
    /// The chair rectangle, as the planner and the navigation metrics use it.
    pub footprint: FootprintConfig,
    pub seat_height_m: f64,
    /// Handles: spacing, height above the floor, distance behind O.
    pub handle_spacing_m: f64,
    pub handle_height_m: f64,
    pub handle_offset_m: f64,
    /// Arrow length per newton of handle force.
    pub force_scale_m_per_n: f64,
    /// Height of an occupied map cell's block.
    pub wall_height_m: f64,
}

impl Default for SceneGeometry {
    fn default() -> Self {
        // Nominal values of config/robot.toml [robot] and config/chair.toml [geometry].
        Self {
            ball_radius_m: 0.1058,
            shoulder_height_m: 1.224,
            shoulder_lateral_m: 0.123,
            footprint: FootprintConfig::default(),
            seat_height_m: 0.5,
            handle_spacing_m: 0.45,
            handle_height_m: 0.92,
            handle_offset_m: 0.15,
            force_scale_m_per_n: 0.01,
            wall_height_m: 0.5,
        }
    }
}

/// The latest message of each topic the scene draws (None until one arrived).
#[derive(Debug, Clone, Default)]
pub struct SceneInputs {
    pub odom: Option<ChairOdometry>,
    pub state: Option<BallbotState>,
    pub arms: Option<ArmState>,
    pub wrench: Option<HandleWrench>,
    pub path: Option<NavPath>,
    pub status: Option<NavStatus>,
    pub params: Option<ChairParams>,
}

type Quat = [f64; 4]; // x, y, z, w

fn quat_yaw(yaw_rad: f64) -> Quat {
    let (s, c) = (yaw_rad * 0.5).sin_cos();
    [0.0, 0.0, s, c]
}

fn quat_mul(a: Quat, b: Quat) -> Quat {
    let [ax, ay, az, aw] = a;
    let [bx, by, bz, bw] = b;
    [
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
        aw * bw - ax * bx - ay * by - az * bz,
    ]
}

/// The rotation taking +x onto `dir` (shortest arc); identity for a zero vector.
fn quat_x_to(dir: [f64; 3]) -> Quat {
    let n = (dir[0] * dir[0] + dir[1] * dir[1] + dir[2] * dir[2]).sqrt();
    if n < 1e-12 {
        return [0.0, 0.0, 0.0, 1.0];
    }
    let d = [dir[0] / n, dir[1] / n, dir[2] / n];
    // q = (x cross d, 1 + x.d), normalized; opposite vectors turn about z.
    let w = 1.0 + d[0];
    if w < 1e-9 {
        return [0.0, 0.0, 1.0, 0.0];
    }
    let q = [0.0, -d[2], d[1], w];
    let qn = (q[1] * q[1] + q[2] * q[2] + q[3] * q[3]).sqrt();
    [0.0, q[1] / qn, q[2] / qn, q[3] / qn]
}

/// Unit body axis for the lean per plane: the x-z lean tilts it towards +x, the y-z lean towards +y.
pub fn body_axis(lean_rad: [f64; 2]) -> [f64; 3] {
    let (tx, ty) = (lean_rad[0].tan(), lean_rad[1].tan());
    let n = (tx * tx + ty * ty + 1.0).sqrt();
    [tx / n, ty / n, 1.0 / n]
}

/// The rotation taking +z onto the unit vector `a`.
fn quat_z_to(a: [f64; 3]) -> Quat {
    let w = 1.0 + a[2];
    if w < 1e-9 {
        return [1.0, 0.0, 0.0, 0.0];
    }
    // (z cross a, 1 + z.a) = (-a_y, a_x, 0, 1 + a_z), normalized.
    let q = [-a[1], a[0], 0.0, w];
    let n = (q[0] * q[0] + q[1] * q[1] + q[3] * q[3]).sqrt();
    [q[0] / n, q[1] / n, 0.0, q[3] / n]
}

/// Rotates `v` by the unit quaternion `q`.
pub fn rotate(q: Quat, v: [f64; 3]) -> [f64; 3] {
    let p = quat_mul(
        quat_mul(q, [v[0], v[1], v[2], 0.0]),
        [-q[0], -q[1], -q[2], q[3]],
    );
    [p[0], p[1], p[2]]
}

fn finite(xs: &[f64]) -> bool {
    xs.iter().all(|x| x.is_finite())
}

fn stamp(ns: u64) -> Value {
    json!({"sec": ns / 1_000_000_000, "nsec": ns % 1_000_000_000})
}

fn v3(v: [f64; 3]) -> Value {
    json!({"x": v[0], "y": v[1], "z": v[2]})
}

fn pose(p: [f64; 3], q: Quat) -> Value {
    json!({"position": v3(p), "orientation": {"x": q[0], "y": q[1], "z": q[2], "w": q[3]}})
}

fn color(r: f64, g: f64, b: f64, a: f64) -> Value {
    json!({"r": r, "g": g, "b": b, "a": a})
}

const IDENTITY: Quat = [0.0, 0.0, 0.0, 1.0];

/// An entity with every primitive list present (the viewer iterates them all).
fn entity(id: &str, frame: &str, stamp_ns: u64) -> serde_json::Map<String, Value> {
    let mut m = serde_json::Map::new();
    m.insert("timestamp".into(), stamp(stamp_ns));
    m.insert("frame_id".into(), json!(frame));
    m.insert("id".into(), json!(id));
    m.insert("lifetime".into(), json!({"sec": 0, "nsec": 0}));
    m.insert("frame_locked".into(), json!(true));
    m.insert("metadata".into(), json!([]));
    for k in [
        "arrows",
        "cubes",
        "spheres",
        "cylinders",
        "lines",
        "triangles",
        "texts",
        "models",
    ] {
        m.insert(k.into(), json!([]));
    }
    m
}

fn push(e: &mut serde_json::Map<String, Value>, list: &str, v: Value) {
    if let Some(Value::Array(a)) = e.get_mut(list) {
        a.push(v);
    }
}

/// Blocking cells merged into rectangles: runs along each row, then equal runs of consecutive
/// rows into one block. `(ix0, iy0, width, height, cell)` in cells.
pub fn blocking_blocks(grid: &Grid) -> Vec<(usize, usize, usize, usize, Cell)> {
    let (w, h) = (grid.width(), grid.height());
    let cells = grid.cells();
    // Open blocks keyed by (ix0, len, kind), with their first row and height.
    let mut open: Vec<(usize, usize, Cell, usize, usize)> = Vec::new();
    let mut out = Vec::new();
    for iy in 0..h {
        let mut runs = Vec::new();
        let mut ix = 0;
        while ix < w {
            let c = cells[iy * w + ix];
            if !c.is_blocking() {
                ix += 1;
                continue;
            }
            let x0 = ix;
            while ix < w && cells[iy * w + ix] == c {
                ix += 1;
            }
            runs.push((x0, ix - x0, c));
        }
        let mut next_open = Vec::new();
        for (x0, len, c, y0, hgt) in open.drain(..) {
            if let Some(i) = runs.iter().position(|r| *r == (x0, len, c)) {
                runs.swap_remove(i);
                next_open.push((x0, len, c, y0, hgt + 1));
            } else {
                out.push((x0, y0, len, hgt, c));
            }
        }
        for (x0, len, c) in runs {
            next_open.push((x0, len, c, iy, 1));
        }
        open = next_open;
    }
    for (x0, len, c, y0, hgt) in open {
        out.push((x0, y0, len, hgt, c));
    }
    out.sort_by_key(|b| (b.1, b.0));
    out
}

/// The occupancy map as one entity in the `map` frame: a block per merged run of occupied cells
/// (unknown cells as flat grey tiles), and the map's outline.
pub fn map_update(grid: &Grid, geo: &SceneGeometry, stamp_ns: u64) -> Value {
    let mut e = entity("map", "map", stamp_ns);
    let res = grid.resolution_m();
    let yaw = grid.origin()[2];
    for (ix, iy, wc, hc, c) in blocking_blocks(grid) {
        let (cx, cy) = (
            (ix as f64 + wc as f64 * 0.5) * res,
            (iy as f64 + hc as f64 * 0.5) * res,
        );
        let [x, y] = grid.map_to_world(cx, cy);
        let (hgt, col) = match c {
            Cell::Occupied => (geo.wall_height_m, color(0.35, 0.35, 0.4, 1.0)),
            _ => (0.02, color(0.6, 0.6, 0.6, 0.6)),
        };
        push(
            &mut e,
            "cubes",
            json!({
                "pose": pose([x, y, hgt * 0.5], quat_yaw(yaw)),
                "size": v3([wc as f64 * res, hc as f64 * res, hgt]),
                "color": col,
            }),
        );
    }
    let (wm, hm) = (grid.width() as f64 * res, grid.height() as f64 * res);
    let corners: Vec<Value> = [[0.0, 0.0], [wm, 0.0], [wm, hm], [0.0, hm]]
        .iter()
        .map(|c| {
            let [x, y] = grid.map_to_world(c[0], c[1]);
            v3([x, y, 0.0])
        })
        .collect();
    push(
        &mut e,
        "lines",
        json!({
            "type": 1, "pose": pose([0.0; 3], IDENTITY), "thickness": 0.03, "scale_invariant": false,
            "points": corners, "color": color(0.2, 0.2, 0.2, 1.0), "colors": [], "indices": []
        }),
    );
    json!({"deletions": [], "entities": [Value::Object(e)]})
}

/// The moving parts: planned path and goal, chair, robot, handle forces, and a label with the
/// speed and the estimated mass. Entities whose inputs have not arrived are left out.
pub fn dynamic_update(inp: &SceneInputs, geo: &SceneGeometry, stamp_ns: u64) -> Value {
    let mut entities = Vec::new();
    if let Some(e) = path_entity(inp, stamp_ns) {
        entities.push(e);
    }
    if let Some(e) = chair_entity(inp, geo, stamp_ns) {
        entities.push(e);
    }
    if let Some(e) = robot_entity(inp, geo, stamp_ns) {
        entities.push(e);
    }
    if let Some(e) = force_entity(inp, geo, stamp_ns) {
        entities.push(e);
    }
    json!({"deletions": [], "entities": entities})
}

fn path_entity(inp: &SceneInputs, stamp_ns: u64) -> Option<Value> {
    let mut e = entity("path", "map", stamp_ns);
    let mut any = false;
    if let Some(p) = &inp.path {
        let n = (p.len as usize).min(p.points_m.len());
        let pts: Vec<Value> = p.points_m[..n]
            .iter()
            .filter(|q| finite(&q[..]))
            .map(|q| v3([q[0], q[1], 0.03]))
            .collect();
        if pts.len() >= 2 {
            push(
                &mut e,
                "lines",
                json!({
                    "type": 0, "pose": pose([0.0; 3], IDENTITY), "thickness": 0.04, "scale_invariant": false,
                    "points": pts, "color": color(0.1, 0.4, 1.0, 1.0), "colors": [], "indices": []
                }),
            );
            any = true;
        }
    }
    // The goal once the planner pursues one (state != idle).
    if let Some(s) = &inp.status
        && s.state != 0
        && finite(&s.goal)
    {
        push(
            &mut e,
            "arrows",
            json!({
                "pose": pose([s.goal[0], s.goal[1], 0.05], quat_yaw(s.goal[2])),
                "shaft_length": 0.35, "shaft_diameter": 0.05, "head_length": 0.15, "head_diameter": 0.12,
                "color": color(0.1, 0.8, 0.2, 1.0)
            }),
        );
        any = true;
    }
    any.then_some(Value::Object(e))
}

fn chair_entity(inp: &SceneInputs, geo: &SceneGeometry, stamp_ns: u64) -> Option<Value> {
    let o = inp.odom.as_ref()?;
    if !finite(&o.pose) {
        return None;
    }
    let f = &geo.footprint;
    let mut e = entity("chair", "chair", stamp_ns);
    let len = f.chair_front_x_m - f.chair_rear_x_m;
    push(
        &mut e,
        "cubes",
        json!({
            "pose": pose([(f.chair_front_x_m + f.chair_rear_x_m) * 0.5, 0.0, geo.seat_height_m * 0.5], IDENTITY),
            "size": v3([len, f.chair_width_m, geo.seat_height_m]),
            "color": color(0.2, 0.45, 0.85, 0.55),
        }),
    );
    // Heading: an arrow from O along the chair's x.
    push(
        &mut e,
        "arrows",
        json!({
            "pose": pose([0.0, 0.0, geo.seat_height_m + 0.02], IDENTITY),
            "shaft_length": 0.5, "shaft_diameter": 0.04, "head_length": 0.15, "head_diameter": 0.1,
            "color": color(1.0, 1.0, 1.0, 1.0)
        }),
    );
    for side in [1.0, -1.0] {
        push(
            &mut e,
            "spheres",
            json!({
                "pose": pose([-geo.handle_offset_m, side * geo.handle_spacing_m * 0.5, geo.handle_height_m], IDENTITY),
                "size": v3([0.06; 3]),
                "color": color(0.1, 0.1, 0.1, 1.0),
            }),
        );
    }
    Some(Value::Object(e))
}

fn robot_entity(inp: &SceneInputs, geo: &SceneGeometry, stamp_ns: u64) -> Option<Value> {
    let s = inp.state.as_ref()?;
    if !finite(&[
        s.lean_rad[0],
        s.lean_rad[1],
        s.ball_pos_m[0],
        s.ball_pos_m[1],
        s.yaw_rad,
    ]) {
        return None;
    }
    let mut e = entity("robot", "body", stamp_ns);
    push_ball_and_body(&mut e, s, geo);
    if let Some(a) = &inp.arms {
        push_arms(&mut e, a, geo);
    }
    // A label above the head: what a user watches the run for.
    let text = robot_label(inp);
    if !text.is_empty() {
        push(
            &mut e,
            "texts",
            json!({
                "pose": pose([0.0, 0.0, 0.35], IDENTITY), "billboard": true, "font_size": 14.0,
                "scale_invariant": true, "color": color(1.0, 1.0, 1.0, 1.0), "text": text
            }),
        );
    }
    Some(Value::Object(e))
}

/// The ball and the body between it and the shoulder, in {B} (shoulder centre, yaw-aligned):
/// the ball and the body axis are found by undoing the lean from the shoulder.
fn push_ball_and_body(
    e: &mut serde_json::Map<String, Value>,
    s: &BallbotState,
    geo: &SceneGeometry,
) {
    let yaw_inv = quat_yaw(-s.yaw_rad);
    let axis_b = rotate(yaw_inv, body_axis(s.lean_rad));
    let ball_b = [
        -axis_b[0] * geo.shoulder_height_m,
        -axis_b[1] * geo.shoulder_height_m,
        -axis_b[2] * geo.shoulder_height_m,
    ];
    push(
        e,
        "spheres",
        json!({
            "pose": pose(ball_b, IDENTITY),
            "size": v3([2.0 * geo.ball_radius_m; 3]),
            "color": color(0.85, 0.2, 0.2, 1.0),
        }),
    );
    let mid = [ball_b[0] * 0.5, ball_b[1] * 0.5, ball_b[2] * 0.5];
    push(
        e,
        "cylinders",
        json!({
            "pose": pose(mid, quat_z_to(axis_b)),
            "size": v3([0.2, 0.2, geo.shoulder_height_m]),
            "bottom_scale": 1.0, "top_scale": 0.8,
            "color": color(0.8, 0.8, 0.82, 0.9),
        }),
    );
}

/// Each arm as a line from its shoulder to its hand, with the hand as a sphere.
fn push_arms(e: &mut serde_json::Map<String, Value>, a: &ArmState, geo: &SceneGeometry) {
    let mut segs = Vec::new();
    for (i, side) in [(0usize, 1.0), (1, -1.0)] {
        let h = a.hand_pos_body_m[i];
        if !finite(&h) {
            continue;
        }
        segs.push(v3([0.0, side * geo.shoulder_lateral_m, 0.0]));
        segs.push(v3(h));
        push(
            e,
            "spheres",
            json!({"pose": pose(h, IDENTITY), "size": v3([0.07; 3]), "color": color(0.95, 0.75, 0.2, 1.0)}),
        );
    }
    if !segs.is_empty() {
        push(
            e,
            "lines",
            json!({
                "type": 2, "pose": pose([0.0; 3], IDENTITY), "thickness": 0.05, "scale_invariant": false,
                "points": segs, "color": color(0.95, 0.75, 0.2, 1.0), "colors": [], "indices": []
            }),
        );
    }
}

/// The chair's speed and the estimated mass, as far as they are known.
fn robot_label(inp: &SceneInputs) -> String {
    let mut text = String::new();
    if let Some(o) = &inp.odom
        && o.v_mps.is_finite()
    {
        text.push_str(&format!("chair {:.2} m/s", o.v_mps));
    }
    if let Some(p) = &inp.params
        && p.mass_kg.is_finite()
    {
        if !text.is_empty() {
            text.push_str(", ");
        }
        text.push_str(&format!("est. mass {:.1} kg", p.mass_kg));
    }
    text
}

/// Handle forces as arrows from each hand, along the force the hand applies to its handle.
fn force_entity(inp: &SceneInputs, geo: &SceneGeometry, stamp_ns: u64) -> Option<Value> {
    let w = inp.wrench.as_ref()?;
    let a = inp.arms.as_ref()?;
    let mut e = entity("forces", "body", stamp_ns);
    let mut any = false;
    for i in 0..2 {
        let (f, h) = (w.hand_force_body_n[i], a.hand_pos_body_m[i]);
        if !finite(&f) || !finite(&h) {
            continue;
        }
        let mag = (f[0] * f[0] + f[1] * f[1] + f[2] * f[2]).sqrt();
        let len = mag * geo.force_scale_m_per_n;
        if len < 1e-3 {
            continue;
        }
        let head = len.min(0.08);
        push(
            &mut e,
            "arrows",
            json!({
                "pose": pose(h, quat_x_to(f)),
                "shaft_length": len - head, "shaft_diameter": 0.025, "head_length": head, "head_diameter": 0.06,
                "color": color(1.0, 0.45, 0.0, 1.0)
            }),
        );
        any = true;
    }
    any.then_some(Value::Object(e))
}

fn transform(parent: &str, child: &str, t: [f64; 3], q: Quat, stamp_ns: u64) -> Value {
    json!({
        "timestamp": stamp(stamp_ns), "parent_frame_id": parent, "child_frame_id": child,
        "translation": v3(t), "rotation": {"x": q[0], "y": q[1], "z": q[2], "w": q[3]}
    })
}

/// The frame tree: map -> odom (the odometry origin), odom -> chair, ball, body_lean, body.
pub fn transforms(
    inp: &SceneInputs,
    geo: &SceneGeometry,
    odom_origin: [f64; 3],
    stamp_ns: u64,
) -> Value {
    let mut tf = Vec::new();
    if finite(&odom_origin) {
        tf.push(transform(
            "map",
            "odom",
            [odom_origin[0], odom_origin[1], 0.0],
            quat_yaw(odom_origin[2]),
            stamp_ns,
        ));
    }
    if let Some(o) = &inp.odom
        && finite(&o.pose)
    {
        tf.push(transform(
            "odom",
            "chair",
            [o.pose[0], o.pose[1], 0.0],
            quat_yaw(o.pose[2]),
            stamp_ns,
        ));
    }
    if let Some(s) = &inp.state
        && finite(&[
            s.lean_rad[0],
            s.lean_rad[1],
            s.ball_pos_m[0],
            s.ball_pos_m[1],
            s.yaw_rad,
        ])
    {
        let c = [s.ball_pos_m[0], s.ball_pos_m[1], geo.ball_radius_m];
        let yaw = quat_yaw(s.yaw_rad);
        let axis = body_axis(s.lean_rad);
        tf.push(transform("odom", "ball", c, yaw, stamp_ns));
        tf.push(transform(
            "odom",
            "body_lean",
            c,
            quat_mul(quat_z_to(axis), yaw),
            stamp_ns,
        ));
        let sh = [
            c[0] + axis[0] * geo.shoulder_height_m,
            c[1] + axis[1] * geo.shoulder_height_m,
            c[2] + axis[2] * geo.shoulder_height_m,
        ];
        tf.push(transform("odom", "body", sh, yaw, stamp_ns));
    }
    json!({"transforms": tf})
}

/// JSON schema of the `foxglove.SceneUpdate` subset this module writes (the viewer recognises the
/// schema by name; the schema documents the fields for other JSON readers).
pub fn scene_schema() -> Value {
    let num = json!({"type": "number"});
    let vec3 = json!({"type": "object", "properties": {"x": num, "y": num, "z": num}});
    let quat = json!({"type": "object", "properties": {"x": num, "y": num, "z": num, "w": num}});
    let pose = json!({"type": "object", "properties": {"position": vec3, "orientation": quat}});
    let color = json!({"type": "object", "properties": {"r": num, "g": num, "b": num, "a": num}});
    let time = json!({"type": "object", "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}}});
    let prim = |extra: Value| {
        let mut p = json!({"pose": pose, "color": color});
        if let (Value::Object(m), Value::Object(x)) = (&mut p, extra) {
            m.extend(x);
        }
        json!({"type": "array", "items": {"type": "object", "properties": p}})
    };
    json!({
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": SCENE_SCHEMA,
        "description": "An update to the entities of a 3D scene (subset written by tap serve)",
        "type": "object",
        "properties": {
            "deletions": {"type": "array", "items": {"type": "object", "properties": {
                "timestamp": time, "type": {"type": "integer"}, "id": {"type": "string"}}}},
            "entities": {"type": "array", "items": {"type": "object", "properties": {
                "timestamp": time, "frame_id": {"type": "string"}, "id": {"type": "string"},
                "lifetime": time, "frame_locked": {"type": "boolean"},
                "metadata": {"type": "array", "items": {"type": "object", "properties": {
                    "key": {"type": "string"}, "value": {"type": "string"}}}},
                "arrows": prim(json!({"shaft_length": num, "shaft_diameter": num, "head_length": num, "head_diameter": num})),
                "cubes": prim(json!({"size": vec3})),
                "spheres": prim(json!({"size": vec3})),
                "cylinders": prim(json!({"size": vec3, "bottom_scale": num, "top_scale": num})),
                "lines": prim(json!({"type": {"type": "integer"}, "thickness": num, "scale_invariant": {"type": "boolean"},
                    "points": {"type": "array", "items": vec3}, "colors": {"type": "array", "items": color},
                    "indices": {"type": "array", "items": {"type": "integer"}}})),
                "triangles": prim(json!({"points": {"type": "array", "items": vec3}})),
                "texts": prim(json!({"billboard": {"type": "boolean"}, "font_size": num, "scale_invariant": {"type": "boolean"}, "text": {"type": "string"}})),
                "models": {"type": "array", "items": {"type": "object"}}
            }}}
        }
    })
}

/// JSON schema of `foxglove.FrameTransforms`.
pub fn tf_schema() -> Value {
    let num = json!({"type": "number"});
    json!({
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": TF_SCHEMA,
        "description": "Transforms between coordinate frames",
        "type": "object",
        "properties": {"transforms": {"type": "array", "items": {"type": "object", "properties": {
            "timestamp": {"type": "object", "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}}},
            "parent_frame_id": {"type": "string"}, "child_frame_id": {"type": "string"},
            "translation": {"type": "object", "properties": {"x": num, "y": num, "z": num}},
            "rotation": {"type": "object", "properties": {"x": num, "y": num, "z": num, "w": num}}
        }}}}
    })
}

#[cfg(test)]
// Messages are built from their zeroed Default (header included) and filled field by field.
#[allow(clippy::field_reassign_with_default)]
mod tests {
    use super::*;

    fn close(a: f64, b: f64) -> bool {
        (a - b).abs() < 1e-9
    }

    fn q_of(v: &Value) -> Quat {
        let f = |k: &str| v[k].as_f64().unwrap();
        [f("x"), f("y"), f("z"), f("w")]
    }

    fn xyz(v: &Value) -> [f64; 3] {
        [
            v["x"].as_f64().unwrap(),
            v["y"].as_f64().unwrap(),
            v["z"].as_f64().unwrap(),
        ]
    }

    fn find<'a>(u: &'a Value, id: &str) -> Option<&'a Value> {
        u["entities"]
            .as_array()
            .unwrap()
            .iter()
            .find(|e| e["id"] == id)
    }

    fn find_tf<'a>(t: &'a Value, child: &str) -> &'a Value {
        t["transforms"]
            .as_array()
            .unwrap()
            .iter()
            .find(|x| x["child_frame_id"] == child)
            .unwrap_or_else(|| panic!("no transform to {child}: {t}"))
    }

    #[test]
    fn merged_blocks_cover_exactly_the_blocking_cells() {
        let mut g = Grid::new(40, 30, 0.05, [1.0, -2.0, 0.0], Cell::Free).unwrap();
        g.add_border(2);
        g.fill_box_m(1.5, -1.5, 1.8, -0.9, Cell::Occupied);
        g.set(20, 20, Cell::Unknown);
        g.set(21, 20, Cell::Unknown);
        let blocks = blocking_blocks(&g);
        let mut covered = vec![None; g.len()];
        for (x0, y0, w, h, c) in &blocks {
            for iy in *y0..y0 + h {
                for ix in *x0..x0 + w {
                    assert!(covered[g.index(ix, iy)].is_none(), "overlap at {ix},{iy}");
                    covered[g.index(ix, iy)] = Some(*c);
                }
            }
        }
        for iy in 0..g.height() {
            for ix in 0..g.width() {
                let c = g.cells()[g.index(ix, iy)];
                let want = c.is_blocking().then_some(c);
                assert_eq!(covered[g.index(ix, iy)], want, "cell {ix},{iy}");
            }
        }
        // The border alone is 4 blocks at most, not one per cell.
        assert!(blocks.len() < 12, "{} blocks", blocks.len());
        let u = map_update(&g, &SceneGeometry::default(), 5);
        let cubes = find(&u, "map").unwrap()["cubes"].as_array().unwrap();
        assert_eq!(cubes.len(), blocks.len());
        // Sizes and positions in metres in the map frame: the map's origin offsets the blocks.
        let area: f64 = cubes
            .iter()
            .map(|c| c["size"]["x"].as_f64().unwrap() * c["size"]["y"].as_f64().unwrap())
            .sum();
        let n_block = g.cells().iter().filter(|c| c.is_blocking()).count();
        assert!(close(area, n_block as f64 * 0.05 * 0.05), "{area}");
        let minx = cubes
            .iter()
            .map(|c| {
                c["pose"]["position"]["x"].as_f64().unwrap()
                    - c["size"]["x"].as_f64().unwrap() / 2.0
            })
            .fold(f64::INFINITY, f64::min);
        assert!(close(minx, 1.0), "{minx}");
    }

    #[test]
    fn transforms_place_the_chair_and_the_leaning_body() {
        let geo = SceneGeometry::default();
        let mut inp = SceneInputs::default();
        let mut o = ChairOdometry::default();
        o.pose = [1.0, 2.0, 0.5];
        inp.odom = Some(o);
        let mut s = BallbotState::default();
        s.ball_pos_m = [0.3, -0.2];
        s.lean_rad = [0.1, 0.0];
        s.yaw_rad = 0.5;
        inp.state = Some(s);
        let t = transforms(&inp, &geo, [1.2, 4.0, 0.3], 7);
        let odom = find_tf(&t, "odom");
        assert_eq!(odom["parent_frame_id"], "map");
        assert_eq!(xyz(&odom["translation"]), [1.2, 4.0, 0.0]);
        let q = q_of(&odom["rotation"]);
        assert!(close(2.0 * q[2].atan2(q[3]), 0.3));
        let chair = find_tf(&t, "chair");
        assert_eq!(xyz(&chair["translation"]), [1.0, 2.0, 0.0]);
        // A forward lean of 0.1 rad puts the shoulder L tan(0.1)/|.| ahead of the ball, lower by cos.
        let body = xyz(&find_tf(&t, "body")["translation"]);
        let l = geo.shoulder_height_m;
        assert!(close(body[0], 0.3 + l * 0.1f64.sin()), "{body:?}");
        assert!(close(body[1], -0.2));
        assert!(close(body[2], geo.ball_radius_m + l * 0.1f64.cos()));
        // body_lean's z axis is the body axis; its x axis carries the yaw.
        let ql = q_of(&find_tf(&t, "body_lean")["rotation"]);
        let z = rotate(ql, [0.0, 0.0, 1.0]);
        let a = body_axis([0.1, 0.0]);
        assert!(
            close(z[0], a[0]) && close(z[1], a[1]) && close(z[2], a[2]),
            "{z:?}"
        );
        assert!(close(body_axis([0.0, 0.2])[1], 0.2f64.sin()));
        // Nothing arrived: only map -> odom.
        let t0 = transforms(&SceneInputs::default(), &geo, [0.0; 3], 0);
        assert_eq!(t0["transforms"].as_array().unwrap().len(), 1);
    }

    #[test]
    fn forces_are_arrows_along_the_force_with_length_by_magnitude() {
        let geo = SceneGeometry::default();
        let mut inp = SceneInputs::default();
        let mut w = HandleWrench::default();
        w.hand_force_body_n = [[30.0, 40.0, 0.0], [0.0, 0.0, 0.0]];
        let mut a = ArmState::default();
        a.hand_pos_body_m = [[0.4, 0.22, -0.4], [0.4, -0.22, -0.4]];
        inp.wrench = Some(w);
        inp.arms = Some(a);
        let u = dynamic_update(&inp, &geo, 1);
        let arrows = find(&u, "forces").unwrap()["arrows"].as_array().unwrap();
        assert_eq!(arrows.len(), 1, "a zero force draws no arrow");
        let ar = &arrows[0];
        assert_eq!(xyz(&ar["pose"]["position"]), [0.4, 0.22, -0.4]);
        let len = ar["shaft_length"].as_f64().unwrap() + ar["head_length"].as_f64().unwrap();
        assert!(close(len, 50.0 * geo.force_scale_m_per_n));
        let d = rotate(q_of(&ar["pose"]["orientation"]), [1.0, 0.0, 0.0]);
        assert!(
            close(d[0], 0.6) && close(d[1], 0.8) && close(d[2], 0.0),
            "{d:?}"
        );
        // No robot state yet: no robot entity, the frame is absent anyway.
        assert!(find(&u, "robot").is_none() && find(&u, "chair").is_none());
        let d = rotate(quat_x_to([-1.0, 0.0, 0.0]), [1.0, 0.0, 0.0]);
        assert!(close(d[0], -1.0), "{d:?}");
    }

    #[test]
    fn robot_chair_path_and_label_appear_and_non_finite_inputs_are_left_out() {
        let geo = SceneGeometry::default();
        let mut inp = SceneInputs::default();
        let mut s = BallbotState::default();
        s.lean_rad = [0.05, -0.02];
        inp.state = Some(s);
        let mut a = ArmState::default();
        a.hand_pos_body_m = [[0.4, 0.22, -0.4], [0.4, -0.22, -0.4]];
        inp.arms = Some(a);
        let mut o = ChairOdometry::default();
        o.v_mps = 0.31;
        inp.odom = Some(o);
        let mut p = ChairParams::default();
        p.mass_kg = 79.42;
        inp.params = Some(p);
        let mut path = NavPath::default();
        path.len = 3;
        path.points_m[..3].copy_from_slice(&[[0.0, 0.0], [1.0, 0.0], [2.0, 1.0]]);
        inp.path = Some(path);
        let u = dynamic_update(&inp, &geo, 9);
        let robot = find(&u, "robot").unwrap();
        assert_eq!(robot["frame_id"], "body");
        // The ball sits one shoulder height down the body axis from the shoulder.
        let ball = xyz(&robot["spheres"][0]["pose"]["position"]);
        let r = (ball[0].powi(2) + ball[1].powi(2) + ball[2].powi(2)).sqrt();
        assert!(
            close(r, geo.shoulder_height_m) && ball[0] < 0.0 && ball[1] > 0.0,
            "{ball:?}"
        );
        assert_eq!(
            robot["lines"][0]["points"].as_array().unwrap().len(),
            4,
            "two arms"
        );
        assert_eq!(
            robot["texts"][0]["text"],
            "chair 0.31 m/s, est. mass 79.4 kg"
        );
        assert_eq!(
            find(&u, "chair").unwrap()["cubes"]
                .as_array()
                .unwrap()
                .len(),
            1
        );
        let line = &find(&u, "path").unwrap()["lines"][0];
        assert_eq!(line["points"].as_array().unwrap().len(), 3);
        assert!(!u.to_string().contains("null"), "{u}");

        inp.state.as_mut().unwrap().lean_rad[0] = f64::NAN;
        inp.odom.as_mut().unwrap().pose[0] = f64::INFINITY;
        let u = dynamic_update(&inp, &geo, 9);
        assert!(find(&u, "robot").is_none() && find(&u, "chair").is_none());
        let t = transforms(&inp, &geo, [0.0; 3], 9);
        assert_eq!(t["transforms"].as_array().unwrap().len(), 1);
        assert!(!u.to_string().contains("null") && !t.to_string().contains("null"));
    }
}
