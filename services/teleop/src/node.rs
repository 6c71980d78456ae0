//! `teleop` node (50 Hz): publishes `cmd/velocity` from one source:
//!
//! * `--profile FILE`: a scripted profile (steps, ramps, holds; `config/profiles/*.toml`), timed
//!   from the node's first tick in simulated time, so a lockstep run is deterministic;
//! * `--keyboard`: keys in this terminal, like ROS's `teleop_twist_keyboard` (raw mode; without a
//!   TTY the node says so and exits with an error);
//! * `--gamepad` (cargo feature `gamepad`, gilrs): left stick, with an enable (dead-man) button.
//!
//! Every command is validated and clamped to the configured limits: NaN/inf is refused with an
//! error naming the field (nothing is published, so the pusher sees the command go stale and brings
//! the chair to rest), an out-of-range value is clamped and reported. A profile whose targets
//! exceed the limits is refused at start-up.

// Messages are built from their zeroed Default (header included) and filled field by field.
#![allow(clippy::field_reassign_with_default)]

use crate::{Command, Limits, Profile, RateLimiter, clamp_command};
use clap::Parser;
use nodekit::{NodeArgs, Ports};
use runtime::signals::ShutdownFlag;
use runtime::{Context, Launch, LoopSpec, Publisher, Tick};
use serde::{Deserialize, Serialize};
use shared_types::VelocityCommand;
use shared_types::messages::velocity_source;
use shared_types::topics::VELOCITY_COMMAND;
use std::path::PathBuf;

#[derive(Parser, Debug)]
#[command(
    name = "teleop",
    about = "Velocity commands from a scripted profile, the keyboard or a gamepad (50 Hz)"
)]
#[command(group(clap::ArgGroup::new("source").required(true).args(["profile", "keyboard", "gamepad"])))]
pub struct Args {
    #[command(flatten)]
    pub node: NodeArgs,
    /// Scripted profile (TOML: [[segment]] kind = step | ramp | hold)
    #[arg(long)]
    pub profile: Option<PathBuf>,
    /// Keyboard in this terminal (teleop_twist_keyboard layout)
    #[arg(long)]
    pub keyboard: bool,
    /// Gamepad (needs the `gamepad` cargo feature)
    #[arg(long)]
    pub gamepad: bool,
    /// Parameter file with [limits], [keyboard] and [gamepad] tables [default: built-in values]
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Loop rate [Hz] (the orchestrator's rate_hz wins)
    #[arg(long, default_value_t = 50.0)]
    pub rate_hz: f64,
    /// Profile: after its end keep publishing its final command (default: stop publishing, which
    /// a consumer sees as a stale command)
    #[arg(long)]
    pub hold_at_end: bool,
}

/// The teleop parameter file.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct TeleopFile {
    pub limits: Limits,
    pub keyboard: crate::KeyConfig,
    pub gamepad: crate::GamepadConfig,
}

pub fn load_config(path: Option<&std::path::Path>) -> runtime::Result<TeleopFile> {
    let file = nodekit::load_optional(path, &["limits", "keyboard", "gamepad"])?;
    let f = TeleopFile {
        limits: nodekit::section_or_default(file.as_ref(), "limits")?,
        keyboard: nodekit::section_or_default(file.as_ref(), "keyboard")?,
        gamepad: nodekit::section_or_default(file.as_ref(), "gamepad")?,
    };
    f.limits.validate().map_err(nodekit::in_file(path))?;
    f.keyboard.validate().map_err(nodekit::in_file(path))?;
    f.gamepad.validate().map_err(nodekit::in_file(path))?;
    Ok(f)
}

/// Validates and clamps one raw command; logs what was clamped (throttled).
pub fn checked(raw: Command, limits: &Limits, warn: &mut nodekit::Throttle) -> Option<Command> {
    match clamp_command(raw.v_mps, raw.omega_radps, limits) {
        Ok(c) => {
            if c.was_clamped() {
                warn.warn(|| {
                    format!(
                        "command (v {:.3} m/s, omega {:.3} rad/s) clamped to the limits (v {}..{} m/s, |omega| <= {} rad/s)",
                        raw.v_mps, raw.omega_radps, limits.v_min_mps, limits.v_max_mps, limits.omega_max_radps
                    )
                });
            }
            Some(c.command)
        }
        Err(e) => {
            warn.warn(|| format!("command refused, nothing published: {e}"));
            None
        }
    }
}

/// Where the commands come from, as configured.
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum SourceSettings {
    /// A scripted profile; after its end, keep publishing its last command or stop.
    Profile {
        file: PathBuf,
        hold_at_end: bool,
    },
    Keyboard,
    Gamepad,
}

