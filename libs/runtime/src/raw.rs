//! Type-erased ports for tools: subscribe to or publish on any topic as bytes, whatever its
//! payload type. Tools decode the bytes through the `shared-types` registry (or show them as hex).
//!
//! The service is opened with iceoryx2's hidden `CustomPayloadMarker` and the type details of its
//! own static config (how `iceoryx2-cli` records and replays). A catalogue topic that does not
//! exist yet is first created with its Rust type and catalogue QoS, so the service looks exactly
//! as if a real publisher had created it (same name, size, alignment, QoS).

use crate::discovery::{CustomFactory, Probe, TypeInfo, open_custom, service_name, static_config};
use crate::error::{Error, Result, ipc, ipc_detail, ipc_lazy};
use crate::pubsub::{open_event, open_pubsub};
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::prelude::*;
use iceoryx2::service::builder::publish_subscribe::PublishSubscribeOpenOrCreateError;
use iceoryx2::service::marker::{CustomHeaderMarker, CustomPayloadMarker};
use iceoryx2::service::static_config::message_type_details::{TypeDetail, TypeVariant};
use shared_types::{Message, MessageVisitor, Qos, visit_type};
use std::any::Any;
use std::time::Duration;

type CustomSubscriber =
    iceoryx2::port::subscriber::Subscriber<ipc::Service, [CustomPayloadMarker], CustomHeaderMarker>;
type CustomPublisher =
    iceoryx2::port::publisher::Publisher<ipc::Service, [CustomPayloadMarker], CustomHeaderMarker>;
type EvFactory = iceoryx2::service::port_factory::event::PortFactory<ipc::Service>;

/// A generic port factory, the payload type it carries, and what keeps a freshly created
/// service alive.
type Opened = (CustomFactory, TypeInfo, Option<Box<dyn Any>>);

/// Creates a catalogue-typed service (open_or_create with its QoS) and keeps the factory alive.
struct Creator<'a> {
    probe: &'a Probe,
    topic: &'a str,
    qos: Qos,
}

impl MessageVisitor for Creator<'_> {
    type Output = Result<Box<dyn Any>>;
    fn visit<T: Message>(self) -> Self::Output {
        let f = open_pubsub::<T>(&self.probe.node, self.topic, &self.qos)?;
        Ok(Box::new(f))
    }
}

/// The QoS a tool creates a missing topic with: the catalogue's, else the control default.
fn qos_for(topic: &str) -> Qos {
    shared_types::topics::find(topic)
        .map(|s| s.qos)
        .unwrap_or(Qos::CONTROL)
}

/// Opens `topic` generically; if it does not exist and `create_as` names a registered type,
/// creates it with that type first. Returns the factory, the payload type and the keep-alive.
fn open_or_create_custom(probe: &Probe, topic: &str, create_as: Option<&str>) -> Result<Opened> {
    let mut keep = None;
    let sc = match static_config(probe.domain(), topic)? {
        Some(sc) => sc,
        None => {
            let Some(type_name) = create_as else {
                return Err(Error::Setting(format!(
                    "topic '{topic}' does not exist in domain '{}'",
                    probe.domain().name()
                )));
            };
            let creator = Creator {
                probe,
                topic,
                qos: qos_for(topic),
            };
            keep = Some(visit_type(type_name, creator).ok_or_else(|| {
                Error::Setting(format!(
                    "cannot create topic '{topic}': type '{type_name}' is not registered"
                ))
            })??);
            static_config(probe.domain(), topic)?.ok_or_else(|| {
                ipc_detail(
                    format!("creating topic '{topic}'"),
                    "the service vanished right after creation",
                )
            })?
        }
    };
    let details = *sc.publish_subscribe().message_type_details();
    let f = open_custom(&probe.node, topic, &details)?;
    Ok((
        f,
        TypeInfo {
            name: details.payload.type_name().to_string(),
            size: details.payload.size(),
            alignment: details.payload.alignment(),
        },
        keep,
    ))
}

/// The event service paired with a topic: created with the catalogue QoS for catalogue topics,
/// only opened for foreign ones (their owner decides whether they have one).
fn event_for(probe: &Probe, topic: &str) -> Option<EvFactory> {
    if shared_types::topics::find(topic).is_some() {
        return open_event(&probe.node, topic, &qos_for(topic)).ok();
    }
    let name = service_name(topic).ok()?;
    probe.node.service_builder(&name).event().open().ok()
}

/// A received sample, read in place from shared memory.
pub struct RawSample(
    iceoryx2::sample::Sample<ipc::Service, [CustomPayloadMarker], CustomHeaderMarker>,
);

