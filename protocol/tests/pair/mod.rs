//! A deterministic two-party harness for the link sessions, on virtual time.
//!
//! [`Pair`] joins a [`RoverSession`] and a [`StationSession`] (the sans-IO
//! state machines that make every decision of the link) with two in-memory
//! directed links, and drives them the way the real async loops do
//! (`rover-agent/src/link/mod.rs` `run_agent_with` and
//! `ground-station/src/link/connection.rs` `run_connection`): it replaces the
//! sockets, tasks and clocks, never the decisions. The idea is quinn-proto's
//! test `Pair`, written for this protocol.
//!
//! What is modelled, and why:
//! - **One virtual clock** (`now`, µs). Each end sees only its own clock:
//!   `rover clock = now + rover offset`, `station clock = now + station
//!   offset`, so the clock-offset estimation is really exercised.
//! - **Links** ([`Link`], one per direction): a sender queue in front of a
//!   wire of optional bandwidth (control messages go before frame data, as
//!   QUIC interleaves its control stream with bulk data), then base latency
//!   plus uniform jitter (which also reorders), independent loss,
//!   duplication and blackouts (everything *sent* inside one is lost).
//!   Datagrams (commands, pings, pongs, frame shards) are lossy; the control
//!   stream (hello, reply, telemetry) and frame streams are reliable: a loss
//!   costs a retransmission round trip, a blackout delays delivery to its
//!   end, and the control stream stays in order.
//! - **Real bytes**: every message is encoded with `protocol::wire` and decoded
//!   at the receiver; frames are real depth-codec payloads, sharded with
//!   `frame_fec::shard_frame` when the session picks datagrams and rebuilt
//!   with a `FrameAssembler` at the station.
//! - **Connections** are numbered (generations). A dial is a QUIC Initial
//!   and its answer (lossy, no retransmission within `dial_answer_ms`, as
//!   quinn's first PTO is later than that), then Hello and HelloReply on the
//!   control stream; each accepted Hello makes a fresh `StationSession`.
//!   Packets of an older connection are dropped at the receiver, as QUIC
//!   would. A rover that gives a connection up sends a (lossy) close.
//! - **Camera**: a frame every 1/fps s; the latest frame waits in a one-frame
//!   slot (the agent's `watch` slot) until the session lets it start.
//! - **Encoder**: a frame's shards are queued `encode_us` after it starts; it
//!   is "written" (`on_frame_sent`) when its last byte has left the wire.
//! - **Processor**: takes `poll_job` jobs and finishes them after
//!   `processing_us` with a caller-supplied decision function.
//!
//! Each side is polled only when one of its own events happens or its
//! `next_wakeup_us` is reached, never "just in case" (the agent's periodic
//! re-apply of the drive output is left out on purpose): a deadline the
//! session forgets to put in `next_wakeup_us` shows up as a late stop.
//! A session asking to be woken at or before the instant it was just polled
//! at, twice in a row, would make the real loop spin; the harness records
//! that ([`Spin`]) and polls it every [`SPIN_POLL_US`] until it stops asking.
//!
//! Everything is deterministic for a seed: no threads, no sleeps, no wall
//! clock, and ties between events are broken by the order they were scheduled.

// Not every test uses every part of the harness.
#![allow(dead_code)]

use std::cmp::Ordering;
use std::collections::{BinaryHeap, HashMap, HashSet, VecDeque};
use std::fmt::Write as _;

use protocol::camera::{DepthImage, Extrinsics, Intrinsics};
use protocol::depth_codec;
use protocol::frame_fec::{self, AssemblerStats, FrameAssembler};
use protocol::messages::{CloudFrame, CodecId, FrameChunk, Hello, HelloReply, RoverMessage, StationMessage, SteerCommand, Twist, PROTOCOL_VERSION};
use protocol::session::{
    answer_ping, CommandReject, DriveOutput, FrameAction, FrameCarriage, FrameCarrier, FrameJob, JobOutcome, PathInfo, RoverLinkState, RoverSession,
    RoverSessionConfig, Skipped, StationSession, StationSessionConfig,
};
use protocol::wire;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

pub const MS: u64 = 1_000;
pub const SEC: u64 = 1_000_000;
/// Virtual time starts here, so that clock offsets of several seconds either
/// way leave both ends' clocks positive.
pub const T0: u64 = 100 * SEC;
/// While a session keeps asking to be woken in the past, it is polled this often.
pub const SPIN_POLL_US: u64 = 100;
/// Size a QUIC handshake packet takes on the wire (Initials are padded to 1200 bytes).
const QUIC_PACKET_BYTES: usize = 1200;
/// Most retransmissions a reliable message suffers before it gets through.
const MAX_RETRANSMISSIONS: u32 = 8;

// ---------------------------------------------------------------------------
// Links
// ---------------------------------------------------------------------------

/// Direction of a link.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Dir {
    RoverToStation,
    StationToRover,
}

/// How one direction of the link behaves. All times are virtual (µs).
#[derive(Debug, Clone, Default)]
pub struct LinkConfig {
    /// Propagation delay every packet has at least.
    pub latency_us: u64,
    /// Extra delay, uniform in `0..=jitter_us`, drawn per packet: this is also
    /// what reorders. The shards of one frame leave back to back into the same
    /// path queue, so they share one draw (they stay in order among
    /// themselves; every other packet is reordered freely).
    pub jitter_us: u64,
    /// Independent loss probability per packet (datagrams are lost; reliable
    /// messages are retransmitted a round trip later).
    pub loss: f64,
    /// Probability that a datagram is delivered twice (each copy with its own jitter).
    pub duplicate: f64,
    /// `[start, end)` intervals in which everything sent is lost (reliable
    /// messages go out again when the interval ends).
    pub blackouts: Vec<(u64, u64)>,
    /// Wire bandwidth; None: sending takes no time.
    pub bytes_per_s: Option<u64>,
    /// `(start, end, extra_us)`: everything sent in `[start, end)` takes
    /// `extra_us` longer (a queue filling up, a radio retrying): unlike
    /// jitter, it delays a run of consecutive packets together.
    pub delay_spikes: Vec<(u64, u64, u64)>,
}

impl LinkConfig {
    /// A clean link with this one-way latency and jitter (ms).
    pub fn clean(latency_ms: u64, jitter_ms: u64) -> Self {
        LinkConfig { latency_us: latency_ms * MS, jitter_us: jitter_ms * MS, ..Default::default() }
    }
    /// The longest a packet that is not lost, retransmitted or in a delay spike takes (µs).
    pub fn max_delay_us(&self) -> u64 {
        self.latency_us + self.jitter_us
    }
    /// The extra delay of a packet sent at `t`.
    pub fn spike_us(&self, t: u64) -> u64 {
        self.delay_spikes.iter().filter(|&&(a, b, _)| a <= t && t < b).map(|s| s.2).sum()
    }
    pub fn in_blackout(&self, t: u64) -> bool {
        self.blackouts.iter().any(|&(a, b)| a <= t && t < b)
    }
    /// The first instant at or after `t` outside every blackout.
    pub fn after_blackouts(&self, mut t: u64) -> u64 {
        while let Some(&(_, end)) = self.blackouts.iter().find(|&&(a, b)| a <= t && t < b) {
            t = end;
        }
        t
    }
}

/// Counters of one direction (all connections).
#[derive(Debug, Clone, Copy, Default)]
pub struct LinkCounts {
    pub datagrams_sent: u64,
    pub datagrams_lost: u64,
    pub datagrams_duplicated: u64,
    pub reliable_sent: u64,
    pub retransmissions: u64,
}

/// QUIC packets the harness stands in for (no protocol bytes of ours).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Quic {
    /// The client's first flight.
    Initial,
    /// The server's answer to it (what `handshake_data()` waits for).
    Answer,
    /// CONNECTION_CLOSE.
    Close,
}

/// How a packet travels.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Carrier {
    /// A QUIC datagram: lossy, may be duplicated.
    Datagram,
    /// The control bi-stream: reliable and ordered.
    Control,
    /// A frame's own uni stream: reliable, reset at the frame's deadline.
    FrameStream {
        seq: u64,
    },
    Quic(Quic),
}

