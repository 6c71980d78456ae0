//! The orchestrator's control protocol: what `orchestrator status | stop | swap` (and the tests)
//! ask a running orchestrator, and what it answers. Both sides use these types; on the channel
//! (`runtime::control`, an iceoryx2 request-response service) they travel as JSON text, tagged by
//! `cmd` (requests) and `reply` (replies), e.g. `{"cmd":"swap","service":"sysid","set":["a=1"]}`.

use serde::{Deserialize, Serialize};

/// A request to the orchestrator.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "cmd", rename_all = "snake_case", deny_unknown_fields)]
pub enum ControlRequest {
    /// The pipeline and every service.
    Status,
    /// Stop the pipeline safely (chair to rest, services in reverse start order).
    Stop,
    /// Hot-swap `service`, make-before-break: another binary and/or `key=value` parameters,
    /// each passed to the new instance as `--key value`.
    Swap {
        service: String,
        #[serde(default)]
        bin: Option<String>,
        #[serde(default)]
        set: Vec<String>,
    },
    /// How the swap `swap_id` is going.
    SwapStatus { swap_id: u64 },
}

/// The orchestrator's answer.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "reply", rename_all = "snake_case", deny_unknown_fields)]
pub enum ControlReply {
    Status {
        status: PipelineStatus,
    },
    /// The stop was requested.
    Stopping,
    /// The replacement was started in standby; ask [`ControlRequest::SwapStatus`] with this id.
    SwapStarted {
        swap_id: u64,
    },
    /// The swap is still in progress.
    SwapPending {
        swap_id: u64,
    },
    /// The swap ended: `swapped` (the new instance is the service) or rolled back, and why.
    SwapDone {
        swap_id: u64,
        swapped: bool,
        message: String,
    },
    /// The request was refused (bad request, unknown service or swap).
    Refused {
        error: String,
    },
}

/// A running pipeline (`orchestrator status --json` prints this).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PipelineStatus {
    pub pipeline: String,
    pub domain: String,
    /// "realtime" or "lockstep".
    pub mode: String,
    pub uptime_s: f64,
    /// In start order.
    pub services: Vec<ServiceStatus>,
}

/// One supervised service.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ServiceStatus {
    pub name: String,
    /// None while it is not running.
    pub pid: Option<u32>,
    pub state: ServiceState,
    pub restarts: u32,
    pub generation: u32,
    pub uptime_s: f64,
    /// Measured loop rate from its last health message.
    pub rate_hz: f64,
    pub overruns: u64,
    pub critical: bool,
    /// How its last instance ended, if one did.
    pub last_exit: Option<String>,
    /// Why it was marked failed, if it was.
    pub failure: Option<String>,
    /// Its hot standby's pid, while one runs (`standby = true` in the pipeline).
    #[serde(default)]
    pub standby_pid: Option<u32>,
}

/// What the supervisor knows of a service.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ServiceState {
    /// Started, no health message saying it runs yet.
    Starting,
    Running,
    /// A hot-swap's new instance, or an old one that handed over.
    Standby,
    /// Waiting for its restart backoff.
    Restarting,
    /// Past its restart intensity, or exited with an error and `restart = never`.
    Failed,
    /// Exited cleanly and is not restarted.
    Finished,
    Stopped,
}

impl ServiceState {
    pub fn as_str(&self) -> &'static str {
        match self {
            ServiceState::Starting => "starting",
            ServiceState::Running => "running",
            ServiceState::Standby => "standby",
            ServiceState::Restarting => "restarting",
            ServiceState::Failed => "failed",
            ServiceState::Finished => "finished",
            ServiceState::Stopped => "stopped",
        }
    }
}

impl std::fmt::Display for ServiceState {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

impl PipelineStatus {
    /// The entry of service `name`.
    pub fn service(&self, name: &str) -> Option<&ServiceStatus> {
        self.services.iter().find(|s| s.name == name)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn requests_read_the_documented_json() {
        let r: ControlRequest = serde_json::from_str(r#"{"cmd":"stop"}"#).unwrap();
        assert_eq!(r, ControlRequest::Stop);
        let r: ControlRequest =
            serde_json::from_str(r#"{"cmd":"swap","service":"sysid","set":["a=1"]}"#).unwrap();
        assert_eq!(
            r,
            ControlRequest::Swap {
                service: "sysid".into(),
                bin: None,
                set: vec!["a=1".into()]
            }
        );
        let text = serde_json::to_string(&ControlRequest::SwapStatus { swap_id: 3 }).unwrap();
        assert_eq!(text, r#"{"cmd":"swap_status","swap_id":3}"#);
        // A misspelt command or field is an error, not a silently different request.
        assert!(serde_json::from_str::<ControlRequest>(r#"{"cmd":"stopp"}"#).is_err());
        assert!(serde_json::from_str::<ControlRequest>(r#"{"cmd":"swap","servce":"x"}"#).is_err());
    }

    #[test]
    fn replies_round_trip() {
        let status = PipelineStatus {
            pipeline: "p".into(),
            domain: "d".into(),
            mode: "lockstep".into(),
            uptime_s: 1.5,
            services: vec![ServiceStatus {
                name: "sim".into(),
                pid: None,
                state: ServiceState::Restarting,
                restarts: 2,
                generation: 2,
                uptime_s: 0.0,
                rate_hz: 999.0,
                overruns: 0,
                critical: true,
                last_exit: Some("killed by signal 9".into()),
                failure: None,
                standby_pid: Some(42),
            }],
        };
        for r in [
            ControlReply::Status {
                status: status.clone(),
            },
            ControlReply::SwapDone {
                swap_id: 1,
                swapped: false,
                message: "rolled back".into(),
            },
            ControlReply::Refused { error: "no".into() },
        ] {
            let text = serde_json::to_string(&r).unwrap();
            assert_eq!(serde_json::from_str::<ControlReply>(&text).unwrap(), r);
        }
        let v = serde_json::to_value(&status).unwrap();
        assert_eq!(v["services"][0]["state"], "restarting");
        assert!(v["services"][0]["pid"].is_null());
    }
}
