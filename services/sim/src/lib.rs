//! Plant simulator library: ballbot (two planar ball+body models plus yaw), arms coupling, wheelchair
//! truth model, sensor noise, motor-driver watchdog. Pure code: no IPC, threads or I/O.
//!
//! Frames: world {I} (x, y horizontal, z up, floor at z = 0); the ballbot's planar models live in the
//! world x-z and y-z planes; the body frame {B} of the paper has its origin at the shoulder centre and
//! is rotated by the body yaw only (z vertical). "Body-fixed" means rotating with yaw and lean.

// Per-axis / per-arm index loops mirror the equations (x, y, z components) more clearly than
// iterator chains.
#![allow(clippy::needless_range_loop)]

pub mod arms;
pub mod ballbot;
pub mod error;
pub mod latency;
pub mod linear;
pub mod node;
pub mod params;
pub mod plant;
pub mod resume;
pub mod rng;
pub mod sensors;
pub mod settings;
pub mod watchdog;

pub use arms::{ArmJointMeasurement, ArmModelKind, ArmPlantConfig, Arms};
pub use ballbot::{
    Ballbot, BallbotInputs, BallbotState, BallbotTruth, ComOffset, ForcePoint, PlaneState,
    PointForce,
};
pub use error::SimError;
pub use params::BallbotParams;
pub use plant::{
    ExternalBodyForce, InitialPose, Plant, PlantConfig, PlantInputs, PlantTruth, TorqueCommand,
};
pub use rng::Rng;
pub use sensors::{
    ArmMeasurement, ArmTruth, BallbotMeasurement, ChairOdometry, SensorNoiseConfig, Sensors,
};
pub use watchdog::{MotorWatchdog, WatchdogConfig, WatchdogStatus};
pub use wheelchair::{ChairGeometry, ChairState, TruthParams};