#[derive(Debug, Clone)]
struct Packet {
    /// Connection generation it belongs to.
    gen: u64,
    carrier: Carrier,
    bytes: Vec<u8>,
}

/// A packet waiting in a sender's queue.
#[derive(Debug, Clone)]
struct Outgoing {
    packet: Packet,
    /// The frame it is part of (frame data only).
    frame: Option<u64>,
    /// The last packet of that frame: when it has left, the frame is written.
    last_of_frame: bool,
    /// A frame stream is reset if not through by then (virtual time).
    stream_deadline: Option<u64>,
}

/// One direction: the sender's queues, the wire and the path.
pub struct Link {
    pub cfg: LinkConfig,
    pub counts: LinkCounts,
    rng: ChaCha8Rng,
    /// Control messages waiting for the wire (served first).
    urgent: VecDeque<Outgoing>,
    /// Frame data waiting for the wire.
    bulk: VecDeque<Outgoing>,
    /// The wire is busy sending until then.
    busy_until: u64,
    wire_free_scheduled: bool,
    /// Last delivery on the control stream of a generation (it stays in order).
    control_tail: HashMap<u64, u64>,
    /// The jitter drawn for the last frame burst: ((generation, frame), jitter).
    burst_jitter: Option<((u64, u64), u64)>,
    /// (generation, datagrams sent, datagrams lost): the path counters QUIC
    /// gives the rover (`PathInfo`), per connection. The loss is known at once
    /// (quinn learns it an RTT later: a small optimism).
    path: (u64, u64, u64),
}

impl Link {
    fn new(cfg: LinkConfig, seed: u64) -> Self {
        Link {
            cfg,
            counts: LinkCounts::default(),
            rng: ChaCha8Rng::seed_from_u64(seed),
            urgent: VecDeque::new(),
            bulk: VecDeque::new(),
            busy_until: 0,
            wire_free_scheduled: false,
            control_tail: HashMap::new(),
            burst_jitter: None,
            path: (0, 0, 0),
        }
    }

    fn jitter(&mut self) -> u64 {
        match self.cfg.jitter_us {
            0 => 0,
            j => self.rng.gen_range(0..=j),
        }
    }

    fn chance(&mut self, p: f64) -> bool {
        p > 0.0 && self.rng.gen::<f64>() < p
    }

    /// Time on the wire for `bytes`.
    fn tx_us(&self, bytes: usize) -> u64 {
        self.cfg.bytes_per_s.map_or(0, |bps| (bytes as u64 * SEC).div_ceil(bps.max(1)))
    }

    /// The jitter of a packet; packets of one frame burst share one draw.
    fn packet_jitter(&mut self, burst: Option<(u64, u64)>) -> u64 {
        match (burst, self.burst_jitter) {
            (Some(b), Some((last, j))) if b == last => j,
            (Some(b), _) => {
                let j = self.jitter();
                self.burst_jitter = Some((b, j));
                j
            }
            (None, _) => self.jitter(),
        }
    }

    /// Arrival times of a lossy packet that started at `start` and left at
    /// `finish`: none if lost, two if duplicated (the copy comes later).
    fn lossy_arrivals(&mut self, start: u64, finish: u64, may_duplicate: bool, burst: Option<(u64, u64)>) -> Vec<u64> {
        self.counts.datagrams_sent += 1;
        let lost = self.chance(self.cfg.loss) || self.cfg.in_blackout(start);
        if lost {
            self.counts.datagrams_lost += 1;
            return vec![];
        }
        let first = finish + self.cfg.latency_us + self.cfg.spike_us(start) + self.packet_jitter(burst);
        let mut out = vec![first];
        if may_duplicate && self.chance(self.cfg.duplicate) {
            self.counts.datagrams_duplicated += 1;
            out.push(first + self.jitter());
        }
        out
    }

    /// Arrival of a reliable message that started at `start` and takes `tx`
    /// on the wire: sent again after a blackout, and a round trip later per loss.
    fn reliable_arrival(&mut self, start: u64, tx: u64) -> u64 {
        self.counts.reliable_sent += 1;
        let mut depart = self.cfg.after_blackouts(start);
        let mut tries = 0;
        while tries < MAX_RETRANSMISSIONS && self.chance(self.cfg.loss) {
            tries += 1;
            self.counts.retransmissions += 1;
            let retry = depart + 2 * self.cfg.latency_us + self.jitter();
            depart = self.cfg.after_blackouts(retry);
        }
        depart + tx + self.cfg.latency_us + self.cfg.spike_us(depart) + self.jitter()
    }

    fn count_path(&mut self, gen: u64, lost: bool) {
        if self.path.0 != gen {
            self.path = (gen, 0, 0);
        }
        self.path.1 += 1;
        self.path.2 += lost as u64;
    }
}

// ---------------------------------------------------------------------------
// Events
// ---------------------------------------------------------------------------

#[derive(Debug)]
enum Ev {
    Deliver {
        dir: Dir,
        packet: Packet,
    },
    /// A link's wire finished sending a packet: take the next one.
    WireFree(Dir),
    Camera,
    /// The encoder finished: the frame's packets join the sender queue.
    FrameEncoded {
        gen: u64,
        seq: u64,
    },
    /// The frame's last byte left the wire (the agent's `FrameDone`).
    FrameWritten {
        gen: u64,
        seq: u64,
    },
    /// A written stream frame was not acknowledged by its deadline (`FrameExpired`).
    FrameExpired {
        gen: u64,
        seq: u64,
    },
    /// `dial_answer_ms` after a dial started.
    DialUnanswered {
        gen: u64,
    },
    /// The processor finished a job.
    JobDone {
        gen: u64,
        seq: u64,
    },
}

struct Scheduled {
    at: u64,
    order: u64,
    ev: Ev,
}

impl PartialEq for Scheduled {
    fn eq(&self, o: &Self) -> bool {
        (self.at, self.order) == (o.at, o.order)
    }
}
impl Eq for Scheduled {}
impl PartialOrd for Scheduled {
    fn partial_cmp(&self, o: &Self) -> Option<Ordering> {
        Some(self.cmp(o))
    }
}
impl Ord for Scheduled {
    // Reversed: BinaryHeap is a max-heap, we want the earliest (then first scheduled) on top.
    fn cmp(&self, o: &Self) -> Ordering {
        (o.at, o.order).cmp(&(self.at, self.order))
    }
}

// ---------------------------------------------------------------------------
// Trace
// ---------------------------------------------------------------------------

/// A change of what the rover's drive was told (`drive(now)`), recorded only when it changes.
#[derive(Debug, Clone)]
pub struct DriveRecord {
    /// Virtual time.
    pub at: u64,
    /// Rover clock.
    pub rover_us: u64,
    pub out: DriveOutput,
}

/// A command the rover received, and what `on_command` said.
#[derive(Debug, Clone)]
pub struct CommandRx {
    pub at: u64,
    pub rover_us: u64,
    pub gen: u64,
    pub cmd: SteerCommand,
    pub result: Result<(), CommandReject>,
    /// The watchdog timeout in force (`command_timeout_us()`).
    pub timeout_us: u64,
}

/// A command the station sent.
#[derive(Debug, Clone)]
pub struct CommandTx {
    pub at: u64,
    pub gen: u64,
    pub cmd: SteerCommand,
    /// Answering a finished job (false: a repeat or stale stop from `poll_command`).
    pub fresh: bool,
}

/// A frame the rover started (`start_frame`).
#[derive(Debug, Clone)]
pub struct FrameTx {
    pub at: u64,
    pub gen: u64,
    pub seq: u64,
    pub capture_rover_us: u64,
    pub level: usize,
    pub codec: CodecId,
    pub decimation: u32,
    /// Bytes of the frame message.
    pub bytes: usize,
    /// Datagram shards, original and recovery (0 and 0 on a stream).
    pub originals: usize,
    pub recoveries: usize,
    pub stream: bool,
    /// The loss the carrier's recovery was sized for.
    pub loss: Option<f64>,
}

/// What became of a frame the rover started.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FrameFate {
    /// Fully written (`on_frame_sent`).
    Written,
    /// Past its deadline before written (`poll_frame_deadline`).
    Reset,
    /// A stream not acknowledged by its deadline.
    Expired,
}

