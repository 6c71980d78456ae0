//! `tap serve`: a Foxglove WebSocket bridge (`foxglove.websocket.v1`, see [`crate::ws`]) for a
//! running pipeline. Foxglove and Lichtblick connect to it and show every topic live, the 3D
//! scene of [`crate::scene`], and publish goals and velocity commands back.
//!
//! Threads: the calling thread owns the iceoryx2 subscribers (ports are not `Send`) and copies what
//! arrived every `POLL` into each subscribed client's outbox; one thread accepts connections and
//! one per client writes its outbox and reads its requests. The shared-memory side never waits for
//! a client: its subscribers use safe overflow (a late bridge loses the oldest samples, counted from
//! the sequence gaps), and an outbox holds at most `backlog` bytes of data, dropping (and counting)
//! the oldest when a client does not keep up. A stuck client can thus slow nothing but itself.
//!
//! Commands from a client (`nav/goal`, `cmd/velocity`, see [`crate::validate`]) are checked on the
//! client's thread and published by the calling thread; a refused one gets a `status` error.

use crate::decode::{self, Codec, decode_as, registered};
use crate::resolve::{self, Sub, subscribe};
use crate::scene::{self, SceneGeometry, SceneInputs};
use crate::validate::{self, CLIENT_TOPICS};
use crate::ws::{self, ClientMessage};
use clap::Parser;
use planner::Grid;
use runtime::clock::{monotonic_ns, wall_ns};
use runtime::discovery::{Probe, TypeInfo};
use runtime::raw::RawPublisher;
use runtime::signals::ShutdownFlag;
use serde_json::Value;
use std::collections::{BTreeMap, HashMap, VecDeque};
use std::io::ErrorKind;
use std::net::{SocketAddr, TcpListener, TcpStream};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::mpsc;
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::{Duration, Instant};
use tungstenite::protocol::WebSocketConfig;
use tungstenite::{Message, WebSocket};

type R<T = ()> = Result<T, String>;

/// How often the shared-memory side collects what arrived (batches the work: one wake-up per
/// period instead of one per sample; 50 Hz is smooth in a viewer, and 10 samples of a 500 Hz
/// topic fit any subscriber queue).
const POLL: Duration = Duration::from_millis(20);
/// A client thread's longest wait for a request before it looks at its outbox again.
const CLIENT_WAIT: Duration = Duration::from_millis(10);
const REPORT_EVERY: Duration = Duration::from_secs(5);
/// Looking for new topics lists the domain's services and parses their configs (about 1 % of a
/// core at 0.5 Hz on the main job): every 10 s, as services start at launch.
const DISCOVERY_EVERY: Duration = Duration::from_secs(10);
/// Kernel send buffer per client: without a bound, autotuning lets the kernel queue megabytes
/// (seconds of stale data) for a slow viewer before the outbox can drop anything.
const SOCKET_SEND_BUFFER: libc::c_int = 256 * 1024;
/// Topics the scene is drawn from.
const SCENE_SOURCES: &[&str] = &[
    "chair/odom",
    "robot/state",
    "robot/arm_state",
    "chair/handle_wrench",
    "nav/path",
    "nav/status",
    "chair/params",
];

/// Options of `tap serve` (see `Cmd::Serve`).
#[derive(Debug, Clone)]
pub struct ServeOptions {
    pub port: u16,
    pub bind: String,
    /// Empty: every topic of the domain, including ones that appear later.
    pub topics: Vec<String>,
    pub map: Option<PathBuf>,
    pub odom_origin: Option<[f64; 3]>,
    pub scene_hz: f64,
    pub backlog_kib: usize,
    pub duration: Option<f64>,
    pub wait: bool,
}

/// One client's side of the bridge, shared between the shared-memory thread and its own thread.
struct Client {
    addr: SocketAddr,
    st: Mutex<ClientState>,
}

#[derive(Default)]
struct ClientState {
    /// subscription id -> channel id
    subs: BTreeMap<u32, u32>,
    control: VecDeque<String>,
    data: VecDeque<Vec<u8>>,
    data_bytes: usize,
    /// Data messages dropped because the client did not keep up, and when last reported.
    dropped: u64,
    dropped_reported: u64,
    sent: u64,
    /// The scene's static part (the map) is due for this client.
    map_due: bool,
    closed: bool,
}

impl Client {
    fn lock(&self) -> MutexGuard<'_, ClientState> {
        self.st.lock().unwrap_or_else(|p| p.into_inner())
    }

    fn control(&self, text: String) {
        self.lock().control.push_back(text);
    }

    fn status(&self, level: u8, msg: &str) {
        self.control(ws::status(level, msg));
    }
}

impl ClientState {
    /// Queues a data frame, dropping the oldest ones past `backlog` bytes.
    fn push_data(&mut self, frame: Vec<u8>, backlog: usize) {
        self.data_bytes += frame.len();
        self.data.push_back(frame);
        while self.data_bytes > backlog && self.data.len() > 1 {
            let old = self.data.pop_front().expect("not empty");
            self.data_bytes -= old.len();
            self.dropped += 1;
        }
    }
}

