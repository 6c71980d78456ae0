//! Typed publish/subscribe. Every topic is an iceoryx2 publish-subscribe service paired with an
//! event service of the same name: a Subscriber cannot be waited on, so each `publish` is
//! followed by a `notify`, and waiting consumers sleep on the event's Listener (no busy spinning).

use crate::clock::{ClockMode, Tick, wall_ns};
use crate::error::{Error, Result, ipc, ipc_detail, ipc_lazy};
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::prelude::*;
use iceoryx2::service::builder::publish_subscribe::{
    PublishSubscribeOpenError, PublishSubscribeOpenOrCreateError,
};
use shared_types::header::FLAG_CLOCK_SOURCE;
use shared_types::{Header, Message, Qos, first_non_finite};
use std::cell::RefCell;
use std::collections::VecDeque;
use std::mem::MaybeUninit;
use std::rc::Rc;
use std::time::Duration;

type IpcPublisher<T> = iceoryx2::port::publisher::Publisher<ipc::Service, T, ()>;
type IpcSubscriber<T> = iceoryx2::port::subscriber::Subscriber<ipc::Service, T, ()>;
type PsFactory<T> =
    iceoryx2::service::port_factory::publish_subscribe::PortFactory<ipc::Service, T, ()>;
type EvFactory = iceoryx2::service::port_factory::event::PortFactory<ipc::Service>;

fn service_name(topic: &str) -> Result<ServiceName> {
    ServiceName::new(topic)
        .map_err(|e| Error::Setting(format!("invalid topic name '{topic}': {e:?}")))
}

/// Opens (or creates) the publish-subscribe service of a topic with the catalogue's QoS.
pub(crate) fn open_pubsub<T: Message>(
    node: &Node<ipc::Service>,
    topic: &str,
    qos: &Qos,
) -> Result<PsFactory<T>> {
    let name = service_name(topic)?;
    let mut last = None;
    // Two processes creating the same service at once can see it "in flux": retry briefly.
    for _ in 0..50 {
        let r = node
            .service_builder(&name)
            .publish_subscribe::<T>()
            .history_size(qos.history)
            .subscriber_max_buffer_size(qos.max_buffer)
            .subscriber_max_borrowed_samples(4)
            .max_publishers(qos.max_publishers)
            .max_subscribers(qos.max_subscribers)
            .max_nodes(qos.max_nodes)
            .enable_safe_overflow(true)
            .open_or_create();
        match r {
            Ok(f) => return Ok(f),
            Err(PublishSubscribeOpenOrCreateError::PublishSubscribeOpenError(
                PublishSubscribeOpenError::IncompatibleTypes,
            )) => {
                return Err(Error::TopicMismatch {
                    topic: topic.into(),
                    detail: format!(
                        "it carries another payload type than '{}' ({} bytes)",
                        T::TYPE_NAME,
                        std::mem::size_of::<T>()
                    ),
                });
            }
            Err(PublishSubscribeOpenOrCreateError::PublishSubscribeOpenError(e))
                if !matches!(
                    e,
                    PublishSubscribeOpenError::DoesNotExist
                        | PublishSubscribeOpenError::HangsInCreation
                        | PublishSubscribeOpenError::IsMarkedForDestruction
                        | PublishSubscribeOpenError::InternalFailure
                ) =>
            {
                return Err(Error::TopicMismatch {
                    topic: topic.into(),
                    detail: format!("{e:?}"),
                });
            }
            Err(e) => {
                last = Some(e);
                std::thread::sleep(Duration::from_millis(2));
            }
        }
    }
    let what = format!("opening topic '{topic}'");
    Err(match last {
        Some(e) => ipc(what)(e),
        None => ipc_detail(what, "no attempt"),
    })
}

pub(crate) fn open_event(node: &Node<ipc::Service>, topic: &str, qos: &Qos) -> Result<EvFactory> {
    let name = service_name(topic)?;
    let mut last = None;
    for _ in 0..50 {
        match node
            .service_builder(&name)
            .event()
            .max_notifiers(qos.max_publishers + 4)
            .max_listeners(qos.max_subscribers + 4)
            .max_nodes(qos.max_nodes)
            .open_or_create()
        {
            Ok(f) => return Ok(f),
            Err(e) => {
                last = Some(e);
                std::thread::sleep(Duration::from_millis(2));
            }
        }
    }
    let what = format!("opening the event service of '{topic}'");
    Err(match last {
        Some(e) => ipc(what)(e),
        None => ipc_detail(what, "no attempt"),
    })
}

/// Settings a publisher stamps into every header.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Stamping {
    pub generation: u32,
    pub flags: u32,
}

/// Shared "muted" switch of every publisher of a context: a standby or handed-over instance runs
/// its loop without publishing (hot-swap).
pub(crate) type MuteSwitch = Rc<std::cell::Cell<bool>>;