/// A whole frame at the station (rebuilt or read from its stream), and what `offer_frame` made of it.
#[derive(Debug, Clone)]
pub struct FrameRx {
    pub at: u64,
    pub gen: u64,
    pub seq: u64,
    pub stream: bool,
    /// Its payload is byte for byte what the rover encoded.
    pub intact: bool,
    /// The station sent a late-arrival report for it.
    pub late_report: bool,
}

/// Connection events.
#[derive(Debug, Clone, PartialEq)]
pub enum ConnEvent {
    Dial,
    Answered,
    Unanswered,
    HandshakeTimeout,
    Connected(CodecId),
    Refused(String),
    /// `poll_link_silence`: nothing from the station since `last_rx_rover_us`.
    Silent {
        last_rx_rover_us: u64,
    },
    /// The station made a fresh session for an accepted Hello.
    StationAccepted,
    StationRejected(String),
    /// The station saw the rover's close.
    StationClosed,
}

#[derive(Debug, Clone)]
pub struct ConnRecord {
    pub at: u64,
    pub rover_us: u64,
    pub gen: u64,
    pub event: ConnEvent,
}

/// A stretch in which a session kept asking to be woken in the past.
#[derive(Debug, Clone)]
pub struct Spin {
    pub side: &'static str,
    pub start: u64,
    pub end: u64,
    pub polls: u64,
}

/// Everything the tests may assert on.
#[derive(Debug, Default)]
pub struct Trace {
    pub drive: Vec<DriveRecord>,
    pub commands_tx: Vec<CommandTx>,
    pub commands_rx: Vec<CommandRx>,
    pub frames_tx: Vec<FrameTx>,
    pub frame_fates: Vec<(u64, u64, u64, FrameFate)>,
    pub frames_rx: Vec<FrameRx>,
    pub skipped: Vec<(u64, u64, Skipped)>,
    /// (virtual time, generation, frame) of each job the processor started.
    pub jobs: Vec<(u64, u64, u64)>,
    pub conn: Vec<ConnRecord>,
    /// Changes of `level_index()`: (virtual time, level).
    pub levels: Vec<(u64, usize)>,
    pub spins: Vec<Spin>,
    pub malformed: Vec<(u64, String)>,
    pub telemetry: u64,
    pub pongs_rejected: u64,
    /// Virtual times at which each loop ran its polls (timer or event).
    pub rover_polls: Vec<u64>,
    pub station_polls: Vec<u64>,
}

// ---------------------------------------------------------------------------
// The pair
// ---------------------------------------------------------------------------

/// The decision function of the station's processor.
pub type Decide = Box<dyn FnMut(&CloudFrame) -> JobOutcome>;

/// What a pair is made of.
#[derive(Debug, Clone)]
pub struct PairConfig {
    pub seed: u64,
    /// Rover clock − virtual time (µs).
    pub rover_clock_offset_us: i64,
    /// Station clock − virtual time (µs).
    pub station_clock_offset_us: i64,
    pub rover: RoverSessionConfig,
    pub station: StationSessionConfig,
    pub carriage: FrameCarriage,
    /// Codecs the rover's Hello offers.
    pub codecs: Vec<CodecId>,
    pub fps: f32,
    /// Depth image size at full resolution.
    pub image: (u32, u32),
    /// Time to encode (and shard) a frame.
    pub encode_us: u64,
    /// Time the processor takes per frame.
    pub processing_us: u64,
    /// Largest datagram the path takes (None: no datagrams, frames go on streams).
    pub max_datagram: Option<usize>,
    pub r2s: LinkConfig,
    pub s2r: LinkConfig,
}

impl PairConfig {
    /// Default sessions, a 30 fps camera, a clean 10 ms link each way and no clock offsets.
    pub fn new(seed: u64) -> Self {
        PairConfig {
            seed,
            rover_clock_offset_us: 0,
            station_clock_offset_us: 0,
            rover: RoverSessionConfig::default(),
            station: StationSessionConfig::default(),
            carriage: FrameCarriage::default(),
            codecs: vec![CodecId::DepthLossless, CodecId::DepthSensorPrecision, CodecId::Raw16],
            fps: 30.0,
            image: (160, 120),
            encode_us: 2 * MS,
            processing_us: 15 * MS,
            max_datagram: Some(1200),
            r2s: LinkConfig::clean(10, 0),
            s2r: LinkConfig::clean(10, 0),
        }
    }
}

struct Dial {
    gen: u64,
    answered: bool,
}

/// A frame between `start_frame` and written/reset.
struct InFlight {
    seq: u64,
    /// Its packets, until the encoder hands them to the sender queue.
    prepared: Vec<Outgoing>,
}

struct Live {
    gen: u64,
    in_flight: Option<InFlight>,
}

/// The rover's I/O layer (what `run_agent_with` keeps around the session).
struct RoverSide {
    session: RoverSession,
    hello: Hello,
    generation: u64,
    dial: Option<Dial>,
    live: Option<Live>,
    /// Station packets of the connection being dialled that came before the
    /// reply (QUIC buffers them until the loop reads them).
    early: Vec<Packet>,
    /// The camera's latest frame waiting to start: (sequence, capture on the rover clock).
    pending: Option<(u64, u64)>,
    next_frame_seq: u64,
    last_out: Option<DriveOutput>,
    last_level: usize,
    /// When the loop's timer fires next (virtual).
    wake_at: u64,
    /// Rover clock of the last station message on the live connection.
    last_rx_us: u64,
    /// Frame streams reset before they were through: (generation, sequence).
    reset_streams: HashSet<(u64, u64)>,
}

struct StationConn {
    gen: u64,
    session: StationSession,
    assembler: FrameAssembler,
    /// The job the processor runs, and when it started (virtual).
    job: Option<(FrameJob, u64)>,
}

/// The station's I/O layer for this one rover (`handle_connection` + `run_connection`).
struct StationSide {
    cfg: StationSessionConfig,
    conn: Option<StationConn>,
    /// Assembler counters of connections already gone.
    fec_done: AssemblerStats,
    wake_at: Option<u64>,
}

/// What a frame of each (codec, decimation) looks like: built once, reused.
struct Payload {
    width: u32,
    height: u32,
    intrinsics: Intrinsics,
    bytes: Vec<u8>,
}

/// The two sessions, the two links and the virtual clock.
pub struct Pair {
    pub now: u64,
    pub cfg: PairConfig,
    pub r2s: Link,
    pub s2r: Link,
    pub trace: Trace,
    /// Time the processor takes per frame (may be changed between runs).
    pub processing_us: u64,
    /// Jobs started while this is set never finish (a hung processor).
    pub processor_hung: bool,
    /// The camera produces frames.
    pub camera_on: bool,
    decide: Decide,
    events: BinaryHeap<Scheduled>,
    order: u64,
    rover: RoverSide,
    station: StationSide,
    base_image: DepthImage,
    base_intrinsics: Intrinsics,
    payloads: HashMap<(CodecId, u32), Payload>,
    frame_interval_us: u64,
}