/// Channels and clients; the lock orders every advertisement before later data.
#[derive(Default)]
struct Hub {
    channels: Vec<ws::Channel>,
    clients: Vec<Arc<Client>>,
}

fn lock_hub(h: &Mutex<Hub>) -> MutexGuard<'_, Hub> {
    h.lock().unwrap_or_else(|p| p.into_inner())
}

/// A command a client sent, checked, for the shared-memory thread to publish.
struct Publish {
    client: Arc<Client>,
    topic: String,
    bytes: Vec<u8>,
}

/// The map the scene shows and where the odometry frame sits in it.
struct SceneMap {
    grid: Grid,
    odom_origin: [f64; 3],
    label: String,
}

fn pose_arr(p: planner::Pose2) -> [f64; 3] {
    [p.x_m, p.y_m, p.heading_rad]
}

/// The map from `--map` (with its scenario's start as the odometry origin, as the planner does).
fn map_from_file(path: &Path, odom_origin: Option<[f64; 3]>) -> R<SceneMap> {
    let args = planner::node::Args::try_parse_from([
        "planner".as_ref(),
        "--map".as_ref(),
        path.as_os_str(),
    ])
    .map_err(|e| e.to_string())?;
    let s = planner::node::resolve(&args, 0).map_err(|e| e.to_string())?;
    Ok(SceneMap {
        grid: s.grid,
        odom_origin: odom_origin.unwrap_or(pose_arr(s.odom_origin)),
        label: s.map_label,
    })
}

/// The running planner's map and odometry origin, resolved from its own command line, working
/// directory and seed exactly as it resolved them (`/proc/<pid>` of the `nav/status` publisher).
fn map_from_planner(probe: &Probe) -> R<Option<SceneMap>> {
    let Some(t) = probe.topic("nav/status").map_err(|e| e.to_string())? else {
        return Ok(None);
    };
    let Some(pid) = t
        .publishers
        .unwrap_or_default()
        .into_iter()
        .find(|p| p.alive)
        .map(|p| p.pid)
    else {
        return Ok(None);
    };
    let proc = PathBuf::from(format!("/proc/{pid}"));
    let read =
        |f: &str| std::fs::read(proc.join(f)).map_err(|e| format!("planner pid {pid}: {f}: {e}"));
    let argv: Vec<String> = read("cmdline")?
        .split(|b| *b == 0)
        .filter(|a| !a.is_empty())
        .map(|a| String::from_utf8_lossy(a).into_owned())
        .collect();
    let cwd =
        std::fs::read_link(proc.join("cwd")).map_err(|e| format!("planner pid {pid}: cwd: {e}"))?;
    let seed = read("environ")?
        .split(|b| *b == 0)
        .filter_map(|kv| std::str::from_utf8(kv).ok())
        .find_map(|kv| kv.strip_prefix("BALLBOT_SEED="))
        .and_then(|s| s.parse::<u64>().ok())
        .unwrap_or(0);
    let mut args = planner::node::Args::try_parse_from(&argv)
        .map_err(|e| format!("planner pid {pid}: its arguments: {e}"))?;
    let abs = |p: &mut Option<PathBuf>| {
        if let Some(x) = p
            && x.is_relative()
        {
            *x = cwd.join(&*x);
        }
    };
    abs(&mut args.map);
    abs(&mut args.scenario);
    if args.map.is_none() && args.random_map.is_none() {
        args.map = Some(cwd.join(planner::node::DEFAULT_MAP));
    }
    let s = planner::node::resolve(&args, seed).map_err(|e| e.to_string())?;
    Ok(Some(SceneMap {
        grid: s.grid,
        odom_origin: pose_arr(s.odom_origin),
        label: s.map_label,
    }))
}

fn running_topics(probe: &Probe) -> R<Vec<String>> {
    Ok(probe
        .topics()
        .map_err(|e| e.to_string())?
        .into_iter()
        .map(|t| t.name)
        .collect())
}

/// Subscriptions of the shared-memory thread: topics, with their channel if advertised.
struct Source {
    sub: Sub,
    channel: Option<u32>,
    /// Index in SCENE_SOURCES.
    scene: Option<usize>,
}

