//! `tap info`: one topic's type, QoS, layout and participants.

use super::*;

impl Tap {
    pub(super) fn info(&self, topic: &str) -> Result {
        let running = self.topics()?;
        let live = running.iter().find(|t| t.name == topic);
        let spec = shared_types::topics::find(topic);
        let ty = self.topic_type(topic, &running)?;
        let codec = codec_for(&ty.name, ty.size, ty.alignment);
        let mut o = info_type(topic, &ty, &*codec, spec);
        o.push_str(&match live {
            Some(l) => info_live_qos(l),
            None => info_catalogue_qos(spec),
        });
        if codec.has_header() {
            o.push_str(&info_layout(&*codec));
        }
        o.push_str(&match live {
            Some(l) => info_participants(l),
            None => format!(
                "status:  not running in domain '{}'\n",
                self.probe.domain().name()
            ),
        });
        emit(&o);
        Ok(())
    }

    /// The payload type of `topic`: as it runs, else from the catalogue.
    pub(super) fn topic_type(&self, topic: &str, running: &[TopicInfo]) -> Result<TypeInfo> {
        if let Some(l) = running.iter().find(|t| t.name == topic) {
            return Ok(l.payload.clone());
        }
        let Some(s) = shared_types::topics::find(topic) else {
            return Err(resolve::unknown_topic(&self.probe, topic, running));
        };
        let c = decode::registered(s.type_name).ok_or_else(|| {
            Error::Unavailable(format!(
                "catalogue type '{}' of '{topic}' is not registered",
                s.type_name
            ))
        })?;
        Ok(TypeInfo {
            name: s.type_name.into(),
            size: c.size(),
            alignment: c.alignment(),
        })
    }
}

/// `tap info`: the topic, its type, doc and catalogue entry.
fn info_type(
    topic: &str,
    ty: &TypeInfo,
    codec: &dyn Codec,
    spec: Option<shared_types::topics::TopicSpec>,
) -> String {
    let mut o = format!("topic:   {topic}\n");
    o.push_str(&format!(
        "type:    {} ({} bytes, alignment {}){}\n",
        ty.name,
        ty.size,
        ty.alignment,
        if codec.has_header() {
            ""
        } else {
            " - not in the registry, shown as hex"
        }
    ));
    if !codec.doc().trim().is_empty() {
        o.push_str(&format!(
            "doc:     {}\n",
            codec.doc().trim().replace('\n', " ")
        ));
    }
    if let Some(s) = spec {
        o.push_str(&format!(
            "catalog: producer {}, nominal rate {} Hz{}\n",
            s.producer,
            s.rate_hz,
            if s.truth {
                ", TRUTH (evaluation only)"
            } else {
                ""
            }
        ));
    }
    o
}

fn info_live_qos(l: &TopicInfo) -> String {
    let q = &l.qos;
    format!(
        "qos:     history {}, max buffer {}, max borrowed {}, max publishers {}, max subscribers {}, max nodes {}, safe overflow {}{}\n",
        q.history,
        q.max_buffer,
        q.max_borrowed,
        q.max_publishers,
        q.max_subscribers,
        q.max_nodes,
        if q.safe_overflow { "yes" } else { "no" },
        if l.has_event {
            ", with event service"
        } else {
            ""
        }
    )
}

fn info_catalogue_qos(spec: Option<shared_types::topics::TopicSpec>) -> String {
    let q = spec.map(|s| s.qos).unwrap_or(shared_types::Qos::CONTROL);
    format!(
        "qos:     (catalogue) history {}, max buffer {}, buffer {}, max publishers {}, max subscribers {}, max nodes {}\n",
        q.history, q.max_buffer, q.buffer, q.max_publishers, q.max_subscribers, q.max_nodes
    )
}

/// The header and each field: offset, size, type, unit, doc.
fn info_layout(codec: &dyn Codec) -> String {
    let mut o = String::from("layout:\n");
    o.push_str(&format!(
        "  {:>6} {:>6}  {:<24} {:<18} {:<16} doc\n",
        "offset", "size", "field", "type", "unit"
    ));
    o.push_str(&format!(
        "  {:>6} {:>6}  {:<24} {:<18} {:<16} seq, stamp_ns (sim time), wall_ns (publish, CLOCK_REALTIME), generation, flags\n",
        0, 32, "header", "Header", ""
    ));
    for f in codec.fields() {
        o.push_str(&format!(
            "  {:>6} {:>6}  {:<24} {:<18} {:<16} {}\n",
            f.offset, f.size, f.name, f.ty, f.unit, f.doc
        ));
    }
    o
}

fn info_participants(l: &TopicInfo) -> String {
    pub(super) fn who(p: &Participant) -> String {
        format!(
            "{} (pid {}{})",
            p.node,
            p.pid,
            if p.alive { "" } else { ", DEAD" }
        )
    }
    pub(super) fn line(label: &str, v: Option<Vec<String>>) -> String {
        match v {
            Some(v) if !v.is_empty() => format!("  {label} {}\n", v.join(", ")),
            Some(_) => format!("  {label} none\n"),
            None => format!("  {label} unknown\n"),
        }
    }
    let mut o = String::from("participants:\n");
    let pubs = l.publishers.as_ref().map(|v| v.iter().map(who).collect());
    o.push_str(&line("publishers: ", pubs));
    let subs = l.subscribers.as_ref().map(|v| {
        v.iter()
            .map(|(p, b)| format!("{} buffer {b}", who(p)))
            .collect()
    });
    o.push_str(&line("subscribers:", subs));
    o.push_str(&format!(
        "  nodes:       {}\n",
        if l.nodes.is_empty() {
            "none".to_string()
        } else {
            l.nodes.iter().map(who).collect::<Vec<_>>().join(", ")
        }
    ));
    o
}
