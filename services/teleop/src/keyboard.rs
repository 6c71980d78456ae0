//! Keyboard teleop as a pure state machine, with the key layout of ROS `teleop_twist_keyboard`:
//!
//! ```text
//!    u    i    o        i / ,   forward / back        q / z  all speeds x1.1 / x0.9
//!    j    k    l        j / l   turn left / right     w / x  linear speed only
//!    m    ,    .        u o m . arcs                  e / c  angular speed only
//!                       k, space, any other key: stop
//! ```
//!
//! The binary reads keys (crossterm) and calls [`KeyTeleop::on_key`]; [`KeyTeleop::tick`] implements the
//! key timeout (stop when no key arrives for `key_timeout_s`, as terminals send no key-up events).
//! Upper-case letters act like lower-case ones (ROS uses them for holonomic strafing, which a chair cannot do).

use crate::error::TeleopError;
use crate::limits::{Command, Limits, clamp_command};
use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct KeyConfig {
    /// Initial linear speed (the paper's step: 0.2 m/s).
    pub speed_mps: f64,
    /// Initial turn rate (the paper's step: 0.15 rad/s).
    pub turn_radps: f64,
    /// Factors of one speed-up / speed-down key press (ROS: x1.1 / x0.9).
    pub speed_up_factor: f64,
    pub speed_down_factor: f64,
    /// Stop after this long without a key (0 = never).
    pub key_timeout_s: f64,
    /// Floor of the speed-down keys so that the speeds never reach zero.
    pub min_speed_mps: f64,
    pub min_turn_radps: f64,
}

impl Default for KeyConfig {
    fn default() -> Self {
        Self {
            speed_mps: 0.2,
            turn_radps: 0.15,
            speed_up_factor: 1.1,
            speed_down_factor: 0.9,
            key_timeout_s: 0.6,
            min_speed_mps: 0.02,
            min_turn_radps: 0.02,
        }
    }
}

impl KeyConfig {
    pub fn validate(&self) -> Result<(), TeleopError> {
        let pos = [
            ("speed_mps", self.speed_mps),
            ("turn_radps", self.turn_radps),
            ("min_speed_mps", self.min_speed_mps),
            ("min_turn_radps", self.min_turn_radps),
        ];
        for (field, v) in pos {
            if !(v.is_finite() && v > 0.0) {
                return Err(TeleopError::BadConfig {
                    field,
                    reason: format!("= {v} must be > 0"),
                });
            }
        }
        if !(self.speed_up_factor.is_finite() && self.speed_up_factor > 1.0) {
            return Err(TeleopError::BadConfig {
                field: "speed_up_factor",
                reason: format!("= {} must be > 1", self.speed_up_factor),
            });
        }
        if !(self.speed_down_factor > 0.0 && self.speed_down_factor < 1.0) {
            return Err(TeleopError::BadConfig {
                field: "speed_down_factor",
                reason: format!("= {} must be in (0, 1)", self.speed_down_factor),
            });
        }
        if !(self.key_timeout_s.is_finite() && self.key_timeout_s >= 0.0) {
            return Err(TeleopError::BadConfig {
                field: "key_timeout_s",
                reason: format!("= {} must be >= 0", self.key_timeout_s),
            });
        }
        Ok(())
    }
}

/// What a key did.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum KeyAction {
    /// Direction set: forward sign (-1, 0, 1) and turn sign (+1 = left).
    Move {
        forward: i8,
        turn: i8,
    },
    Stop,
    /// Speeds changed (the direction is kept).
    Speed {
        speed_mps: f64,
        turn_radps: f64,
    },
    /// Unbound key: stops, as in teleop_twist_keyboard.
    Unknown(char),
}

#[derive(Debug, Clone, PartialEq)]
pub struct KeyTeleop {
    cfg: KeyConfig,
    limits: Limits,
    speed_mps: f64,
    turn_radps: f64,
    forward: i8,
    turn: i8,
    since_key_s: f64,
}

impl KeyTeleop {
    pub fn new(cfg: KeyConfig, limits: Limits) -> Result<Self, TeleopError> {
        cfg.validate()?;
        limits.validate()?;
        Ok(Self {
            speed_mps: cfg.speed_mps.min(limits.v_max_mps),
            turn_radps: cfg.turn_radps.min(limits.omega_max_radps),
            cfg,
            limits,
            forward: 0,
            turn: 0,
            since_key_s: 0.0,
        })
    }

    pub fn speed_mps(&self) -> f64 {
        self.speed_mps
    }
    pub fn turn_radps(&self) -> f64 {
        self.turn_radps
    }