impl Pair {
    /// A pair at [`T0`]; the rover dials at once.
    pub fn new(cfg: PairConfig, decide: Decide) -> Self {
        let rover_now = clock(T0, cfg.rover_clock_offset_us);
        let session = RoverSession::new(cfg.rover.clone(), cfg.fps, rover_now)
            .unwrap_or_else(|e| panic!("rover session config: {e}"))
            .with_carriage(cfg.carriage.clone());
        let (w, h) = cfg.image;
        let base_intrinsics = Intrinsics::from_fov(w, h, 87f32.to_radians(), 58f32.to_radians());
        let hello = Hello {
            protocol_version: PROTOCOL_VERSION,
            rover_id: "rover-1".into(),
            camera_model: "harness".into(),
            intrinsics: base_intrinsics,
            extrinsics: Extrinsics::default(),
            depth_unit_m: 0.001,
            codecs: cfg.codecs.clone(),
        };
        let frame_interval_us = (SEC as f64 / cfg.fps as f64) as u64;
        let mut pair = Pair {
            now: T0,
            r2s: Link::new(cfg.r2s.clone(), cfg.seed.wrapping_mul(2).wrapping_add(1)),
            s2r: Link::new(cfg.s2r.clone(), cfg.seed.wrapping_mul(2).wrapping_add(2)),
            trace: Trace::default(),
            processing_us: cfg.processing_us,
            processor_hung: false,
            camera_on: true,
            decide,
            events: BinaryHeap::new(),
            order: 0,
            rover: RoverSide {
                session,
                hello,
                generation: 0,
                dial: None,
                live: None,
                early: Vec::new(),
                pending: None,
                next_frame_seq: 1,
                last_out: None,
                last_level: 0,
                wake_at: T0,
                last_rx_us: rover_now,
                reset_streams: HashSet::new(),
            },
            station: StationSide { cfg: cfg.station.clone(), conn: None, fec_done: AssemblerStats::default(), wake_at: None },
            base_image: scene(w, h, &base_intrinsics),
            base_intrinsics,
            payloads: HashMap::new(),
            frame_interval_us,
            cfg,
        };
        // The camera's phase against the link's timers is part of the seed.
        let phase = ChaCha8Rng::seed_from_u64(pair.cfg.seed ^ 0x00CA_3E7A).gen_range(0..frame_interval_us);
        pair.schedule(T0 + phase, Ev::Camera);
        pair
    }

    // --- clocks ---

    pub fn rover_clock(&self, t: u64) -> u64 {
        clock(t, self.cfg.rover_clock_offset_us)
    }
    pub fn station_clock(&self, t: u64) -> u64 {
        clock(t, self.cfg.station_clock_offset_us)
    }
    /// Virtual time of a rover clock reading.
    pub fn rover_to_virtual(&self, r: u64) -> u64 {
        clock(r, -self.cfg.rover_clock_offset_us)
    }
    pub fn station_to_virtual(&self, s: u64) -> u64 {
        clock(s, -self.cfg.station_clock_offset_us)
    }
    /// The true `rover clock − station clock` (what the station's `ClockSync` estimates).
    pub fn true_offset_us(&self) -> i64 {
        self.cfg.rover_clock_offset_us - self.cfg.station_clock_offset_us
    }

    // --- access ---

    pub fn rover(&self) -> &RoverSession {
        &self.rover.session
    }
    /// The station's session for the current connection.
    pub fn station(&self) -> Option<&StationSession> {
        self.station.conn.as_ref().map(|c| &c.session)
    }
    /// Generation of the rover's live connection.
    pub fn live_generation(&self) -> Option<u64> {
        self.rover.live.as_ref().map(|l| l.gen)
    }
    pub fn link_mut(&mut self, dir: Dir) -> &mut LinkConfig {
        match dir {
            Dir::RoverToStation => &mut self.r2s.cfg,
            Dir::StationToRover => &mut self.s2r.cfg,
        }
    }
    /// FrameAssembler counters over all the station's connections.
    pub fn fec_stats(&self) -> AssemblerStats {
        let mut s = self.station.fec_done;
        if let Some(c) = &self.station.conn {
            add_stats(&mut s, c.assembler.stats());
        }
        s
    }
    /// Frame message bytes at a degradation level's (codec, decimation).
    pub fn frame_message_bytes(&mut self, codec: CodecId, decimation: u32) -> usize {
        let p = self.payload(codec, decimation);
        let frame = CloudFrame {
            sequence: 1,
            capture_us: 1,
            source_us: 1,
            sent_us: 1,
            codec,
            width: p.width,
            height: p.height,
            intrinsics: p.intrinsics,
            odometry: None,
            payload: p.bytes.clone(),
        };
        wire::encode_frame_stream(&frame).map(|b| b.len()).unwrap_or(0)
    }
    pub fn frame_interval_us(&self) -> u64 {
        self.frame_interval_us
    }

    /// The drive output in force at virtual time `t` (the last change at or before it).
    pub fn drive_at(&self, t: u64) -> Option<&DriveRecord> {
        self.trace.drive.iter().take_while(|d| d.at <= t).last()
    }

    // --- running ---

    /// The next instant anything happens.
    fn next_time(&self) -> u64 {
        let mut t = self.rover.wake_at;
        if let Some(w) = self.station.wake_at {
            t = t.min(w);
        }
        if let Some(e) = self.events.peek() {
            t = t.min(e.at);
        }
        t.max(self.now)
    }

    /// Advances to the next instant anything happens and handles all of it.
    pub fn step(&mut self) {
        self.now = self.next_time();
        while self.events.peek().is_some_and(|e| e.at <= self.now) {
            let Some(e) = self.events.pop() else { break };
            self.handle(e.ev);
        }
        if self.rover.wake_at <= self.now {
            self.rover_poll();
        }
        if self.station.wake_at.is_some_and(|w| w <= self.now) {
            self.station_poll();
        }
    }

    /// Runs every event up to and including virtual time `t`.
    pub fn run_until(&mut self, t: u64) {
        while self.next_time() <= t {
            self.step();
        }
        self.now = self.now.max(t);
    }

    /// Runs for `d` µs of virtual time.
    pub fn run_for(&mut self, d: u64) {
        self.run_until(self.now + d);
    }

    /// Runs until `pred` holds (checked after every step) or virtual time `t`;
    /// returns whether it held.
    pub fn run_until_or(&mut self, t: u64, mut pred: impl FnMut(&Pair) -> bool) -> bool {
        while self.next_time() <= t {
            self.step();
            if pred(self) {
                return true;
            }
        }
        self.now = self.now.max(t);
        pred(self)
    }

    fn schedule(&mut self, at: u64, ev: Ev) {
        self.order += 1;
        self.events.push(Scheduled { at, order: self.order, ev });
    }

    fn handle(&mut self, ev: Ev) {
        match ev {
            Ev::Deliver { dir: Dir::RoverToStation, packet } => self.station_receive(packet),
            Ev::Deliver { dir: Dir::StationToRover, packet } => self.rover_receive(packet),
            Ev::WireFree(dir) => {
                self.link(dir).wire_free_scheduled = false;
                self.pump(dir);
            }
            Ev::Camera => self.camera(),
            Ev::FrameEncoded { gen, seq } => {
                let prepared = match self.rover.live.as_mut() {
                    Some(Live { gen: g, in_flight: Some(f) }) if *g == gen && f.seq == seq => std::mem::take(&mut f.prepared),
                    _ => return, // reset meanwhile: the encoder's output is thrown away
                };
                self.r2s.bulk.extend(prepared);
                self.pump(Dir::RoverToStation);
            }
            Ev::FrameWritten { gen, seq } => {
                let Some(live) = self.rover.live.as_mut().filter(|l| l.gen == gen) else { return };
                if live.in_flight.as_ref().is_some_and(|f| f.seq == seq) {
                    live.in_flight = None;
                    let now = self.rover_clock(self.now);
                    self.rover.session.on_frame_sent(seq, now);
                    self.trace.frame_fates.push((self.now, gen, seq, FrameFate::Written));
                }
                self.rover_poll();
            }
            Ev::FrameExpired { gen, seq } => {
                if self.live_generation() != Some(gen) {
                    return;
                }
                self.rover.reset_streams.insert((gen, seq));
                let now = self.rover_clock(self.now);
                self.rover.session.on_frame_reset(seq, now);
                self.trace.frame_fates.push((self.now, gen, seq, FrameFate::Expired));
                self.rover_poll();
            }
            Ev::DialUnanswered { gen } => {
                if self.rover.dial.as_ref().is_some_and(|d| d.gen == gen && !d.answered) {
                    self.rover.dial = None;
                    let now = self.rover_clock(self.now);
                    self.rover.session.on_dial_unanswered(now);
                    self.conn_event(gen, ConnEvent::Unanswered);
                    self.send_quic(Dir::RoverToStation, gen, Quic::Close);
                    self.rover_poll();
                }
            }
            Ev::JobDone { gen, seq } => self.job_done(gen, seq),
        }
    }

    fn link(&mut self, dir: Dir) -> &mut Link {
        match dir {
            Dir::RoverToStation => &mut self.r2s,
            Dir::StationToRover => &mut self.s2r,
        }
    }

    // --- the wire ---

