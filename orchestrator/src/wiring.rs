//! A pipeline's dataflow, known before anything starts: every service's [`Declaration`] (what its
//! binary answers to `--describe` with the pipeline's arguments and environment), the wiring
//! check the orchestrator runs before it starts a pipeline, and its drawings (`orchestrator
//! graph`: text and Mermaid; ARCHITECTURE.md's topic table).
//!
//! Why `--describe` and not a registry linked into the orchestrator: the orchestrator then learns
//! what the very binary it will start opens with these arguments (a service's inputs can depend
//! on them, e.g. `sysid --wrench-source`), for any binary a pipeline names, including a new
//! service's own crate that the orchestrator does not link, so adding one needs no edit here.
//! It costs one short process per service (no iceoryx2, a few milliseconds) per run.

use crate::config::PipelineConfig;
use crate::error::{Error, Result};
use crate::launch;
use nodekit::{Declaration, Port, Ports};
use shared_types::topics::{self, SAFETY_COMMAND};
use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

/// The name the orchestrator's own ports go by in the dataflow.
pub const ORCHESTRATOR: &str = "orchestrator";
/// The in-process recorder, reading the pipeline's `record` topics.
pub const RECORDER: &str = "recorder";

/// The dataflow of a pipeline: its services' declarations and the orchestrator's own ports.
#[derive(Debug, Clone)]
pub struct Dataflow {
    pub pipeline: String,
    pub base_rate_hz: f64,
    /// In start order, then the orchestrator (the supervisor's safety stop) and, if the pipeline
    /// records, the recorder.
    pub nodes: Vec<Declaration>,
    /// Topics the pipeline gets from outside (`[pipeline] external`: teleop in another terminal,
    /// a viewer).
    pub external: Vec<String>,
}

/// The declaration of one service: its binary's `--describe` with the pipeline's arguments and
/// environment.
pub fn describe_service(
    cfg: &PipelineConfig,
    svc: &crate::config::ServiceConfig,
) -> Result<Declaration> {
    let bin = launch::resolve_bin(&svc.bin).map_err(Error::service(&svc.name, "its executable"))?;
    let env = launch::service_env(
        cfg,
        svc,
        cfg.domain.as_deref().unwrap_or("describe"),
        0,
        &[],
    );
    let mut child = Command::new(&bin)
        .args(&svc.args)
        .arg("--describe")
        .envs(env.iter().map(|(k, v)| (k.as_str(), v.as_str())))
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .map_err(Error::service(
            &svc.name,
            format!("starting {} --describe", bin.display()),
        ))?;
    // A binary that does not know --describe might just run: it gets a few seconds.
    let t0 = Instant::now();
    let waiting = || format!("waiting for {} --describe", bin.display());
    while child
        .try_wait()
        .map_err(Error::service(&svc.name, waiting()))?
        .is_none()
    {
        if t0.elapsed() > Duration::from_secs(10) {
            let _ = child.kill();
            let _ = child.wait();
            return Err(Error::service_msg(
                &svc.name,
                format!(
                    "`{} --describe` did not answer within 10 s (every service runs on nodekit::Node, whose binaries answer it)",
                    bin.display()
                ),
            ));
        }
        std::thread::sleep(Duration::from_millis(2));
    }
    let out = child
        .wait_with_output()
        .map_err(Error::service(&svc.name, waiting()))?;
    let stderr = String::from_utf8_lossy(&out.stderr);
    if !out.status.success() {
        return Err(Error::RefusedConfig {
            service: svc.name.clone(),
            reason: stderr.trim().to_string(),
        });
    }
    let text = String::from_utf8_lossy(&out.stdout);
    serde_json::from_str(text.trim()).map_err(Error::service(
        &svc.name,
        format!(
            "`{} --describe` printed no declaration: '{}'",
            bin.display(),
            text.trim()
        ),
    ))
}

/// The dataflow of `cfg`: every service described, plus the orchestrator's own ports.
pub fn dataflow(cfg: &PipelineConfig) -> Result<Dataflow> {
    let mut nodes = Vec::new();
    for svc in &cfg.services {
        nodes.push(describe_service(cfg, svc)?);
    }
    Ok(with_orchestrator(cfg, nodes))
}

