//! Hot-swap, make-before-break, on the service side.
//!
//! The new instance starts in standby (`BALLBOT_STANDBY=1`): it opens every port and runs its loop
//! with all publishers muted. On the orchestrator's `HANDOVER` command the old instance, right
//! after finishing a tick, publishes a snapshot of its state (serde + bincode) stamped with that
//! tick and mutes itself (it keeps computing, so it can resume if the swap is rolled back). The
//! new instance restores the snapshot before its next tick, skips any tick the old one already
//! published, and unmutes: every tick gets exactly one output on each topic.

use crate::error::Result;
use crate::pubsub::{MuteSwitch, Publisher, Stamping, Subscriber};
use iceoryx2::prelude::*;
use shared_types::messages::{HANDOVER_CAPACITY, control_command};
use shared_types::topics::{HANDOVER_PREFIX, SERVICE_CONTROL_PREFIX, SWAP_QOS};
use shared_types::{HandoverState, ServiceControl};

pub(crate) enum Event {
    /// Old instance: hand the state over to this generation now.
    Handover(u32),
    /// Rolled back: publish again.
    Resume,
}

pub(crate) struct SwapPort {
    generation: u32,
    ctl: Subscriber<ServiceControl>,
    handover_pub: Publisher<HandoverState>,
    handover_sub: Subscriber<HandoverState>,
    pub mute: MuteSwitch,
    /// Waiting for a snapshot (new instance).
    pub standby: bool,
    /// Handed over, computing without publishing (old instance).
    pub shadow: bool,
}

impl SwapPort {
    pub fn new(
        node: &Node<ipc::Service>,
        service: &str,
        generation: u32,
        standby: bool,
        mute: MuteSwitch,
    ) -> Result<Self> {
        let stamping = Stamping {
            generation,
            flags: 0,
        };
        let ctl = Subscriber::new(
            node,
            &format!("{SERVICE_CONTROL_PREFIX}{service}"),
            &SWAP_QOS,
            SWAP_QOS.buffer,
            false,
        )?;
        let topic = format!("{HANDOVER_PREFIX}{service}");
        let handover_pub = Publisher::new(node, &topic, &SWAP_QOS, stamping)?;
        let handover_sub = Subscriber::new(node, &topic, &SWAP_QOS, SWAP_QOS.buffer, false)?;
        mute.set(standby);
        Ok(Self {
            generation,
            ctl,
            handover_pub,
            handover_sub,
            mute,
            standby,
            shadow: false,
        })
    }

    /// Orchestrator commands addressed to this instance.
    pub fn poll_commands(&mut self) -> Result<Vec<Event>> {
        let mut out = Vec::new();
        while let Some(s) = self.ctl.receive()? {
            let c = *s.payload();
            match c.command {
                control_command::HANDOVER
                    if !self.standby && !self.shadow && c.generation != self.generation =>
                {
                    out.push(Event::Handover(c.generation))
                }
                control_command::RESUME if c.generation == self.generation && self.shadow => {
                    out.push(Event::Resume)
                }
                _ => {}
            }
        }
        Ok(out)
    }

    /// A snapshot addressed to this (standby) instance: (stamp of the last published tick, bytes).
    pub fn poll_snapshot(&mut self) -> Result<Option<(i64, Vec<u8>)>> {
        let mut found = None;
        while let Some(s) = self.handover_sub.receive()? {
            let h = s.payload();
            if self.standby && h.to_generation == self.generation {
                let n = (h.len as usize).min(HANDOVER_CAPACITY);
                found = Some((h.last_tick_stamp_ns, h.state[..n].to_vec()));
            }
        }
        Ok(found)
    }

    pub fn send_snapshot(
        &mut self,
        last_tick_stamp_ns: i64,
        to_generation: u32,
        bytes: &[u8],
    ) -> Result<()> {
        if bytes.len() > HANDOVER_CAPACITY {
            return Err(crate::Error::step(
                "sending the state for a hot-swap",
                format!(
                    "its snapshot of {} bytes exceeds the handover capacity of {HANDOVER_CAPACITY}",
                    bytes.len()
                ),
            ));
        }
        let mut msg = HandoverState {
            last_tick_stamp_ns,
            from_generation: self.generation,
            to_generation,
            len: bytes.len() as u32,
            ..Default::default()
        };
        msg.state[..bytes.len()].copy_from_slice(bytes);
        self.handover_pub.publish_at(last_tick_stamp_ns, msg)
    }
}