    fn enqueue(&mut self, dir: Dir, out: Outgoing, urgent: bool) {
        let link = self.link(dir);
        if urgent {
            link.urgent.push_back(out);
        } else {
            link.bulk.push_back(out);
        }
        self.pump(dir);
    }

    /// Puts queued packets on the wire while it is free, and schedules what becomes of them.
    fn pump(&mut self, dir: Dir) {
        let now = self.now;
        let mut due: Vec<(u64, Ev)> = Vec::new();
        {
            let (link, back) = match dir {
                Dir::RoverToStation => (&mut self.r2s, &mut self.s2r),
                Dir::StationToRover => (&mut self.s2r, &mut self.r2s),
            };
            loop {
                if link.busy_until > now {
                    if !link.wire_free_scheduled {
                        link.wire_free_scheduled = true;
                        due.push((link.busy_until, Ev::WireFree(dir)));
                    }
                    break;
                }
                let Some(out) = link.urgent.pop_front().or_else(|| link.bulk.pop_front()) else { break };
                let size = match out.packet.carrier {
                    Carrier::Quic(_) => QUIC_PACKET_BYTES,
                    _ => out.packet.bytes.len(),
                };
                let tx = link.tx_us(size);
                let (start, finish) = (now, now + tx);
                link.busy_until = finish;
                let gen = out.packet.gen;
                if let (true, Some(seq)) = (out.last_of_frame, out.frame) {
                    due.push((finish, Ev::FrameWritten { gen, seq }));
                }
                match out.packet.carrier {
                    Carrier::Datagram | Carrier::Quic(_) => {
                        let datagram = out.packet.carrier == Carrier::Datagram;
                        let burst = out.frame.map(|seq| (gen, seq));
                        let arrivals = link.lossy_arrivals(start, finish, datagram, burst);
                        if datagram {
                            link.count_path(gen, arrivals.is_empty());
                        }
                        for at in arrivals {
                            due.push((at, Ev::Deliver { dir, packet: out.packet.clone() }));
                        }
                    }
                    Carrier::Control => {
                        let at = link.reliable_arrival(start, tx);
                        let tail = link.control_tail.entry(gen).or_insert(0);
                        let at = at.max(*tail);
                        *tail = at;
                        due.push((at, Ev::Deliver { dir, packet: out.packet }));
                    }
                    Carrier::FrameStream { seq } => {
                        let at = link.reliable_arrival(start, tx);
                        let deadline = out.stream_deadline.unwrap_or(u64::MAX);
                        // The rover learns it was all received from the station's ack.
                        let acked = back.reliable_arrival(at, 0);
                        if acked > deadline {
                            due.push((deadline.max(finish), Ev::FrameExpired { gen, seq }));
                        }
                        // A stream not through by the deadline is reset: the station never reads it.
                        if at <= deadline {
                            due.push((at, Ev::Deliver { dir, packet: out.packet }));
                        }
                    }
                }
            }
        }
        for (at, ev) in due {
            self.schedule(at, ev);
        }
    }

    fn send_quic(&mut self, dir: Dir, gen: u64, what: Quic) {
        let out = Outgoing { packet: Packet { gen, carrier: Carrier::Quic(what), bytes: vec![] }, frame: None, last_of_frame: false, stream_deadline: None };
        self.enqueue(dir, out, true);
    }

    /// Sends a rover message as a datagram when it prefers one and it fits, else on the control stream.
    fn send_rover(&mut self, gen: u64, msg: &RoverMessage) {
        let bytes = wire::encode_rover(msg).unwrap_or_else(|e| panic!("encode {msg:?}: {e}"));
        let carrier = self.carrier_for(msg.prefers_datagram(), bytes.len());
        let out = Outgoing { packet: Packet { gen, carrier, bytes }, frame: None, last_of_frame: false, stream_deadline: None };
        self.enqueue(Dir::RoverToStation, out, true);
    }

    fn send_station(&mut self, gen: u64, msg: &StationMessage) {
        let bytes = wire::encode_station(msg).unwrap_or_else(|e| panic!("encode {msg:?}: {e}"));
        let carrier = self.carrier_for(msg.prefers_datagram(), bytes.len());
        let out = Outgoing { packet: Packet { gen, carrier, bytes }, frame: None, last_of_frame: false, stream_deadline: None };
        self.enqueue(Dir::StationToRover, out, true);
    }

    fn carrier_for(&self, prefers_datagram: bool, len: usize) -> Carrier {
        if prefers_datagram && self.cfg.max_datagram.is_some_and(|m| m >= len) {
            Carrier::Datagram
        } else {
            Carrier::Control
        }
    }

    // --- the rover's loop ---

    fn conn_event(&mut self, gen: u64, event: ConnEvent) {
        let rover_us = self.rover_clock(self.now);
        self.trace.conn.push(ConnRecord { at: self.now, rover_us, gen, event });
    }

    /// One pass of the agent loop's top half, then its timer: polls twice at
    /// one instant at most, and records a spin if the session still wants waking now.
    fn rover_poll(&mut self) {
        for _ in 0..2 {
            self.rover_poll_once();
            let now = self.rover_clock(self.now);
            let wake = self.rover_to_virtual(self.rover.session.next_wakeup_us(now));
            if wake > self.now {
                self.rover.wake_at = wake;
                return;
            }
        }
        self.record_spin("rover");
        self.rover.wake_at = self.now + SPIN_POLL_US;
    }

    fn record_spin(&mut self, side: &'static str) {
        match self.trace.spins.last_mut() {
            Some(s) if s.side == side && s.end + SPIN_POLL_US >= self.now => {
                s.end = self.now;
                s.polls += 1;
            }
            _ => self.trace.spins.push(Spin { side, start: self.now, end: self.now, polls: 1 }),
        }
    }

    fn rover_poll_once(&mut self) {
        self.trace.rover_polls.push(self.now);
        let now = self.rover_clock(self.now);
        if self.rover.live.is_none() && self.rover.dial.is_none() && self.rover.session.poll_connect(now) {
            let hello = self.rover.hello.clone();
            let hello = self.rover.session.on_connected(hello, now);
            self.rover.hello = hello;
            self.rover.generation += 1;
            let gen = self.rover.generation;
            self.rover.dial = Some(Dial { gen, answered: false });
            self.rover.early.clear();
            self.conn_event(gen, ConnEvent::Dial);
            self.send_quic(Dir::RoverToStation, gen, Quic::Initial);
            let at = self.now + self.cfg.rover.dial_answer_ms * MS;
            self.schedule(at, Ev::DialUnanswered { gen });
        }
        if self.rover.dial.is_some() && self.rover.session.poll_handshake_timeout(now) {
            if let Some(d) = self.rover.dial.take() {
                self.conn_event(d.gen, ConnEvent::HandshakeTimeout);
                self.send_quic(Dir::RoverToStation, d.gen, Quic::Close);
            }
        }
        if self.rover.live.is_some() && self.rover.session.poll_link_silence(now) {
            let last_rx_rover_us = self.rover.last_rx_us;
            if let Some(gen) = self.live_generation() {
                self.conn_event(gen, ConnEvent::Silent { last_rx_rover_us });
            }
            self.drop_live();
        }
        if let Some(gen) = self.live_generation() {
            if let Some(FrameAction::Reset(seq)) = self.rover.session.poll_frame_deadline(now) {
                self.cancel_frame(gen);
                self.rover.session.on_frame_reset(seq, now);
                self.trace.frame_fates.push((self.now, gen, seq, FrameFate::Reset));
            }
            if let Some((seq, at)) = self.rover.pending.filter(|&(_, at)| self.rover.session.can_send_frame(at)) {
                self.rover.pending = None;
                self.start_frame(gen, seq, at, now);
            }
            if let Some(p) = self.rover.session.poll_ping(now) {
                self.send_rover(gen, &RoverMessage::Ping(p));
            }
            if let Some(t) = self.rover.session.poll_telemetry(now) {
                self.send_rover(gen, &RoverMessage::Telemetry(t));
            }
        }
        let out = self.rover.session.drive(now);
        if self.rover.last_out != Some(out) {
            self.rover.last_out = Some(out);
            self.trace.drive.push(DriveRecord { at: self.now, rover_us: now, out });
        }
        let level = self.rover.session.level_index();
        if level != self.rover.last_level {
            self.rover.last_level = level;
            self.trace.levels.push((self.now, level));
        }
    }