/// A typed publisher that stamps the header (sequence, sim time, wall time, generation) and
/// wakes the topic's listeners.
pub struct Publisher<T: Message> {
    topic: String,
    port: IpcPublisher<T>,
    notifier: Notifier<ipc::Service>,
    seq: u64,
    stamping: Stamping,
    muted: bool,
    switch: Option<MuteSwitch>,
    _ps: PsFactory<T>,
    _ev: EvFactory,
}

impl<T: Message> Publisher<T> {
    pub(crate) fn new(
        node: &Node<ipc::Service>,
        topic: &str,
        qos: &Qos,
        stamping: Stamping,
    ) -> Result<Self> {
        let ps = open_pubsub::<T>(node, topic, qos)?;
        let ev = open_event(node, topic, qos)?;
        let port = ps
            .publisher_builder()
            .max_loaned_samples(2)
            .create()
            .map_err(ipc(format!("creating a publisher on '{topic}'")))?;
        let notifier = ev
            .notifier_builder()
            .create()
            .map_err(ipc(format!("creating a notifier on '{topic}'")))?;
        Ok(Self {
            topic: topic.into(),
            port,
            notifier,
            seq: 0,
            stamping,
            muted: false,
            switch: None,
            _ps: ps,
            _ev: ev,
        })
    }

    pub fn topic(&self) -> &str {
        &self.topic
    }

    /// Sequence number of the last published message (0 before the first).
    pub fn last_seq(&self) -> u64 {
        self.seq
    }

    /// While muted, `publish` drops messages silently (a standby instance during a hot-swap).
    pub fn set_muted(&mut self, muted: bool) {
        self.muted = muted;
    }

    pub(crate) fn with_switch(mut self, switch: MuteSwitch) -> Self {
        self.switch = Some(switch);
        self
    }

    fn is_muted(&self) -> bool {
        self.muted || self.switch.as_ref().is_some_and(|s| s.get())
    }

    fn stamp(&mut self, h: &mut Header, stamp_ns: i64) {
        self.seq += 1;
        h.seq = self.seq;
        h.stamp_ns = stamp_ns;
        h.generation = self.stamping.generation;
        h.flags = self.stamping.flags;
        // Last, so the latency measured from it excludes building the message.
        h.wall_ns = wall_ns();
    }

    /// Publishes `msg` stamped with the tick's simulated time.
    pub fn publish(&mut self, tick: &Tick, msg: T) -> Result<()> {
        self.publish_at(tick.stamp_ns, msg)
    }

    /// Publishes with an explicit simulated-time stamp (tools, benchmarks).
    pub fn publish_at(&mut self, stamp_ns: i64, mut msg: T) -> Result<()> {
        if self.is_muted() {
            return Ok(());
        }
        let mut h = *msg.header();
        self.stamp(&mut h, stamp_ns);
        *msg.header_mut() = h;
        let sample = self
            .port
            .loan_uninit()
            .map_err(ipc_lazy(|| format!("loaning a sample on '{}'", self.topic)))?;
        sample
            .write_payload(msg)
            .send()
            .map_err(ipc_lazy(|| format!("sending on '{}'", self.topic)))?;
        self.notify()
    }

    /// Zero-copy publish for large payloads: `fill` writes the payload in shared memory.
    ///
    /// # Safety
    /// `fill` must initialize every field of `T` except `header`, which is written here.
    pub unsafe fn publish_in_place(
        &mut self,
        stamp_ns: i64,
        fill: impl FnOnce(&mut MaybeUninit<T>),
    ) -> Result<()> {
        if self.is_muted() {
            return Ok(());
        }
        let mut sample = self
            .port
            .loan_uninit()
            .map_err(ipc_lazy(|| format!("loaning a sample on '{}'", self.topic)))?;
        fill(sample.payload_mut());
        let mut h = Header::default();
        self.stamp(&mut h, stamp_ns);
        // SAFETY: `header` is the first field of every `#[repr(C)]` message (messages! macro),
        // so the payload starts with a Header; the caller initialized the rest.
        let sample = unsafe {
            (sample.payload_mut().as_mut_ptr() as *mut Header).write(h);
            sample.assume_init()
        };
        sample
            .send()
            .map_err(ipc_lazy(|| format!("sending on '{}'", self.topic)))?;
        self.notify()
    }

    fn notify(&self) -> Result<()> {
        self.notifier
            .notify()
            .map(|_| ())
            .map_err(ipc_lazy(|| format!("notifying '{}'", self.topic)))
    }
}

/// A received sample, read in place from shared memory.
pub type ReceivedSample<T> = iceoryx2::sample::Sample<ipc::Service, T, ()>;

