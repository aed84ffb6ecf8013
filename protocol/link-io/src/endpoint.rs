//! QUIC endpoints on UDP sockets sized for frame bursts.

use std::net::SocketAddr;

/// Binds a QUIC endpoint (a server when `server` is given) on a UDP socket
/// whose kernel buffers are raised to `buffer_bytes`, best effort: the kernel
/// caps them at `net.core.rmem_max` / `wmem_max`, which is logged.
/// `endpoint` defaults to quinn's (a random stateless-reset key).
pub fn bind_endpoint(
    addr: SocketAddr,
    server: Option<quinn::ServerConfig>,
    endpoint: Option<quinn::EndpointConfig>,
    buffer_bytes: usize,
) -> std::io::Result<quinn::Endpoint> {
    let socket = bind_udp(addr, buffer_bytes)?;
    quinn::Endpoint::new(endpoint.unwrap_or_default(), server, socket, std::sync::Arc::new(quinn::TokioRuntime))
}

/// Binds a UDP socket whose kernel receive buffer is raised to `buffer_bytes`,
/// best effort (the kernel caps it at `net.core.rmem_max`, which is logged):
/// a frame is a burst of a hundred datagrams, and the 208 KiB default drops
/// the end of one whenever the reader is a few milliseconds late.
pub fn bind_udp(addr: SocketAddr, buffer_bytes: usize) -> std::io::Result<std::net::UdpSocket> {
    let socket = std::net::UdpSocket::bind(addr)?;
    let sock = socket2::SockRef::from(&socket);
    let _ = sock.set_recv_buffer_size(buffer_bytes);
    // Linux reports twice what it granted (its bookkeeping included).
    let got = sock.recv_buffer_size().unwrap_or(0) / 2;
    if got < buffer_bytes {
        tracing::warn!(%addr, asked_kib = buffer_bytes / 1024, got_kib = got / 1024,
            "UDP receive buffer capped by the kernel (raise net.core.rmem_max): frame bursts may be dropped");
    }
    Ok(socket)
}
