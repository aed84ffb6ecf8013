//! One dial: QUIC handshake, then Hello → HelloReply on the control stream.
//! An attempt with no answer at all is given up early (`dial_answer_ms`), so a
//! station that comes back is found at once rather than after quinn's backoff.

use std::future::Future;
use std::net::SocketAddr;
use std::pin::Pin;
use std::time::Duration;

use link_io::control::{RecordStream, StreamEnd};
use protocol::messages::{Hello, HelloReply, RoverMessage, StationMessage};
use protocol::wire;

pub(super) struct Dialed {
    pub(super) conn: quinn::Connection,
    pub(super) send: quinn::SendStream,
    pub(super) control: RecordStream,
    pub(super) reply: HelloReply,
}

pub(super) async fn dial(
    endpoint: quinn::Endpoint,
    cfg: quinn::ClientConfig,
    addr: SocketAddr,
    server_name: String,
    hello: Hello,
    answer_within: Duration,
) -> Result<Dialed, DialError> {
    let mut connecting = endpoint.connect_with(cfg, addr, &server_name).map_err(|e| e.to_string())?;
    // quinn retransmits an unanswered Initial with exponential backoff, so an
    // attempt made while the station was down (or the radio out) would find it
    // back late: an attempt with no answer at all is given up early and redialed.
    match tokio::time::timeout(answer_within, connecting.handshake_data()).await {
        Err(_) => return Err(DialError::Unanswered(answer_within)),
        Ok(Err(e)) => return Err(e.to_string().into()),
        Ok(Ok(_)) => {}
    }
    let conn = connecting.await.map_err(|e| e.to_string())?;
    let (mut send, recv) = conn.open_bi().await.map_err(|e| e.to_string())?;
    let hello = wire::encode_rover(&RoverMessage::Hello(hello)).map_err(|e| e.to_string())?;
    send.write_all(&wire::length_prefixed(&hello)).await.map_err(|e| e.to_string())?;
    let mut control = RecordStream::new(recv);
    let rec = control.next_record().await.map_err(|e| match e {
        StreamEnd::Finished => "station closed the control stream before replying".to_string(),
        e => e.to_string(),
    })?;
    match wire::decode_station(&rec).map_err(|e| e.to_string())? {
        StationMessage::HelloReply(reply) => Ok(Dialed { conn, send, control, reply }),
        _ => Err("station's first message is not a HelloReply".into()),
    }
}

/// Why a dial failed: no answer at all (redial soon), or anything else (back off).
#[derive(Debug)]
pub(super) enum DialError {
    Unanswered(Duration),
    Failed(String),
}

impl From<String> for DialError {
    fn from(s: String) -> Self {
        DialError::Failed(s)
    }
}

impl From<&str> for DialError {
    fn from(s: &str) -> Self {
        DialError::Failed(s.into())
    }
}

impl std::fmt::Display for DialError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            DialError::Unanswered(d) => write!(f, "no answer from the station within {} ms", d.as_millis()),
            DialError::Failed(s) => f.write_str(s),
        }
    }
}

pub(super) type DialFuture = Pin<Box<dyn Future<Output = Result<Dialed, DialError>> + Send>>;