impl RawSample {
    /// The payload's bytes (exactly the payload type's size).
    pub fn bytes(&self) -> &[u8] {
        let p = self.0.payload();
        // SAFETY: CustomPayloadMarker is a 1-byte wrapper of u8 (iceoryx2 asserts its size), and
        // the slice covers exactly the sample's payload.
        unsafe { std::slice::from_raw_parts(p.as_ptr() as *const u8, p.len()) }
    }
}

/// A subscriber to any topic, delivering bytes. Overflow drops the oldest sample (safe overflow),
/// so a slow or paused subscriber never blocks a publisher.
pub struct RawSubscriber {
    topic: String,
    payload: TypeInfo,
    port: CustomSubscriber,
    listener: Option<Listener<ipc::Service>>,
    _ev: Option<EvFactory>,
    _factory: CustomFactory,
    _keep: Option<Box<dyn Any>>,
}

impl RawSubscriber {
    /// Subscribes to `topic` with a queue of `buffer` samples (clamped to the topic's maximum).
    /// With `create_as`, a missing topic is created with that registered type (waiting for a
    /// publisher that has not started yet).
    pub fn open(
        probe: &Probe,
        topic: &str,
        buffer: usize,
        create_as: Option<&str>,
    ) -> Result<Self> {
        let (f, payload, keep) = open_or_create_custom(probe, topic, create_as)?;
        let max = f.static_config().subscriber_max_buffer_size();
        let port = f
            .subscriber_builder()
            .buffer_size(buffer.clamp(1, max.max(1)))
            .create()
            .map_err(ipc(format!("creating a subscriber on '{topic}'")))?;
        let ev = event_for(probe, topic);
        let listener = match &ev {
            Some(ev) => Some(
                ev.listener_builder()
                    .create()
                    .map_err(ipc(format!("creating a listener on '{topic}'")))?,
            ),
            None => None,
        };
        Ok(Self {
            topic: topic.into(),
            payload,
            port,
            listener,
            _ev: ev,
            _factory: f,
            _keep: keep,
        })
    }

    pub fn topic(&self) -> &str {
        &self.topic
    }

    pub fn payload_type(&self) -> &TypeInfo {
        &self.payload
    }

    /// Largest queue this topic allows a subscriber.
    pub fn max_buffer(&self) -> usize {
        self._factory.static_config().subscriber_max_buffer_size()
    }

    /// The next queued sample, if any.
    pub fn receive(&self) -> Result<Option<RawSample>> {
        self.port
            .receive()
            .map(|o| o.map(RawSample))
            .map_err(ipc_lazy(|| format!("receiving on '{}'", self.topic)))
    }

    /// Publishers currently connected to the topic.
    pub fn publisher_count(&self) -> usize {
        self._factory.dynamic_config().number_of_publishers()
    }
}

/// A publisher on any topic, sending bytes. Samples are sent as given (the caller sets the header);
/// every send wakes the topic's listeners.
pub struct RawPublisher {
    topic: String,
    payload: TypeInfo,
    port: CustomPublisher,
    notifier: Option<Notifier<ipc::Service>>,
    _ev: Option<EvFactory>,
    factory: CustomFactory,
    _keep: Option<Box<dyn Any>>,
}

impl RawPublisher {
    /// Publishes on `topic` with payload type `payload`. A missing topic is created: with the Rust
    /// type if it is registered, else generically with the given name, size and alignment.
    /// An existing topic of another type is refused.
    pub fn open(probe: &Probe, topic: &str, payload: &TypeInfo) -> Result<Self> {
        let registered =
            shared_types::registry::registered_type_names().contains(&payload.name.as_str());
        let (factory, actual, keep) =
            if registered || static_config(probe.domain(), topic)?.is_some() {
                open_or_create_custom(probe, topic, registered.then_some(payload.name.as_str()))?
            } else {
                (
                    create_foreign(probe, topic, payload)?,
                    payload.clone(),
                    None,
                )
            };
        if actual.name != payload.name || actual.size != payload.size {
            return Err(Error::TopicMismatch {
                topic: topic.into(),
                detail: format!(
                    "it carries '{}' ({} bytes), not '{}' ({} bytes)",
                    actual.name, actual.size, payload.name, payload.size
                ),
            });
        }
        let port = factory
            .publisher_builder()
            .max_loaned_samples(2)
            .create()
            .map_err(ipc(format!("creating a publisher on '{topic}'")))?;
        let ev = event_for(probe, topic);
        let notifier = match &ev {
            Some(ev) => Some(
                ev.notifier_builder()
                    .create()
                    .map_err(ipc(format!("creating a notifier on '{topic}'")))?,
            ),
            None => None,
        };
        Ok(Self {
            topic: topic.into(),
            payload: actual,
            port,
            notifier,
            _ev: ev,
            factory,
            _keep: keep,
        })
    }

    pub fn topic(&self) -> &str {
        &self.topic
    }