pub fn run(probe: &Probe, shutdown: &ShutdownFlag, o: &ServeOptions) -> R {
    if !(o.scene_hz.is_finite() && o.scene_hz > 0.0 && o.scene_hz <= 100.0) {
        return Err(format!("--scene-hz {} must be in (0, 100]", o.scene_hz));
    }
    if o.backlog_kib == 0 {
        return Err("--backlog-kib must be > 0".into());
    }
    let until = match o.duration {
        None => None,
        Some(d) if d.is_finite() && d >= 0.0 => Some(Instant::now() + Duration::from_secs_f64(d)),
        Some(d) => {
            return Err(format!(
                "--duration {d} must be a non-negative number of seconds"
            ));
        }
    };
    let all = o.topics.is_empty();
    if all && !o.wait && !probe.pipeline_running().map_err(|e| e.to_string())? {
        return Err(resolve::no_pipeline(probe));
    }
    let mut scene_map = match &o.map {
        Some(p) => Some(map_from_file(p, o.odom_origin)?),
        None => None,
    };
    let listener = TcpListener::bind((o.bind.as_str(), o.port))
        .map_err(|e| format!("listening on {}:{}: {e}", o.bind, o.port))?;
    let addr = listener.local_addr().map_err(|e| e.to_string())?;
    listener
        .set_nonblocking(true)
        .map_err(|e| format!("listener: {e}"))?;

    let hub = Arc::new(Mutex::new(Hub::default()));
    let backlog = o.backlog_kib * 1024;
    let mut bridge = Bridge {
        probe,
        hub: hub.clone(),
        sources: Vec::new(),
        backlog,
        next_channel: 0,
        scene_channel: 0,
        tf_channel: 0,
        publishers: HashMap::new(),
        scene_latest: vec![None; SCENE_SOURCES.len()],
    };
    let names: Vec<String> = if all {
        probe
            .topics()
            .map_err(|e| e.to_string())?
            .into_iter()
            .map(|t| t.name)
            .collect()
    } else {
        let mut seen = std::collections::HashSet::new();
        o.topics
            .iter()
            .filter(|t| seen.insert(*t))
            .cloned()
            .collect()
    };
    bridge.add(subscribe(probe, &names, None, o.wait)?, true);
    bridge.scene_channel = bridge.add_channel(
        scene::SCENE_TOPIC,
        scene::SCENE_SCHEMA,
        &scene::scene_schema(),
    );
    bridge.tf_channel = bridge.add_channel(scene::TF_TOPIC, scene::TF_SCHEMA, &scene::tf_schema());
    bridge.add_scene_sources(&running_topics(probe)?)?;

    let (pub_tx, pub_rx) = mpsc::channel::<Publish>();
    let accept = {
        let hub = hub.clone();
        let shutdown = shutdown.clone();
        std::thread::Builder::new()
            .name("tap-serve-accept".into())
            .spawn(move || accept_loop(listener, hub, pub_tx, shutdown))
            .map_err(|e| e.to_string())?
    };
    eprintln!(
        "tap: serving {} topic(s) and the 3D scene ({}, {}) on ws://{addr} ({}); in Foxglove or Lichtblick: Open connection -> Foxglove WebSocket -> ws://{addr}",
        bridge
            .sources
            .iter()
            .filter(|s| s.channel.is_some())
            .count(),
        scene::SCENE_TOPIC,
        scene::TF_TOPIC,
        ws::SUBPROTOCOL
    );
    if let Some(m) = &scene_map {
        eprintln!(
            "tap: scene map {} ({} x {} cells)",
            m.label,
            m.grid.width(),
            m.grid.height()
        );
    }

    let geo = SceneGeometry::default();
    let scene_period = Duration::from_secs_f64(1.0 / o.scene_hz);
    let mut next_scene = Instant::now();
    let mut next_discovery = Instant::now() + DISCOVERY_EVERY;
    let mut next_report = Instant::now() + REPORT_EVERY;
    let mut planner_map_failed = false;
    let mut next_map_try = Instant::now();
    let mut map_try_every = Duration::from_secs(1);
    let mut next_tick = Instant::now();
    let result = loop {
        if shutdown.requested() || until.is_some_and(|u| Instant::now() >= u) {
            break Ok(());
        }
        while let Ok(p) = pub_rx.try_recv() {
            bridge.publish(p);
        }
        let routes = bridge.routes();
        if let Err(e) = bridge.pump(&routes) {
            break Err(e);
        }
        let now = Instant::now();
        if now >= next_scene {
            next_scene = (next_scene + scene_period).max(now);
            bridge.scene(&routes, scene_map.as_ref(), &geo);
        }
        if now >= next_discovery {
            next_discovery = now + DISCOVERY_EVERY;
            let scene_complete = SCENE_SOURCES
                .iter()
                .all(|t| bridge.sources.iter().any(|s| s.sub.topic() == *t));
            match if all || !scene_complete {
                running_topics(probe)
            } else {
                Ok(Vec::new())
            } {
                Ok(running) => {
                    if all && let Err(e) = bridge.discover(&running) {
                        eprintln!("tap: discovering new topics: {e}");
                    }
                    if let Err(e) = bridge.add_scene_sources(&running) {
                        eprintln!("tap: scene topics: {e}");
                    }
                }
                Err(e) => eprintln!("tap: listing topics: {e}"),
            }
        }
        // The scene's map, as soon as a planner runs: looked up after 1 s, 2 s, 4 s, then every
        // 10 s (a lookup lists the domain's services, and a pipeline may have no planner).
        if scene_map.is_none() && o.map.is_none() && !planner_map_failed && now >= next_map_try {
            next_map_try = now + map_try_every;
            map_try_every = (map_try_every * 2).min(DISCOVERY_EVERY);
            match map_from_planner(probe) {
                Ok(Some(m)) => {
                    eprintln!(
                        "tap: scene map {} ({} x {} cells), from the running planner",
                        m.label,
                        m.grid.width(),
                        m.grid.height()
                    );
                    scene_map = Some(m);
                    for c in &lock_hub(&hub).clients {
                        c.lock().map_due = true;
                    }
                }
                Ok(None) => {}
                Err(e) => {
                    eprintln!("tap: no scene map: {e} (pass --map FILE.yaml)");
                    // Asked once: a map the planner cannot give will not appear later.
                    planner_map_failed = true;
                }
            }
        }
        if now >= next_report {
            next_report = now + REPORT_EVERY;
            bridge.report();
        }
        next_tick += POLL;
        let now = Instant::now();
        if next_tick > now {
            std::thread::sleep(next_tick - now);
        } else {
            next_tick = now;
        }
    };
    // Closes the clients: their threads end, the accept loop sees the flag.
    shutdown.request();
    for c in &lock_hub(&hub).clients {
        c.lock().closed = true;
    }
    let _ = accept.join();
    bridge.report_final();
    result
}

