//! Carrying out the session's [`FrameSend`]: encode on a blocking thread,
//! shard for datagrams or write one uni stream, and report back as
//! [`LinkEvent`]s. What to send and how was decided by the session.

use std::sync::Arc;
use std::time::Duration;

use bytes::Bytes;
use link_io::MonotonicClock;
use protocol::frame_fec;
use protocol::messages::RoverMessage;
use protocol::session::{FrameCarrier, FrameSend};
use protocol::wire;
use tokio::sync::{mpsc, oneshot};

use super::{Captured, LinkEvent, Live};

/// A frame encoded for its carrier.
enum Encoded {
    Stream(Vec<u8>),
    Datagrams(Vec<Bytes>),
}

/// Encodes a frame, stamps it and prepares it for the carrier the session
/// chose (blocking: runs the codec).
fn encode_for(captured: &Captured, send: &FrameSend, clock: MonotonicClock) -> Result<Encoded, String> {
    let mut cf = crate::cloud::encode_frame(&captured.frame, send.codec, send.decimation).map_err(|e| e.to_string())?;
    cf.capture_us = captured.at_us;
    cf.sent_us = clock.now_us();
    let bytes = wire::encode_frame_stream(&cf).map_err(|e| e.to_string())?;
    match &send.carrier {
        FrameCarrier::Datagrams { shard_bytes, .. } => {
            let recoveries = send.carrier.recovery_shards(bytes.len());
            match frame_fec::shard_frame(cf.sequence, &bytes, *shard_bytes, recoveries) {
                Ok(chunks) => chunks
                    .into_iter()
                    .map(|c| wire::encode_rover(&RoverMessage::FrameChunk(c)).map(Bytes::from).map_err(|e| e.to_string()))
                    .collect::<Result<_, _>>()
                    .map(Encoded::Datagrams),
                // Too large for datagrams (or too many shards for a small path MTU): a stream takes it.
                Err(e) => {
                    tracing::debug!(seq = cf.sequence, error = %e, "frame goes on a stream");
                    Ok(Encoded::Stream(bytes))
                }
            }
        }
        FrameCarrier::Stream => Ok(Encoded::Stream(bytes)),
    }
}

/// Encodes and sends one frame. Reports `FrameDone` once the frame is written
/// into the transport (the next frame may start then: the send window, not an
/// RTT, paces frames). A stream frame the station has not acknowledged by
/// `deadline` is reset (`FrameExpired`); datagrams are never retransmitted,
/// so a datagram frame is done once queued.
pub(super) fn start_frame_send(live: &mut Live, captured: Arc<Captured>, send: FrameSend, clock: MonotonicClock, ev_tx: mpsc::UnboundedSender<(u64, LinkEvent)>) {
    let (cancel_tx, cancel_rx) = oneshot::channel();
    let seq = send.sequence;
    let deadline_us = send.deadline_us;
    let conn = live.conn.clone();
    let generation = live.generation;
    live.in_flight = Some((seq, cancel_tx));
    let t = tokio::spawn(async move {
        let write = async {
            let c = captured.clone();
            let encoded = tokio::task::spawn_blocking(move || encode_for(&c, &send, clock))
                .await
                .map_err(|e| e.to_string())??;
            match encoded {
                Encoded::Datagrams(datagrams) => {
                    for d in datagrams {
                        // Queue what fits at once (one wake of the connection for many
                        // packets); then wait for room rather than evict this frame's own shards.
                        if conn.datagram_send_buffer_space() >= d.len() {
                            conn.send_datagram(d).map_err(|e| e.to_string())?;
                        } else {
                            conn.send_datagram_wait(d).await.map_err(|e| e.to_string())?;
                        }
                    }
                    Ok::<_, String>(None)
                }
                Encoded::Stream(bytes) => {
                    let mut s = conn.open_uni().await.map_err(|e| e.to_string())?;
                    s.write_all(&bytes).await.map_err(|e| e.to_string())?;
                    s.finish().map_err(|e| e.to_string())?;
                    Ok(Some(s))
                }
            }
        };
        let mut stream = tokio::select! {
            r = write => {
                let _ = ev_tx.send((generation, LinkEvent::FrameDone { seq, ok: r.as_ref().map(Option::is_none).map_err(Clone::clone) }));
                match r {
                    Ok(Some(s)) => s,
                    _ => return,
                }
            },
            // The session decided the frame is past its deadline; dropping the
            // write future stops queueing its datagrams or drops (resets) its stream.
            _ = cancel_rx => return,
        };
        let left = deadline_us.saturating_sub(clock.now_us());
        match tokio::time::timeout(Duration::from_micros(left), stream.stopped()).await {
            Ok(Ok(None)) => {}
            Ok(_) => {}
            Err(_) => {
                // Still not all acknowledged: the station would get it stale. Drop it.
                let _ = stream.reset(0u32.into());
                let _ = ev_tx.send((generation, LinkEvent::FrameExpired { seq }));
            }
        }
    });
    live.tasks.retain(|t| !t.is_finished());
    live.tasks.push(t);
}