/// What the teleop service runs with.
#[derive(Debug, Clone, Serialize)]
pub struct TeleopSettings {
    pub rate_hz: f64,
    pub config: TeleopFile,
    pub source: SourceSettings,
    /// The loaded profile (checked against the limits).
    #[serde(skip)]
    profile: Option<Profile>,
}

enum Source {
    Script {
        profile: Profile,
        start_ns: Option<i64>,
        hold_at_end: bool,
        announced_end: bool,
    },
    Keyboard(keyboard_io::Keys),
    #[cfg(feature = "gamepad")]
    Gamepad(gamepad_io::Pad),
}

/// The teleop service.
pub struct TeleopNode {
    rate_hz: f64,
    cfg: TeleopFile,
    source: Source,
    out: Publisher<VelocityCommand>,
    limiter: RateLimiter,
    warn: nodekit::Throttle,
    shutdown: ShutdownFlag,
}

impl TeleopNode {
    /// This tick's raw command and its source code; None: nothing to publish.
    fn raw_command(&mut self, tick: &Tick) -> runtime::Result<Option<(Command, u32)>> {
        Ok(Some(match &mut self.source {
            Source::Script {
                profile,
                start_ns,
                hold_at_end,
                announced_end,
            } => {
                let t0 = *start_ns.get_or_insert(tick.stamp_ns);
                let t = (tick.stamp_ns - t0) as f64 * 1e-9;
                if profile.is_finished(t) && !*hold_at_end {
                    if !*announced_end {
                        tracing::info!("profile finished at {t:.2} s: no more commands");
                        *announced_end = true;
                    }
                    return Ok(None);
                }
                (profile.command_at(t), velocity_source::SCRIPT)
            }
            Source::Keyboard(k) => match k.poll(tick.dt_s())? {
                keyboard_io::Poll::Command(c) => (c, velocity_source::KEYBOARD),
                keyboard_io::Poll::Quit => {
                    self.shutdown.request();
                    return Ok(None);
                }
            },
            #[cfg(feature = "gamepad")]
            Source::Gamepad(g) => (g.poll(&self.cfg.limits)?, velocity_source::GAMEPAD),
        }))
    }
}

impl nodekit::Node for TeleopNode {
    const NAME: &'static str = "teleop";
    type Args = Args;
    type Settings = TeleopSettings;

    fn node_args(args: &Args) -> &NodeArgs {
        &args.node
    }

    fn settings(args: Args, launch: &Launch) -> runtime::Result<TeleopSettings> {
        let config = load_config(args.config.as_deref())?;
        let (source, profile) = if let Some(p) = args.profile {
            let profile = Profile::load(&p).map_err(runtime::Error::config)?;
            profile
                .check_limits(&config.limits, &p.display().to_string())
                .map_err(runtime::Error::config)?;
            let s = SourceSettings::Profile {
                file: p,
                hold_at_end: args.hold_at_end,
            };
            (s, Some(profile))
        } else if args.keyboard {
            (SourceSettings::Keyboard, None)
        } else {
            (SourceSettings::Gamepad, None)
        };
        Ok(TeleopSettings {
            rate_hz: launch.rate_hz(args.rate_hz),
            config,
            source,
            profile,
        })
    }

    fn ports(s: &TeleopSettings) -> Ports {
        Ports::new(s.rate_hz).output(&VELOCITY_COMMAND)
    }

    fn open(ctx: &Context, s: TeleopSettings) -> runtime::Result<Self> {
        let cfg = s.config;
        let source = match (s.source, s.profile) {
            (SourceSettings::Profile { hold_at_end, .. }, Some(profile)) => Source::Script {
                profile,
                start_ns: None,
                hold_at_end,
                announced_end: false,
            },
            (SourceSettings::Keyboard, _) => {
                Source::Keyboard(keyboard_io::Keys::open(cfg.keyboard, cfg.limits)?)
            }
            _ => open_gamepad(&cfg)?,
        };
        let node = Self {
            rate_hz: s.rate_hz,
            cfg,
            source,
            out: ctx.publisher(&VELOCITY_COMMAND)?,
            limiter: RateLimiter::new(Command::ZERO),
            warn: nodekit::Throttle::default(),
            shutdown: ctx.shutdown_flag(),
        };
        tracing::info!(
            "teleop up in domain '{}' ({}), {} Hz",
            ctx.domain().name(),
            ctx.mode(),
            node.rate_hz
        );
        Ok(node)
    }

