//! How the next frame goes out, decided by the session: its codec and
//! decimation (the degradation level), its deadline, and its carrier —
//! Reed–Solomon-coded datagrams with recovery shards sized for the measured
//! loss, or a stream when datagrams are off, unavailable or too small. The
//! I/O layer reports the path ([`PathInfo`]) and carries out [`FrameSend`].

use serde::{Deserialize, Serialize};

use crate::frame_fec::{self, FecParams, LossEstimate};
use crate::messages::CodecId;

/// How frames are carried to the station (`[link] frame_transport`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FrameTransport {
    /// QUIC datagrams with Reed–Solomon recovery shards: no retransmission waits.
    #[default]
    Datagrams,
    /// One reliable uni stream per frame: retransmits lost packets (a round trip each).
    Stream,
}

/// The rover's frame carriage settings (from `[link]`).
#[derive(Debug, Clone, PartialEq)]
pub struct FrameCarriage {
    pub transport: FrameTransport,
    pub fec: FecParams,
    /// Datagrams are switched on in this end's transport (`transport.datagrams`);
    /// off means streams for frames too.
    pub datagrams_enabled: bool,
}

impl Default for FrameCarriage {
    fn default() -> Self {
        FrameCarriage { transport: FrameTransport::Datagrams, fec: FecParams::default(), datagrams_enabled: true }
    }
}

/// What the I/O layer knows of the QUIC path when a frame starts.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct PathInfo {
    /// The largest datagram the peer takes now (None: no datagrams on this connection).
    pub max_datagram_size: Option<usize>,
    /// The connection's packet counters so far.
    pub sent_packets: u64,
    pub lost_packets: u64,
}

/// How one frame is to be sent ([`super::RoverSession::start_frame`]).
#[derive(Debug, Clone, PartialEq)]
pub struct FrameSend {
    pub sequence: u64,
    pub codec: CodecId,
    pub decimation: u32,
    /// Give the frame up if it is not through by then (rover clock, µs).
    pub deadline_us: u64,
    pub carrier: FrameCarrier,
}

/// The carrier chosen for one frame.
#[derive(Debug, Clone, PartialEq)]
pub enum FrameCarrier {
    /// One uni stream, reset when not acknowledged by the deadline.
    Stream,
    /// Shards of `shard_bytes`, plus recovery shards for packet loss `loss`
    /// of burstiness `burst` ([`LossEstimate::correlation`]).
    Datagrams { shard_bytes: usize, loss: f64, burst: f64, fec: FecParams },
}

impl FrameCarrier {
    /// Recovery shards for a frame of `frame_bytes` (0 on a stream).
    pub fn recovery_shards(&self, frame_bytes: usize) -> usize {
        match self {
            FrameCarrier::Stream => 0,
            FrameCarrier::Datagrams { shard_bytes, loss, burst, fec } => frame_fec::recovery_count(frame_bytes.div_ceil(*shard_bytes), *loss, *burst, fec),
        }
    }
}

impl FrameCarriage {
    /// The carrier for the next frame on `path`, updating the loss estimate.
    pub(super) fn choose(&self, path: PathInfo, estimate: &mut LossEstimate) -> FrameCarrier {
        let shard_bytes = path.max_datagram_size.and_then(frame_fec::shard_bytes_for);
        match (self.transport, self.datagrams_enabled, shard_bytes) {
            (FrameTransport::Datagrams, true, Some(shard_bytes)) => {
                // Before any measurement, the floor recovery_count applies anyway.
                let loss = estimate.update(path.sent_packets, path.lost_packets).unwrap_or(self.fec.loss_floor);
                FrameCarrier::Datagrams { shard_bytes, loss, burst: estimate.correlation(), fec: self.fec.clone() }
            }
            _ => FrameCarrier::Stream,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const PATH: PathInfo = PathInfo { max_datagram_size: Some(1200), sent_packets: 0, lost_packets: 0 };

    #[test]
    fn datagrams_when_wanted_enabled_and_big_enough_else_a_stream() {
        let c = FrameCarriage::default();
        let mut loss = LossEstimate::default();
        assert!(matches!(c.choose(PATH, &mut loss), FrameCarrier::Datagrams { shard_bytes: 1168, .. }));
        assert_eq!(c.choose(PathInfo { max_datagram_size: None, ..PATH }, &mut loss), FrameCarrier::Stream);
        assert_eq!(c.choose(PathInfo { max_datagram_size: Some(40), ..PATH }, &mut loss), FrameCarrier::Stream);
        let off = FrameCarriage { datagrams_enabled: false, ..FrameCarriage::default() };
        assert_eq!(off.choose(PATH, &mut loss), FrameCarrier::Stream);
        let stream = FrameCarriage { transport: FrameTransport::Stream, ..FrameCarriage::default() };
        assert_eq!(stream.choose(PATH, &mut loss), FrameCarrier::Stream);
    }

    #[test]
    fn recovery_grows_with_measured_loss() {
        let c = FrameCarriage::default();
        let mut loss = LossEstimate::default();
        let clean = c.choose(PathInfo { sent_packets: 1000, lost_packets: 0, ..PATH }, &mut loss);
        let lossy = c.choose(PathInfo { sent_packets: 11_000, lost_packets: 2_000, ..PATH }, &mut loss);
        let frame = 40 * 1168;
        assert!(lossy.recovery_shards(frame) > clean.recovery_shards(frame), "{lossy:?} vs {clean:?}");
        assert_eq!(FrameCarrier::Stream.recovery_shards(frame), 0);
        assert!(clean.recovery_shards(frame) >= c.fec.min_recovery as usize);
    }
}
