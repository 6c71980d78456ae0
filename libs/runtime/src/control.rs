//! The orchestrator's control channel: an iceoryx2 request-response service carrying the typed
//! control protocol of `shared_types::control` as JSON text, used by `orchestrator status | stop |
//! swap` to talk to a running orchestrator.

use crate::domain::Domain;
use crate::error::{Error, Result, ipc, ipc_detail};
use iceoryx2::prelude::*;
use shared_types::control::{ControlReply, ControlRequest};
use shared_types::messages::ControlText;
use shared_types::topics::ORCHESTRATOR_CONTROL;
use std::time::{Duration, Instant};

type Factory = iceoryx2::service::port_factory::request_response::PortFactory<
    ipc::Service,
    ControlText,
    (),
    ControlText,
    (),
>;

fn factory(node: &Node<ipc::Service>, create: bool) -> Result<Factory> {
    let name =
        ServiceName::new(ORCHESTRATOR_CONTROL).map_err(|e| Error::Setting(format!("{e:?}")))?;
    let b = node
        .service_builder(&name)
        .request_response::<ControlText, ControlText>()
        .max_servers(1)
        .max_clients(8)
        .max_active_requests_per_client(2)
        .max_response_buffer_size(2);
    if create {
        b.create().map_err(ipc(
            "creating the orchestrator control channel (is another orchestrator running on this domain?)",
        ))
    } else {
        b.open()
            .map_err(ipc("opening the orchestrator control channel"))
    }
}

/// Server side, polled by the orchestrator's supervision loop.
pub struct ControlServer {
    _node: Node<ipc::Service>,
    _factory: Factory,
    server: iceoryx2::port::server::Server<ipc::Service, ControlText, (), ControlText, ()>,
}

impl ControlServer {
    pub fn new(domain: &Domain) -> Result<Self> {
        let node = domain.node("orchestrator-control")?;
        // A dead orchestrator's channel may outlive it while a client still holds it open: a
        // successor opens it instead. The single server port (max_servers 1) stays the lock.
        let f = match factory(&node, true) {
            Ok(f) => f,
            Err(e) => factory(&node, false).map_err(|_| e)?,
        };
        let server = f.server_builder().create().map_err(ipc(
            "creating the control server (is another orchestrator running on this domain?)",
        ))?;
        Ok(Self {
            _node: node,
            _factory: f,
            server,
        })
    }

    /// Answers every pending request with `handle(request)`; a request that is not one of the
    /// protocol's is refused with the parse error.
    pub fn poll(&self, mut handle: impl FnMut(ControlRequest) -> ControlReply) -> Result<usize> {
        let mut n = 0;
        while let Some(req) = self
            .server
            .receive()
            .map_err(ipc("receiving a control request"))?
        {
            let reply = match serde_json::from_str::<ControlRequest>(&req.payload().text()) {
                Ok(r) => handle(r),
                Err(e) => ControlReply::Refused {
                    error: format!("bad request: {e}"),
                },
            };
            let msg = encode(&reply).unwrap_or_else(|e| {
                let refused = ControlReply::Refused {
                    error: e.to_string(),
                };
                encode(&refused).expect("a short refusal fits")
            });
            req.send_copy(msg)
                .map_err(ipc("sending a control response"))?;
            n += 1;
        }
        Ok(n)
    }
}

fn encode<T: serde::Serialize>(value: &T) -> Result<ControlText> {
    let text = serde_json::to_string(value).map_err(ipc("encoding a control message"))?;
    ControlText::new(&text).map_err(Error::Setting)
}

/// Sends one request to the orchestrator of `domain` and waits for its answer.
pub fn request(domain: &Domain, req: &ControlRequest, timeout: Duration) -> Result<ControlReply> {
    let node = domain.node("orchestrator-client")?;
    let f = factory(&node, false).map_err(|_| {
        Error::Setting(format!(
            "no orchestrator is running on domain '{}' (its control channel does not exist)",
            domain.name()
        ))
    })?;
    let client = f
        .client_builder()
        .create()
        .map_err(ipc("creating a control client"))?;
    let msg = encode(req)?;
    let pending = client
        .send_copy(msg)
        .map_err(ipc("sending the control request"))?;
    let t0 = Instant::now();
    loop {
        if let Some(r) = pending
            .receive()
            .map_err(ipc("receiving the control response"))?
        {
            let text = r.payload().text();
            return serde_json::from_str(&text)
                .map_err(ipc(format!("reading the orchestrator's answer '{text}'")));
        }
        if t0.elapsed() > timeout {
            return Err(ipc_detail(
                "waiting for the orchestrator",
                format!("no answer within {timeout:?}"),
            ));
        }
        std::thread::sleep(Duration::from_millis(2));
    }
}

/// Asks the orchestrator of `domain` to hot-swap `service`: the swap's id, or the orchestrator's
/// reason for refusing it.
pub fn start_swap(
    domain: &Domain,
    service: &str,
    bin: Option<&str>,
    set: &[String],
) -> Result<std::result::Result<u64, String>> {
    let req = ControlRequest::Swap {
        service: service.to_string(),
        bin: bin.map(str::to_string),
        set: set.to_vec(),
    };
    Ok(match request(domain, &req, Duration::from_secs(3))? {
        ControlReply::SwapStarted { swap_id } => Ok(swap_id),
        ControlReply::Refused { error } => Err(error),
        other => Err(format!("unexpected answer {other:?}")),
    })
}

/// How swap `swap_id` ended, if it did: (the new instance is the service, what happened).
pub fn swap_result(domain: &Domain, swap_id: u64) -> Result<Option<(bool, String)>> {
    match request(
        domain,
        &ControlRequest::SwapStatus { swap_id },
        Duration::from_secs(3),
    )? {
        ControlReply::SwapDone {
            swapped, message, ..
        } => Ok(Some((swapped, message))),
        ControlReply::SwapPending { .. } => Ok(None),
        other => Err(ipc_detail(
            format!("asking for swap {swap_id}"),
            format!("{other:?}"),
        )),
    }
}

/// Waits up to `timeout` for swap `swap_id` to end, asking every 50 ms.
pub fn wait_for_swap(domain: &Domain, swap_id: u64, timeout: Duration) -> Result<(bool, String)> {
    let t0 = Instant::now();
    loop {
        std::thread::sleep(Duration::from_millis(50));
        if let Some(end) = swap_result(domain, swap_id)? {
            return Ok(end);
        }
        if t0.elapsed() > timeout {
            return Err(ipc_detail(
                format!("waiting for swap {swap_id}"),
                format!("it did not end within {timeout:?}"),
            ));
        }
    }
}