    /// Closes the live connection (the session already counts it lost): its
    /// queued packets go with it, the frame waiting for it is forgotten.
    fn drop_live(&mut self) {
        self.rover.pending = None;
        if let Some(l) = self.rover.live.take() {
            self.r2s.bulk.retain(|o| o.packet.gen != l.gen);
            self.r2s.urgent.retain(|o| o.packet.gen != l.gen);
            self.send_quic(Dir::RoverToStation, l.gen, Quic::Close);
        }
    }

    /// Gives up the frame in flight: packets not yet on the wire are dropped,
    /// a stream is reset.
    fn cancel_frame(&mut self, gen: u64) {
        let Some(f) = self.rover.live.as_mut().and_then(|l| l.in_flight.take()) else { return };
        self.r2s.bulk.retain(|o| !(o.packet.gen == gen && o.frame == Some(f.seq)));
        self.rover.reset_streams.insert((gen, f.seq));
    }

    fn payload(&mut self, codec: CodecId, decimation: u32) -> &Payload {
        let (img, intr) = (&self.base_image, &self.base_intrinsics);
        self.payloads.entry((codec, decimation)).or_insert_with(|| {
            let (img, intr) = depth_codec::decimate(img, intr, decimation);
            let mut bytes = Vec::new();
            depth_codec::encode(codec, &img, &mut bytes).unwrap_or_else(|e| panic!("encode {codec:?} /{decimation}: {e}"));
            Payload { width: img.width, height: img.height, intrinsics: intr, bytes }
        })
    }

    /// `start_frame` and the agent's `start_frame_send`: encode, shard or stream, queue.
    fn start_frame(&mut self, gen: u64, seq: u64, capture_us: u64, now: u64) {
        let (sent, lost) = if self.r2s.path.0 == gen { (self.r2s.path.1, self.r2s.path.2) } else { (0, 0) };
        let path = PathInfo { max_datagram_size: self.cfg.max_datagram, sent_packets: sent, lost_packets: lost };
        let level = self.rover.session.level_index();
        let send = self.rover.session.start_frame(seq, capture_us, now, path);
        let encode_us = self.cfg.encode_us;
        let p = self.payload(send.codec, send.decimation);
        let frame = CloudFrame {
            sequence: seq,
            capture_us,
            source_us: capture_us,
            sent_us: now + encode_us,
            codec: send.codec,
            width: p.width,
            height: p.height,
            intrinsics: p.intrinsics,
            odometry: None,
            payload: p.bytes.clone(),
        };
        let bytes = wire::encode_frame_stream(&frame).unwrap_or_else(|e| panic!("encode frame {seq}: {e}"));
        let deadline = self.rover_to_virtual(send.deadline_us);
        let mut rec = FrameTx {
            at: self.now,
            gen,
            seq,
            capture_rover_us: capture_us,
            level,
            codec: send.codec,
            decimation: send.decimation,
            bytes: bytes.len(),
            originals: 0,
            recoveries: 0,
            stream: true,
            loss: None,
        };
        let shards = match &send.carrier {
            FrameCarrier::Datagrams { shard_bytes, loss, .. } => {
                rec.loss = Some(*loss);
                // As the agent: a frame the code cannot shard goes on a stream.
                frame_fec::shard_frame(seq, &bytes, *shard_bytes, send.carrier.recovery_shards(bytes.len())).ok()
            }
            FrameCarrier::Stream => None,
        };
        let mut prepared: Vec<Outgoing> = match shards {
            Some(chunks) => {
                rec.stream = false;
                rec.originals = chunks.first().map_or(0, |c| c.originals as usize);
                rec.recoveries = chunks.first().map_or(0, |c| c.recoveries as usize);
                chunks
                    .into_iter()
                    .map(|c: FrameChunk| {
                        let bytes = wire::encode_rover(&RoverMessage::FrameChunk(c)).unwrap_or_else(|e| panic!("encode chunk of {seq}: {e}"));
                        Outgoing { packet: Packet { gen, carrier: Carrier::Datagram, bytes }, frame: Some(seq), last_of_frame: false, stream_deadline: None }
                    })
                    .collect()
            }
            None => vec![Outgoing {
                packet: Packet { gen, carrier: Carrier::FrameStream { seq }, bytes },
                frame: Some(seq),
                last_of_frame: false,
                stream_deadline: Some(deadline),
            }],
        };
        if let Some(last) = prepared.last_mut() {
            last.last_of_frame = true;
        }
        self.trace.frames_tx.push(rec);
        if let Some(l) = self.rover.live.as_mut() {
            l.in_flight = Some(InFlight { seq, prepared });
        }
        let at = self.now + encode_us;
        self.schedule(at, Ev::FrameEncoded { gen, seq });
    }

    /// The camera delivered a frame: the agent's `frame_rx.changed()` branch.
    fn camera(&mut self) {
        if !self.camera_on {
            let at = self.now + self.frame_interval_us;
            self.schedule(at, Ev::Camera);
            return;
        }
        let now = self.rover_clock(self.now);
        let seq = self.rover.next_frame_seq;
        self.rover.next_frame_seq += 1;
        self.rover.session.on_frame_captured(now);
        self.rover.session.on_frames_dropped(self.rover.pending.is_some() as u64);
        self.rover.pending = self.rover.live.is_some().then_some((seq, now));
        let at = self.now + self.frame_interval_us;
        self.schedule(at, Ev::Camera);
        self.rover_poll();
    }

    fn rover_receive(&mut self, packet: Packet) {
        let gen = packet.gen;
        match packet.carrier {
            Carrier::Quic(Quic::Answer) => {
                if let Some(d) = self.rover.dial.as_mut().filter(|d| d.gen == gen && !d.answered) {
                    d.answered = true;
                    self.conn_event(gen, ConnEvent::Answered);
                    let hello = RoverMessage::Hello(self.rover.hello.clone());
                    self.send_rover(gen, &hello);
                }
            }
            Carrier::Quic(_) | Carrier::FrameStream { .. } => {}
            Carrier::Datagram | Carrier::Control => {
                let msg = match wire::decode_station(&packet.bytes) {
                    Ok(m) => m,
                    Err(e) => {
                        self.trace.malformed.push((self.now, format!("rover got: {e}")));
                        return;
                    }
                };
                let dialing = self.rover.dial.as_ref().is_some_and(|d| d.gen == gen && d.answered);
                match msg {
                    StationMessage::HelloReply(reply) if dialing => self.on_reply(gen, reply),
                    msg if self.live_generation() == Some(gen) => self.on_station_message(gen, msg),
                    _ if dialing => self.rover.early.push(packet),
                    _ => {} // an older connection's packet
                }
            }
        }
        self.rover_poll();
    }

    fn on_reply(&mut self, gen: u64, reply: HelloReply) {
        self.rover.dial = None;
        let now = self.rover_clock(self.now);
        match self.rover.session.on_hello_reply(reply, now) {
            Ok(codec) => {
                self.rover.live = Some(Live { gen, in_flight: None });
                self.rover.last_rx_us = now;
                self.conn_event(gen, ConnEvent::Connected(codec));
                for p in std::mem::take(&mut self.rover.early) {
                    if let Ok(m) = wire::decode_station(&p.bytes) {
                        self.on_station_message(gen, m);
                    }
                }
            }
            Err(e) => {
                self.conn_event(gen, ConnEvent::Refused(e.to_string()));
                self.send_quic(Dir::RoverToStation, gen, Quic::Close);
            }
        }
    }

    /// The agent's `LinkEvent::Station` branch.
    fn on_station_message(&mut self, gen: u64, msg: StationMessage) {
        let now = self.rover_clock(self.now);
        self.rover.session.on_station_activity(now);
        self.rover.last_rx_us = now;
        match msg {
            StationMessage::Steer(cmd) => {
                let result = self.rover.session.on_command(cmd.clone(), now);
                let timeout_us = self.rover.session.command_timeout_us();
                self.trace.commands_rx.push(CommandRx { at: self.now, rover_us: now, gen, cmd, result, timeout_us });
            }
            StationMessage::FrameTiming(t) => self.rover.session.on_frame_timing(t, now),
            StationMessage::Ping(p) => self.send_rover(gen, &RoverMessage::Pong(answer_ping(p, now))),
            StationMessage::Pong(p) => {
                if self.rover.session.on_pong(p, now).is_err() {
                    self.trace.pongs_rejected += 1;
                }
            }
            StationMessage::HelloReply(_) => self.trace.malformed.push((self.now, "unexpected HelloReply".into())),
        }
    }