/// Adds the orchestrator's ports to the services' declarations.
pub fn with_orchestrator(cfg: &PipelineConfig, mut nodes: Vec<Declaration>) -> Dataflow {
    // The supervisor latches the safety stop on a safe stop; it watches the odometry to see the
    // chair at rest.
    nodes.push(Declaration {
        service: ORCHESTRATOR.into(),
        node: ORCHESTRATOR.into(),
        ports: Ports::new(1000.0).output_at(&SAFETY_COMMAND, 0.0),
    });
    if !cfg.record.is_empty() {
        let inputs = cfg
            .record
            .iter()
            .map(|t| {
                let spec = topics::find(t);
                Port {
                    topic: t.clone(),
                    type_name: spec.map(|s| s.type_name).unwrap_or("?").to_string(),
                    rate_hz: spec.map(|s| s.rate_hz).unwrap_or(0.0),
                    optional: false,
                }
            })
            .collect();
        nodes.push(Declaration {
            service: RECORDER.into(),
            node: RECORDER.into(),
            ports: Ports {
                rate_hz: cfg.base_rate_hz,
                inputs,
                outputs: Vec::new(),
            },
        });
    }
    Dataflow {
        pipeline: cfg.name.clone(),
        base_rate_hz: cfg.base_rate_hz,
        nodes,
        external: cfg.external.clone(),
    }
}

/// Who publishes `topic` in the dataflow: (service, port). Health topics are every service's.
fn producers<'a>(d: &'a Dataflow, topic: &str) -> Vec<(&'a Declaration, Option<&'a Port>)> {
    if let Some(svc) = topic.strip_prefix(topics::HEALTH_PREFIX) {
        return d
            .nodes
            .iter()
            .filter(|n| n.service == svc)
            .map(|n| (n, None))
            .collect();
    }
    d.nodes
        .iter()
        .flat_map(|n| {
            n.ports
                .outputs
                .iter()
                .filter(|p| p.topic == topic)
                .map(move |p| (n, Some(p)))
        })
        .collect()
}

fn divides(base_hz: f64, rate_hz: f64) -> bool {
    let r = base_hz / rate_hz;
    (r - r.round()).abs() <= 1e-6 && r.round() >= 1.0
}

/// The wiring check: every input has a producer in the pipeline (or is optional, or comes from
/// outside), of the same type as the catalogue's; a topic has one producer; every rate divides
/// the base rate. Every problem is listed, each naming the services and the topic.
pub fn check(d: &Dataflow) -> std::result::Result<(), Vec<String>> {
    let mut problems = Vec::new();
    for n in &d.nodes {
        if !divides(d.base_rate_hz, n.ports.rate_hz) && n.service != ORCHESTRATOR {
            problems.push(format!(
                "service '{}' runs at {} Hz, which does not divide the base rate {} Hz",
                n.service, n.ports.rate_hz, d.base_rate_hz
            ));
        }
        for p in n.ports.inputs.iter().chain(&n.ports.outputs) {
            if let Some(c) = topics::find(&p.topic) {
                if c.type_name != p.type_name {
                    problems.push(format!(
                        "service '{}' opens '{}' as {}, but the catalogue's type is {}",
                        n.service, p.topic, p.type_name, c.type_name
                    ));
                }
            } else {
                problems.push(format!(
                    "service '{}' declares '{}', which is not in the topic catalogue",
                    n.service, p.topic
                ));
            }
        }
        for p in &n.ports.outputs {
            if p.rate_hz > 0.0 && !divides(d.base_rate_hz, p.rate_hz) {
                problems.push(format!(
                    "service '{}' publishes '{}' at {} Hz, which does not divide the base rate {} Hz",
                    n.service, p.topic, p.rate_hz, d.base_rate_hz
                ));
            }
            let others: Vec<&str> = producers(d, &p.topic)
                .iter()
                .map(|(o, _)| o.service.as_str())
                .filter(|o| *o != n.service)
                .collect();
            // Reported once, by the first producer in start order.
            if !others.is_empty()
                && d.nodes.iter().position(|x| x.service == n.service)
                    < others
                        .iter()
                        .filter_map(|o| d.nodes.iter().position(|x| x.service == *o))
                        .min()
            {
                problems.push(format!(
                    "'{}' has more than one producer: '{}' and {}",
                    p.topic,
                    n.service,
                    others
                        .iter()
                        .map(|o| format!("'{o}'"))
                        .collect::<Vec<_>>()
                        .join(", ")
                ));
            }
        }
        for p in &n.ports.inputs {
            check_input(d, n, p, &mut problems);
        }
    }
    if problems.is_empty() {
        Ok(())
    } else {
        Err(problems)
    }
}

