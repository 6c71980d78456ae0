//! hop-bench: one-way latency of one hop between two processes, measured side by side in one run
//! for (a) our runtime, (b) raw iceoryx2 with the same wait strategy (event listener wake-up),
//! (c) a Unix socket with bincode (a copy baseline), at 256 B and 1 MiB payloads.
//!
//! The publisher fills the whole payload, stamps CLOCK_REALTIME last, and sends one message per
//! millisecond (so the subscriber is asleep each time and the wake-up is part of the hop). The
//! subscriber stamps on receipt. Results: a table with ratios and `target/bench/hop.json`.

use runtime::Domain;
use runtime::clock::wall_ns;
use runtime::context::{Context, RuntimeArgs};
use runtime::signals::ShutdownFlag;
use shared_types::messages::{BENCH_LARGE_BYTES, BenchLarge, BenchSmall};
use shared_types::topics::{BENCH_LARGE, BENCH_SMALL};
use shared_types::{Header, Message, Qos};
use std::io::{Read, Write};
use std::mem::MaybeUninit;
use std::os::unix::net::{UnixListener, UnixStream};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

const SMALL: usize = 256;
const LARGE: usize = BENCH_LARGE_BYTES;
const TRANSPORTS: [&str; 3] = ["runtime", "raw_iceoryx2", "uds_bincode"];

/// Rounds per case: the cases take turns so slow drifts of a shared machine hit them alike.
const ROUNDS: usize = 3;

/// Publishes one message filled with the given byte.
type PublishFn = Box<dyn FnMut(u8) -> Result<(), String>>;

struct Opts {
    samples: usize,
    warmup: usize,
}

impl Opts {
    /// One message per period, the same for every case (a longer idle period lets the CPU sleep
    /// deeper and slows the wake-up), long enough that the copy baseline rarely queues up.
    fn period(_payload: usize) -> Duration {
        Duration::from_millis(3)
    }
}

fn opts() -> Opts {
    let total = std::env::var("HOP_BENCH_SAMPLES")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(1200usize);
    let samples = (total / ROUNDS).max(10);
    Opts {
        samples,
        warmup: samples / 10 + 10,
    }
}

fn percentile(sorted: &[u64], q: f64) -> u64 {
    if sorted.is_empty() {
        return 0;
    }
    sorted[((sorted.len() - 1) as f64 * q).round() as usize]
}

fn main() -> std::process::ExitCode {
    let args: Vec<String> = std::env::args().collect();
    if args.len() >= 5 && args[1] == "--role-sub" {
        // Child: subscriber side. args: --role-sub TRANSPORT PAYLOAD DOMAIN_OR_SOCKET COUNT
        let count: usize = args[5].parse().expect("count");
        let lat = match args[2].as_str() {
            "runtime" => sub_runtime(&args[4], args[3].parse().expect("payload"), count),
            "raw_iceoryx2" => sub_raw(&args[4], args[3].parse().expect("payload"), count),
            _ => sub_uds(&args[4], count),
        };
        match lat {
            Ok(v) => {
                let s: Vec<String> = v.iter().map(u64::to_string).collect();
                println!("{}", s.join(","));
                std::process::ExitCode::SUCCESS
            }
            Err(e) => {
                eprintln!("hop-bench subscriber: {e}");
                std::process::ExitCode::FAILURE
            }
        }
    } else {
        match bench() {
            Ok(()) => std::process::ExitCode::SUCCESS,
            Err(e) => {
                eprintln!("hop-bench: {e}");
                std::process::ExitCode::FAILURE
            }
        }
    }
}