/// A streaming subscriber: every sample, in order, zero-copy (tools, recorder, benchmarks).
pub struct Subscriber<T: Message> {
    topic: String,
    port: IpcSubscriber<T>,
    listener: Option<Rc<Listener<ipc::Service>>>,
    _ps: PsFactory<T>,
    _ev: Option<EvFactory>,
}

impl<T: Message> Subscriber<T> {
    pub(crate) fn new(
        node: &Node<ipc::Service>,
        topic: &str,
        qos: &Qos,
        buffer: usize,
        listen: bool,
    ) -> Result<Self> {
        let ps = open_pubsub::<T>(node, topic, qos)?;
        let port = ps
            .subscriber_builder()
            .buffer_size(buffer.clamp(1, qos.max_buffer))
            .create()
            .map_err(ipc(format!("creating a subscriber on '{topic}'")))?;
        let (ev, listener) = if listen {
            let ev = open_event(node, topic, qos)?;
            let l = ev
                .listener_builder()
                .create()
                .map_err(ipc(format!("creating a listener on '{topic}'")))?;
            (Some(ev), Some(Rc::new(l)))
        } else {
            (None, None)
        };
        Ok(Self {
            topic: topic.into(),
            port,
            listener,
            _ps: ps,
            _ev: ev,
        })
    }

    pub fn topic(&self) -> &str {
        &self.topic
    }

    /// The next queued sample, if any.
    pub fn receive(&self) -> Result<Option<ReceivedSample<T>>> {
        self.port
            .receive()
            .map_err(ipc_lazy(|| format!("receiving on '{}'", self.topic)))
    }

    /// Blocks until a publisher notified or `timeout` passed, then drains the notifications.
    /// Returns whether a notification arrived. Signals interrupt the wait early.
    pub fn wait(&self, timeout: Duration) -> Result<bool> {
        let Some(l) = &self.listener else {
            std::thread::sleep(timeout);
            return Ok(false);
        };
        let mut got = false;
        // timed_wait hands over every pending notification, so nothing is left to drain.
        if let Err(e) = l.timed_wait(|_| got = true, timeout) {
            // An interrupted wait is a signal: the caller checks its shutdown flag.
            tracing::trace!("wait on '{}' ended: {e:?}", self.topic);
        }
        Ok(got)
    }

    pub(crate) fn listener(&self) -> Option<Rc<Listener<ipc::Service>>> {
        self.listener.clone()
    }
}

/// What an input holds for the current tick.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Freshness<T> {
    /// Newer than the input's maximum age.
    Fresh(T),
    /// Older than the maximum age: the consumer must fall back to its safe behaviour.
    Stale { msg: T, age_ns: i64 },
    /// Nothing received yet.
    Missing,
}

impl<T: Copy> Freshness<T> {
    pub fn fresh(self) -> Option<T> {
        match self {
            Freshness::Fresh(m) => Some(m),
            _ => None,
        }
    }
    pub fn any(self) -> Option<T> {
        match self {
            Freshness::Fresh(m) | Freshness::Stale { msg: m, .. } => Some(m),
            Freshness::Missing => None,
        }
    }
    pub fn is_fresh(&self) -> bool {
        matches!(self, Freshness::Fresh(_))
    }
}

pub(crate) struct InputCore<T: Message> {
    sub: Subscriber<T>,
    mode: ClockMode,
    pending: VecDeque<(T, u64)>,
    latest: Option<(T, u64)>,
    received: u64,
    rejected: u64,
    last_reject_log_ns: u64,
}

impl<T: Message> InputCore<T> {
    /// Moves every queued sample into `pending` (copy: control messages are small), stamping
    /// the receive time and rejecting non-finite ones.
    pub(crate) fn drain(&mut self) -> Result<usize> {
        let mut n = 0;
        while let Some(s) = self.sub.receive()? {
            let msg: T = *s.payload();
            drop(s);
            let now = wall_ns();
            if let Some(field) = first_non_finite(&msg) {
                self.rejected += 1;
                if now.saturating_sub(self.last_reject_log_ns) > 1_000_000_000 {
                    self.last_reject_log_ns = now;
                    tracing::warn!(
                        "rejected a message on '{}': field '{field}' is not finite ({} rejected so far)",
                        self.sub.topic,
                        self.rejected
                    );
                }
                continue;
            }
            self.received += 1;
            self.pending.push_back((msg, now));
            // Bound memory if nobody reads for a long time: the newest entries are what counts.
            if self.pending.len() > 1024 {
                self.pending.pop_front();
            }
            n += 1;
        }
        Ok(n)
    }

    /// Accepts the pending messages visible at `tick`. Lockstep: those stamped before the tick,
    /// or at the tick if the clock master published them before announcing it (its sensor data);
    /// this makes every run see exactly the same inputs. Real time: everything received.
    fn accept(&mut self, tick: &Tick) {
        while let Some((m, _)) = self.pending.front() {
            if !visible(self.mode, m.header(), tick) {
                break;
            }
            self.latest = self.pending.pop_front();
        }
    }
}

