//! The topic catalogue: every topic's name, type and QoS, declared once. Every binary opens topics
//! through these constants, so the QoS a service is created with is the same everywhere (in
//! iceoryx2 the creator's QoS defines the service and an opener's is only a minimum).

use crate::messages::*;
use crate::registry::Message;
use std::marker::PhantomData;

/// Quality of service of a topic, mapped onto iceoryx2's publish-subscribe settings by the runtime.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Qos {
    /// Samples a late subscriber receives on connect (1: the last value).
    pub history: usize,
    /// Largest queue a subscriber may request (the recorder asks for the most).
    pub max_buffer: usize,
    /// Queue of an ordinary consumer; overflow drops the oldest, the publisher never blocks.
    pub buffer: usize,
    /// At least 2 so a hot-swap can run old and new instance side by side; more for `tap pub`.
    pub max_publishers: usize,
    pub max_subscribers: usize,
    pub max_nodes: usize,
}

impl Qos {
    /// State and command streams.
    pub const CONTROL: Qos = Qos {
        history: 1,
        max_buffer: 256,
        buffer: 4,
        max_publishers: 4,
        max_subscribers: 16,
        max_nodes: 32,
    };
    /// Infrastructure streams (clock, acks): deep queues, nothing may be dropped.
    pub const INFRA: Qos = Qos {
        history: 0,
        max_buffer: 256,
        buffer: 256,
        max_publishers: 24,
        max_subscribers: 24,
        max_nodes: 40,
    };
    /// Large benchmark payloads: few samples in flight.
    pub const BULK: Qos = Qos {
        history: 0,
        max_buffer: 4,
        buffer: 2,
        max_publishers: 2,
        max_subscribers: 4,
        max_nodes: 8,
    };
}

/// Name, type and QoS of one topic, without the Rust type (for listings).
#[derive(Debug, Clone, Copy)]
pub struct TopicSpec {
    pub name: &'static str,
    pub type_name: &'static str,
    pub qos: Qos,
    /// Nominal publish rate, 0 for event-like topics.
    pub rate_hz: f64,
    pub producer: &'static str,
    pub truth: bool,
}

/// A typed topic.
#[derive(Debug, Clone, Copy)]
pub struct Topic<T: Message> {
    pub spec: TopicSpec,
    _t: PhantomData<T>,
}

impl<T: Message> Topic<T> {
    pub const fn new(
        name: &'static str,
        qos: Qos,
        rate_hz: f64,
        producer: &'static str,
        truth: bool,
    ) -> Self {
        Self {
            spec: TopicSpec {
                name,
                type_name: T::TYPE_NAME,
                qos,
                rate_hz,
                producer,
                truth,
            },
            _t: PhantomData,
        }
    }
    pub fn name(&self) -> &'static str {
        self.spec.name
    }
}