fn bench() -> Result<(), String> {
    runtime::logging::init("hop-bench");
    let o = opts();
    let domain = format!("hopbench{}", std::process::id());
    let mut results = serde_json::Map::new();
    println!(
        "hop-bench: {} samples per case in {ROUNDS} interleaved rounds, one message per {:?}, blocking event wake-up",
        o.samples * ROUNDS,
        Opts::period(SMALL)
    );
    let cases: Vec<(&str, usize)> = TRANSPORTS
        .iter()
        .flat_map(|t| [(*t, SMALL), (*t, LARGE)])
        .collect();
    let mut lats: Vec<Vec<u64>> = vec![Vec::new(); cases.len()];
    for round in 0..ROUNDS {
        for i in 0..cases.len() {
            let idx = (i + round * 2) % cases.len();
            let (t, p) = cases[idx];
            lats[idx].extend(run_case(t, p, &domain, &o)?);
        }
    }
    let mut table: Vec<(String, usize, u64, u64)> = Vec::new();
    for t in TRANSPORTS {
        let mut per = serde_json::Map::new();
        for payload in [SMALL, LARGE] {
            let idx = cases.iter().position(|c| *c == (t, payload)).expect("case");
            let mut s = lats[idx].clone();
            s.sort_unstable();
            let (p50, p99) = (percentile(&s, 0.5), percentile(&s, 0.99));
            per.insert(payload.to_string(), serde_json::json!({"p50_ns": p50, "p99_ns": p99, "max_ns": s.last().copied().unwrap_or(0), "samples": s.len()}));
            table.push((t.to_string(), payload, p50, p99));
        }
        results.insert(t.to_string(), serde_json::Value::Object(per));
    }
    let _ = Domain::new(&domain).and_then(|d| d.remove_all());
    println!(
        "\n{:<14} {:>9} {:>11} {:>11}",
        "transport", "payload", "p50 [us]", "p99 [us]"
    );
    for (t, p, p50, p99) in &table {
        println!(
            "{t:<14} {p:>9} {:>11.2} {:>11.2}",
            *p50 as f64 / 1e3,
            *p99 as f64 / 1e3
        );
    }
    let get = |t: &str, p: usize, k: &str| {
        results[t][p.to_string()][k].as_u64().unwrap_or(1).max(1) as f64
    };
    println!("\nratios (same run):");
    for p in [SMALL, LARGE] {
        for k in ["p50_ns", "p99_ns"] {
            println!(
                "  {p:>8} B {k}: runtime / raw_iceoryx2 = {:.3} (target <= 1.2), uds_bincode / runtime = {:.2}",
                get("runtime", p, k) / get("raw_iceoryx2", p, k),
                get("uds_bincode", p, k) / get("runtime", p, k)
            );
        }
    }
    for k in ["p50_ns", "p99_ns"] {
        println!(
            "  runtime 1 MiB / 256 B {k} = {:.3} (target <= 1.2)",
            get("runtime", LARGE, k) / get("runtime", SMALL, k)
        );
    }
    let dir = std::path::Path::new("target/bench");
    std::fs::create_dir_all(dir).map_err(|e| format!("creating {}: {e}", dir.display()))?;
    let path = dir.join("hop.json");
    std::fs::write(
        &path,
        serde_json::to_string_pretty(&serde_json::Value::Object(results)).expect("json"),
    )
    .map_err(|e| format!("writing {}: {e}", path.display()))?;
    println!("\nwrote {}", path.display());
    Ok(())
}