struct Bridge<'a> {
    probe: &'a Probe,
    hub: Arc<Mutex<Hub>>,
    sources: Vec<Source>,
    backlog: usize,
    next_channel: u32,
    scene_channel: u32,
    tf_channel: u32,
    publishers: HashMap<String, (Box<dyn Codec>, RawPublisher, u64)>,
    /// The latest sample of each scene source (bytes; decoded at the scene's rate only).
    scene_latest: Vec<Option<Vec<u8>>>,
}

/// Per channel id: (client, subscription id) of every subscriber.
type Routes = Vec<Vec<(Arc<Client>, u32)>>;

impl Bridge<'_> {
    fn add_channel(&mut self, topic: &str, schema_name: &str, schema: &Value) -> u32 {
        let id = self.next_channel;
        self.next_channel += 1;
        let c = ws::Channel {
            id,
            topic: topic.to_string(),
            schema_name: schema_name.to_string(),
            schema: schema.to_string(),
        };
        let mut hub = lock_hub(&self.hub);
        let adv = ws::advertise([&c]);
        for cl in &hub.clients {
            cl.control(adv.clone());
        }
        hub.channels.push(c);
        id
    }

    /// Adds subscriptions; advertised ones get a channel.
    fn add(&mut self, subs: Vec<Sub>, advertise: bool) {
        for sub in subs {
            let topic = sub.topic().to_string();
            if self.sources.iter().any(|s| s.sub.topic() == topic) {
                continue;
            }
            let channel = advertise.then(|| {
                let (name, schema) = (sub.codec.type_name().to_string(), sub.codec.schema());
                self.add_channel(&topic, &name, &schema)
            });
            let scene = SCENE_SOURCES.iter().position(|s| *s == topic);
            self.sources.push(Source {
                sub,
                channel,
                scene,
            });
        }
    }

    /// Scene sources that run but are not read yet (not advertised unless they were asked for).
    fn add_scene_sources(&mut self, running: &[String]) -> R {
        let missing: Vec<String> = SCENE_SOURCES
            .iter()
            .filter(|s| running.iter().any(|r| r == *s))
            .filter(|s| !self.sources.iter().any(|x| x.sub.topic() == **s))
            .map(|s| s.to_string())
            .collect();
        if !missing.is_empty() {
            self.add(subscribe(self.probe, &missing, None, true)?, false);
        }
        Ok(())
    }

    /// `--all`: topics that appeared since (a service started late).
    fn discover(&mut self, running: &[String]) -> R {
        let new: Vec<String> = running
            .iter()
            .filter(|n| {
                !self
                    .sources
                    .iter()
                    .any(|s| s.sub.topic() == n.as_str() && s.channel.is_some())
            })
            .cloned()
            .collect();
        if new.is_empty() {
            return Ok(());
        }
        let fresh: Vec<String> = new
            .iter()
            .filter(|n| !self.sources.iter().any(|s| s.sub.topic() == n.as_str()))
            .cloned()
            .collect();
        // Scene sources already read: advertise them.
        for n in new.iter().filter(|n| !fresh.contains(n)) {
            if let Some(i) = self.sources.iter().position(|s| s.sub.topic() == n) {
                let (name, schema) = (
                    self.sources[i].sub.codec.type_name().to_string(),
                    self.sources[i].sub.codec.schema(),
                );
                let id = self.add_channel(n, &name, &schema);
                self.sources[i].channel = Some(id);
            }
        }
        if !fresh.is_empty() {
            let subs = subscribe(self.probe, &fresh, None, true)?;
            for s in &subs {
                eprintln!("tap: now also serving '{}'", s.topic());
            }
            self.add(subs, true);
        }
        Ok(())
    }

    fn routes(&self) -> Routes {
        let mut r: Routes = vec![Vec::new(); self.next_channel as usize];
        let mut hub = lock_hub(&self.hub);
        hub.clients.retain(|c| !c.lock().closed);
        for c in &hub.clients {
            for (sub, ch) in &c.lock().subs {
                if let Some(v) = r.get_mut(*ch as usize) {
                    v.push((c.clone(), *sub));
                }
            }
        }
        r
    }

    /// Copies what arrived on shared memory to the subscribed clients.
    fn pump(&mut self, routes: &Routes) -> R {
        for s in &mut self.sources {
            loop {
                let Some(sample) = s.sub.sub.receive().map_err(|e| e.to_string())? else {
                    break;
                };
                let bytes = sample.bytes();
                let h = decode::header(&*s.sub.codec, bytes);
                match h {
                    Some(h) => s.sub.drops.observe(h.generation, h.seq),
                    None => s.sub.drops.received += 1,
                }
                if let Some(i) = s.scene {
                    let slot = self.scene_latest[i].get_or_insert_with(Vec::new);
                    slot.clear();
                    slot.extend_from_slice(bytes);
                }
                let Some(ch) = s.channel else { continue };
                let subscribers = &routes[ch as usize];
                if subscribers.is_empty() {
                    continue;
                }
                let json = s.sub.codec.to_json_bytes(bytes)?;
                let t = h.map(|h| h.wall_ns).unwrap_or_else(wall_ns);
                for (c, sub_id) in subscribers {
                    c.lock()
                        .push_data(ws::message_data(*sub_id, t, &json), self.backlog);
                }
            }
        }
        Ok(())
    }

    fn scene(&mut self, routes: &Routes, map: Option<&SceneMap>, geo: &SceneGeometry) {
        let (scene_subs, tf_subs) = (
            &routes[self.scene_channel as usize],
            &routes[self.tf_channel as usize],
        );
        if scene_subs.is_empty() && tf_subs.is_empty() {
            return;
        }
        let inp = self.scene_inputs();
        let now = wall_ns();
        let send = |subs: &Vec<(Arc<Client>, u32)>, v: &Value, only_map_due: bool| {
            let text = v.to_string();
            for (c, sub) in subs {
                let mut st = c.lock();
                if only_map_due {
                    if !st.map_due {
                        continue;
                    }
                    st.map_due = false;
                }
                st.push_data(ws::message_data(*sub, now, text.as_bytes()), self.backlog);
            }
        };
        if let Some(m) = map
            && scene_subs.iter().any(|(c, _)| c.lock().map_due)
        {
            send(scene_subs, &scene::map_update(&m.grid, geo, now), true);
        }
        if !scene_subs.is_empty() {
            send(scene_subs, &scene::dynamic_update(&inp, geo, now), false);
        }
        if !tf_subs.is_empty() {
            let origin = map.map(|m| m.odom_origin).unwrap_or([0.0; 3]);
            send(tf_subs, &scene::transforms(&inp, geo, origin, now), false);
        }
    }

    fn scene_inputs(&self) -> SceneInputs {
        fn get<T: shared_types::Message>(b: &Option<Vec<u8>>) -> Option<T> {
            b.as_deref().and_then(|b| decode_as::<T>(b).ok())
        }
        let l = &self.scene_latest;
        SceneInputs {
            odom: get(&l[0]),
            state: get(&l[1]),
            arms: get(&l[2]),
            wrench: get(&l[3]),
            path: get(&l[4]),
            status: get(&l[5]),
            params: get(&l[6]),
        }
    }

    fn publish(&mut self, p: Publish) {
        let r = (|| -> R<bool> {
            if !self.publishers.contains_key(&p.topic) {
                let spec = shared_types::topics::find(&p.topic).ok_or("not a catalogue topic")?;
                let codec = registered(spec.type_name).ok_or("type not registered")?;
                let ty = TypeInfo {
                    name: spec.type_name.into(),
                    size: codec.size(),
                    alignment: codec.alignment(),
                };
                let publisher =
                    RawPublisher::open(self.probe, &p.topic, &ty).map_err(|e| e.to_string())?;
                self.publishers
                    .insert(p.topic.clone(), (codec, publisher, 0));
            }
            let (codec, publisher, seq) = self.publishers.get_mut(&p.topic).expect("inserted");
            let mut bytes = p.bytes;
            *seq += 1;
            // Stamped like `tap pub`: a real-time service's clocks, our own sequence.
            let mut h = decode::header(&**codec, &bytes).unwrap_or_default();
            h.seq = *seq;
            h.stamp_ns = monotonic_ns();
            h.wall_ns = wall_ns();
            decode::set_header(&**codec, &mut bytes, h);
            publisher.send(&bytes).map_err(|e| e.to_string())?;
            Ok(*seq == 1)
        })();
        match r {
            Ok(true) => p
                .client
                .status(ws::INFO, &format!("tap serve: publishing on '{}'", p.topic)),
            Ok(false) => {}
            Err(e) => p.client.status(
                ws::ERROR,
                &format!("tap serve: publishing on '{}' failed: {e}", p.topic),
            ),
        }
    }

    /// Clients that dropped messages since the last report are told, and so is the terminal.
    fn report(&self) {
        let hub = lock_hub(&self.hub);
        for c in &hub.clients {
            let mut st = c.lock();
            let new = st.dropped - st.dropped_reported;
            if new > 0 {
                st.dropped_reported = st.dropped;
                let msg = format!(
                    "tap serve: {} is not keeping up: {new} message(s) dropped in the last {} s ({} in all, {} sent); subscribe to fewer topics",
                    c.addr,
                    REPORT_EVERY.as_secs(),
                    st.dropped,
                    st.sent
                );
                eprintln!("{msg}");
                st.control.push_back(ws::status(ws::WARNING, &msg));
            }
        }
    }

    fn report_final(&self) {
        let lost: Vec<String> = self
            .sources
            .iter()
            .filter(|s| s.sub.drops.dropped > 0)
            .map(|s| format!("{} {}", s.sub.topic(), s.sub.drops.dropped))
            .collect();
        eprintln!(
            "tap: serve stopped; {} message(s) read from shared memory{}",
            self.sources
                .iter()
                .map(|s| s.sub.drops.received)
                .sum::<u64>(),
            if lost.is_empty() {
                String::new()
            } else {
                format!(", missed by the bridge: {}", lost.join(", "))
            }
        );
    }
}

