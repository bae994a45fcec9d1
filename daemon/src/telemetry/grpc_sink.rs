//! `--rerun serve`, `connect` and `spawn` without LZ4 (`--rerun-compression off`).
//!
//! Rerun 0.36's own serving sink LZ4-compresses every message on its way into the
//! server's history, and its gRPC client compresses everything it sends; neither can be
//! turned off from the SDK's sinks. On the daemon's per-frame maps that CPU is taken from
//! inference when the engine keeps every core busy.
//!
//! [`UncompressedGrpcSink`] sends through Rerun's gRPC client with compression off.
//! [`UncompressedServer`] hosts Rerun's gRPC server (the same service, history and
//! web-viewer endpoints as `serve_grpc`) on a thread of its own, and the daemon's
//! recording reaches it through such a client over loopback. That path (protobuf, HTTP/2,
//! two copies through the kernel, decoding in the server) costs less than LZ4 did
//! (docs/rerun.md, "Overhead"). Viewers receive the messages uncompressed, more bytes; `--rerun-compression lz4` keeps Rerun's own sinks
//! for remote viewers on slow links.

use std::net::{IpAddr, Ipv4Addr, SocketAddr, TcpListener};
use std::thread::JoinHandle;
use std::time::Duration;

use rerun::external::re_grpc_client::write::{Client, GrpcFlushError, Options};
use rerun::external::re_grpc_server;
use rerun::external::re_log_encoding::rrd::Compression;
use rerun::external::re_uri::{Origin, ProxyUri, Scheme};
use rerun::log::LogMsg;
use rerun::sink::{LogSink, SinkFlushError};

/// Why the server could not start.
#[derive(Debug, thiserror::Error)]
pub enum GrpcServeError {
    #[error("`{bind_ip}:{port}` is not an address to serve Rerun on")]
    Address {
        bind_ip: String,
        port: u16,
        #[source]
        source: std::net::AddrParseError,
    },
    #[error("could not listen for Rerun viewers on {addr}")]
    Listen {
        addr: SocketAddr,
        #[source]
        source: std::io::Error,
    },
    #[error("could not start the thread that serves Rerun on {addr}")]
    Thread {
        addr: SocketAddr,
        #[source]
        source: std::io::Error,
    },
}

/// The proxy address in `url` (`rerun+http://HOST:PORT/proxy`), as Rerun's `connect` reads it.
pub fn proxy_uri(url: &str) -> Result<ProxyUri, rerun::RecordingStreamError> {
    match url.parse()? {
        rerun::external::re_uri::RedapUri::Proxy(uri) => Ok(uri),
        _ => Err(rerun::RecordingStreamError::NotAProxyEndpoint),
    }
}

/// A Rerun log sink that sends every message uncompressed to a gRPC proxy (a viewer or
/// a `rerun --serve-grpc` server). Messages wait in the client's queue while it connects.
pub struct UncompressedGrpcSink {
    client: Client,
}

impl UncompressedGrpcSink {
    /// Starts Rerun's gRPC client thread for `uri`; it keeps retrying until the proxy answers.
    pub fn new(uri: ProxyUri) -> Self {
        let options = Options {
            compression: Compression::Off,
            ..Options::default()
        };
        Self {
            client: Client::new(uri, options),
        }
    }
}

impl LogSink for UncompressedGrpcSink {
    fn send(&self, msg: LogMsg) {
        self.client.send_blocking(msg);
    }

    fn flush_blocking(&self, timeout: Duration) -> Result<(), SinkFlushError> {
        self.client
            .flush_blocking(timeout)
            .map_err(|err| match err {
                GrpcFlushError::Timeout { .. } => SinkFlushError::Timeout,
                err => SinkFlushError::failed(err.to_string()),
            })
    }
}

/// Rerun's gRPC server on a thread of its own (`scv-rerun-grpc`), and the sink that
/// feeds it. Dropping it flushes what is queued and stops the server.
pub struct UncompressedServer {
    sink: Option<UncompressedGrpcSink>,
    stop: re_grpc_server::shutdown::Signal,
    server: Option<JoinHandle<()>>,
}

impl UncompressedServer {
    /// Listens on `addr` (see [`listen_addr`]) and connects the sink to it over loopback (or
    /// the address itself when it names one interface). The server thread inherits the
    /// caller's scheduling priority.
    pub fn start(
        addr: SocketAddr,
        options: re_grpc_server::ServerOptions,
    ) -> Result<Self, GrpcServeError> {
        let (stop, shutdown) = re_grpc_server::shutdown::shutdown();
        let server = std::thread::Builder::new()
            .name("scv-rerun-grpc".to_owned())
            .spawn(move || serve(addr, options, shutdown))
            .map_err(|source| GrpcServeError::Thread { addr, source })?;
        Ok(Self {
            sink: Some(UncompressedGrpcSink::new(viewer_uri(addr))),
            stop,
            server: Some(server),
        })
    }
}

/// The address to serve on for `bind_ip:port`, checked by binding it once: a port in use is
/// an error now (naming the address), not a log line from the server later, and port 0 becomes
/// the free port the server then takes.
pub fn listen_addr(bind_ip: &str, port: u16) -> Result<SocketAddr, GrpcServeError> {
    let addr: SocketAddr =
        format!("{bind_ip}:{port}")
            .parse()
            .map_err(|source| GrpcServeError::Address {
                bind_ip: bind_ip.to_owned(),
                port,
                source,
            })?;
    TcpListener::bind(addr)
        .and_then(|listener| listener.local_addr())
        .map_err(|source| GrpcServeError::Listen { addr, source })
}

/// Where a viewer on this machine reaches a server listening on `addr`.
pub fn viewer_uri(addr: SocketAddr) -> ProxyUri {
    let target = if addr.ip().is_unspecified() {
        SocketAddr::new(IpAddr::V4(Ipv4Addr::LOCALHOST), addr.port())
    } else {
        addr
    };
    ProxyUri::new(Origin::from_scheme_and_socket_addr(
        Scheme::RerunHttp,
        target,
    ))
}

/// The server thread's body: a one-thread tokio runtime running Rerun's server until
/// `shutdown`.
fn serve(
    addr: SocketAddr,
    options: re_grpc_server::ServerOptions,
    shutdown: re_grpc_server::shutdown::Shutdown,
) {
    let runtime = match tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
    {
        Ok(runtime) => runtime,
        Err(err) => {
            eprintln!("scvd: warning: could not start the Rerun server on {addr}: {err}");
            return;
        }
    };
    if let Err(err) = runtime.block_on(re_grpc_server::serve(addr, options, shutdown)) {
        eprintln!("scvd: warning: the Rerun server on {addr} stopped: {err:#}");
    }
}

impl LogSink for UncompressedServer {
    fn send(&self, msg: LogMsg) {
        if let Some(sink) = &self.sink {
            sink.send(msg);
        }
    }

    fn flush_blocking(&self, timeout: Duration) -> Result<(), SinkFlushError> {
        match &self.sink {
            Some(sink) => sink.flush_blocking(timeout),
            None => Ok(()),
        }
    }
}

impl Drop for UncompressedServer {
    fn drop(&mut self) {
        if let Some(sink) = self.sink.take() {
            // What the recording has handed over reaches the server's history first.
            sink.flush_blocking(Duration::from_secs(5)).ok();
        }
        self.stop.stop();
        if let Some(server) = self.server.take() {
            server.join().ok();
        }
    }
}
