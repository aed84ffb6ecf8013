//! The I/O edge of the link that both ends share: reading the pairing PEM
//! files, the monotonic clock the sans-IO sessions are driven by, and the
//! control-stream tasks (length-prefixed writer and record reader) and the
//! datagram-or-stream send that rover and station run alike.
//!
//! `protocol::session::quic` stays sans-IO (it parses PEM bytes); this is the
//! one place that touches the filesystem and `Instant::now()` for it. The
//! station uses it too (`ground-station` already depends on this crate).

use std::future::Future;
use std::net::SocketAddr;
use std::path::Path;
use std::time::{Duration, Instant};

use bytes::Bytes;
use protocol::session::quic::{Identity, QuicConfigError, TlsFiles};
use protocol::wire::{self, WireError};
use tokio::sync::mpsc;
use tokio::task::JoinHandle;

/// Reads and parses one end's PEM files; errors name the file at fault.
pub fn read_pem_files(files: &TlsFiles) -> Result<Identity, QuicConfigError> {
    let read = |path: &Path| {
        std::fs::read(path).map_err(|e| QuicConfigError::File { path: path.display().to_string(), detail: e.to_string() })
    };
    let (cert, key, ca) = (read(&files.cert)?, read(&files.key)?, read(&files.ca_cert)?);
    Identity::from_pem(&cert, &key, &ca).map_err(|e| match e {
        QuicConfigError::Pem { part, detail } => {
            QuicConfigError::File { path: files.path_of(part).display().to_string(), detail }
        }
        other => other,
    })
}

/// Reads the PEM files and checks the identity can work for `role` now
/// (`protocol::session::pki`): errors name the file at fault; returns the
/// identity and any warnings (a certificate close to expiry).
pub fn load_checked_identity(files: &TlsFiles, role: protocol::session::pki::Role<'_>) -> Result<(Identity, Vec<String>), QuicConfigError> {
    let id = read_pem_files(files)?;
    let warnings = id.check(role, rustls::pki_types::UnixTime::now()).map_err(|e| match e {
        QuicConfigError::Pem { part, detail } => QuicConfigError::File { path: files.path_of(part).display().to_string(), detail },
        other => other,
    })?;
    Ok((id, warnings))
}

/// A monotonic microsecond clock from an arbitrary origin: the `now_us` the
/// sessions are driven by. Each process has its own; Ping/Pong relates them.
#[derive(Debug, Clone, Copy)]
pub struct MonotonicClock {
    origin: Instant,
}

impl Default for MonotonicClock {
    fn default() -> Self {
        Self::new()
    }
}

impl MonotonicClock {
    pub fn new() -> Self {
        // Start at 1 s so that "time zero" never coincides with a real event.
        MonotonicClock { origin: Instant::now() - Duration::from_secs(1) }
    }
    pub fn now_us(&self) -> u64 {
        self.origin.elapsed().as_micros() as u64
    }
    /// The Instant of a clock reading (for timers).
    pub fn instant_at(&self, us: u64) -> Instant {
        self.origin + Duration::from_micros(us)
    }
}

/// Rate limit for warnings a peer can trigger at will (refused connections,
/// rejected commands): the first one in each interval is logged, with how many
/// were suppressed since the last one logged. Pure logic on a caller's clock.
#[derive(Debug, Clone)]
pub struct LogLimiter {
    interval_us: u64,
    next_us: u64,
    suppressed: u64,
}

impl LogLimiter {
    pub fn new(interval_us: u64) -> Self {
        LogLimiter { interval_us, next_us: 0, suppressed: 0 }
    }
    /// `Some(suppressed)` when this event should be logged now, else `None` (counted).
    pub fn allow(&mut self, now_us: u64) -> Option<u64> {
        if now_us >= self.next_us {
            self.next_us = now_us.saturating_add(self.interval_us);
            Some(std::mem::take(&mut self.suppressed))
        } else {
            self.suppressed += 1;
            None
        }
    }
}