    fn scale(&mut self, linear: f64, angular: f64) -> KeyAction {
        // Speeds stay within the limits so that the display matches what is sent.
        self.speed_mps =
            (self.speed_mps * linear).clamp(self.cfg.min_speed_mps, self.limits.v_max_mps);
        self.turn_radps =
            (self.turn_radps * angular).clamp(self.cfg.min_turn_radps, self.limits.omega_max_radps);
        KeyAction::Speed {
            speed_mps: self.speed_mps,
            turn_radps: self.turn_radps,
        }
    }

    pub fn on_key(&mut self, key: char) -> KeyAction {
        self.since_key_s = 0.0;
        let (up, down) = (self.cfg.speed_up_factor, self.cfg.speed_down_factor);
        let mv = |f: i8, t: i8| Some((f, t));
        let dir = match key.to_ascii_lowercase() {
            'i' => mv(1, 0),
            'o' => mv(1, -1),
            'j' => mv(0, 1),
            'l' => mv(0, -1),
            'u' => mv(1, 1),
            ',' | '<' => mv(-1, 0),
            '.' | '>' => mv(-1, 1),
            'm' => mv(-1, -1),
            'q' => return self.scale(up, up),
            'z' => return self.scale(down, down),
            'w' => return self.scale(up, 1.0),
            'x' => return self.scale(down, 1.0),
            'e' => return self.scale(1.0, up),
            'c' => return self.scale(1.0, down),
            'k' | ' ' => {
                self.stop();
                return KeyAction::Stop;
            }
            _ => {
                self.stop();
                return KeyAction::Unknown(key);
            }
        };
        let (forward, turn) = dir.unwrap_or((0, 0));
        self.forward = forward;
        self.turn = turn;
        KeyAction::Move { forward, turn }
    }

    pub fn stop(&mut self) {
        self.forward = 0;
        self.turn = 0;
    }

    /// Advances the key timeout; returns true if it just stopped the robot.
    pub fn tick(&mut self, dt_s: f64) -> bool {
        if !(dt_s.is_finite() && dt_s >= 0.0) {
            // A broken clock must not keep the robot driving.
            self.stop();
            return true;
        }
        self.since_key_s += dt_s;
        let moving = self.forward != 0 || self.turn != 0;
        if moving && self.cfg.key_timeout_s > 0.0 && self.since_key_s > self.cfg.key_timeout_s {
            self.stop();
            return true;
        }
        false
    }

    /// The keyboard screen's status line: the command being sent, in words and numbers, and the
    /// speeds the movement keys use. `note` says why it changed when that is not obvious (a
    /// timeout, an unbound key).
    pub fn screen_line(&self, note: Option<&str>) -> String {
        let c = self.current_command();
        let mut s = format!(
            "{:<30} v {:+.2} m/s  turn {:+.2} rad/s | keys: {:.2} m/s, {:.2} rad/s",
            describe(c),
            c.v_mps,
            c.omega_radps,
            self.speed_mps,
            self.turn_radps
        );
        if let Some(n) = note {
            s.push_str(&format!(" ({n})"));
        }
        s
    }

    /// Why the command stopped after `tick` returned true.
    pub fn timeout_note(&self) -> String {
        format!("no key for {} s", self.cfg.key_timeout_s)
    }

    /// Command for the current direction and speeds, within the limits (reverse is clamped by
    /// `v_min_mps`).
    pub fn current_command(&self) -> Command {
        let v = f64::from(self.forward) * self.speed_mps;
        let w = f64::from(self.turn) * self.turn_radps;
        // Inputs are finite by construction, so clamping cannot fail; fall back to a stop regardless.
        clamp_command(v, w, &self.limits).map_or(Command::ZERO, |c| c.command)
    }
}