/// Publisher side of one case; spawns the subscriber process and collects its latencies.
fn run_case(transport: &str, payload: usize, domain: &str, o: &Opts) -> Result<Vec<u64>, String> {
    let exe = std::env::current_exe().map_err(|e| e.to_string())?;
    let total = o.samples + o.warmup;
    let sock = std::env::temp_dir().join(format!("hop-bench-{}.sock", std::process::id()));
    let _ = std::fs::remove_file(&sock);
    let endpoint = if transport == "uds_bincode" {
        sock.to_string_lossy().to_string()
    } else {
        domain.to_string()
    };
    let listener = if transport == "uds_bincode" {
        Some(UnixListener::bind(&sock).map_err(|e| format!("binding {}: {e}", sock.display()))?)
    } else {
        None
    };
    // The publisher side is created before the subscriber starts so it can connect at once.
    let mut publish: Box<dyn FnMut(u8) -> Result<(), String>> = match transport {
        "runtime" => pub_runtime(domain, payload)?,
        "raw_iceoryx2" => pub_raw(domain, payload)?,
        _ => Box::new(|_| Ok(())),
    };
    let child = Command::new(&exe)
        .args([
            "--role-sub",
            transport,
            &payload.to_string(),
            &endpoint,
            &o.samples.to_string(),
        ])
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .spawn()
        .map_err(|e| format!("starting the subscriber: {e}"))?;
    let mut stream = match listener {
        Some(l) => {
            let (s, _) = l.accept().map_err(|e| e.to_string())?;
            Some(s)
        }
        None => None,
    };
    // Let the subscriber connect before counting.
    std::thread::sleep(Duration::from_millis(300));
    let mut next = Instant::now();
    for i in 0..total + 50 {
        next += Opts::period(payload);
        if let Some(s) = stream.as_mut() {
            if pub_uds(s, payload, i as u8).is_err() {
                break; // the subscriber has what it needs and closed
            }
        } else {
            publish(i as u8)?;
        }
        let now = Instant::now();
        if next > now {
            std::thread::sleep(next - now);
        }
    }
    let out = child.wait_with_output().map_err(|e| e.to_string())?;
    let _ = std::fs::remove_file(&sock);
    if !out.status.success() {
        return Err(format!("{transport} {payload} B subscriber failed"));
    }
    let text = String::from_utf8_lossy(&out.stdout);
    let mut lat: Vec<u64> = text
        .trim()
        .split(',')
        .filter_map(|v| v.parse().ok())
        .collect();
    if lat.len() > o.samples {
        lat.drain(..lat.len() - o.samples);
    }
    Ok(lat)
}

fn bench_ctx(domain: &str, name: &str) -> Result<Context, String> {
    let args = RuntimeArgs {
        domain: Some(domain.into()),
        name: Some(name.into()),
        ..Default::default()
    };
    Context::with_shutdown(name, &args, ShutdownFlag::manual()).map_err(|e| e.to_string())
}

fn fill_bytes(p: *mut u8, len: usize, v: u8) {
    // SAFETY: callers pass a pointer to `len` writable bytes of a loaned sample.
    unsafe { std::ptr::write_bytes(p, v, len) };
}

fn pub_runtime(domain: &str, payload: usize) -> Result<PublishFn, String> {
    // The closure owns the context, so its node is released when the case ends.
    let ctx = bench_ctx(domain, "hop-pub")?;
    if payload == SMALL {
        let mut p = ctx.publisher(&BENCH_SMALL).map_err(|e| e.to_string())?;
        Ok(Box::new(move |v| unsafe {
            let _keep = &ctx;
            p.publish_in_place(0, |m: &mut MaybeUninit<BenchSmall>| {
                fill_bytes((m.as_mut_ptr() as *mut u8).add(32), SMALL - 32, v)
            })
            .map_err(|e| e.to_string())
        }))
    } else {
        let mut p = ctx.publisher(&BENCH_LARGE).map_err(|e| e.to_string())?;
        Ok(Box::new(move |v| unsafe {
            let _keep = &ctx;
            p.publish_in_place(0, |m: &mut MaybeUninit<BenchLarge>| {
                fill_bytes((m.as_mut_ptr() as *mut u8).add(32), LARGE - 32, v)
            })
            .map_err(|e| e.to_string())
        }))
    }
}

