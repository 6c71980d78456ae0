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
use crate::error::{Error, Result};
use crate::resolve::{self, Sub, pipeline_running, running_topics, subscribe};
use crate::scene::{self, SceneGeometry, SceneInputs};
use crate::validate::{self, CLIENT_TOPICS};
use crate::ws::{self, ClientMessage};
use clap::Parser;
use planner::Grid;
use runtime::clock::wall_ns;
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

    /// The control messages, and one poll's worth of data (so that a fast producer cannot
    /// starve the client's reads).
    fn take_outbox(&self) -> (Vec<String>, Vec<Vec<u8>>) {
        let mut st = self.lock();
        let c: Vec<String> = st.control.drain(..).collect();
        let mut d = Vec::new();
        while let Some(f) = st.data.pop_front() {
            st.data_bytes -= f.len();
            d.push(f);
            if d.len() >= 4096 {
                break;
            }
        }
        (c, d)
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
fn map_from_file(path: &Path, odom_origin: Option<[f64; 3]>) -> Result<SceneMap> {
    let what = || format!("loading the map {}", path.display());
    let args = planner::node::Args::try_parse_from([
        "planner".as_ref(),
        "--map".as_ref(),
        path.as_os_str(),
    ])
    .map_err(Error::map(what()))?;
    let s = planner::node::resolve(&args, 0).map_err(Error::map(what()))?;
    Ok(SceneMap {
        grid: s.grid,
        odom_origin: odom_origin.unwrap_or(pose_arr(s.odom_origin)),
        label: s.map_label,
    })
}

/// The running planner's map and odometry origin, resolved from its own command line, working
/// directory and seed exactly as it resolved them (`/proc/<pid>` of the `nav/status` publisher).
fn map_from_planner(probe: &Probe) -> Result<Option<SceneMap>> {
    let status = probe.topic("nav/status");
    let Some(t) = status.map_err(Error::runtime("looking up the publisher of nav/status"))? else {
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
    let read = |f: &str| {
        let path = proc.join(f);
        std::fs::read(&path).map_err(Error::io("reading the planner's", &path))
    };
    let argv: Vec<String> = read("cmdline")?
        .split(|b| *b == 0)
        .filter(|a| !a.is_empty())
        .map(|a| String::from_utf8_lossy(a).into_owned())
        .collect();
    let cwd_link = proc.join("cwd");
    let cwd =
        std::fs::read_link(&cwd_link).map_err(Error::io("reading the planner's", &cwd_link))?;
    let seed = read("environ")?
        .split(|b| *b == 0)
        .filter_map(|kv| std::str::from_utf8(kv).ok())
        .find_map(|kv| kv.strip_prefix("BALLBOT_SEED="))
        .and_then(|s| s.parse::<u64>().ok())
        .unwrap_or(0);
    let mut args = planner::node::Args::try_parse_from(&argv)
        .map_err(Error::map(format!("planner pid {pid}: its arguments")))?;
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
    let s = planner::node::resolve(&args, seed)
        .map_err(Error::map(format!("planner pid {pid}: resolving its map")))?;
    Ok(Some(SceneMap {
        grid: s.grid,
        odom_origin: pose_arr(s.odom_origin),
        label: s.map_label,
    }))
}

/// Subscriptions of the shared-memory thread: topics, with their channel if advertised.
struct Source {
    sub: Sub,
    channel: Option<u32>,
    /// Index in SCENE_SOURCES.
    scene: Option<usize>,
}

pub fn run(probe: &Probe, shutdown: &ShutdownFlag, o: &ServeOptions) -> Result {
    let until = check_options(o)?;
    let all = o.topics.is_empty();
    if all && !o.wait && !pipeline_running(probe)? {
        return Err(resolve::no_pipeline(probe));
    }
    let scene_map = match &o.map {
        Some(p) => Some(map_from_file(p, o.odom_origin)?),
        None => None,
    };
    let (listener, addr) = listen(&o.bind, o.port)?;
    let hub = Arc::new(Mutex::new(Hub::default()));
    let names = if all {
        running_topics(probe)?
    } else {
        resolve::unique(&o.topics)
    };
    let bridge = Bridge::start(probe, hub.clone(), o.backlog_kib * 1024, &names, o.wait)?;
    let (pub_tx, pub_rx) = mpsc::channel::<Publish>();
    let accept = {
        let (hub, shutdown) = (hub.clone(), shutdown.clone());
        std::thread::Builder::new()
            .name("tap-serve-accept".into())
            .spawn(move || accept_loop(listener, hub, pub_tx, shutdown))
            .map_err(Error::os("starting the thread accepting connections"))?
    };
    announce(&bridge, addr, scene_map.as_ref());
    let mut serving = Serving::new(bridge, pub_rx, scene_map, all, o.scene_hz);
    let result = serving.run(shutdown, until);
    // Closes the clients: their threads end, the accept loop sees the flag.
    shutdown.request();
    for c in &lock_hub(&hub).clients {
        c.lock().closed = true;
    }
    let _ = accept.join();
    serving.bridge.report_final();
    result
}

/// The deadline of `--duration`, once the other options are checked.
fn check_options(o: &ServeOptions) -> Result<Option<Instant>> {
    if !(o.scene_hz.is_finite() && o.scene_hz > 0.0 && o.scene_hz <= 100.0) {
        return Err(Error::Usage(format!(
            "--scene-hz {} must be in (0, 100]",
            o.scene_hz
        )));
    }
    if o.backlog_kib == 0 {
        return Err(Error::usage("--backlog-kib must be > 0"));
    }
    crate::commands::deadline(o.duration)
}

/// The non-blocking listener the accept thread polls.
fn listen(bind: &str, port: u16) -> Result<(TcpListener, SocketAddr)> {
    let listener = TcpListener::bind((bind, port))
        .map_err(Error::os(format!("listening on {bind}:{port}")))?;
    let addr = listener
        .local_addr()
        .map_err(Error::os("the listener's address"))?;
    listener
        .set_nonblocking(true)
        .map_err(Error::os("listener"))?;
    Ok((listener, addr))
}

/// What the bridge serves and where, for the terminal.
fn announce(bridge: &Bridge<'_>, addr: SocketAddr, scene_map: Option<&SceneMap>) {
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
    if let Some(m) = scene_map {
        eprintln!(
            "tap: scene map {} ({} x {} cells)",
            m.label,
            m.grid.width(),
            m.grid.height()
        );
    }
}

/// The shared-memory thread's loop: the bridge and what is due when.
struct Serving<'a> {
    bridge: Bridge<'a>,
    pub_rx: mpsc::Receiver<Publish>,
    scene_map: Option<SceneMap>,
    map_lookup: MapLookup,
    geo: SceneGeometry,
    /// `--all`: topics that appear later are served too.
    all: bool,
    scene_period: Duration,
    next_scene: Instant,
    next_discovery: Instant,
    next_report: Instant,
    next_tick: Instant,
}

impl<'a> Serving<'a> {
    fn new(
        bridge: Bridge<'a>,
        pub_rx: mpsc::Receiver<Publish>,
        scene_map: Option<SceneMap>,
        all: bool,
        scene_hz: f64,
    ) -> Self {
        let now = Instant::now();
        Serving {
            bridge,
            pub_rx,
            scene_map,
            map_lookup: MapLookup::new(now),
            geo: SceneGeometry::default(),
            all,
            scene_period: Duration::from_secs_f64(1.0 / scene_hz),
            next_scene: now,
            next_discovery: now + DISCOVERY_EVERY,
            next_report: now + REPORT_EVERY,
            next_tick: now,
        }
    }

    /// Steps every `POLL` until a signal or `until`.
    fn run(&mut self, shutdown: &ShutdownFlag, until: Option<Instant>) -> Result {
        loop {
            if shutdown.requested() || until.is_some_and(|u| Instant::now() >= u) {
                return Ok(());
            }
            self.step()?;
            self.next_tick += POLL;
            let now = Instant::now();
            if self.next_tick > now {
                std::thread::sleep(self.next_tick - now);
            } else {
                self.next_tick = now;
            }
        }
    }

    /// Publishes the clients' commands, forwards what arrived, and does what is due.
    fn step(&mut self) -> Result {
        while let Ok(p) = self.pub_rx.try_recv() {
            self.bridge.publish(p);
        }
        let routes = self.bridge.routes();
        self.bridge.pump(&routes)?;
        let now = Instant::now();
        if now >= self.next_scene {
            self.next_scene = (self.next_scene + self.scene_period).max(now);
            self.bridge
                .scene(&routes, self.scene_map.as_ref(), &self.geo);
        }
        if now >= self.next_discovery {
            self.next_discovery = now + DISCOVERY_EVERY;
            self.bridge.rediscover(self.all);
        }
        if self.scene_map.is_none()
            && let Some(m) = self.map_lookup.poll(self.bridge.probe, now)
        {
            self.scene_map = Some(m);
            for c in &lock_hub(&self.bridge.hub).clients {
                c.lock().map_due = true;
            }
        }
        if now >= self.next_report {
            self.next_report = now + REPORT_EVERY;
            self.bridge.report();
        }
        Ok(())
    }
}

/// The scene's map, as soon as a planner runs: looked up after 1 s, 2 s, 4 s, then every 10 s
/// (a lookup lists the domain's services, and a pipeline may have no planner).
struct MapLookup {
    /// Asked once: a map the planner cannot give will not appear later.
    failed: bool,
    next_try: Instant,
    every: Duration,
}

impl MapLookup {
    fn new(now: Instant) -> Self {
        MapLookup {
            failed: false,
            next_try: now,
            every: Duration::from_secs(1),
        }
    }

    /// The running planner's map, if a try is due and it gives one.
    fn poll(&mut self, probe: &Probe, now: Instant) -> Option<SceneMap> {
        if self.failed || now < self.next_try {
            return None;
        }
        self.next_try = now + self.every;
        self.every = (self.every * 2).min(DISCOVERY_EVERY);
        match map_from_planner(probe) {
            Ok(Some(m)) => {
                eprintln!(
                    "tap: scene map {} ({} x {} cells), from the running planner",
                    m.label,
                    m.grid.width(),
                    m.grid.height()
                );
                Some(m)
            }
            Ok(None) => None,
            Err(e) => {
                eprintln!("tap: no scene map: {e} (pass --map FILE.yaml)");
                self.failed = true;
                None
            }
        }
    }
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

impl<'a> Bridge<'a> {
    /// Subscribes to `names` (advertised), the scene's sources and the scene's channels.
    fn start(
        probe: &'a Probe,
        hub: Arc<Mutex<Hub>>,
        backlog: usize,
        names: &[String],
        wait: bool,
    ) -> Result<Self> {
        let mut bridge = Bridge {
            probe,
            hub,
            sources: Vec::new(),
            backlog,
            next_channel: 0,
            scene_channel: 0,
            tf_channel: 0,
            publishers: HashMap::new(),
            scene_latest: vec![None; SCENE_SOURCES.len()],
        };
        bridge.add(subscribe(probe, names, None, wait)?, true);
        bridge.scene_channel = bridge.add_channel(
            scene::SCENE_TOPIC,
            scene::SCENE_SCHEMA,
            &scene::scene_schema(),
        );
        bridge.tf_channel =
            bridge.add_channel(scene::TF_TOPIC, scene::TF_SCHEMA, &scene::tf_schema());
        bridge.add_scene_sources(&running_topics(probe)?)?;
        Ok(bridge)
    }

    /// Every `DISCOVERY_EVERY`: topics that appeared (with `all`) and scene sources that started.
    /// Failures are reported, not fatal: the topics served so far go on.
    fn rediscover(&mut self, all: bool) {
        let scene_complete = SCENE_SOURCES
            .iter()
            .all(|t| self.sources.iter().any(|s| s.sub.topic() == *t));
        if !all && scene_complete {
            return;
        }
        match running_topics(self.probe) {
            Ok(running) => {
                if all && let Err(e) = self.discover(&running) {
                    eprintln!("tap: discovering new topics: {e}");
                }
                if let Err(e) = self.add_scene_sources(&running) {
                    eprintln!("tap: scene topics: {e}");
                }
            }
            Err(e) => eprintln!("tap: listing topics: {e}"),
        }
    }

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
    fn add_scene_sources(&mut self, running: &[String]) -> Result {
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
    fn discover(&mut self, running: &[String]) -> Result {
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
    fn pump(&mut self, routes: &Routes) -> Result {
        for s in &mut self.sources {
            loop {
                let received = s.sub.sub.receive();
                let Some(sample) = received
                    .map_err(Error::runtime(format!("receiving on '{}'", s.sub.topic())))?
                else {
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
                let json = s
                    .sub
                    .codec
                    .to_json_bytes(bytes)
                    .map_err(Error::decode("serving a sample on", s.sub.topic()))?;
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
        match self.publish_checked(&p.topic, p.bytes) {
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

    /// Publishes a checked command on `topic`, opening its publisher the first time (true then).
    fn publish_checked(&mut self, topic: &str, mut bytes: Vec<u8>) -> Result<bool> {
        if !self.publishers.contains_key(topic) {
            let not_client_topic = || {
                Error::Unavailable(format!(
                    "'{topic}': not a catalogue topic with a registered type"
                ))
            };
            let spec = shared_types::topics::find(topic).ok_or_else(not_client_topic)?;
            let codec = registered(spec.type_name).ok_or_else(not_client_topic)?;
            let ty = TypeInfo {
                name: spec.type_name.into(),
                size: codec.size(),
                alignment: codec.alignment(),
            };
            let publisher = RawPublisher::open(self.probe, topic, &ty)
                .map_err(Error::runtime(format!("opening a publisher on '{topic}'")))?;
            self.publishers
                .insert(topic.to_string(), (codec, publisher, 0));
        }
        let (codec, publisher, seq) = self.publishers.get_mut(topic).expect("inserted");
        *seq += 1;
        // Stamped like `tap pub`: a real-time service's clocks, our own sequence.
        decode::stamp_realtime(&**codec, &mut bytes, *seq);
        publisher
            .send(&bytes)
            .map_err(Error::runtime(format!("publishing on '{topic}'")))?;
        Ok(*seq == 1)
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
fn handshake(stream: TcpStream) -> Result<WebSocket<TcpStream>> {
    stream
        .set_read_timeout(Some(Duration::from_secs(5)))
        .map_err(Error::os("setting the handshake's timeout"))?;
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
    tungstenite::accept_hdr_with_config(stream, cb, Some(cfg)).map_err(|e| match e {
        tungstenite::HandshakeError::Failure(e) => Error::websocket("handshake")(e),
        // A blocking socket is interrupted only by its read timeout.
        tungstenite::HandshakeError::Interrupted(_) => {
            Error::websocket("handshake")(tungstenite::Error::Io(ErrorKind::TimedOut.into()))
        }
    })
}

fn serve_client(
    stream: TcpStream,
    addr: SocketAddr,
    hub: &Mutex<Hub>,
    pubs: &mpsc::Sender<Publish>,
    shutdown: &ShutdownFlag,
) -> Result {
    bound_send_buffer(&stream, addr)?;
    let sock = handshake(stream)?;
    for (what, r) in [
        (
            "setting the read timeout",
            sock.get_ref().set_read_timeout(Some(CLIENT_WAIT)),
        ),
        (
            "setting the write timeout",
            sock.get_ref().set_write_timeout(Some(CLIENT_WAIT)),
        ),
    ] {
        r.map_err(Error::os(what))?;
    }
    let client = join_hub(hub, addr);
    eprintln!("tap: client {addr} connected");
    let mut conn = Connection {
        sock,
        client,
        channels: HashMap::new(),
        blocked: false,
    };
    let result = loop {
        if shutdown.requested() || conn.client.lock().closed {
            let _ = conn.sock.close(None);
            let _ = conn.sock.flush();
            break Ok(());
        }
        if let Err(e) = conn.write_outbox() {
            break Err(e);
        }
        match conn.read_request(hub, pubs) {
            Ok(true) => {}
            Ok(false) => break Ok(()),
            Err(e) => break Err(e),
        }
    };
    let st = {
        let mut st = conn.client.lock();
        st.closed = true;
        (st.sent, st.dropped)
    };
    eprintln!(
        "tap: client {addr} disconnected ({} message(s) sent, {} dropped for not keeping up)",
        st.0, st.1
    );
    result
}

/// A blocking socket with a bounded kernel send buffer (see `SOCKET_SEND_BUFFER`).
fn bound_send_buffer(stream: &TcpStream, addr: SocketAddr) -> Result {
    use std::os::fd::AsRawFd;
    stream
        .set_nonblocking(false)
        .map_err(Error::os("making the socket blocking"))?;
    let _ = stream.set_nodelay(true);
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
    Ok(())
}

/// A new client, greeted with the server info and every channel so far, joins the hub.
fn join_hub(hub: &Mutex<Hub>, addr: SocketAddr) -> Arc<Client> {
    let client = Arc::new(Client {
        addr,
        st: Mutex::new(ClientState::default()),
    });
    let mut h = lock_hub(hub);
    client.control(ws::server_info(
        "ballbot tap serve",
        &format!("{}", wall_ns()),
        true,
    ));
    client.control(ws::advertise(&h.channels));
    h.clients.push(client.clone());
    client
}

/// The client channels a viewer advertised: id -> (topic, codec).
type ClientChannels = HashMap<u32, (String, Box<dyn Codec>)>;

/// One client's socket, on its own thread.
struct Connection {
    sock: WebSocket<TcpStream>,
    client: Arc<Client>,
    channels: ClientChannels,
    /// The socket was full: flush before writing more.
    blocked: bool,
}

impl Connection {
    /// Writes the outbox, control first, then data, until the socket is full.
    fn write_outbox(&mut self) -> Result {
        if self.blocked {
            match self.sock.flush() {
                Ok(()) => self.blocked = false,
                Err(e) if is_would_block(&e) => return Ok(()),
                Err(e) => return Err(Error::websocket("writing")(e)),
            }
        }
        let (control, data) = self.client.take_outbox();
        let mut n = 0u64;
        for m in control
            .into_iter()
            .map(Message::text)
            .chain(data.into_iter().map(Message::binary))
        {
            match self.sock.write(m) {
                Ok(()) => n += 1,
                Err(e) if is_would_block(&e) => {
                    // Buffered by the socket wrapper: it goes out with the next flush.
                    n += 1;
                    self.blocked = true;
                }
                Err(tungstenite::Error::WriteBufferFull(_)) => {
                    self.client.lock().dropped += 1;
                    self.blocked = true;
                }
                Err(e) => return Err(Error::websocket("writing")(e)),
            }
        }
        self.client.lock().sent += n;
        if n > 0 && !self.blocked {
            match self.sock.flush() {
                Ok(()) => {}
                Err(e) if is_would_block(&e) => self.blocked = true,
                Err(e) => return Err(Error::websocket("writing")(e)),
            }
        }
        Ok(())
    }

    /// Reads and handles one request (waits at most `CLIENT_WAIT`); false once the client left.
    fn read_request(&mut self, hub: &Mutex<Hub>, pubs: &mpsc::Sender<Publish>) -> Result<bool> {
        match self.sock.read() {
            Ok(Message::Text(t)) => on_text(&self.client, hub, &mut self.channels, t.as_str()),
            Ok(Message::Binary(b)) => on_binary(&self.client, &self.channels, pubs, &b),
            Ok(Message::Close(_)) => return Ok(false),
            Ok(_) => {}
            Err(e) if is_would_block(&e) => {}
            Err(tungstenite::Error::ConnectionClosed | tungstenite::Error::AlreadyClosed) => {
                return Ok(false);
            }
            Err(tungstenite::Error::Io(e)) if e.kind() == ErrorKind::ConnectionReset => {
                return Ok(false);
            }
            Err(e) => return Err(Error::websocket("reading")(e)),
        }
        Ok(true)
    }
}

fn on_text(client: &Arc<Client>, hub: &Mutex<Hub>, channels: &mut ClientChannels, text: &str) {
    let msg = match ws::parse_client_text(text) {
        Ok(m) => m,
        Err(e) => return client.status(ws::ERROR, &format!("tap serve: {e}")),
    };
    match msg {
        ClientMessage::Subscribe(subs) => subscribe_client(client, hub, subs),
        ClientMessage::Unsubscribe(ids) => {
            let mut st = client.lock();
            for id in ids {
                st.subs.remove(&id);
            }
        }
        ClientMessage::Advertise(chs) => {
            for c in chs {
                match client_channel(&c) {
                    Ok(codec) => {
                        channels.insert(c.id, (c.topic, codec));
                    }
                    Err(e) => client.status(ws::ERROR, &format!("tap serve: {e}")),
                }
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

/// Subscriptions to channels that exist; the scene's map is sent again to a new scene subscriber.
fn subscribe_client(client: &Client, hub: &Mutex<Hub>, subs: Vec<ws::Subscription>) {
    let (known, scene): (Vec<u32>, Option<u32>) = {
        let h = lock_hub(hub);
        (
            h.channels.iter().map(|c| c.id).collect(),
            h.channels
                .iter()
                .find(|c| c.topic == scene::SCENE_TOPIC)
                .map(|c| c.id),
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

/// The codec of a channel a viewer advertises, if it may publish on it.
fn client_channel(c: &ws::ClientChannel) -> Result<Box<dyn Codec>> {
    if !CLIENT_TOPICS.contains(&c.topic.as_str()) {
        return Err(Error::Client(format!(
            "publishing on '{}' is refused; a viewer may publish on {}",
            c.topic,
            CLIENT_TOPICS.join(" and ")
        )));
    }
    if c.encoding != "json" {
        return Err(Error::Client(format!(
            "channel '{}' has encoding '{}'; only json is accepted",
            c.topic, c.encoding
        )));
    }
    Ok(shared_types::topics::find(&c.topic)
        .and_then(|s| registered(s.type_name))
        .expect("client topics are registered catalogue topics"))
}

fn on_binary(
    client: &Arc<Client>,
    channels: &ClientChannels,
    pubs: &mpsc::Sender<Publish>,
    b: &[u8],
) {
    let r = (|| -> Result<Publish> {
        let (id, payload) = ws::parse_client_binary(b).map_err(Error::Protocol)?;
        let (topic, codec) = channels.get(&id).ok_or_else(|| {
            Error::Client(format!(
                "client channel {id} was not advertised (or was refused)"
            ))
        })?;
        let v = decode::parse_json_text(topic, &**codec, payload)?;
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
            .unwrap()
            .to_string();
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
