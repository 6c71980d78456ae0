//! Every message of the pipeline. Frames: {I} world (x, y horizontal, z up), {B} robot body
//! (origin at the shoulder centre, yaw-aligned, z vertical), {W} wheelchair (origin at the
//! rear-axle midpoint O, x forward). Arrays `[x, y]` of lean angles are per plane: index 0 is the
//! lean in the x-z plane (about the y axis, positive moves the CoM towards +x), index 1 the lean in
//! the y-z plane (positive moves the CoM towards +y). Arm arrays are `[left, right]`.

use crate::fixed_str::FixedStr;
use crate::header::Header;
use crate::registry::{FieldInfo, Message, MessageVisitor};
use iceoryx2::prelude::ZeroCopySend;
use serde::{Deserialize, Serialize};

macro_rules! messages {
    ($(
        $(#[doc = $sdoc:literal])*
        $name:ident = $tname:literal {
            $( $(#[$fattr:meta])* $field:ident : $ty:ty, $unit:literal, $fdoc:literal; )*
        }
    )*) => {
        $(
            $(#[doc = $sdoc])*
            #[repr(C)]
            #[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend, Serialize, Deserialize)]
            #[type_name($tname)]
            pub struct $name {
                pub header: Header,
                $( #[doc = $fdoc] $(#[$fattr])* pub $field: $ty, )*
            }

            impl Default for $name {
                fn default() -> Self {
                    // SAFETY: every field is a number, bool, array of those or a FixedStr
                    // (length + bytes), for all of which the all-zero bit pattern is valid.
                    unsafe { core::mem::zeroed() }
                }
            }

            impl Message for $name {
                const TYPE_NAME: &'static str = $tname;
                const DOC: &'static str = concat!($($sdoc, "\n",)* "");
                const FIELDS: &'static [FieldInfo] = &[
                    $( FieldInfo {
                        name: stringify!($field),
                        ty: stringify!($ty),
                        unit: $unit,
                        doc: $fdoc,
                        offset: core::mem::offset_of!($name, $field),
                        size: core::mem::size_of::<$ty>(),
                    }, )*
                ];
                fn header(&self) -> &Header { &self.header }
                fn header_mut(&mut self) -> &mut Header { &mut self.header }
            }
        )*

        pub(crate) const REGISTERED: &[&str] = &[$($tname),*];

        pub(crate) fn visit_registered<V: MessageVisitor>(type_name: &str, v: V) -> Option<V::Output> {
            $( if type_name == $tname { return Some(v.visit::<$name>()); } )*
            None
        }
    };
}

/// Capacity of a published navigation path.
pub const NAV_PATH_CAPACITY: usize = 512;
/// Capacity of a hot-swap state snapshot.
pub const HANDOVER_CAPACITY: usize = 64 * 1024;
/// Capacity of a control-channel message (JSON).
pub const CONTROL_CAPACITY: usize = 16 * 1024;
/// Capacity of the hop benchmark's large payload.
pub const BENCH_LARGE_BYTES: usize = 1 << 20;

messages! {
    /// The ballbot as its own sensors measure it (IMU, ball encoders, arm joint encoders), noisy.
    /// (v2: the arms' CoM and mass are the controllers' business, from their nominal model.)
    BallbotState = "ballbot/BallbotState/v2" {
        lean_rad: [f64; 2], "rad", "Body lean per plane (x-z, y-z) in {I}";
        lean_rate_radps: [f64; 2], "rad/s", "Body lean rate per plane";
        ball_pos_m: [f64; 2], "m", "Ball centre position in {I}";
        ball_vel_mps: [f64; 2], "m/s", "Ball centre velocity in {I}";
        yaw_rad: f64, "rad", "Body yaw";
        yaw_rate_radps: f64, "rad/s", "Body yaw rate";
    }

    /// Ground truth of the robot. Evaluation only: no controller or estimator may read it.
    BallbotTruth = "ballbot/BallbotTruth/v1" {
        lean_rad: [f64; 2], "rad", "Body lean per plane";
        lean_rate_radps: [f64; 2], "rad/s", "Body lean rate per plane";
        com_lean_rad: [f64; 2], "rad", "Whole-robot CoM lean (including arms) per plane";
        ball_pos_m: [f64; 2], "m", "Ball position in {I}";
        ball_vel_mps: [f64; 2], "m/s", "Ball velocity in {I}";
        yaw_rad: f64, "rad", "Body yaw";
        yaw_rate_radps: f64, "rad/s", "Body yaw rate";
        ball_torque_nm: [f64; 2], "N m", "Ball torque applied by the motor driver (after the watchdog)";
        hand_force_n: [[f64; 3]; 2], "N", "Force each hand applies to its handle, in {I}";
        body_force_n: [f64; 3], "N", "External disturbance force on the body, in {I}";
    }

    /// Ball drive torque command of the balancing controller.
    BallTorque = "ballbot/BallTorque/v1" {
        torque_nm: [f64; 2], "N m", "Ball torque per plane (x-z, y-z) in {I}";
        yaw_torque_nm: f64, "N m", "Body yaw torque";
        state_seq: u64, "", "Sequence number of the BallbotState this torque was computed from";
        state_stamp_ns: i64, "ns", "Stamp of that state";
        state_recv_wall_ns: u64, "ns (wall)", "CLOCK_REALTIME when the balancer received that state";
    }

    /// Desired whole-robot CoM lean (the balancer tracks it) and yaw.
    LeanCommand = "ballbot/LeanCommand/v1" {
        com_lean_body_rad: [f64; 2], "rad", "Desired CoM lean in {B}: [forward, left]";
        yaw_rad: f64, "rad", "Desired body yaw in {I}";
        yaw_rate_radps: f64, "rad/s", "Desired body yaw rate (feedforward)";
        hold_position: u32, "", "1: ignore the lean and hold the ball in place (standing)";
    }

    /// The arms as their joint encoders and torque sensors measure them, noisy.
    ArmState = "ballbot/ArmState/v1" {
        hand_pos_body_m: [[f64; 3]; 2], "m", "Hand positions in {B} [left, right]";
        hand_vel_body_mps: [[f64; 3]; 2], "m/s", "Hand velocities in {B}";
        hand_force_body_n: [[f64; 3]; 2], "N", "Force each hand applies to the handle, in {B} (joint torque sensing)";
        grasping: u32, "", "1 while both hands hold the handles";
    }

    /// The arms' joint encoders and link-side joint torque sensors, noisy (multibody arms only).
    ArmJoints = "ballbot/ArmJoints/v1" {
        q_rad: [[f64; 7]; 2], "rad", "Joint angles JRA1..JRA7 [left, right] (encoders)";
        qd_radps: [[f64; 7]; 2], "rad/s", "Joint velocities";
        tau_sensed_nm: [[f64; 7]; 2], "N m", "Joint torques on the link side of the joint friction (torque sensors)";
    }

    /// Commands of the arm impedance controller: a task-space force per hand (force-source arms)
    /// or joint torques (multibody arms), as `joint_torques` says.
    /// (v2: joint torques.)
    ArmCommand = "ballbot/ArmCommand/v2" {
        force_body_n: [[f64; 3]; 2], "N", "Commanded hand force in {B} [left, right]";
        joint_torque_nm: [[f64; 7]; 2], "N m", "Commanded joint torques JRA1..JRA7 [left, right]";
        joint_torques: u32, "", "1: the joint torques are the command; 0: the hand forces are";
    }

    /// End-effector targets of the pushing controller.
    EeTargets = "ballbot/EeTargets/v1" {
        pos_body_m: [[f64; 3]; 2], "m", "Target hand positions in {B} [left, right]";
        vel_body_mps: [[f64; 3]; 2], "m/s", "Target hand velocities in {B}";
    }

    /// Estimated handle wrench, moving-average filtered.
    HandleWrench = "ballbot/HandleWrench/v1" {
        hand_force_body_n: [[f64; 3]; 2], "N", "Filtered force per hand in {B}";
        total_force_body_n: [f64; 3], "N", "Filtered total hand force in {B}";
        chair_force_n: [f64; 2], "N", "Total force on the chair in {W} [x, y]";
        chair_torque_o_nm: f64, "N m", "Torque on the chair about O";
        chair_rel_yaw_rad: f64, "rad", "Chair heading relative to the body, from the hand positions";
        filter_delay_s: f64, "s", "Group delay of the moving average; consumers align to it";
    }

    /// Chair odometry as a tracking camera (T265) on the chair measures it: noisy, drifting with
    /// distance, and some milliseconds old (v2: the sample's own time; v3: yaw acceleration).
    ChairOdometry = "ballbot/ChairOdometry/v3" {
        pose: [f64; 3], "m, m, rad", "Rear-axle centre O in {I}: [x, y, heading]";
        v_mps: f64, "m/s", "Forward velocity in {W}";
        omega_radps: f64, "rad/s", "Yaw rate";
        accel_w_mps2: [f64; 2], "m/s^2", "Acceleration of O in {W} [x, y]";
        yaw_accel_radps2: f64, "rad/s^2", "Yaw acceleration (the T265 reports angular acceleration)";
        sample_stamp_ns: i64, "ns", "When the camera took this sample (its device timestamp, in the pipeline's clock); the header stamp is when it was published";
    }

    /// Ground truth of the chair. Evaluation only.
    ChairTruth = "ballbot/ChairTruth/v1" {
        pose: [f64; 3], "m, m, rad", "Rear-axle centre O in {I}: [x, y, heading]";
        v_mps: f64, "m/s", "Forward velocity";
        omega_radps: f64, "rad/s", "Yaw rate";
        accel_w_mps2: [f64; 2], "m/s^2", "Acceleration of O in {W} [x, y]";
        force_x_n: f64, "N", "Input force along {W} x";
        torque_o_nm: f64, "N m", "Input torque about O";
        mass_kg: f64, "kg", "True total mass (chair + load)";
        com_w_m: [f64; 2], "m", "True CoM in {W}";
        inertia_kgm2: f64, "kg m^2", "True inertia about the CoM";
    }

    /// Online EKF estimate of the chair's parameters phi = [m, m p_x, m p_y, I + m p^2, sigma_v]
    /// (v2: with the improved model's friction terms beyond the viscous one).
    ChairParams = "ballbot/ChairParams/v2" {
        phi: [f64; 5], "kg, kg m, kg m, kg m^2, N s/m", "Parameter vector";
        phi_cov: [f64; 25], "", "Covariance of phi, row-major 5x5";
        mass_kg: f64, "kg", "Estimated mass";
        com_w_m: [f64; 2], "m", "Estimated CoM in {W}";
        inertia_kgm2: f64, "kg m^2", "Estimated inertia about the CoM";
        sigma_v: f64, "N s/m", "Viscous rolling coefficient";
        excitation: f64, "", "Excitation measure; updates are frozen below the threshold";
        updating: u32, "", "1 while parameter updates are enabled";
        coulomb: [f64; 2], "N, N m", "Estimated Coulomb rolling force F_c and scrub torque tau_s (0 for the paper's model)";
        coulomb_std: [f64; 2], "N, N m", "One-sigma of those";
        coulomb_smoothing: [f64; 2], "m/s, rad/s", "The model's tanh smoothing [eps_v, eps_omega] of those terms (0: not estimated)";
        sigma_omega: f64, "N m s/rad", "Yaw viscous coefficient the filter uses";
    }

    /// Desired chair velocity (teleop, planner, or the supervisor's safe stop).
    VelocityCommand = "ballbot/VelocityCommand/v1" {
        v_mps: f64, "m/s", "Desired forward velocity of the chair";
        omega_radps: f64, "rad/s", "Desired yaw rate of the chair";
        source: u32, "", "0 teleop script, 1 keyboard, 2 gamepad, 3 planner, 4 tap, 5 supervisor";
    }

    /// What the pushing controller is doing.
    PusherStatus = "ballbot/PusherStatus/v1" {
        steering_angle_rad: f64, "rad", "Steering angle beta (body relative to chair)";
        com_lean_body_rad: [f64; 2], "rad", "Commanded CoM lean in {B}";
        ref_v_mps: f64, "m/s", "Rate-limited velocity reference";
        ref_omega_radps: f64, "rad/s", "Rate-limited yaw-rate reference";
        wrench_des: [f64; 2], "N, N m", "Desired chair wrench [F_x, tau_O]";
        mode: u32, "", "0 paper, 1 improved";
        cmd_stale: u32, "", "1 while the velocity command is stale (bringing the chair to rest)";
    }

    /// A navigation goal for the rear-axle centre O.
    NavGoal = "ballbot/NavGoal/v1" {
        pose: [f64; 3], "m, m, rad", "Goal [x, y, heading] in {I}";
        tolerance_m: f64, "m", "Position tolerance";
    }

    /// The planner's global path.
    NavPath = "ballbot/NavPath/v1" {
        len: u32, "", "Number of valid points";
        #[serde(with = "serde_big_array::BigArray")]
        points_m: [[f64; 2]; NAV_PATH_CAPACITY], "m", "Path points in {I}";
    }

    /// Planner status.
    NavStatus = "ballbot/NavStatus/v1" {
        state: u32, "", "0 idle, 1 planning, 2 driving, 3 reached, 4 unreachable, 5 blocked";
        pose: [f64; 3], "m, m, rad", "Estimated pose of O";
        goal: [f64; 3], "m, m, rad", "Current goal";
        dist_to_goal_m: f64, "m", "Remaining path length";
        clearance_m: f64, "m", "Distance of the footprint to the nearest obstacle";
        cmd: [f64; 2], "m/s, rad/s", "Commanded [v, omega]";
    }

    /// External force on the robot body (compliance tests), applied while fresh.
    BodyDisturbance = "ballbot/BodyDisturbance/v1" {
        force_n: [f64; 3], "N", "Force in {I}";
        height_m: f64, "m", "Application height above the floor";
    }

    /// Supervisor's safety command: bring the chair to rest.
    SafetyCommand = "ballbot/SafetyCommand/v1" {
        stop: u32, "", "1: bring the chair to rest and hold";
        reason: FixedStr<64>, "", "Why";
    }

    /// The supervisor's heartbeat (real time, 10 Hz): a service started by an orchestrator that
    /// stops hearing it for its grace period knows it is unsupervised (the pusher brings the chair
    /// to rest and waits); a restarted orchestrator that adopts the services resumes it.
    SupervisorHeartbeat = "ballbot/SupervisorHeartbeat/v1" {
        orchestrator_pid: u32, "", "Process id of the supervising orchestrator";
        adopted: u32, "", "1: this orchestrator adopted services a predecessor started";
        uptime_s: f64, "s", "Time since this orchestrator started supervising";
    }

    /// Health of one service, published about 10 times a second.
    /// (v2: cumulative compute and lockstep wait times, for `pipeline-bench`.)
    Health = "ballbot/Health/v2" {
        service: FixedStr<32>, "", "Service name";
        pid: u32, "", "Process id";
        state: u32, "", "0 starting, 1 running, 2 standby, 3 stopping";
        loop_count: u64, "", "Completed cycles";
        overruns: u64, "", "Cycles that missed their period";
        last_cycle_ns: u64, "ns", "Compute time of the last cycle";
        max_cycle_ns: u64, "ns", "Largest compute time so far";
        period_ns: u64, "ns", "Nominal period";
        rate_hz: f64, "Hz", "Measured cycle rate over the last health interval";
        stale_inputs: u32, "", "Number of inputs currently stale";
        latency_p50_ns: u64, "ns", "Service-specific latency median (sim: sensor to torque)";
        latency_p99_ns: u64, "ns", "Service-specific latency p99";
        latency_count: u64, "", "Samples behind the latency figures";
        busy_ns: u64, "ns", "Sum of the compute times of all cycles";
        lockstep_wait_ns: u64, "ns", "Lockstep: time spent in the protocol (master: announcing ticks and waiting for acknowledgements; participant: waiting for its tick)";
    }

    /// Lockstep clock: tick announced by the clock master.
    /// (v2: the count of dropped participants, so that a run that lost one is known.)
    LockstepClock = "ballbot/LockstepClock/v2" {
        tick: u64, "", "Base tick index";
        end: u32, "", "1: the run is over, participants exit";
        dropped: u32, "", "Participants the master dropped so far (silent past the timeout)";
    }

    /// Lockstep participant message: join, tick done, or leave.
    LockstepAck = "ballbot/LockstepAck/v2" {
        participant: FixedStr<32>, "", "Participant (service) name";
        kind: u32, "", "0 join, 1 done, 2 leave";
        pid: u32, "", "Participant's process id: the master drops a participant whose process is gone";
        tick: u64, "", "Tick done (kind 1), or first tick wanted (kind 0)";
        period_ticks: u64, "", "Participant period in base ticks";
    }

    /// Snapshot of a service's state handed from the old to the new instance in a hot-swap.
    HandoverState = "ballbot/HandoverState/v1" {
        last_tick_stamp_ns: i64, "ns", "Stamp of the last tick the old instance published; the new one publishes from the next";
        from_generation: u32, "", "Generation of the old instance";
        to_generation: u32, "", "Generation of the new instance";
        len: u32, "", "Valid bytes in `state` (bincode)";
        #[serde(with = "serde_big_array::BigArray")]
        state: [u8; HANDOVER_CAPACITY], "", "Serialized service state";
    }

    /// Orchestrator -> service instance control (hot-swap).
    ServiceControl = "ballbot/ServiceControl/v1" {
        command: u32, "", "1 hand over to `generation`, 2 resume publishing, 3 stand by";
        generation: u32, "", "Generation the command is addressed to or names";
    }

    /// Hop benchmark payload, small.
    BenchSmall = "ballbot/BenchSmall/v1" {
        #[serde(with = "serde_big_array::BigArray")]
        data: [u8; 224], "", "Filler (256 B message with the header)";
    }

    /// Hop benchmark payload, 1 MiB.
    BenchLarge = "ballbot/BenchLarge/v1" {
        #[serde(with = "serde_big_array::BigArray")]
        data: [u8; BENCH_LARGE_BYTES - 32], "", "Filler (1 MiB message with the header)";
    }
}

/// A control-channel request or response of the orchestrator (JSON text).
#[repr(C)]
#[derive(Debug, Clone, Copy, ZeroCopySend)]
#[type_name("ballbot/ControlText/v1")]
pub struct ControlText {
    pub len: u32,
    pub bytes: [u8; CONTROL_CAPACITY],
}

impl ControlText {
    pub fn new(text: &str) -> Result<Self, String> {
        if text.len() > CONTROL_CAPACITY {
            return Err(format!(
                "control message of {} bytes exceeds {CONTROL_CAPACITY}",
                text.len()
            ));
        }
        let mut bytes = [0u8; CONTROL_CAPACITY];
        bytes[..text.len()].copy_from_slice(text.as_bytes());
        Ok(Self {
            len: text.len() as u32,
            bytes,
        })
    }
    pub fn text(&self) -> String {
        let n = (self.len as usize).min(CONTROL_CAPACITY);
        String::from_utf8_lossy(&self.bytes[..n]).into_owned()
    }
}

/// Values of `ServiceControl::command`.
pub mod control_command {
    pub const HANDOVER: u32 = 1;
    pub const RESUME: u32 = 2;
}

/// Values of `LockstepAck::kind`.
pub mod ack_kind {
    pub const JOIN: u32 = 0;
    pub const DONE: u32 = 1;
    pub const LEAVE: u32 = 2;
}

/// Values of `Health::state`.
pub mod health_state {
    pub const STARTING: u32 = 0;
    pub const RUNNING: u32 = 1;
    pub const STANDBY: u32 = 2;
    pub const STOPPING: u32 = 3;
}

/// Values of `VelocityCommand::source`: who sent the command.
pub mod velocity_source {
    /// A scripted teleop profile.
    pub const SCRIPT: u32 = 0;
    pub const KEYBOARD: u32 = 1;
    pub const GAMEPAD: u32 = 2;
    pub const PLANNER: u32 = 3;
    /// `tap pub` or a viewer through `tap serve`.
    pub const TAP: u32 = 4;
    pub const SUPERVISOR: u32 = 5;
}

/// Values of `NavStatus::state`.
pub mod nav_state {
    pub const IDLE: u32 = 0;
    /// A goal is set but no odometry has arrived yet.
    pub const PLANNING: u32 = 1;
    pub const DRIVING: u32 = 2;
    pub const REACHED: u32 = 3;
    pub const UNREACHABLE: u32 = 4;
    /// No admissible motion, or the odometry is stale: braking.
    pub const BLOCKED: u32 = 5;

    pub fn name(state: u32) -> &'static str {
        match state {
            IDLE => "idle",
            PLANNING => "planning",
            DRIVING => "driving",
            REACHED => "reached",
            UNREACHABLE => "unreachable",
            BLOCKED => "blocked",
            _ => "unknown",
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bench_payload_sizes() {
        assert_eq!(std::mem::size_of::<BenchSmall>(), 256);
        assert_eq!(std::mem::size_of::<BenchLarge>(), BENCH_LARGE_BYTES);
        assert_eq!(std::mem::size_of::<Header>(), 32);
    }
}