static CLIENT_IDS: AtomicU64 = AtomicU64::new(1);

fn accept_loop(
    listener: TcpListener,
    hub: Arc<Mutex<Hub>>,
    pubs: mpsc::Sender<Publish>,
    shutdown: ShutdownFlag,
) {
    let mut threads = Vec::new();
    while !shutdown.requested() {
        match listener.accept() {
            Ok((stream, addr)) => {
                let (hub, pubs, shutdown) = (hub.clone(), pubs.clone(), shutdown.clone());
                let id = CLIENT_IDS.fetch_add(1, Ordering::Relaxed);
                match std::thread::Builder::new()
                    .name(format!("tap-serve-client-{id}"))
                    .spawn(move || {
                        if let Err(e) = serve_client(stream, addr, &hub, &pubs, &shutdown) {
                            eprintln!("tap: client {addr}: {e}");
                        }
                    }) {
                    Ok(t) => threads.push(t),
                    Err(e) => eprintln!("tap: client {addr}: no thread: {e}"),
                }
            }
            Err(e) if e.kind() == ErrorKind::WouldBlock => {
                std::thread::sleep(Duration::from_millis(20))
            }
            Err(e) => {
                eprintln!("tap: accepting a connection: {e}");
                std::thread::sleep(Duration::from_millis(100));
            }
        }
        threads.retain(|t| !t.is_finished());
    }
    for t in threads {
        let _ = t.join();
    }
}