fn check_input(d: &Dataflow, n: &Declaration, p: &Port, problems: &mut Vec<String>) {
    let found = producers(d, &p.topic);
    if found.is_empty() {
        if !p.optional && !d.external.contains(&p.topic) {
            problems.push(format!(
                "service '{}' reads '{}' ({}) but no service of the pipeline publishes it; add one, or list the topic in [pipeline] external if it comes from outside the pipeline",
                n.service,
                p.topic,
                short_type(&p.type_name)
            ));
        }
        return;
    }
    for (prod, port) in found {
        if let Some(q) = port
            && q.type_name != p.type_name
        {
            problems.push(format!(
                "service '{}' reads '{}' as {} but '{}' publishes it as {}",
                n.service, p.topic, p.type_name, prod.service, q.type_name
            ));
        }
    }
}

/// `ballbot/BallbotState/v2` -> `BallbotState`.
pub fn short_type(type_name: &str) -> &str {
    type_name.split('/').nth(1).unwrap_or(type_name)
}

fn rate(hz: f64) -> String {
    if hz > 0.0 {
        format!("{hz} Hz")
    } else {
        "event".into()
    }
}

/// Who reads `topic`: (service, optional).
fn consumers<'a>(d: &'a Dataflow, topic: &str) -> Vec<(&'a str, bool)> {
    d.nodes
        .iter()
        .flat_map(|n| {
            n.ports
                .inputs
                .iter()
                .filter(|p| p.topic == topic)
                .map(move |p| (n.service.as_str(), p.optional))
        })
        .collect()
}

/// The dataflow as text: each service with what it publishes (to whom) and reads (from whom).
pub fn text(d: &Dataflow) -> String {
    let mut s = format!(
        "pipeline '{}', base rate {} Hz\n",
        d.pipeline, d.base_rate_hz
    );
    for n in &d.nodes {
        let _ = writeln!(s, "\n{} ({}, {} Hz)", n.service, n.node, n.ports.rate_hz);
        for p in &n.ports.outputs {
            let to: Vec<&str> = consumers(d, &p.topic).into_iter().map(|c| c.0).collect();
            let _ = writeln!(
                s,
                "  publishes {:<22} {:<16} {:>8} -> {}",
                p.topic,
                short_type(&p.type_name),
                rate(p.rate_hz),
                if to.is_empty() {
                    "(nobody)".into()
                } else {
                    to.join(", ")
                }
            );
        }
        for p in &n.ports.inputs {
            let from: Vec<&str> = producers(d, &p.topic)
                .into_iter()
                .map(|(o, _)| o.service.as_str())
                .collect();
            let from = if !from.is_empty() {
                from.join(", ")
            } else if d.external.contains(&p.topic) {
                "(outside the pipeline)".into()
            } else {
                "(nobody: optional)".into()
            };
            let _ = writeln!(
                s,
                "  reads     {:<22} {:<16} {:>8} <- {from}",
                p.topic,
                short_type(&p.type_name),
                if p.optional { "optional" } else { "" }
            );
        }
    }
    s
}

fn mermaid_id(name: &str) -> String {
    name.chars()
        .map(|c| if c.is_ascii_alphanumeric() { c } else { '_' })
        .collect()
}

/// The dataflow as a Mermaid flowchart: one edge per (producer, topic, consumer); dashed to the
/// recorder and from outside the pipeline.
pub fn mermaid(d: &Dataflow) -> String {
    let mut s = String::from("flowchart LR\n");
    for n in &d.nodes {
        let _ = writeln!(
            s,
            "  {}[\"{}<br/>{} Hz\"]",
            mermaid_id(&n.service),
            n.service,
            n.ports.rate_hz
        );
    }
    for t in &d.external {
        let _ = writeln!(s, "  ext_{}([\"outside: {t}\"])", mermaid_id(t));
    }
    for n in &d.nodes {
        for p in &n.ports.inputs {
            let label = format!("{} {}", p.topic, rate(p.rate_hz));
            let from = producers(d, &p.topic);
            let arrow = if n.service == RECORDER { "-.->" } else { "-->" };
            for (prod, port) in &from {
                let label = match port {
                    Some(q) => format!("{} {}", p.topic, rate(q.rate_hz)),
                    None => label.clone(),
                };
                let _ = writeln!(
                    s,
                    "  {} {arrow}|\"{label}\"| {}",
                    mermaid_id(&prod.service),
                    mermaid_id(&n.service)
                );
            }
            if from.is_empty() && d.external.contains(&p.topic) {
                let _ = writeln!(
                    s,
                    "  ext_{} -.->|\"{}\"| {}",
                    mermaid_id(&p.topic),
                    p.topic,
                    mermaid_id(&n.service)
                );
            }
        }
    }
    s
}

