//! The orchestrator's control channel: an iceoryx2 request-response service carrying JSON text,
//! used by `orchestrator status | stop | swap` to talk to a running orchestrator.

use crate::domain::Domain;
use crate::error::{Error, Result, ipc};
use iceoryx2::prelude::*;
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
        ServiceName::new(ORCHESTRATOR_CONTROL).map_err(|e| Error::Config(format!("{e:?}")))?;
    let b = node
        .service_builder(&name)
        .request_response::<ControlText, ControlText>()
        .max_servers(1)
        .max_clients(8)
        .max_active_requests_per_client(2)
        .max_response_buffer_size(2);
    if create {
        b.create().map_err(|e| Error::Ipc {
            what: "creating the orchestrator control channel".into(),
            detail: format!("{e:?} (is another orchestrator running on this domain?)"),
        })
    } else {
        b.open().map_err(|e| Error::Ipc {
            what: "opening the orchestrator control channel".into(),
            detail: format!("{e:?}"),
        })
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
        let f = factory(&node, true)?;
        let server = f
            .server_builder()
            .create()
            .map_err(ipc("creating the control server"))?;
        Ok(Self {
            _node: node,
            _factory: f,
            server,
        })
    }

    /// Answers every pending request with `handle(request_text) -> response_text`.
    pub fn poll(&self, mut handle: impl FnMut(&str) -> String) -> Result<usize> {
        let mut n = 0;
        while let Some(req) = self
            .server
            .receive()
            .map_err(ipc("receiving a control request"))?
        {
            let text = req.payload().text();
            let resp = handle(&text);
            let msg = ControlText::new(&resp).unwrap_or_else(|e| {
                ControlText::new(&format!("{{\"error\":\"{e}\"}}")).expect("short")
            });
            req.send_copy(msg)
                .map_err(ipc("sending a control response"))?;
            n += 1;
        }
        Ok(n)
    }
}

/// Sends one request to the orchestrator of `domain` and waits for its answer.
pub fn request(domain: &Domain, text: &str, timeout: Duration) -> Result<String> {
    let node = domain.node("orchestrator-client")?;
    let f = factory(&node, false).map_err(|_| {
        Error::Config(format!(
            "no orchestrator is running on domain '{}' (its control channel does not exist)",
            domain.name()
        ))
    })?;
    let client = f
        .client_builder()
        .create()
        .map_err(ipc("creating a control client"))?;
    let msg = ControlText::new(text).map_err(Error::Config)?;
    let pending = client
        .send_copy(msg)
        .map_err(ipc("sending the control request"))?;
    let t0 = Instant::now();
    loop {
        if let Some(r) = pending
            .receive()
            .map_err(ipc("receiving the control response"))?
        {
            return Ok(r.payload().text());
        }
        if t0.elapsed() > timeout {
            return Err(Error::Ipc {
                what: "waiting for the orchestrator".into(),
                detail: format!("no answer within {timeout:?}"),
            });
        }
        std::thread::sleep(Duration::from_millis(2));
    }
}