/// Whether a message is visible at `tick` (see `InputCore::accept`).
fn visible(mode: ClockMode, h: &Header, tick: &Tick) -> bool {
    match mode {
        ClockMode::Realtime => true,
        ClockMode::Lockstep => {
            h.stamp_ns < tick.stamp_ns
                || (h.stamp_ns == tick.stamp_ns && h.flags & FLAG_CLOCK_SOURCE != 0)
        }
    }
}

/// The latest value of a topic with a maximum age: what a control service reads each cycle.
pub struct Input<T: Message> {
    core: Rc<RefCell<InputCore<T>>>,
    max_age_ns: i64,
    stale: Option<StaleSlot>,
}

impl<T: Message> Input<T> {
    pub(crate) fn new(sub: Subscriber<T>, mode: ClockMode, max_age: Duration) -> Self {
        Self {
            core: Rc::new(RefCell::new(InputCore {
                sub,
                mode,
                pending: VecDeque::new(),
                latest: None,
                received: 0,
                rejected: 0,
                last_reject_log_ns: 0,
            })),
            max_age_ns: max_age.as_nanos().min(i64::MAX as u128) as i64,
            stale: None,
        }
    }

    pub fn topic(&self) -> String {
        self.core.borrow().sub.topic.clone()
    }

    /// The newest message visible at `tick`, judged against the maximum age.
    pub fn get(&mut self, tick: &Tick) -> Result<Freshness<T>> {
        let mut c = self.core.borrow_mut();
        c.drain()?;
        c.accept(tick);
        let r = match c.latest {
            None => Freshness::Missing,
            Some((m, _)) => {
                let age = tick.stamp_ns - m.header().stamp_ns;
                if age <= self.max_age_ns {
                    Freshness::Fresh(m)
                } else {
                    Freshness::Stale {
                        msg: m,
                        age_ns: age,
                    }
                }
            }
        };
        if let Some(slot) = &self.stale
            && let Some(f) = slot.table.borrow_mut().get_mut(slot.index)
        {
            *f = !r.is_fresh();
        }
        Ok(r)
    }

    /// Like `get`, but only a fresh value.
    pub fn fresh(&mut self, tick: &Tick) -> Result<Option<T>> {
        Ok(self.get(tick)?.fresh())
    }

    /// CLOCK_REALTIME at which the current latest value was received.
    pub fn latest_recv_wall_ns(&self) -> Option<u64> {
        self.core.borrow().latest.map(|(_, t)| t)
    }

    /// Every message received since the last call, in order, with its receive time; marks them
    /// consumed (for consumers that must see each message, e.g. latency statistics).
    pub fn take_all(&mut self, tick: &Tick) -> Result<Vec<(T, u64)>> {
        let mut c = self.core.borrow_mut();
        c.drain()?;
        let mut out = Vec::new();
        while let Some(&(m, t)) = c.pending.front() {
            if !visible(c.mode, m.header(), tick) {
                break;
            }
            c.pending.pop_front();
            c.latest = Some((m, t));
            out.push((m, t));
        }
        Ok(out)
    }

    pub fn received(&self) -> u64 {
        self.core.borrow().received
    }

    pub fn rejected(&self) -> u64 {
        self.core.borrow().rejected
    }

    /// Handle for the loop: drain function and listener (None without a listener).
    pub(crate) fn wake_handle(&self) -> Option<WakeHandle> {
        let l = self.core.borrow().sub.listener()?;
        Some((self.core.clone() as Rc<dyn Drain>, l))
    }

    pub(crate) fn set_stale_slot(&mut self, slot: StaleSlot) {
        self.stale = Some(slot);
    }
}

/// What a loop needs to wake on an input: its drain function and its listener.
pub(crate) type WakeHandle = (Rc<dyn Drain>, Rc<Listener<ipc::Service>>);

/// Lets the loop drain an input when its listener fires (receive timestamps stay accurate).
pub(crate) trait Drain {
    /// Drains the queue; returns the stamp of the newest message received, if any.
    fn drain_now(&self) -> Result<Option<i64>>;
}

impl<T: Message> Drain for RefCell<InputCore<T>> {
    fn drain_now(&self) -> Result<Option<i64>> {
        let mut c = self.borrow_mut();
        let n = c.drain()?;
        Ok(if n > 0 {
            c.pending.back().map(|(m, _)| m.header().stamp_ns)
        } else {
            None
        })
    }
}

/// One input's "is stale" flag inside the context's table, for the health topic.
#[derive(Clone)]
pub(crate) struct StaleSlot {
    pub table: Rc<RefCell<Vec<bool>>>,
    pub index: usize,
}