/// One row per topic of the catalogue that some node of `flows` publishes or reads: type, rates,
/// producers -> consumers (by node, over every pipeline), plus the infrastructure rows. This is
/// ARCHITECTURE.md's topic table.
pub fn topic_table(flows: &[Dataflow]) -> String {
    let mut s =
        String::from("| topic | type | rate | producer -> consumers |\n|---|---|---|---|\n");
    for spec in topics::CATALOGUE {
        // node -> its rates for this topic; node -> optional?
        let mut prod: BTreeMap<&str, Vec<f64>> = BTreeMap::new();
        let mut cons: BTreeMap<&str, bool> = BTreeMap::new();
        for d in flows {
            for n in &d.nodes {
                for p in n.ports.outputs.iter().filter(|p| p.topic == spec.name) {
                    let r = prod.entry(n.node.as_str()).or_default();
                    if !r.contains(&p.rate_hz) {
                        r.push(p.rate_hz);
                    }
                }
                for p in n.ports.inputs.iter().filter(|p| p.topic == spec.name) {
                    let o = cons.entry(n.node.as_str()).or_insert(true);
                    *o &= p.optional;
                }
            }
        }
        if prod.is_empty() && cons.is_empty() {
            continue;
        }
        // One rate when every producer agrees, else each producer's.
        let mut distinct: Vec<f64> = prod.values().flatten().copied().collect();
        distinct.sort_by(f64::total_cmp);
        distinct.dedup();
        let rates: Vec<String> = if distinct.len() <= 1 {
            distinct.iter().map(|hz| rate(*hz)).collect()
        } else {
            prod.iter()
                .flat_map(|(node, r)| r.iter().map(move |hz| format!("{} ({node})", rate(*hz))))
                .collect()
        };
        let producers: Vec<&str> = prod.keys().copied().collect();
        let consumers: Vec<String> = cons
            .iter()
            .map(|(n, opt)| {
                if *opt {
                    format!("{n} (optional)")
                } else {
                    n.to_string()
                }
            })
            .collect();
        let _ = writeln!(
            s,
            "| `{}` | {} | {} | {} -> {} |",
            spec.name,
            short_type(spec.type_name),
            if rates.is_empty() {
                "-".into()
            } else {
                rates.join(", ")
            },
            if producers.is_empty() {
                "outside".into()
            } else {
                producers.join(", ")
            },
            if consumers.is_empty() {
                "tools".into()
            } else {
                consumers.join(", ")
            }
        );
    }
    s.push_str("| `health/<service>` | Health | 10 Hz | every service -> orchestrator, tap |\n");
    s.push_str("| `lockstep/clock`, `lockstep/ack`, `lockstep/wake/<svc>` | LockstepClock, LockstepAck, event | per tick | clock master <-> participants |\n");
    s
}

/// Where ARCHITECTURE.md's generated topic table sits.
pub const TABLE_BEGIN: &str =
    "<!-- topic-table: generated by `orchestrator graph --topic-table`; do not edit -->";
pub const TABLE_END: &str = "<!-- topic-table end -->";

/// `doc` with the text between the table markers replaced by `table`; None without markers.
pub fn replace_table(doc: &str, table: &str) -> Option<String> {
    let b = doc.find(TABLE_BEGIN)? + TABLE_BEGIN.len();
    let e = doc[b..].find(TABLE_END)? + b;
    Some(format!("{}\n{}{}", &doc[..b], table, &doc[e..]))
}

#[cfg(test)]
mod tests {
    use super::*;
    use shared_types::topics::{
        ARM_STATE, BALL_TORQUE, CHAIR_ODOMETRY, CHAIR_PARAMS, LEAN_COMMAND, ROBOT_STATE,
    };
    use std::path::Path;

    fn decl(service: &str, ports: Ports) -> Declaration {
        Declaration {
            service: service.into(),
            node: service.into(),
            ports,
        }
    }

    fn flow(nodes: Vec<Declaration>) -> Dataflow {
        let cfg = PipelineConfig::parse(
            Path::new("p.toml"),
            "[pipeline]\nname = \"t\"\nclock_master = \"sim\"\n[services.sim]\nbin = \"sim\"\nrate_hz = 1000\n",
        )
        .unwrap();
        with_orchestrator(&cfg, nodes)
    }

    fn sim() -> Declaration {
        decl(
            "sim",
            Ports::new(1000.0)
                .input(&BALL_TORQUE)
                .output_at(&ROBOT_STATE, 500.0)
                .output_at(&ARM_STATE, 500.0),
        )
    }