/// Starts the task that writes one end's control stream: each message sent on
/// the returned channel goes out length-prefixed (`protocol::wire`). The
/// channel is bounded (64): a peer that stops reading loses messages (callers
/// `try_send`), the sender is never stalled by it. The task ends when the
/// stream fails or the channel closes.
pub fn spawn_control_writer(mut send: quinn::SendStream) -> (mpsc::Sender<Vec<u8>>, JoinHandle<()>) {
    let (tx, mut rx) = mpsc::channel::<Vec<u8>>(64);
    let task = tokio::spawn(async move {
        while let Some(b) = rx.recv().await {
            if send.write_all(&wire::length_prefixed(&b)).await.is_err() {
                return;
            }
        }
    });
    (tx, task)
}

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
    let socket = std::net::UdpSocket::bind(addr)?;
    let sock = socket2::SockRef::from(&socket);
    let _ = sock.set_recv_buffer_size(buffer_bytes);
    // Linux reports twice what it granted (its bookkeeping included).
    let got = sock.recv_buffer_size().unwrap_or(0) / 2;
    if got < buffer_bytes {
        tracing::warn!(%addr, asked_kib = buffer_bytes / 1024, got_kib = got / 1024,
            "UDP receive buffer capped by the kernel (raise net.core.rmem_max): frame bursts may be dropped");
    }
    quinn::Endpoint::new(endpoint.unwrap_or_default(), server, socket, std::sync::Arc::new(quinn::TokioRuntime))
}

/// Sends one encoded message as a datagram when `prefer_datagram`, the peer
/// takes datagrams and it fits; otherwise queues it on the control stream
/// (dropped if the writer's queue is full).
pub fn send_datagram_or_control(conn: &quinn::Connection, control: &mpsc::Sender<Vec<u8>>, bytes: Vec<u8>, prefer_datagram: bool) {
    // Only into free buffer space: a full buffer holds frame shards, and
    // `send_datagram` would evict the oldest of them to make room.
    if prefer_datagram
        && conn.max_datagram_size().is_some_and(|m| m >= bytes.len())
        && conn.datagram_send_buffer_space() >= bytes.len()
        && conn.send_datagram(Bytes::from(bytes.clone())).is_ok()
    {
        return;
    }
    let _ = control.try_send(bytes);
}

/// The receiving half of a control stream, as length-prefixed records.
pub struct RecordStream {
    recv: quinn::RecvStream,
    reader: wire::FrameReader,
    buf: Vec<u8>,
}

/// Why a [`RecordStream`] has no more records.
#[derive(Debug)]
pub enum StreamEnd {
    /// The framing is broken: nothing after this can be trusted.
    Framing(WireError),
    /// The peer finished the stream.
    Finished,
    /// Reading failed (connection lost, stream reset).
    Read(quinn::ReadError),
}

impl std::fmt::Display for StreamEnd {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            StreamEnd::Framing(e) => e.fmt(f),
            StreamEnd::Finished => f.write_str("stream finished"),
            StreamEnd::Read(e) => e.fmt(f),
        }
    }
}

impl RecordStream {
    pub fn new(recv: quinn::RecvStream) -> Self {
        RecordStream { recv, reader: wire::FrameReader::new(), buf: vec![0u8; 8192] }
    }

    /// The next complete record, reading from the stream as needed.
    pub async fn next_record(&mut self) -> Result<Vec<u8>, StreamEnd> {
        loop {
            if let Some(rec) = self.reader.next_record().map_err(StreamEnd::Framing)? {
                return Ok(rec);
            }
            match self.recv.read(&mut self.buf).await {
                Ok(Some(n)) => self.reader.push(&self.buf[..n]),
                Ok(None) => return Err(StreamEnd::Finished),
                Err(e) => return Err(StreamEnd::Read(e)),
            }
        }
    }
}