    // --- the station's loop ---

    fn station_receive(&mut self, packet: Packet) {
        let gen = packet.gen;
        let current = self.station.conn.as_ref().is_some_and(|c| c.gen == gen);
        match packet.carrier {
            // The QUIC stack answers every Initial.
            Carrier::Quic(Quic::Initial) => self.send_quic(Dir::StationToRover, gen, Quic::Answer),
            Carrier::Quic(Quic::Close) if current => {
                self.close_station();
                self.conn_event(gen, ConnEvent::StationClosed);
            }
            Carrier::Quic(_) => {}
            Carrier::Control => match wire::decode_rover(&packet.bytes) {
                Ok(RoverMessage::Hello(h)) if !current => self.on_hello(gen, h),
                Ok(m) if current => self.on_rover_message(m, false),
                Ok(_) => {}
                Err(e) => self.station_malformed(current, format!("control: {e}")),
            },
            Carrier::Datagram if current => match wire::decode_rover(&packet.bytes) {
                Ok(RoverMessage::FrameChunk(c)) => {
                    let Some(conn) = self.station.conn.as_mut() else { return };
                    match conn.assembler.push(c) {
                        Ok(None) => {}
                        Ok(Some(bytes)) => match wire::decode_frame_stream(&bytes) {
                            Ok(f) => self.offer(f, false),
                            Err(e) => self.station_malformed(true, format!("datagram frame: {e}")),
                        },
                        Err(e) => self.station_malformed(true, format!("chunk: {e}")),
                    }
                }
                Ok(m) => self.on_rover_message(m, true),
                Err(e) => self.station_malformed(true, format!("datagram: {e}")),
            },
            // A stream the rover reset before it was through never completes
            // (its RESET_STREAM is taken to arrive at once).
            Carrier::FrameStream { .. } if current && !self.rover.reset_streams.contains(&(gen, frame_seq(&packet))) => {
                match wire::decode_frame_stream(&packet.bytes) {
                    Ok(f) => self.offer(f, true),
                    Err(e) => self.station_malformed(true, format!("frame stream: {e}")),
                }
            }
            Carrier::Datagram | Carrier::FrameStream { .. } => {}
        }
        self.station_poll();
    }

    fn station_malformed(&mut self, current: bool, detail: String) {
        self.trace.malformed.push((self.now, format!("station got: {detail}")));
        let now = self.station_clock(self.now);
        if let Some(c) = self.station.conn.as_mut().filter(|_| current) {
            c.session.on_malformed(now);
        }
    }

    fn close_station(&mut self) {
        if let Some(c) = self.station.conn.take() {
            add_stats(&mut self.station.fec_done, c.assembler.stats());
        }
        self.station.wake_at = None;
    }

    /// `handle_connection`: a fresh session per accepted Hello.
    fn on_hello(&mut self, gen: u64, hello: Hello) {
        let now = self.station_clock(self.now);
        let mut session = StationSession::new(self.station.cfg.clone(), now).unwrap_or_else(|e| panic!("station session config: {e}"));
        let reply = session.on_hello(hello, now);
        self.send_station(gen, &StationMessage::HelloReply(reply.clone()));
        match reply {
            HelloReply::Accepted { .. } => {
                self.close_station();
                self.station.conn = Some(StationConn { gen, session, assembler: FrameAssembler::default(), job: None });
                self.conn_event(gen, ConnEvent::StationAccepted);
            }
            HelloReply::Rejected { reason } => self.conn_event(gen, ConnEvent::StationRejected(reason)),
        }
    }

    /// `run_connection`'s inbound control messages.
    fn on_rover_message(&mut self, msg: RoverMessage, datagram: bool) {
        let now = self.station_clock(self.now);
        let Some(gen) = self.station.conn.as_ref().map(|c| c.gen) else { return };
        match msg {
            RoverMessage::Ping(p) => self.send_station(gen, &StationMessage::Pong(answer_ping(p, now))),
            RoverMessage::Pong(p) => {
                if let Some(c) = self.station.conn.as_mut() {
                    if c.session.on_pong(p, now).is_err() {
                        self.trace.pongs_rejected += 1;
                    }
                }
            }
            RoverMessage::Telemetry(_) => self.trace.telemetry += 1,
            RoverMessage::Hello(_) => self.station_malformed(true, "duplicate Hello".into()),
            RoverMessage::Frame(_) | RoverMessage::FrameChunk(_) => {
                self.station_malformed(true, format!("frame data on the {}", if datagram { "datagram path" } else { "control stream" }))
            }
        }
    }

    /// `Inbound::Frame`: a whole frame is offered to the session.
    fn offer(&mut self, frame: CloudFrame, stream: bool) {
        let now = self.station_clock(self.now);
        let intact = self.payloads.values().any(|p| p.width == frame.width && p.height == frame.height && p.bytes == frame.payload);
        let seq = frame.sequence;
        let Some(conn) = self.station.conn.as_mut() else { return };
        let gen = conn.gen;
        let late = conn.session.offer_frame(frame, now, now);
        self.trace.frames_rx.push(FrameRx { at: self.now, gen, seq, stream, intact, late_report: late.is_some() });
        if let Some(t) = late {
            self.send_station(gen, &StationMessage::FrameTiming(t));
        }
    }

    fn job_done(&mut self, gen: u64, seq: u64) {
        let Some(conn) = self.station.conn.as_mut().filter(|c| c.gen == gen) else { return };
        let Some((job, started)) = conn.job.take_if(|(j, _)| j.frame.sequence == seq) else { return };
        let start = self.station_clock(started);
        let outcome = if job.stale_at_us.is_some_and(|d| start > d) { JobOutcome::NotStarted } else { (self.decide)(&job.frame) };
        let now = self.station_clock(self.now);
        let Some(conn) = self.station.conn.as_mut() else { return };
        if let Some((timing, cmd)) = conn.session.on_job_done(seq, job.received_us, outcome, now) {
            self.send_station(gen, &StationMessage::FrameTiming(timing));
            self.send_station(gen, &StationMessage::Steer(cmd.clone()));
            self.trace.commands_tx.push(CommandTx { at: self.now, gen, cmd, fresh: true });
        }
        self.station_poll();
    }

    /// The top of `run_connection`'s loop, then its timer.
    fn station_poll(&mut self) {
        let now = self.station_clock(self.now);
        let hung = self.processor_hung;
        let processing = self.processing_us;
        let Some(conn) = self.station.conn.as_mut() else {
            self.station.wake_at = None;
            return;
        };
        self.trace.station_polls.push(self.now);
        let gen = conn.gen;
        if let Some(job) = conn.session.poll_job(now) {
            let seq = job.frame.sequence;
            conn.job = Some((job, self.now));
            self.trace.jobs.push((self.now, gen, seq));
            if !hung {
                let at = self.now + processing;
                self.schedule(at, Ev::JobDone { gen, seq });
            }
        }
        let Some(conn) = self.station.conn.as_mut() else { return };
        while let Some(s) = conn.session.poll_skipped() {
            self.trace.skipped.push((self.now, gen, s));
        }
        if let Some(cmd) = conn.session.poll_command(now) {
            self.send_station(gen, &StationMessage::Steer(cmd.clone()));
            self.trace.commands_tx.push(CommandTx { at: self.now, gen, cmd, fresh: false });
        }
        let Some(conn) = self.station.conn.as_mut() else { return };
        if let Some(p) = conn.session.poll_ping(now) {
            self.send_station(gen, &StationMessage::Ping(p));
        }
        let Some(conn) = self.station.conn.as_ref() else { return };
        let wake = self.station_to_virtual(conn.session.next_wakeup_us(now));
        if wake > self.now {
            self.station.wake_at = Some(wake);
        } else {
            self.record_spin("station");
            self.station.wake_at = Some(self.now + SPIN_POLL_US);
        }
    }

