//! Discovery of a domain's topics and participants for tools (`tap`), as plain structs so no
//! tool has to import iceoryx2.
//!
//! iceoryx2 0.10: `Service::list` walks the static configs of every service under the domain's
//! prefix (name, messaging pattern, payload type name/size/alignment, QoS); the dynamic details
//! only name the nodes attached to a service. Publisher and subscriber counts live in the
//! service's dynamic config, which needs an opened port factory: a [`Probe`] opens each topic
//! with the type details read from its own static config (iceoryx2's hidden custom-payload
//! marker, as `iceoryx2-cli` does), so this works for payload types we do not know.

use crate::domain::Domain;
use crate::error::{Error, Result, ipc, ipc_detail};
use iceoryx2::node::NodeView;
use iceoryx2::prelude::*;
use iceoryx2::service::builder::publish_subscribe::PublishSubscribeOpenError;
use iceoryx2::service::marker::{CustomHeaderMarker, CustomPayloadMarker};
use iceoryx2::service::static_config::StaticConfig;
use iceoryx2::service::static_config::message_type_details::{MessageTypeDetails, TypeDetail};
use iceoryx2::service::static_config::messaging_pattern::MessagingPattern as StaticPattern;
use std::collections::HashMap;
use std::time::Duration;

pub(crate) type CustomFactory = iceoryx2::service::port_factory::publish_subscribe::PortFactory<
    ipc::Service,
    [CustomPayloadMarker],
    CustomHeaderMarker,
>;

/// Name, size and alignment of a payload type as iceoryx2 records it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TypeInfo {
    pub name: String,
    pub size: usize,
    pub alignment: usize,
}

impl TypeInfo {
    fn from_detail(d: &TypeDetail) -> Self {
        Self {
            name: d.type_name().to_string(),
            size: d.size(),
            alignment: d.alignment(),
        }
    }
}

/// The QoS a topic was created with (the creator's settings define the service).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct QosInfo {
    pub history: usize,
    pub max_buffer: usize,
    pub max_borrowed: usize,
    pub max_publishers: usize,
    pub max_subscribers: usize,
    pub max_nodes: usize,
    /// Overflow drops the oldest sample instead of blocking the publisher.
    pub safe_overflow: bool,
}

/// A process attached to the domain.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Participant {
    pub node: String,
    pub pid: i32,
    /// False for a node whose process died without cleaning up.
    pub alive: bool,
}

/// One publish-subscribe topic of the domain.
#[derive(Debug, Clone)]
pub struct TopicInfo {
    pub name: String,
    pub payload: TypeInfo,
    pub qos: QosInfo,
    /// Nodes attached to the service (publishers, subscribers and mere openers).
    pub nodes: Vec<Participant>,
    /// Owner of each publisher port; None when the service could not be opened to count them.
    pub publishers: Option<Vec<Participant>>,
    /// Owner of each subscriber port, with its buffer size.
    pub subscribers: Option<Vec<(Participant, usize)>>,
    /// Whether the topic has its paired event service (listeners can sleep on it).
    pub has_event: bool,
}

pub(crate) fn service_name(topic: &str) -> Result<ServiceName> {
    ServiceName::new(topic)
        .map_err(|e| Error::Setting(format!("invalid topic name '{topic}': {e:?}")))
}

/// Opens an existing publish-subscribe service whatever its payload type, with the type details
/// of its own static config (so iceoryx2's name/size/alignment check passes by construction).
/// A topic's publishers and its subscribers with their buffer sizes.
type PortLists = (Vec<Participant>, Vec<(Participant, usize)>);

/// The participant of a node id, `?` for a node the table does not know.
fn participant(table: &HashMap<u128, Participant>, id: u128) -> Participant {
    table.get(&id).cloned().unwrap_or(Participant {
        node: "?".into(),
        pid: 0,
        alive: false,
    })
}

impl QosInfo {
    fn of(ps: &iceoryx2::service::static_config::publish_subscribe::StaticConfig) -> Self {
        QosInfo {
            history: ps.history_size(),
            max_buffer: ps.subscriber_max_buffer_size(),
            max_borrowed: ps.subscriber_max_borrowed_samples(),
            max_publishers: ps.max_publishers(),
            max_subscribers: ps.max_subscribers(),
            max_nodes: ps.max_nodes(),
            safe_overflow: ps.has_safe_overflow(),
        }
    }
}

pub(crate) fn open_custom(
    node: &Node<ipc::Service>,
    topic: &str,
    details: &MessageTypeDetails,
) -> Result<CustomFactory> {
    let name = service_name(topic)?;
    let mut last = None;
    for _ in 0..20 {
        // SAFETY: the type details are the service's own, read from its static config; the
        // bytes are only ever handled as a byte slice of exactly `payload.size`.
        let r = unsafe {
            node.service_builder(&name)
                .publish_subscribe::<[CustomPayloadMarker]>()
                .user_header::<CustomHeaderMarker>()
                .__internal_set_user_header_type_details(&details.user_header)
                .__internal_set_payload_type_details(&details.payload)
                .open()
        };
        match r {
            Ok(f) => return Ok(f),
            Err(
                e @ (PublishSubscribeOpenError::HangsInCreation
                | PublishSubscribeOpenError::InternalFailure
                | PublishSubscribeOpenError::IsMarkedForDestruction),
            ) => {
                last = Some(e);
                std::thread::sleep(Duration::from_millis(5));
            }
            Err(e) => return Err(ipc(format!("opening topic '{topic}' generically"))(e)),
        }
    }
    let what = format!("opening topic '{topic}' generically");
    Err(match last {
        Some(e) => ipc(what)(e),
        None => ipc_detail(what, "no attempt"),
    })
}