fn is_would_block(e: &tungstenite::Error) -> bool {
    matches!(e, tungstenite::Error::Io(io) if matches!(io.kind(), ErrorKind::WouldBlock | ErrorKind::TimedOut))
}

/// The WebSocket handshake, offering our subprotocol to a client that asks for it.
fn handshake(stream: TcpStream) -> R<WebSocket<TcpStream>> {
    stream
        .set_read_timeout(Some(Duration::from_secs(5)))
        .map_err(|e| e.to_string())?;
    let cb = |req: &tungstenite::handshake::server::Request,
              mut resp: tungstenite::handshake::server::Response| {
        let asked = req
            .headers()
            .get_all("Sec-WebSocket-Protocol")
            .iter()
            .filter_map(|v| v.to_str().ok())
            .flat_map(|v| v.split(',').map(str::trim))
            .any(|p| p == ws::SUBPROTOCOL);
        if asked {
            resp.headers_mut().insert(
                "Sec-WebSocket-Protocol",
                tungstenite::http::HeaderValue::from_static(ws::SUBPROTOCOL),
            );
        }
        Ok(resp)
    };
    let cfg = WebSocketConfig::default()
        .write_buffer_size(64 * 1024)
        .max_write_buffer_size(16 << 20)
        .max_message_size(Some(1 << 20));
    tungstenite::accept_hdr_with_config(stream, cb, Some(cfg))
        .map_err(|e| format!("handshake: {e}"))
}