/// One thing a control-stream reader task saw.
#[derive(Debug)]
pub enum Record<M> {
    /// A record that decoded.
    Message(M),
    /// A record that did not decode; the framing is intact, so reading goes on.
    Malformed(WireError),
    /// The stream ended; this is the task's last report.
    End(StreamEnd),
}

/// Where a reader task delivers its events: a bounded channel (waiting for
/// room) or an unbounded one.
pub trait EventSink<E>: Send + Sync + 'static {
    /// Delivers `event`; false once nobody listens.
    fn deliver(&self, event: E) -> impl Future<Output = bool> + Send;
}

impl<E: Send + 'static> EventSink<E> for mpsc::Sender<E> {
    fn deliver(&self, event: E) -> impl Future<Output = bool> + Send {
        async move { self.send(event).await.is_ok() }
    }
}

impl<E: Send + 'static> EventSink<E> for mpsc::UnboundedSender<E> {
    fn deliver(&self, event: E) -> impl Future<Output = bool> + Send {
        std::future::ready(self.send(event).is_ok())
    }
}

/// Starts the task that reads a control stream: each record is decoded with
/// `decode`, turned into an event by `event` (None: nothing to report) and
/// delivered to `sink`. The task ends after the stream ends (reported as
/// [`Record::End`]) or once the sink has no listener.
pub fn spawn_record_reader<M, E>(
    mut control: RecordStream,
    decode: fn(&[u8]) -> Result<M, WireError>,
    sink: impl EventSink<E>,
    mut event: impl FnMut(Record<M>) -> Option<E> + Send + 'static,
) -> JoinHandle<()>
where
    M: Send + 'static,
    E: Send + 'static,
{
    tokio::spawn(async move {
        loop {
            let (record, last) = match control.next_record().await {
                Ok(rec) => (decode(&rec).map_or_else(Record::Malformed, Record::Message), false),
                Err(end) => (Record::End(end), true),
            };
            if let Some(e) = event(record) {
                if !sink.deliver(e).await {
                    return;
                }
            }
            if last {
                return;
            }
        }
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn log_limiter_logs_one_per_interval_and_counts_the_rest() {
        let mut l = LogLimiter::new(1_000);
        assert_eq!(l.allow(5_000), Some(0));
        assert_eq!(l.allow(5_500), None);
        assert_eq!(l.allow(5_999), None);
        assert_eq!(l.allow(6_000), Some(2));
        assert_eq!(l.allow(9_000), Some(0));
    }

    #[test]
    fn missing_and_bad_files_are_named() {
        let f = TlsFiles { ca_cert: "/nonexistent/ca.pem".into(), cert: "/nonexistent/c.pem".into(), key: "/nonexistent/k.pem".into() };
        let e = read_pem_files(&f).err().unwrap().to_string();
        assert!(e.contains("/nonexistent/c.pem"), "{e}");

        // Readable files that are not PEM: the parse error names the file it came from.
        let dir = tempfile::tempdir().unwrap();
        let junk = |name: &str| {
            let p = dir.path().join(name);
            std::fs::write(&p, b"not pem").unwrap();
            p
        };
        let f = TlsFiles { ca_cert: junk("ca.pem"), cert: junk("cert.pem"), key: junk("cert.key") };
        let e = read_pem_files(&f).err().unwrap();
        let want = f.cert.display().to_string();
        assert!(matches!(&e, QuicConfigError::File { path, detail } if *path == want && detail.contains("no certificate")), "{e}");
    }

    #[test]
    fn clock_is_monotonic_and_maps_back_to_instants() {
        let c = MonotonicClock::new();
        let a = c.now_us();
        assert!(a >= 1_000_000, "starts at 1 s, got {a}");
        let b = c.now_us();
        assert!(b >= a);
        let at = c.instant_at(b);
        assert!(at <= Instant::now());
        assert_eq!(c.instant_at(a + 1000) - c.instant_at(a), Duration::from_micros(1000));
    }
}
