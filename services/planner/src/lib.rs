//! Navigation on a known map for the ballbot pushing a wheelchair (model notes section 5).
//!
//! Pure algorithm code, no IPC, except [`node`], which wires [`Navigator::step`] to topics.
//!
//! - [`grid`], [`mapio`]: occupancy grid with ROS map_server conventions; PGM (P5/P2) + YAML sidecar
//!   reader and writer.
//! - [`distance`]: exact Euclidean distance transform, conservative point clearance.
//! - [`footprint`]: chair rectangle + robot disc about the rear-axle centre O; conservative and exact
//!   clearance.
//! - [`global`]: inflation, 8-connected A* (octile heuristic), shortcutting, footprint check along the path.
//! - [`local`]: dynamic-window planner at 20 Hz with acceleration limits and lag-aware rollouts.
//! - [`navigator`]: goal handling, replanning, goal approach and turn in place; states Idle / Driving /
//!   Reached / Unreachable / Blocked.
//! - [`maps`]: the lab map of the paper's experiment and seeded random maps.
//! - [`sim`]: closed-loop kinematic check with navigation metrics.
//! - [`node`]: the `planner` service (20 Hz) on the pipeline's topics.

pub mod distance;
pub mod error;
pub mod footprint;
pub mod global;
pub mod grid;
pub mod local;
pub mod mapio;
pub mod maps;
pub mod navigator;
pub mod node;
pub mod sim;

pub use distance::DistanceField;
pub use error::{MapError, PlanError};
pub use footprint::{Footprint, FootprintConfig};
pub use global::{GlobalConfig, GlobalPlan, GlobalPlanner, astar, inflate, path_length_m};
pub use grid::{Cell, Grid, Pose2, wrap_angle};
pub use local::{DwaConfig, Twist2, Window};
pub use mapio::{load_map, save_map};
pub use maps::{Scenario, lab_map, lab_scenario, random_map};
pub use navigator::{NavConfig, NavOutput, NavState, Navigator};
pub use sim::{SimConfig, SimReport, simulate};