    /// Subscribers currently connected to the topic.
    pub fn subscriber_count(&self) -> usize {
        self.factory.dynamic_config().number_of_subscribers()
    }

    /// Sends one sample; `bytes` must be exactly the payload size.
    pub fn send(&mut self, bytes: &[u8]) -> Result<()> {
        if bytes.len() != self.payload.size {
            return Err(Error::TopicMismatch {
                topic: self.topic.clone(),
                detail: format!(
                    "a sample of {} bytes for a {}-byte payload",
                    bytes.len(),
                    self.payload.size
                ),
            });
        }
        // SAFETY: a fixed-size payload is loaned as one element of `payload.size` bytes.
        let mut sample = unsafe { self.port.loan_custom_payload(1) }
            .map_err(ipc_lazy(|| format!("loaning a sample on '{}'", self.topic)))?;
        let dst = sample.payload_mut();
        if dst.len() != bytes.len() {
            return Err(ipc_detail(
                format!("loaning a sample on '{}'", self.topic),
                format!("got {} bytes, need {}", dst.len(), bytes.len()),
            ));
        }
        // SAFETY: dst has exactly bytes.len() one-byte elements; the regions do not overlap.
        unsafe {
            std::ptr::copy_nonoverlapping(bytes.as_ptr(), dst.as_mut_ptr() as *mut u8, bytes.len());
        }
        // SAFETY: every byte was written just above.
        let sample = unsafe { sample.assume_init() };
        sample
            .send()
            .map_err(ipc_lazy(|| format!("sending on '{}'", self.topic)))?;
        if let Some(n) = &self.notifier {
            n.notify()
                .map_err(ipc_lazy(|| format!("notifying '{}'", self.topic)))?;
        }
        Ok(())
    }
}

/// Creates a topic of a type we do not know (replaying a foreign recording).
fn create_foreign(probe: &Probe, topic: &str, payload: &TypeInfo) -> Result<CustomFactory> {
    let name = service_name(topic)?;
    let detail = TypeDetail::__internal_new_from_parts(
        TypeVariant::FixedSize,
        &payload.name,
        payload.size,
        payload.alignment,
    )
    .map_err(|e| {
        Error::Setting(format!(
            "type name '{}' does not fit iceoryx2: {e:?}",
            payload.name
        ))
    })?;
    let header = TypeDetail::new::<()>(TypeVariant::FixedSize);
    let qos = Qos::CONTROL;
    // SAFETY: samples are written as byte slices of exactly `payload.size`.
    let r = unsafe {
        probe
            .node
            .service_builder(&name)
            .publish_subscribe::<[CustomPayloadMarker]>()
            .user_header::<CustomHeaderMarker>()
            .__internal_set_user_header_type_details(&header)
            .__internal_set_payload_type_details(&detail)
            .history_size(qos.history)
            .subscriber_max_buffer_size(qos.max_buffer)
            .max_publishers(qos.max_publishers)
            .max_subscribers(qos.max_subscribers)
            .max_nodes(qos.max_nodes)
            .enable_safe_overflow(true)
            .open_or_create()
    };
    r.map_err(|e: PublishSubscribeOpenOrCreateError| {
        ipc(format!(
            "creating topic '{topic}' for type '{}'",
            payload.name
        ))(e)
    })
}

/// Sleeps until one of several subscribers is notified (no busy polling).
pub struct Waiter {
    ws: WaitSet<ipc::Service>,
}

impl Waiter {
    pub fn new() -> Result<Self> {
        let ws = WaitSetBuilder::new()
            .signal_handling_mode(SignalHandlingMode::Disabled)
            .create::<ipc::Service>()
            .map_err(ipc("creating a waitset"))?;
        Ok(Self { ws })
    }

    /// Returns once one of `subs` was notified, `timeout` passed or a signal arrived. Subscribers
    /// without an event service are polled (the wait is capped at 5 ms then).
    pub fn wait(&self, subs: &[&RawSubscriber], timeout: Duration) -> Result<()> {
        let mut timeout = timeout;
        let mut guards = Vec::new();
        for s in subs {
            match &s.listener {
                Some(l) => guards.push(
                    self.ws
                        .attach_notification(l)
                        .map_err(ipc(format!("attaching '{}' to the waitset", s.topic)))?,
                ),
                None => timeout = timeout.min(Duration::from_millis(5)),
            }
        }
        if guards.is_empty() {
            std::thread::sleep(timeout);
            return Ok(());
        }
        // Errors here are interrupted waits (signals): the caller checks its shutdown flag.
        let _ = self
            .ws
            .wait_and_process_once_with_timeout(|_| CallbackProgression::Stop, timeout);
        drop(guards);
        for s in subs {
            if let Some(l) = &s.listener {
                // Drain, or the next wait returns at once.
                let _ = l.try_wait(|_| {});
            }
        }
        Ok(())
    }
}
