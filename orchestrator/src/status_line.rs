//! The live status line of a real-time run: chair position and speed, the estimated mass, the
//! navigation state and how many services are up. On a terminal it is one line refreshed in place
//! (`\r`) about 4 times a second; otherwise (a log file, a pipe) a plain line every 5 s.

use crate::supervisor::{Slot, SlotState};
use runtime::Context;
use shared_types::messages::nav_state;
use shared_types::topics::{CHAIR_ODOMETRY, CHAIR_PARAMS, NAV_STATUS};
use shared_types::{ChairOdometry, ChairParams, NavStatus};
use std::io::{IsTerminal, Write};
use std::time::{Duration, Instant};

const TTY_PERIOD: Duration = Duration::from_millis(250);
const PLAIN_PERIOD: Duration = Duration::from_secs(5);

/// Latest values, as the status line shows them.
#[derive(Debug, Clone, Default)]
pub struct Snapshot {
    pub odom: Option<ChairOdometry>,
    pub params: Option<ChairParams>,
    pub nav: Option<NavStatus>,
    pub services_up: usize,
    pub services: usize,
}

impl Snapshot {
    /// One line, without a newline.
    pub fn render(&self, uptime_s: f64) -> String {
        let mut s = format!("{uptime_s:>6.1} s |");
        // The planner's pose is in the map frame; the raw odometry is the fallback.
        match (&self.nav, &self.odom) {
            (Some(n), _) if n.state != nav_state::IDLE || self.odom.is_none() => {
                s.push_str(&format!(
                    " chair ({:5.2}, {:5.2}) m {:+5.2} rad |",
                    n.pose[0], n.pose[1], n.pose[2]
                ))
            }
            (_, Some(o)) => s.push_str(&format!(
                " chair ({:5.2}, {:5.2}) m {:+5.2} rad (odom) |",
                o.pose[0], o.pose[1], o.pose[2]
            )),
            _ => s.push_str(" chair: no odometry |"),
        }
        match &self.odom {
            Some(o) => s.push_str(&format!(
                " v {:+.2} m/s  w {:+.2} rad/s |",
                o.v_mps, o.omega_radps
            )),
            None => s.push_str(" v - |"),
        }
        match &self.params {
            Some(p) => s.push_str(&format!(" mass {:5.1} kg |", p.mass_kg)),
            None => s.push_str(" mass - |"),
        }
        match &self.nav {
            Some(n) if n.state == nav_state::DRIVING || n.state == nav_state::BLOCKED => s
                .push_str(&format!(
                    " nav {} {:.1} m to go |",
                    nav_state::name(n.state),
                    n.dist_to_goal_m
                )),
            Some(n) => s.push_str(&format!(" nav {} |", nav_state::name(n.state))),
            None => s.push_str(" nav - |"),
        }
        s.push_str(&format!(
            " services {}/{} up",
            self.services_up, self.services
        ));
        s
    }
}

/// Subscribers and print timing.
pub struct StatusLine {
    odom: runtime::Subscriber<ChairOdometry>,
    params: runtime::Subscriber<ChairParams>,
    nav: runtime::Subscriber<NavStatus>,
    snap: Snapshot,
    tty: bool,
    started: Instant,
    last_print: Option<Instant>,
    printed: bool,
}

impl StatusLine {
    /// Opens the subscribers on the orchestrator's own node (the supervisor's context).
    pub fn new(ctx: &Context) -> crate::error::Result<Self> {
        let e = || crate::error::Error::runtime("opening the status line's subscribers");
        Ok(Self {
            odom: ctx.subscriber(&CHAIR_ODOMETRY, 4).map_err(e())?,
            params: ctx.subscriber(&CHAIR_PARAMS, 4).map_err(e())?,
            nav: ctx.subscriber(&NAV_STATUS, 4).map_err(e())?,
            snap: Snapshot::default(),
            tty: std::io::stdout().is_terminal(),
            started: Instant::now(),
            last_print: None,
            printed: false,
        })
    }

    fn drain(&mut self) {
        // Only the newest of each matters; a receive error leaves the last value in place.
        while let Ok(Some(s)) = self.odom.receive() {
            self.snap.odom = Some(*s.payload());
        }
        while let Ok(Some(s)) = self.params.receive() {
            self.snap.params = Some(*s.payload());
        }
        while let Ok(Some(s)) = self.nav.receive() {
            self.snap.nav = Some(*s.payload());
        }
    }

    /// Call often (the run loop's cadence); prints when due.
    pub fn poll(&mut self, slots: &[Slot]) {
        self.drain();
        let period = if self.tty { TTY_PERIOD } else { PLAIN_PERIOD };
        if self.last_print.is_some_and(|t| t.elapsed() < period) {
            return;
        }
        self.last_print = Some(Instant::now());
        self.snap.services = slots.len();
        self.snap.services_up = slots
            .iter()
            .filter(|s| s.state == SlotState::Running && s.instance.is_some())
            .count();
        let line = self.snap.render(self.started.elapsed().as_secs_f64());
        let mut out = std::io::stdout().lock();
        // A failed write to stdout (closed pipe) must not stop the pipeline.
        let _ = if self.tty {
            write!(out, "\r{line}\x1b[K")
        } else {
            writeln!(out, "status: {line}")
        };
        let _ = out.flush();
        self.printed = true;
    }

    /// Ends the refreshed line so later output starts on a fresh one.
    pub fn finish(&mut self) {
        if self.tty && self.printed {
            println!();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn renders_every_field_and_falls_back_without_data() {
        let empty = Snapshot::default().render(1.0);
        assert!(
            empty.contains("no odometry") && empty.contains("mass -"),
            "{empty}"
        );
        let snap = Snapshot {
            odom: Some(ChairOdometry {
                pose: [0.1, 0.2, 0.0],
                v_mps: 0.31,
                ..Default::default()
            }),
            params: Some(ChairParams {
                mass_kg: 35.2,
                ..Default::default()
            }),
            nav: Some(NavStatus {
                state: nav_state::DRIVING,
                pose: [3.25, 2.5, 0.1],
                dist_to_goal_m: 4.04,
                ..Default::default()
            }),
            services_up: 6,
            services: 7,
        };
        let s = snap.render(12.34);
        for want in [
            "12.3 s",
            "( 3.25,  2.50) m",
            "v +0.31 m/s",
            "mass  35.2 kg",
            "nav driving 4.0 m to go",
            "services 6/7 up",
        ] {
            assert!(s.contains(want), "'{want}' missing in '{s}'");
        }
    }
}