fn sub_runtime(domain: &str, payload: usize, count: usize) -> Result<Vec<u64>, String> {
    let ctx = bench_ctx(domain, "hop-sub")?;
    fn drive<T: Message>(
        ctx: &Context,
        topic: &shared_types::Topic<T>,
        count: usize,
    ) -> Result<Vec<u64>, String> {
        let sub = ctx.subscriber(topic, 2).map_err(|e| e.to_string())?;
        let mut out = Vec::with_capacity(count);
        let deadline = Instant::now() + Duration::from_secs(60);
        while out.len() < count && Instant::now() < deadline {
            sub.wait(Duration::from_millis(100))
                .map_err(|e| e.to_string())?;
            while let Some(s) = sub.receive().map_err(|e| e.to_string())? {
                let now = wall_ns();
                let m = s.payload();
                std::hint::black_box(m.header().seq);
                out.push(now.saturating_sub(m.header().wall_ns));
            }
        }
        Ok(out)
    }
    if payload == SMALL {
        drive(&ctx, &BENCH_SMALL, count)
    } else {
        drive(&ctx, &BENCH_LARGE, count)
    }
}

mod raw {
    //! The same hop written directly against iceoryx2 (the baseline the runtime must match).
    use super::*;
    use iceoryx2::prelude::*;

    pub fn node(domain: &str) -> Result<Node<ipc::Service>, String> {
        let d = Domain::new(domain).map_err(|e| e.to_string())?;
        NodeBuilder::new()
            .config(d.iceoryx_config())
            .signal_handling_mode(SignalHandlingMode::Disabled)
            .create::<ipc::Service>()
            .map_err(|e| format!("{e:?}"))
    }

    pub fn names(payload: usize) -> ServiceName {
        ServiceName::new(if payload == SMALL {
            "bench/raw/small"
        } else {
            "bench/raw/large"
        })
        .expect("valid")
    }

    pub fn qos<T: std::fmt::Debug + ZeroCopySend + 'static>(
        node: &Node<ipc::Service>,
        payload: usize,
    ) -> Result<
        iceoryx2::service::port_factory::publish_subscribe::PortFactory<ipc::Service, T, ()>,
        String,
    > {
        let q: Qos = shared_types::Qos::BULK;
        node.service_builder(&names(payload))
            .publish_subscribe::<T>()
            .history_size(q.history)
            .subscriber_max_buffer_size(q.max_buffer)
            .max_publishers(q.max_publishers)
            .max_subscribers(q.max_subscribers)
            .enable_safe_overflow(true)
            .open_or_create()
            .map_err(|e| format!("{e:?}"))
    }

    pub fn event(
        node: &Node<ipc::Service>,
        payload: usize,
    ) -> Result<iceoryx2::service::port_factory::event::PortFactory<ipc::Service>, String> {
        node.service_builder(&names(payload))
            .event()
            .open_or_create()
            .map_err(|e| format!("{e:?}"))
    }
}

fn pub_raw(domain: &str, payload: usize) -> Result<PublishFn, String> {
    type Ipc = iceoryx2::prelude::ipc::Service;
    let node = raw::node(domain)?;
    let ev = raw::event(&node, payload)?;
    let notifier = ev
        .notifier_builder()
        .create()
        .map_err(|e| format!("{e:?}"))?;
    // Everything is moved into the closure, so the node is released when the case ends.
    fn make<T: std::fmt::Debug + iceoryx2::prelude::ZeroCopySend + 'static>(
        node: iceoryx2::prelude::Node<Ipc>,
        ev: iceoryx2::service::port_factory::event::PortFactory<Ipc>,
        payload: usize,
        notifier: iceoryx2::port::notifier::Notifier<Ipc>,
    ) -> Result<PublishFn, String> {
        let svc = raw::qos::<T>(&node, payload)?;
        let publisher = svc
            .publisher_builder()
            .max_loaned_samples(2)
            .create()
            .map_err(|e| format!("{e:?}"))?;
        let mut seq = 0u64;
        Ok(Box::new(move |v| {
            let _keep = (&node, &ev, &svc);
            let mut s = publisher.loan_uninit().map_err(|e| format!("{e:?}"))?;
            let base = s.payload_mut().as_mut_ptr() as *mut u8;
            fill_bytes(unsafe { base.add(32) }, payload - 32, v);
            seq += 1;
            let h = Header {
                seq,
                wall_ns: wall_ns(),
                ..Default::default()
            };
            // SAFETY: the payload starts with a Header (repr(C) first field); the rest was filled.
            let s = unsafe {
                (base as *mut Header).write(h);
                s.assume_init()
            };
            s.send().map_err(|e| format!("{e:?}"))?;
            notifier.notify().map_err(|e| format!("{e:?}"))?;
            Ok(())
        }))
    }
    if payload == SMALL {
        make::<BenchSmall>(node, ev, payload, notifier)
    } else {
        make::<BenchLarge>(node, ev, payload, notifier)
    }
}