macro_rules! catalogue {
    ($( $(#[doc = $doc:literal])* $konst:ident : $ty:ty = ($name:literal, $qos:expr, $rate:expr, $producer:literal, $truth:expr); )*) => {
        $( $(#[doc = $doc])* pub const $konst: Topic<$ty> = Topic::new($name, $qos, $rate, $producer, $truth); )*
        /// Every fixed topic of the pipeline.
        pub const CATALOGUE: &[TopicSpec] = &[$($konst.spec),*];
    };
}

catalogue! {
    ROBOT_STATE: BallbotState = ("robot/state", Qos::CONTROL, 500.0, "sim", false);
    ROBOT_TRUTH: BallbotTruth = ("truth/robot", Qos::CONTROL, 100.0, "sim", true);
    BALL_TORQUE: BallTorque = ("robot/ball_torque", Qos::CONTROL, 500.0, "balancer", false);
    LEAN_COMMAND: LeanCommand = ("robot/lean_cmd", Qos::CONTROL, 100.0, "pusher", false);
    ARM_STATE: ArmState = ("robot/arm_state", Qos::CONTROL, 500.0, "sim", false);
    ARM_JOINTS: ArmJoints = ("robot/arm_joints", Qos::CONTROL, 500.0, "sim", false);
    ARM_COMMAND: ArmCommand = ("robot/arm_cmd", Qos::CONTROL, 500.0, "arm", false);
    EE_TARGETS: EeTargets = ("robot/ee_targets", Qos::CONTROL, 100.0, "pusher", false);
    HANDLE_WRENCH: HandleWrench = ("chair/handle_wrench", Qos::CONTROL, 500.0, "wrench", false);
    CHAIR_ODOMETRY: ChairOdometry = ("chair/odom", Qos::CONTROL, 100.0, "sim", false);
    CHAIR_TRUTH: ChairTruth = ("truth/chair", Qos::CONTROL, 100.0, "sim", true);
    CHAIR_PARAMS: ChairParams = ("chair/params", Qos::CONTROL, 100.0, "sysid", false);
    VELOCITY_COMMAND: VelocityCommand = ("cmd/velocity", Qos::CONTROL, 50.0, "teleop|planner", false);
    PUSHER_STATUS: PusherStatus = ("pusher/status", Qos::CONTROL, 100.0, "pusher", false);
    NAV_GOAL: NavGoal = ("nav/goal", Qos::CONTROL, 0.0, "config|tap", false);
    NAV_PATH: NavPath = ("nav/path", Qos::CONTROL, 0.0, "planner", false);
    NAV_STATUS: NavStatus = ("nav/status", Qos::CONTROL, 20.0, "planner", false);
    BODY_DISTURBANCE: BodyDisturbance = ("sim/disturbance", Qos::CONTROL, 0.0, "experiment|tap", false);
    SAFETY_COMMAND: SafetyCommand = ("safety/stop", Qos::CONTROL, 0.0, "orchestrator", false);
    SUPERVISOR_HEARTBEAT: SupervisorHeartbeat = ("supervisor/heartbeat", Qos::CONTROL, 10.0, "orchestrator", false);
    LOCKSTEP_CLOCK: LockstepClock = ("lockstep/clock", Qos::INFRA, 0.0, "clock master", false);
    LOCKSTEP_ACK: LockstepAck = ("lockstep/ack", Qos::INFRA, 0.0, "participants", false);
    BENCH_SMALL: BenchSmall = ("bench/small", Qos::BULK, 0.0, "hop-bench", false);
    BENCH_LARGE: BenchLarge = ("bench/large", Qos::BULK, 0.0, "hop-bench", false);
}

/// Prefix of the per-service health topics: `health/<service>`.
pub const HEALTH_PREFIX: &str = "health/";
/// Prefix of the per-participant lockstep wake-up events: `lockstep/wake/<service>`.
pub const LOCKSTEP_WAKE_PREFIX: &str = "lockstep/wake/";

/// Prefix of the per-service hot-swap topics: `handover/<service>` (state snapshots) and
/// `ctl/<service>` (orchestrator commands).
pub const HANDOVER_PREFIX: &str = "handover/";
pub const SERVICE_CONTROL_PREFIX: &str = "ctl/";
/// QoS of the hot-swap topics (`ctl/<service>` and `handover/<service>`): no history, a few
/// messages buffered, room for the old and the new instance and the supervisor.
pub const SWAP_QOS: Qos = Qos {
    history: 0,
    max_buffer: 8,
    buffer: 8,
    max_publishers: 4,
    max_subscribers: 8,
    max_nodes: 16,
};
/// The orchestrator's request-response control channel.
pub const ORCHESTRATOR_CONTROL: &str = "orchestrator/control";

/// The health topic of one service (name built at run time, type and QoS fixed here).
pub fn health_topic(service: &str) -> (String, Qos) {
    (format!("{HEALTH_PREFIX}{service}"), Qos::CONTROL)
}

/// Looks a topic up by name, including the per-service health topics.
pub fn find(name: &str) -> Option<TopicSpec> {
    if let Some(s) = CATALOGUE.iter().find(|s| s.name == name) {
        return Some(*s);
    }
    name.strip_prefix(HEALTH_PREFIX)
        .filter(|svc| !svc.is_empty())
        .map(|_| TopicSpec {
            name: "health/<service>",
            type_name: Health::TYPE_NAME,
            qos: Qos::CONTROL,
            rate_hz: 10.0,
            producer: "every service",
            truth: false,
        })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_unique_and_types_registered() {
        let mut names: Vec<_> = CATALOGUE.iter().map(|s| s.name).collect();
        names.sort();
        names.dedup();
        assert_eq!(names.len(), CATALOGUE.len());
        for s in CATALOGUE {
            assert!(
                crate::registry::registered_type_names().contains(&s.type_name),
                "{}",
                s.name
            );
            assert!(
                s.qos.max_publishers >= 2,
                "make-before-break needs 2 publishers: {}",
                s.name
            );
            assert!(s.qos.buffer <= s.qos.max_buffer);
        }
    }

    #[test]
    fn health_lookup() {
        assert_eq!(find("health/sim").unwrap().type_name, Health::TYPE_NAME);
        assert!(find("health/").is_none());
        assert!(find("nope").is_none());
    }
}
