//! The control stream both ends keep open beside the datagrams: a writer task
//! (length-prefixed, bounded queue), a reader task (records decoded into
//! events) and the datagram-or-stream send of small messages.

use std::future::Future;

use bytes::Bytes;
use protocol::wire::{self, WireError};
use tokio::sync::mpsc;
use tokio::task::JoinHandle;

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