    fn balancer() -> Declaration {
        decl(
            "balancer",
            Ports::new(500.0)
                .input(&ROBOT_STATE)
                .optional_input(&LEAN_COMMAND)
                .output(&BALL_TORQUE),
        )
    }

    #[test]
    fn a_complete_pipeline_passes_and_optional_inputs_need_no_producer() {
        let d = flow(vec![sim(), balancer()]);
        check(&d).unwrap();
        let t = text(&d);
        assert!(
            t.contains("robot/state") && t.contains("-> balancer"),
            "{t}"
        );
        assert!(t.contains("(nobody: optional)"), "{t}");
        let m = mermaid(&d);
        assert!(
            m.contains("sim -->|\"robot/state 500 Hz\"| balancer"),
            "{m}"
        );
    }

    #[test]
    fn a_missing_producer_names_the_service_and_the_topic() {
        let d = flow(vec![sim()]);
        let e = check(&d).unwrap_err();
        assert_eq!(e.len(), 1, "{e:?}");
        assert!(
            e[0].contains("service 'sim' reads 'robot/ball_torque' (BallTorque)")
                && e[0].contains("no service of the pipeline publishes it"),
            "{e:?}"
        );
        // The same topic from outside the pipeline is fine.
        let mut d = d;
        d.external.push("robot/ball_torque".into());
        check(&d).unwrap();
    }

    #[test]
    fn types_rates_and_double_producers_are_refused() {
        let mut b = balancer();
        b.ports.inputs[0].type_name = "ballbot/BallbotState/v1".into();
        let mut s = sim();
        s.ports.outputs[0].rate_hz = 300.0;
        let scripted = decl("scripted", Ports::new(100.0).output(&BALL_TORQUE));
        let e = check(&flow(vec![s, b, scripted])).unwrap_err().join("\n");
        assert!(
            e.contains("service 'balancer' opens 'robot/state' as ballbot/BallbotState/v1, but the catalogue's type is ballbot/BallbotState/v2"),
            "{e}"
        );
        assert!(
            e.contains("service 'balancer' reads 'robot/state' as ballbot/BallbotState/v1 but 'sim' publishes it as ballbot/BallbotState/v2"),
            "{e}"
        );
        assert!(
            e.contains("service 'sim' publishes 'robot/state' at 300 Hz, which does not divide the base rate 1000 Hz"),
            "{e}"
        );
        assert!(
            e.contains("'robot/ball_torque' has more than one producer: 'balancer' and 'scripted'"),
            "{e}"
        );
    }

    #[test]
    fn the_table_lists_producers_and_consumers_by_node() {
        let t = topic_table(&[flow(vec![sim(), balancer()])]);
        assert!(
            t.contains("| `robot/state` | BallbotState | 500 Hz | sim -> balancer |"),
            "{t}"
        );
        assert!(
            t.contains("| `robot/lean_cmd` | LeanCommand | - | outside -> balancer (optional) |"),
            "{t}"
        );
        let doc = format!("# A\n{TABLE_BEGIN}\nold\n{TABLE_END}\nafter\n");
        let new = replace_table(&doc, "new\n").unwrap();
        assert_eq!(
            new,
            format!("# A\n{TABLE_BEGIN}\nnew\n{TABLE_END}\nafter\n")
        );
        assert!(replace_table("no markers", "x").is_none());
    }

    #[test]
    fn a_new_estimator_wires_by_its_declaration_alone() {
        // ARCHITECTURE.md's "Adding a service" example: an estimator of chair/params in place of
        // sysid; nothing else declares anything for it.
        let mut s = sim();
        s.ports = s.ports.output_at(&CHAIR_ODOMETRY, 100.0);
        let estimator = decl(
            "mass-estimator",
            Ports::new(100.0)
                .input(&CHAIR_ODOMETRY)
                .input(&ARM_STATE)
                .output(&CHAIR_PARAMS),
        );
        let pusher = decl(
            "pusher",
            Ports::new(100.0)
                .input(&CHAIR_ODOMETRY)
                .optional_input(&CHAIR_PARAMS)
                .output(&LEAN_COMMAND),
        );
        let d = flow(vec![s, balancer(), estimator, pusher]);
        check(&d).unwrap();
        let t = text(&d);
        assert!(
            t.contains("publishes chair/params") && t.contains("-> pusher"),
            "{t}"
        );
        // Without the odometry it needs, the check names it.
        let e = check(&flow(vec![sim(), balancer(), d.nodes[2].clone()])).unwrap_err();
        assert!(
            e.iter()
                .any(|p| p.contains("service 'mass-estimator' reads 'chair/odom'")),
            "{e:?}"
        );
    }
}