fn sub_raw(domain: &str, payload: usize, count: usize) -> Result<Vec<u64>, String> {
    let node = raw::node(domain)?;
    let ev = raw::event(&node, payload)?;
    let listener = ev
        .listener_builder()
        .create()
        .map_err(|e| format!("{e:?}"))?;
    fn drive<T: std::fmt::Debug + iceoryx2::prelude::ZeroCopySend + 'static>(
        node: &iceoryx2::prelude::Node<iceoryx2::prelude::ipc::Service>,
        listener: &iceoryx2::port::listener::Listener<iceoryx2::prelude::ipc::Service>,
        payload: usize,
        count: usize,
    ) -> Result<Vec<u64>, String> {
        let svc = raw::qos::<T>(node, payload)?;
        let sub = svc
            .subscriber_builder()
            .buffer_size(2)
            .create()
            .map_err(|e| format!("{e:?}"))?;
        let mut out = Vec::with_capacity(count);
        let deadline = Instant::now() + Duration::from_secs(60);
        while out.len() < count && Instant::now() < deadline {
            let _ = listener.timed_wait(|_| {}, Duration::from_millis(100));
            while let Some(s) = sub.receive().map_err(|e| format!("{e:?}"))? {
                let now = wall_ns();
                // SAFETY: every bench payload starts with a Header.
                let h = unsafe { &*(s.payload() as *const T as *const Header) };
                out.push(now.saturating_sub(h.wall_ns));
            }
        }
        Ok(out)
    }
    if payload == SMALL {
        drive::<BenchSmall>(&node, &listener, payload, count)
    } else {
        drive::<BenchLarge>(&node, &listener, payload, count)
    }
}

#[derive(serde::Serialize, serde::Deserialize)]
struct UdsFrame {
    wall_ns: u64,
    // As bytes, not a sequence of u8: the fast path of any serde format.
    #[serde(with = "serde_bytes")]
    data: Vec<u8>,
}

fn pub_uds(s: &mut UnixStream, payload: usize, v: u8) -> std::io::Result<()> {
    // The copy path: build the message, serialize, write; the stamp precedes the serialization.
    let frame = UdsFrame {
        wall_ns: wall_ns(),
        data: vec![v; payload - 8],
    };
    let bytes = shared_types::codec::encode(&frame).map_err(std::io::Error::other)?;
    s.write_all(&(bytes.len() as u64).to_le_bytes())?;
    s.write_all(&bytes)
}

fn sub_uds(path: &str, count: usize) -> Result<Vec<u64>, String> {
    let mut s = UnixStream::connect(path).map_err(|e| format!("connecting {path}: {e}"))?;
    let mut out = Vec::with_capacity(count);
    let mut len = [0u8; 8];
    let mut buf = Vec::new();
    let mut skipped = 0;
    while out.len() < count {
        s.read_exact(&mut len).map_err(|e| e.to_string())?;
        buf.resize(u64::from_le_bytes(len) as usize, 0);
        s.read_exact(&mut buf).map_err(|e| e.to_string())?;
        let f: UdsFrame = shared_types::codec::decode(&buf).map_err(|e| e.to_string())?;
        let now = wall_ns();
        std::hint::black_box(f.data.len());
        // Skip the warm-up frames like the other transports do (their subscriber connects late).
        if skipped < count / 10 + 10 {
            skipped += 1;
            continue;
        }
        out.push(now.saturating_sub(f.wall_ns));
    }
    Ok(out)
}