    fn loop_spec(&self) -> runtime::Result<LoopSpec> {
        Ok(LoopSpec::periodic(self.rate_hz))
    }

    fn step(&mut self, tick: &Tick) -> runtime::Result<()> {
        let Some((raw, code)) = self.raw_command(tick)? else {
            return Ok(());
        };
        let limits = self.cfg.limits;
        let Some(c) = checked(raw, &limits, &mut self.warn) else {
            return Ok(());
        };
        let c = self
            .limiter
            .apply(c, tick.dt_s(), &limits)
            .map_err(|e| runtime::Error::step("rate-limiting the command", e))?;
        let mut m = VelocityCommand::default();
        m.v_mps = c.v_mps;
        m.omega_radps = c.omega_radps;
        m.source = code;
        self.out.publish(tick, m)
    }
}

#[cfg(feature = "gamepad")]
fn open_gamepad(cfg: &TeleopFile) -> runtime::Result<Source> {
    Ok(Source::Gamepad(gamepad_io::Pad::open(cfg.gamepad)?))
}

#[cfg(not(feature = "gamepad"))]
fn open_gamepad(_: &TeleopFile) -> runtime::Result<Source> {
    Err(runtime::Error::Setting(
        "--gamepad needs the `gamepad` feature: cargo build -p orchestrator --features gamepad (needs libudev-dev and pkg-config)".into(),
    ))
}

/// Keyboard input in raw mode (crossterm). Raw mode is undone on drop, also on an error path.
mod keyboard_io {
    use crate::{Command, KeyAction, KeyConfig, KeyTeleop, Limits};
    use crossterm::event::{self, Event, KeyCode, KeyEventKind, KeyModifiers};
    use std::io::IsTerminal;
    use std::io::Write;
    use std::time::Duration;

    pub enum Poll {
        Command(Command),
        Quit,
    }

    pub struct Keys {
        teleop: KeyTeleop,
        /// Why the command last changed, when the keys do not say it.
        note: Option<String>,
        /// The status line on screen.
        shown: String,
    }

    // One literal per line: a `\` continuation would strip the layout's leading spaces.
    const HELP: &str = concat!(
        "\r\nteleop keyboard (teleop_twist_keyboard layout)\r\n\r\n",
        "   u    i    o        i / ,  forward / back      q / z  all speeds x1.1 / x0.9\r\n",
        "   j    k    l        j / l  turn left / right   w / x  linear only\r\n",
        "   m    ,    .        k, space: stop             e / c  angular only\r\n",
    );

    impl Keys {
        pub fn open(cfg: KeyConfig, limits: Limits) -> runtime::Result<Self> {
            if !std::io::stdin().is_terminal() {
                return Err(runtime::Error::Setting(
                    "--keyboard needs a terminal: stdin is not a TTY (run `teleop --keyboard` in its own terminal, not under the orchestrator)".into(),
                ));
            }
            let teleop = KeyTeleop::new(cfg, limits).map_err(runtime::Error::config)?;
            crossterm::terminal::enable_raw_mode()
                .map_err(runtime::Error::io("putting the terminal in raw mode"))?;
            print!("{HELP}");
            print!(
                "\r\nHold a key to keep driving: the robot stops {} s after the last key. Ctrl-C: quit\r\n\r\n",
                cfg.key_timeout_s
            );
            Ok(Self {
                teleop,
                note: None,
                shown: String::new(),
            })
        }

        /// Reads every pending key (never blocks), then the command; redraws the status line
        /// when what it says changed.
        pub fn poll(&mut self, dt_s: f64) -> runtime::Result<Poll> {
            let io = || runtime::Error::io("reading the keyboard");
            while event::poll(Duration::ZERO).map_err(io())? {
                if let Event::Key(k) = event::read().map_err(io())? {
                    if k.kind == KeyEventKind::Release {
                        continue;
                    }
                    if k.modifiers.contains(KeyModifiers::CONTROL) && k.code == KeyCode::Char('c') {
                        return Ok(Poll::Quit);
                    }
                    let ch = match k.code {
                        KeyCode::Char(c) => c,
                        _ => ' ',
                    };
                    self.note = match self.teleop.on_key(ch) {
                        KeyAction::Unknown(c) => Some(format!("key '{c}' is not bound: stop")),
                        _ => None,
                    };
                }
            }
            if self.teleop.tick(dt_s) {
                self.note = Some(self.teleop.timeout_note());
            }
            self.draw()?;
            Ok(Poll::Command(self.teleop.current_command()))
        }