fn serve_client(
    stream: TcpStream,
    addr: SocketAddr,
    hub: &Mutex<Hub>,
    pubs: &mpsc::Sender<Publish>,
    shutdown: &ShutdownFlag,
) -> R {
    stream.set_nonblocking(false).map_err(|e| e.to_string())?;
    let _ = stream.set_nodelay(true);
    {
        use std::os::fd::AsRawFd;
        // SAFETY: setsockopt on the fd of a socket we own, with a c_int option value.
        let r = unsafe {
            libc::setsockopt(
                stream.as_raw_fd(),
                libc::SOL_SOCKET,
                libc::SO_SNDBUF,
                &SOCKET_SEND_BUFFER as *const libc::c_int as *const libc::c_void,
                std::mem::size_of::<libc::c_int>() as libc::socklen_t,
            )
        };
        if r != 0 {
            eprintln!(
                "tap: client {addr}: cannot bound the send buffer: {}",
                std::io::Error::last_os_error()
            );
        }
    }
    let mut sock = handshake(stream)?;
    sock.get_ref()
        .set_read_timeout(Some(CLIENT_WAIT))
        .map_err(|e| e.to_string())?;
    sock.get_ref()
        .set_write_timeout(Some(CLIENT_WAIT))
        .map_err(|e| e.to_string())?;
    let client = Arc::new(Client {
        addr,
        st: Mutex::new(ClientState::default()),
    });
    {
        let mut h = lock_hub(hub);
        client.control(ws::server_info(
            "ballbot tap serve",
            &format!("{}", wall_ns()),
            true,
        ));
        client.control(ws::advertise(&h.channels));
        h.clients.push(client.clone());
    }
    eprintln!("tap: client {addr} connected");
    // Client channel id -> (topic, codec).
    let mut channels: HashMap<u32, (String, Box<dyn Codec>)> = HashMap::new();
    let mut blocked = false;
    let result = loop {
        if shutdown.requested() || client.lock().closed {
            let _ = sock.close(None);
            let _ = sock.flush();
            break Ok(());
        }
        // Write: control first, then data, until the socket is full.
        if blocked {
            match sock.flush() {
                Ok(()) => blocked = false,
                Err(e) if is_would_block(&e) => {}
                Err(e) => break Err(format!("writing: {e}")),
            }
        }
        if !blocked {
            let (control, data) = {
                let mut st = client.lock();
                let c: Vec<String> = st.control.drain(..).collect();
                let mut d = Vec::new();
                // One poll's worth at a time, so a fast producer cannot starve the reads.
                while let Some(f) = st.data.pop_front() {
                    st.data_bytes -= f.len();
                    d.push(f);
                    if d.len() >= 4096 {
                        break;
                    }
                }
                (c, d)
            };
            let mut n = 0u64;
            let mut err = None;
            for m in control
                .into_iter()
                .map(Message::text)
                .chain(data.into_iter().map(Message::binary))
            {
                match sock.write(m) {
                    Ok(()) => n += 1,
                    Err(e) if is_would_block(&e) => {
                        // Buffered by the socket wrapper: it goes out with the next flush.
                        n += 1;
                        blocked = true;
                    }
                    Err(tungstenite::Error::WriteBufferFull(_)) => {
                        client.lock().dropped += 1;
                        blocked = true;
                    }
                    Err(e) => {
                        err = Some(format!("writing: {e}"));
                        break;
                    }
                }
            }
            if let Some(e) = err {
                break Err(e);
            }
            client.lock().sent += n;
            if n > 0 && !blocked {
                match sock.flush() {
                    Ok(()) => {}
                    Err(e) if is_would_block(&e) => blocked = true,
                    Err(e) => break Err(format!("writing: {e}")),
                }
            }
        }
        // Read one request (waits at most CLIENT_WAIT).
        match sock.read() {
            Ok(Message::Text(t)) => on_text(&client, hub, &mut channels, t.as_str()),
            Ok(Message::Binary(b)) => on_binary(&client, &channels, pubs, &b),
            Ok(Message::Close(_)) => break Ok(()),
            Ok(_) => {}
            Err(e) if is_would_block(&e) => {}
            Err(tungstenite::Error::ConnectionClosed | tungstenite::Error::AlreadyClosed) => {
                break Ok(());
            }
            Err(tungstenite::Error::Io(e)) if e.kind() == ErrorKind::ConnectionReset => {
                break Ok(());
            }
            Err(e) => break Err(format!("reading: {e}")),
        }
    };
    let st = {
        let mut st = client.lock();
        st.closed = true;
        (st.sent, st.dropped)
    };
    eprintln!(
        "tap: client {addr} disconnected ({} message(s) sent, {} dropped for not keeping up)",
        st.0, st.1
    );
    result
}

fn on_text(
    client: &Arc<Client>,
    hub: &Mutex<Hub>,
    channels: &mut HashMap<u32, (String, Box<dyn Codec>)>,
    text: &str,
) {
    let msg = match ws::parse_client_text(text) {
        Ok(m) => m,
        Err(e) => return client.status(ws::ERROR, &format!("tap serve: {e}")),
    };
    match msg {
        ClientMessage::Subscribe(subs) => {
            let (known, scene): (Vec<u32>, Option<u32>) = {
                let h = lock_hub(hub);
                (
                    h.channels.iter().map(|c| c.id).collect(),
                    h.channels.iter().find(|c| c.topic == scene::SCENE_TOPIC).map(|c| c.id),
                )
            };
            let mut st = client.lock();
            let mut bad = Vec::new();
            for s in subs {
                if !known.contains(&s.channel_id) {
                    bad.push(s.channel_id);
                    continue;
                }
                if Some(s.channel_id) == scene {
                    st.map_due = true;
                }
                st.subs.insert(s.id, s.channel_id);
            }
            if !bad.is_empty() {
                st.control.push_back(ws::status(
                    ws::WARNING,
                    &format!("tap serve: no channel {bad:?}; nothing subscribed for those"),
                ));
            }
        }
        ClientMessage::Unsubscribe(ids) => {
            let mut st = client.lock();
            for id in ids {
                st.subs.remove(&id);
            }
        }
        ClientMessage::Advertise(chs) => {
            for c in chs {
                if !CLIENT_TOPICS.contains(&c.topic.as_str()) {
                    client.status(
                        ws::ERROR,
                        &format!(
                            "tap serve: publishing on '{}' is refused; a viewer may publish on {}",
                            c.topic,
                            CLIENT_TOPICS.join(" and ")
                        ),
                    );
                    continue;
                }
                if c.encoding != "json" {
                    client.status(
                        ws::ERROR,
                        &format!(
                            "tap serve: channel '{}' has encoding '{}'; only json is accepted",
                            c.topic, c.encoding
                        ),
                    );
                    continue;
                }
                let codec = shared_types::topics::find(&c.topic)
                    .and_then(|s| registered(s.type_name))
                    .expect("client topics are registered catalogue topics");
                channels.insert(c.id, (c.topic, codec));
            }
        }
        ClientMessage::Unadvertise(ids) => {
            for id in ids {
                channels.remove(&id);
            }
        }
        ClientMessage::Unsupported(op) => client.status(
            ws::WARNING,
            &format!("tap serve: '{op}' is not supported (topics, the scene and publishing on nav/goal and cmd/velocity are)"),
        ),
    }
}