/// The static config of a topic's publish-subscribe service, if it exists.
pub(crate) fn static_config(domain: &Domain, topic: &str) -> Result<Option<StaticConfig>> {
    let name = service_name(topic)?;
    let d = ipc::Service::details(
        &name,
        domain.iceoryx_config(),
        MessagingPattern::PublishSubscribe,
    )
    .map_err(ipc(format!("reading the details of '{topic}'")))?;
    Ok(d.map(|d| d.static_details))
}

/// A tool's view of one domain. Owns the tool's iceoryx2 node (ports of `raw` hang off it).
pub struct Probe {
    domain: Domain,
    pub(crate) node: Node<ipc::Service>,
}

impl Probe {
    /// Joins `domain` with a node named `name` (signal handling stays with the caller).
    pub fn new(domain: &Domain, name: &str) -> Result<Self> {
        let node = domain.node(name)?;
        Ok(Self {
            domain: domain.clone(),
            node,
        })
    }

    pub fn domain(&self) -> &Domain {
        &self.domain
    }

    fn node_table(&self) -> Result<HashMap<u128, Participant>> {
        let mut out = HashMap::new();
        Node::<ipc::Service>::list(self.domain.iceoryx_config(), |state| {
            let entry = match &state {
                NodeState::Alive(v) => Some((v.id().value(), v.details().clone(), true)),
                NodeState::Dead(v) => Some((v.id().value(), v.details().clone(), false)),
                _ => None,
            };
            if let Some((id, details, alive)) = entry {
                let (node, pid) = match details {
                    Some(d) => (d.name().to_string(), d.process_id().value()),
                    None => ("?".to_string(), 0),
                };
                out.insert(id, Participant { node, pid, alive });
            }
            CallbackProgression::Continue
        })
        .map_err(ipc("listing nodes"))?;
        Ok(out)
    }

    /// Every node of the domain except this probe's own.
    pub fn nodes(&self) -> Result<Vec<Participant>> {
        let own = self.node.id().value();
        let mut v: Vec<(u128, Participant)> = self
            .node_table()?
            .into_iter()
            .filter(|(id, _)| *id != own)
            .collect();
        v.sort_by(|a, b| (&a.1.node, a.1.pid).cmp(&(&b.1.node, b.1.pid)));
        Ok(v.into_iter().map(|(_, p)| p).collect())
    }

    /// Whether any live process other than this one is attached to the domain.
    pub fn pipeline_running(&self) -> Result<bool> {
        Ok(self.nodes()?.iter().any(|p| p.alive))
    }

    /// Every publish-subscribe topic of the domain, sorted by name.
    pub fn topics(&self) -> Result<Vec<TopicInfo>> {
        let table = self.node_table()?;
        let own = self.node.id().value();
        let mut raw = Vec::new();
        let mut events = std::collections::HashSet::new();
        ipc::Service::list(self.domain.iceoryx_config(), |details| {
            let name = details.static_details.name().to_string();
            match details.static_details.messaging_pattern() {
                StaticPattern::PublishSubscribe(_) => {
                    let nodes: Vec<u128> = details
                        .dynamic_details
                        .as_ref()
                        .map(|d| {
                            d.nodes
                                .iter()
                                .filter_map(|n| match n {
                                    NodeState::Alive(v) => Some(v.id().value()),
                                    NodeState::Dead(v) => Some(v.id().value()),
                                    _ => None,
                                })
                                .collect()
                        })
                        .unwrap_or_default();
                    raw.push((name, details.static_details, nodes));
                }
                StaticPattern::Event(_) => {
                    events.insert(name);
                }
                _ => {}
            }
            CallbackProgression::Continue
        })
        .map_err(ipc("listing services"))?;
        let mut out = Vec::new();
        for (name, sc, nodes) in raw {
            let ps = sc.publish_subscribe();
            let details = ps.message_type_details();
            let lookup = |id: u128| participant(&table, id);
            let (publishers, subscribers) = match self.ports_of(&name, details, &table) {
                Some((p, s)) => (Some(p), Some(s)),
                None => (None, None),
            };
            out.push(TopicInfo {
                has_event: events.contains(&name),
                payload: TypeInfo::from_detail(&details.payload),
                qos: QosInfo::of(ps),
                nodes: nodes
                    .into_iter()
                    .filter(|id| *id != own)
                    .map(lookup)
                    .collect(),
                publishers,
                subscribers,
                name,
            });
        }
        out.sort_by(|a, b| a.name.cmp(&b.name));
        Ok(out)
    }

    /// The publishers and the subscribers (with their buffer sizes) of a topic; `None` when it
    /// cannot be opened to count them.
    fn ports_of(
        &self,
        name: &str,
        details: &MessageTypeDetails,
        table: &HashMap<u128, Participant>,
    ) -> Option<PortLists> {
        let f = open_custom(&self.node, name, details)
            .map_err(|e| tracing::debug!("cannot open '{name}' to count its ports: {e}"))
            .ok()?;
        let mut pubs = Vec::new();
        let mut subs = Vec::new();
        f.dynamic_config().list_publishers(|p| {
            pubs.push(participant(table, p.node_id.value()));
            CallbackProgression::Continue
        });
        f.dynamic_config().list_subscribers(|s| {
            subs.push((participant(table, s.node_id.value()), s.buffer_size));
            CallbackProgression::Continue
        });
        Some((pubs, subs))
    }

    /// One topic, if it exists.
    pub fn topic(&self, name: &str) -> Result<Option<TopicInfo>> {
        Ok(self.topics()?.into_iter().find(|t| t.name == name))
    }
}