/// A command in words, as a driver would say it.
pub fn describe(c: Command) -> String {
    let turn = if c.omega_radps > 0.0 {
        Some("left")
    } else if c.omega_radps < 0.0 {
        Some("right")
    } else {
        None
    };
    match (c.v_mps.partial_cmp(&0.0), turn) {
        (Some(std::cmp::Ordering::Greater), None) => "driving forward".into(),
        (Some(std::cmp::Ordering::Greater), Some(t)) => format!("forward, turning {t}"),
        (Some(std::cmp::Ordering::Less), None) => "backing up".into(),
        (Some(std::cmp::Ordering::Less), Some(t)) => format!("backing up, turning {t}"),
        (_, Some(t)) => format!("turning {t} on the spot"),
        (_, None) => "stopped".into(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn kt() -> KeyTeleop {
        KeyTeleop::new(KeyConfig::default(), Limits::default()).unwrap()
    }

    #[test]
    fn movement_keys_follow_teleop_twist_keyboard() {
        let mut k = kt();
        let cases = [
            ('i', 0.2, 0.0),
            ('o', 0.2, -0.15),
            ('j', 0.0, 0.15),
            ('l', 0.0, -0.15),
            ('u', 0.2, 0.15),
            (',', -0.2, 0.0),
            ('.', -0.2, 0.15),
            ('m', -0.2, -0.15),
            ('I', 0.2, 0.0),
        ];
        for (key, v, w) in cases {
            assert!(matches!(k.on_key(key), KeyAction::Move { .. }));
            let c = k.current_command();
            assert!(
                (c.v_mps - v).abs() < 1e-12 && (c.omega_radps - w).abs() < 1e-12,
                "{key}: {c:?}"
            );
        }
        assert_eq!(k.on_key('k'), KeyAction::Stop);
        assert_eq!(k.current_command(), Command::ZERO);
        k.on_key('i');
        assert_eq!(k.on_key(' '), KeyAction::Stop);
        assert_eq!(k.current_command(), Command::ZERO);
        k.on_key('i');
        assert_eq!(k.on_key('?'), KeyAction::Unknown('?'));
        assert_eq!(k.current_command(), Command::ZERO);
    }

    #[test]
    fn speed_keys_scale_and_saturate_at_the_limits() {
        let mut k = kt();
        k.on_key('i');
        k.on_key('q');
        assert!(
            (k.current_command().v_mps - 0.22).abs() < 1e-12,
            "direction kept"
        );
        assert!((k.turn_radps() - 0.165).abs() < 1e-12);
        for _ in 0..50 {
            k.on_key('q');
        }
        assert_eq!(k.speed_mps(), 0.45);
        assert_eq!(k.turn_radps(), 0.3);
        for _ in 0..100 {
            k.on_key('z');
        }
        assert_eq!(k.speed_mps(), 0.02);
        let before = k.turn_radps();
        k.on_key('w');
        assert!((k.speed_mps() - 0.022).abs() < 1e-12 && k.turn_radps() == before);
        k.on_key('e');
        assert!((k.turn_radps() - before * 1.1).abs() < 1e-12);
        k.on_key('x');
        k.on_key('c');
        assert!((k.speed_mps() - 0.02).abs() < 1e-12);
    }

    #[test]
    fn reverse_respects_v_min() {
        let limits = Limits {
            v_min_mps: 0.0,
            ..Default::default()
        };
        let mut k = KeyTeleop::new(KeyConfig::default(), limits).unwrap();
        k.on_key(',');
        assert_eq!(k.current_command().v_mps, 0.0);
    }

    #[test]
    fn key_timeout_stops() {
        let mut k = kt();
        k.on_key('i');
        assert!(!k.tick(0.5));
        assert_eq!(k.current_command().v_mps, 0.2);
        assert!(k.tick(0.2));
        assert_eq!(k.current_command(), Command::ZERO);
        // A key resets the timer (key repeat keeps driving).
        k.on_key('i');
        for _ in 0..10 {
            assert!(!k.tick(0.3));
            k.on_key('i');
        }
        assert_eq!(k.current_command().v_mps, 0.2);
        assert!(k.tick(f64::NAN));
        assert_eq!(k.current_command(), Command::ZERO);
    }

    #[test]
    fn the_screen_says_what_is_sent_in_words() {
        let mut k = kt();
        assert!(
            k.screen_line(None).starts_with("stopped "),
            "{}",
            k.screen_line(None)
        );
        k.on_key('u');
        let l = k.screen_line(None);
        assert!(
            l.starts_with("forward, turning left")
                && l.contains("v +0.20 m/s")
                && l.contains("turn +0.15 rad/s"),
            "{l}"
        );
        k.on_key('l');
        assert!(k.screen_line(None).starts_with("turning right on the spot"));
        k.on_key('m');
        assert!(k.screen_line(None).starts_with("backing up, turning right"));
        k.on_key('q');
        let l = k.screen_line(None);
        assert!(l.contains("keys: 0.22 m/s, 0.17 rad/s"), "{l}");
        assert!(k.tick(1.0));
        let l = k.screen_line(Some(&k.timeout_note()));
        assert!(
            l.starts_with("stopped") && l.ends_with("(no key for 0.6 s)"),
            "{l}"
        );
        assert!(
            !l.contains("Move") && !l.contains('{'),
            "no debug structs: {l}"
        );
        assert_eq!(describe(Command::new(-0.1, 0.0)), "backing up");
        assert_eq!(describe(Command::new(0.3, 0.0)), "driving forward");
    }

    #[test]
    fn bad_key_config_rejected() {
        let cfg = KeyConfig {
            speed_up_factor: 0.9,
            ..Default::default()
        };
        assert!(KeyTeleop::new(cfg, Limits::default()).is_err());
        let cfg: KeyConfig = toml::from_str("speed_mps = 0.1").unwrap();
        assert_eq!(cfg.turn_radps, 0.15);
    }
}