fn on_binary(
    client: &Arc<Client>,
    channels: &HashMap<u32, (String, Box<dyn Codec>)>,
    pubs: &mpsc::Sender<Publish>,
    b: &[u8],
) {
    let r = (|| -> R<Publish> {
        let (id, payload) = ws::parse_client_binary(b)?;
        let (topic, codec) = channels
            .get(&id)
            .ok_or_else(|| format!("client channel {id} was not advertised (or was refused)"))?;
        let v: Value = serde_json::from_slice(payload).map_err(|e| {
            format!(
                "bad JSON for '{topic}': {e}; {} fields: {}",
                codec.type_name(),
                decode::field_names(&**codec).join(", ")
            )
        })?;
        let bytes = validate::message(topic, &**codec, &v)?;
        Ok(Publish {
            client: client.clone(),
            topic: topic.clone(),
            bytes,
        })
    })();
    match r {
        Ok(p) => {
            let _ = pubs.send(p);
        }
        Err(e) => client.status(ws::ERROR, &format!("tap serve: {e}")),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_full_outbox_drops_the_oldest_and_counts() {
        let mut st = ClientState::default();
        for i in 0..10u8 {
            st.push_data(vec![i; 100], 350);
        }
        assert_eq!(st.data.len(), 3);
        assert_eq!(st.dropped, 7);
        assert_eq!(st.data_bytes, 300);
        assert_eq!(st.data.front().unwrap()[0], 7, "the newest are kept");
        // One frame larger than the backlog is still delivered (alone).
        st.push_data(vec![0; 1000], 350);
        assert_eq!((st.data.len(), st.dropped), (1, 10));
    }

    #[test]
    fn a_map_file_gives_the_scenario_start_as_odometry_origin() {
        let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
        let m = map_from_file(&root.join("config/maps/lab.yaml"), None).unwrap();
        let s = planner::lab_scenario();
        assert_eq!(m.odom_origin, s.start);
        let m = map_from_file(&root.join("config/maps/lab.yaml"), Some([1.0, 2.0, 3.0])).unwrap();
        assert_eq!(m.odom_origin, [1.0, 2.0, 3.0]);
        let e = map_from_file(Path::new("/nonexistent/map.yaml"), None)
            .err()
            .unwrap();
        assert!(e.contains("/nonexistent/map.yaml"), "{e}");
    }

    #[test]
    fn the_shipped_layout_shows_what_the_bridge_serves() {
        let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
        let text = std::fs::read_to_string(root.join("config/foxglove-layout.json")).unwrap();
        let l: Value = serde_json::from_str(&text).unwrap();
        let cfg = &l["configById"];
        // Every panel of the layout tree is configured.
        fn leaves<'a>(v: &'a Value, out: &mut Vec<&'a str>) {
            match v {
                Value::String(s) => out.push(s),
                Value::Object(m) => {
                    for k in ["first", "second"] {
                        if let Some(x) = m.get(k) {
                            leaves(x, out);
                        }
                    }
                }
                _ => {}
            }
        }
        let mut panels = Vec::new();
        leaves(&l["layout"], &mut panels);
        assert!(panels.len() >= 5, "{panels:?}");
        for p in &panels {
            assert!(cfg.get(*p).is_some(), "panel {p} has no config");
        }
        let three_d = &cfg["3D!scene"];
        assert_eq!(three_d["followTf"], "map");
        for t in [scene::SCENE_TOPIC, scene::TF_TOPIC] {
            assert_eq!(three_d["topics"][t]["visible"], true, "{t}");
        }
        assert!(CLIENT_TOPICS.contains(&three_d["publish"]["poseTopic"].as_str().unwrap()));
        assert!(CLIENT_TOPICS.contains(&cfg["Teleop!drive"]["topic"].as_str().unwrap()));
        // Plot paths name catalogue topics and fields of their types.
        let mut plotted = Vec::new();
        for p in panels.iter().filter(|p| p.starts_with("Plot!")) {
            for path in cfg[*p]["paths"].as_array().unwrap() {
                let v = path["value"].as_str().unwrap();
                let rest = v.strip_prefix('"').unwrap();
                let (topic, field) = rest.split_once("\".").unwrap();
                let field = field.split('[').next().unwrap();
                let spec = shared_types::topics::find(topic).unwrap_or_else(|| panic!("{v}"));
                let codec = registered(spec.type_name).unwrap();
                assert!(
                    codec.fields().iter().any(|f| f.name == field),
                    "{v}: no field {field}"
                );
                plotted.push(field.to_string());
            }
        }
        for f in ["v_mps", "lean_rad", "mass_kg"] {
            assert!(plotted.iter().any(|p| p == f), "{f} not plotted");
        }
    }
}