    // --- checks ---

    /// Safety properties that must hold in every run, whatever the link did:
    /// commands apply in order and only while valid, the drive follows them
    /// and is stopped by the deadline, frames arrive intact, nothing malformed.
    pub fn violations(&self) -> Vec<String> {
        let mut v = Vec::new();
        let t = &self.trace;
        let mut last_ok: HashMap<u64, u64> = HashMap::new();
        for c in t.commands_rx.iter().filter(|c| c.result.is_ok()) {
            if let Some(&prev) = last_ok.get(&c.gen) {
                if c.cmd.sequence <= prev {
                    v.push(format!("t={} gen {}: applied command {} after {}", c.at, c.gen, c.cmd.sequence, prev));
                }
            }
            last_ok.insert(c.gen, c.cmd.sequence);
            if c.cmd.expires_rover_us <= c.rover_us {
                v.push(format!("t={}: accepted command {} expired at {} (rover {})", c.at, c.cmd.sequence, c.cmd.expires_rover_us, c.rover_us));
            }
            if c.cmd.expires_rover_us - c.rover_us.min(c.cmd.expires_rover_us) > self.cfg.rover.max_command_ttl_ms * MS {
                v.push(format!("t={}: accepted command {} living beyond max_command_ttl_ms", c.at, c.cmd.sequence));
            }
        }
        for (i, d) in t.drive.iter().enumerate() {
            let Some(seq) = d.out.command_sequence else {
                if d.out.twist != Twist::STOP {
                    v.push(format!("t={}: drive moves without a command: {:?}", d.at, d.out));
                }
                continue;
            };
            let Some(c) = t.commands_rx.iter().rev().find(|c| c.at <= d.at && c.result.is_ok() && c.cmd.sequence == seq) else {
                v.push(format!("t={}: drive applies command {seq}, never accepted", d.at));
                continue;
            };
            let valid_until = (c.rover_us + c.timeout_us).min(c.cmd.expires_rover_us);
            if d.rover_us >= valid_until {
                v.push(format!("t={}: drive applies command {seq} at rover {} past its validity {valid_until}", d.at, d.rover_us));
            }
            if d.out.twist != c.cmd.twist || d.out.valid_until_us != Some(valid_until) {
                v.push(format!("t={}: drive {:?} does not match command {:?} (valid until {valid_until})", d.at, d.out, c.cmd));
            }
            let next = t.drive.get(i + 1).map_or(self.rover_clock(self.now), |n| n.rover_us);
            if next > valid_until && valid_until <= self.rover_clock(self.now) {
                v.push(format!("t={}: command {seq} held until rover {next}, {} µs past its validity {valid_until}", d.at, next - valid_until));
            }
        }
        for f in t.frames_rx.iter().filter(|f| !f.intact) {
            v.push(format!("t={}: frame {} arrived corrupted", f.at, f.seq));
        }
        for (at, m) in &t.malformed {
            v.push(format!("t={at}: malformed: {m}"));
        }
        v
    }

    /// Panics with the violations, if any, naming `ctx` (say, the seed).
    pub fn assert_safe(&self, ctx: &str) {
        let v = self.violations();
        assert!(v.is_empty(), "{ctx}: {} safety violations, first ones:\n{}", v.len(), v.iter().take(8).cloned().collect::<Vec<_>>().join("\n"));
    }

    /// The trace between two virtual times, in words (for failure messages and reports).
    pub fn describe(&self, from: u64, to: u64) -> String {
        let t = &self.trace;
        let mut lines: Vec<(u64, String)> = Vec::new();
        let ms = |x: u64| format!("{:.3}", (x as f64 - T0 as f64) / 1000.0);
        let inside = |x: u64| from <= x && x <= to;
        for d in t.drive.iter().filter(|d| inside(d.at)) {
            lines.push((d.at, format!("drive {:?} {:?} cmd {:?} valid_until {:?}", d.out.state, d.out.twist, d.out.command_sequence, d.out.valid_until_us)));
        }
        for c in t.commands_rx.iter().filter(|c| inside(c.at)) {
            lines
                .push((c.at, format!("rover got cmd {} (frame {}) expires {} → {:?}", c.cmd.sequence, c.cmd.frame_sequence, c.cmd.expires_rover_us, c.result)));
        }
        for c in t.commands_tx.iter().filter(|c| inside(c.at)) {
            lines.push((
                c.at,
                format!("station sent cmd {} {:?} {:?} (frame {}, fresh {})", c.cmd.sequence, c.cmd.reason, c.cmd.twist, c.cmd.frame_sequence, c.fresh),
            ));
        }
        for f in t.frames_tx.iter().filter(|f| inside(f.at)) {
            lines.push((
                f.at,
                format!(
                    "rover started frame {} level {} {:?}/{} {} B, {}+{} shards",
                    f.seq, f.level, f.codec, f.decimation, f.bytes, f.originals, f.recoveries
                ),
            ));
        }
        for f in t.frames_rx.iter().filter(|f| inside(f.at)) {
            lines.push((f.at, format!("station got frame {} (late report {})", f.seq, f.late_report)));
        }
        for (at, seq, s) in t.jobs.iter().filter(|j| inside(j.0)).map(|j| (j.0, j.2, "job")) {
            lines.push((at, format!("{s} started on frame {seq}")));
        }
        for (at, _, s) in t.skipped.iter().filter(|s| inside(s.0)) {
            lines.push((*at, format!("skipped frame {} ({})", s.sequence, s.why)));
        }
        for c in t.conn.iter().filter(|c| inside(c.at)) {
            lines.push((c.at, format!("gen {}: {:?}", c.gen, c.event)));
        }
        for (at, l) in t.levels.iter().filter(|l| inside(l.0)) {
            lines.push((*at, format!("level → {l}")));
        }
        lines.sort_by_key(|l| l.0);
        let mut s = String::new();
        for (at, l) in lines {
            let _ = writeln!(s, "  {:>12} ms  {l}", ms(at));
        }
        s
    }

    /// Whether the rover is connected.
    pub fn connected(&self) -> bool {
        self.rover.session.state() == RoverLinkState::Connected && self.rover.live.is_some()
    }
}

/// A virtual time on a clock `offset` µs ahead of it.
fn clock(t: u64, offset: i64) -> u64 {
    u64::try_from(t as i64 + offset).unwrap_or_else(|_| panic!("clock offset {offset} takes virtual time {t} below zero"))
}

fn frame_seq(p: &Packet) -> u64 {
    match p.carrier {
        Carrier::FrameStream { seq } => seq,
        _ => 0,
    }
}

fn add_stats(a: &mut AssemblerStats, b: AssemblerStats) {
    a.frames_completed += b.frames_completed;
    a.frames_recovered += b.frames_recovered;
    a.frames_abandoned += b.frames_abandoned;
    a.chunks_stale += b.chunks_stale;
    a.chunks_duplicate += b.chunks_duplicate;
}

/// A small deterministic depth scene (mm): a ground plane seen from a
/// camera 0.25 m up, a wall at 6 m above the horizon, a box at 1.5 m,
/// a little sensor noise and a few holes. Only its encoded size and bytes matter.
fn scene(width: u32, height: u32, intr: &Intrinsics) -> DepthImage {
    let mut s: u64 = 0x2545_F491_4F6C_DD1D;
    let mut data = Vec::with_capacity((width * height) as usize);
    let horizon = intr.ppy - 0.17 * intr.fy; // ~10° tilt down
    for v in 0..height {
        for u in 0..width {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            let below = v as f32 - horizon;
            let mut z_mm = if below > 1.0 { (250.0 * intr.fy / below).min(6000.0) } else { 6000.0 };
            let in_box = u > width / 3 && u < width / 2 && v > height / 3 && v < 2 * height / 3;
            if in_box {
                z_mm = 1500.0;
            }
            let noise = ((s >> 40) % 9) as f32 - 4.0;
            let z = (z_mm + noise * z_mm / 2000.0).max(100.0) as u16;
            data.push(if (s >> 20) & 31 == 0 { 0 } else { z });
        }
    }
    DepthImage { width, height, depth_unit_m: 0.001, data }
}