        fn draw(&mut self) -> runtime::Result<()> {
            let line = self.teleop.screen_line(self.note.as_deref());
            if line != self.shown {
                // Clear the line and rewrite it in place (raw mode: no newline translation).
                let mut o = std::io::stdout().lock();
                let _ = write!(o, "\r\x1b[2K{line}");
                let _ = o.flush();
                self.shown = line;
            }
            Ok(())
        }
    }

    impl Drop for Keys {
        fn drop(&mut self) {
            let _ = crossterm::terminal::disable_raw_mode();
            // The last line on screen may say "driving": say that it ended.
            // Not println!: it panics once the orchestrator (our stdout) is gone.
            let _ = writeln!(
                std::io::stdout(),
                "\r\nteleop stopped: no more commands (the chair is brought to rest)"
            );
        }
    }
}

/// Gamepad input (gilrs): left stick y = forward, left stick x = turn (left positive), South
/// button (A / cross) = enable.
#[cfg(feature = "gamepad")]
mod gamepad_io {
    use crate::{Command, GamepadConfig, Limits, gamepad_command};
    use gilrs::{Axis, Button, Gilrs};

    pub struct Pad {
        gilrs: Gilrs,
        cfg: GamepadConfig,
        axes: [f64; 2],
        enable: bool,
    }

    impl Pad {
        pub fn open(cfg: GamepadConfig) -> runtime::Result<Self> {
            let gilrs =
                Gilrs::new().map_err(|e| runtime::Error::Setting(format!("gamepad: {e}")))?;
            let n = gilrs.gamepads().count();
            if n == 0 {
                return Err(runtime::Error::Setting(
                    "gamepad: no gamepad connected".into(),
                ));
            }
            for (_, g) in gilrs.gamepads() {
                tracing::info!("gamepad: {}", g.name());
            }
            Ok(Self {
                gilrs,
                cfg,
                axes: [0.0; 2],
                enable: false,
            })
        }

        pub fn poll(&mut self, limits: &Limits) -> runtime::Result<Command> {
            while let Some(ev) = self.gilrs.next_event() {
                let _ = ev;
            }
            // Read the state of the first connected pad (events only keep the cache current).
            let mut connected = false;
            if let Some((_, g)) = self.gilrs.gamepads().next() {
                connected = g.is_connected();
                self.axes = [
                    g.value(Axis::LeftStickY) as f64,
                    -(g.value(Axis::LeftStickX) as f64),
                ];
                self.enable = g.is_pressed(Button::South);
            }
            if !connected {
                // Lost pad: zero command (the pusher brings the chair to rest).
                return Ok(Command::ZERO);
            }
            gamepad_command(self.axes[0], self.axes[1], self.enable, &self.cfg, limits)
                .map_err(|e| runtime::Error::step("reading the gamepad", e))
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn checked_refuses_nan_and_clamps_out_of_range() {
        let limits = Limits::default();
        let mut w = nodekit::Throttle::default();
        assert_eq!(checked(Command::new(f64::NAN, 0.0), &limits, &mut w), None);
        assert_eq!(
            checked(Command::new(0.1, f64::INFINITY), &limits, &mut w),
            None
        );
        let c = checked(Command::new(2.0, -1.0), &limits, &mut w).unwrap();
        assert_eq!(c, Command::new(limits.v_max_mps, -limits.omega_max_radps));
        assert_eq!(
            checked(Command::new(0.2, 0.1), &limits, &mut w),
            Some(Command::new(0.2, 0.1))
        );
    }

    #[test]
    fn shipped_profiles_load_within_the_default_limits() {
        // The velocity profiles of the pushing experiments (lean-step.toml is a lean profile of
        // the `scripted` service, not a teleop one).
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../config/profiles");
        let limits = Limits::default();
        for name in ["step-empty", "step-loaded", "max-speed", "turn-in-place"] {
            let p = dir.join(format!("{name}.toml"));
            let prof = Profile::load(&p).unwrap();
            prof.check_limits(&limits, &p.display().to_string())
                .unwrap();
            assert!(prof.duration_s() > 20.0, "{name}");
        }
    }

    #[test]
    fn config_errors_name_the_field() {
        let dir = std::env::temp_dir().join(format!("teleop_cfg_{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join("t.toml");
        std::fs::write(&p, "[limits]\nv_max_mps = -1.0\n").unwrap();
        assert!(
            load_config(Some(&p))
                .unwrap_err()
                .to_string()
                .contains("v_max_mps")
        );
        std::fs::write(&p, "[limts]\nv_max_mps = 1.0\n").unwrap();
        assert!(
            load_config(Some(&p))
                .unwrap_err()
                .to_string()
                .contains("limts")
        );
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
