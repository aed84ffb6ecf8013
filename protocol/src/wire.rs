//! Framing and bincode encoding with explicit size limits.
//!
//! This is the only module that knows the byte layout of link messages: every
//! message is `[WIRE_TAG, WIRE_VERSION]` followed by its bincode 2 (standard
//! config, varint) body. Decoders are given a hostile peer's bytes, so each
//! one is bounded (the message size, then a bincode limit sized to the input:
//! [`decode_sized`]), rejects trailing bytes, and returns a [`WireError`]
//! rather than panicking.
//!
//! Three carriers use it:
//! - a QUIC uni stream carries exactly one [`RoverMessage::Frame`]
//!   ([`encode_frame_stream`] / [`decode_frame_stream`], [`MAX_FRAME_MESSAGE`]);
//!   the same bytes, cut into [`RoverMessage::FrameChunk`]s by
//!   [`crate::frame_fec`], make a frame sent as datagrams;
//! - a QUIC datagram carries one control message or frame chunk ([`encode_rover`] /
//!   [`decode_rover`], [`encode_station`] / [`decode_station`], [`MAX_CONTROL_MESSAGE`]);
//! - the control bi-stream carries length-prefixed control messages
//!   ([`length_prefixed`], [`FrameReader`]).

use serde::de::DeserializeOwned;
use serde::Serialize;

use crate::messages::{CloudFrame, RoverMessage, StationMessage};

/// First byte of every encoded message: cheaply rejects stray bytes.
pub const WIRE_TAG: u8 = 0xD4;
/// Second byte: the wire layout version (bumped with [`crate::messages::PROTOCOL_VERSION`]).
pub const WIRE_VERSION: u8 = 4;

/// Largest control message (Hello, command, telemetry, ping) in bytes.
pub const MAX_CONTROL_MESSAGE: usize = 64 * 1024;
/// Largest frame message: a raw 16 Mpx u16 image (the [`crate::camera::MAX_PIXELS`]
/// cap) plus headroom for the header.
pub const MAX_FRAME_MESSAGE: usize = 32 * 1024 * 1024 + 64 * 1024;

const CONTROL_CONFIG: bincode::config::Configuration<
    bincode::config::LittleEndian,
    bincode::config::Varint,
    bincode::config::Limit<MAX_CONTROL_MESSAGE>,
> = bincode::config::standard().with_limit::<MAX_CONTROL_MESSAGE>();

const FRAME_CONFIG: bincode::config::Configuration<
    bincode::config::LittleEndian,
    bincode::config::Varint,
    bincode::config::Limit<MAX_FRAME_MESSAGE>,
> = bincode::config::standard().with_limit::<MAX_FRAME_MESSAGE>();

/// Why bytes could not be encoded or decoded.
#[derive(Debug, thiserror::Error, PartialEq, Eq)]
pub enum WireError {
    #[error("message of {len} bytes exceeds the {limit}-byte limit")]
    TooLarge { len: usize, limit: usize },
    #[error("truncated message: {0}")]
    Truncated(String),
    #[error("not a link message (bad tag byte {0:#04x})")]
    BadTag(u8),
    #[error("unsupported wire version {got} (this build speaks {WIRE_VERSION})")]
    BadVersion { got: u8 },
    #[error("malformed message: {0}")]
    Malformed(String),
    #[error("{0} unexpected trailing bytes after the message")]
    TrailingBytes(usize),
    #[error("expected a frame message, got another kind")]
    NotAFrame,
    #[error("encode: {0}")]
    Encode(String),
}

/// Says what is wrong with bytes bincode could not decode, in words for the
/// person who supplied them (bincode's own `Display` is its `Debug` output).
/// Every decoder of ours that uses bincode (link messages, recordings)
/// reports through this.
pub fn describe_decode_error(e: &bincode::error::DecodeError) -> String {
    use bincode::error::DecodeError as E;
    match e {
        E::UnexpectedEnd { additional } => format!("ends early (at least {additional} more bytes needed)"),
        E::LimitExceeded => "a length in it exceeds the size limit".into(),
        E::InvalidIntegerType { .. } | E::NonZeroTypeIsZero { .. } => "an integer field holds an invalid value".into(),
        E::UnexpectedVariant { type_name, found, .. } => format!("unknown {} kind {found}", type_name.rsplit("::").next().unwrap_or(type_name)),
        E::Utf8 { .. } => "a text field is not valid UTF-8".into(),
        E::InvalidCharEncoding(_) => "a character field is not valid UTF-8".into(),
        E::InvalidBooleanValue(v) => format!("a yes/no field holds {v}, not 0 or 1"),
        E::ArrayLengthMismatch { required, found } => format!("an array has {found} elements, {required} expected"),
        E::OutsideUsizeRange(n) => format!("a length of {n} is beyond this machine's range"),
        E::EmptyEnum { type_name } => format!("{type_name} has no values"),
        E::InvalidDuration { .. } | E::InvalidSystemTime { .. } => "a time field is out of range".into(),
        E::Io { inner, .. } => format!("read failed: {inner}"),
        E::Other(m) => (*m).to_string(),
        // serde's own messages ("invalid value: integer `5`, expected …") are already words.
        E::OtherString(m) => m.clone(),
        _ => "the bytes do not form a valid message".into(),
    }
}

/// Deserializes a sequence without trusting its declared length for the
/// allocation: serde pre-sizes a `Vec` up to 1 MiB from the length prefix
/// alone, which bincode does not check against the bytes left. For short
/// lists in messages (a Hello's codecs).
pub fn short_seq<'de, D, T>(d: D) -> Result<Vec<T>, D::Error>
where
    D: serde::Deserializer<'de>,
    T: serde::Deserialize<'de>,
{
    struct V<T>(std::marker::PhantomData<T>);
    impl<'de, T: serde::Deserialize<'de>> serde::de::Visitor<'de> for V<T> {
        type Value = Vec<T>;
        fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
            f.write_str("a short list")
        }
        fn visit_seq<A: serde::de::SeqAccess<'de>>(self, mut seq: A) -> Result<Vec<T>, A::Error> {
            let mut v = Vec::with_capacity(seq.size_hint().unwrap_or(0).min(16));
            while let Some(x) = seq.next_element()? {
                v.push(x);
            }
            Ok(v)
        }
    }
    d.deserialize_seq(V(std::marker::PhantomData))
}

fn encode_with<T: Serialize, C: bincode::config::Config>(msg: &T, config: C, limit: usize) -> Result<Vec<u8>, WireError> {
    let mut out = vec![WIRE_TAG, WIRE_VERSION];
    bincode::serde::encode_into_std_write(msg, &mut out, config).map_err(|e| match e {
        bincode::error::EncodeError::UnexpectedEnd => WireError::TooLarge { len: usize::MAX, limit },
        other => WireError::Encode(other.to_string()),
    })?;
    if out.len() > limit {
        return Err(WireError::TooLarge { len: out.len(), limit });
    }
    Ok(out)
}

/// Decodes bincode `body` with a limit sized to it: 16× its length (at least
/// 4 KiB), in tiers up to 64 MiB. bincode allocates a declared string or
/// byte length after checking it only against the config's limit, not
/// against the bytes left, so a fixed 32 MiB limit let a 9-byte message
/// allocate 32 MiB; now what a length prefix can make the decoder allocate
/// is bounded by 16× the input (what a legitimate message holds in memory
/// is at most 8× its varint bytes). Every bincode decoder of ours (link
/// messages, recordings) goes through this.
pub fn decode_sized<T: DeserializeOwned>(body: &[u8]) -> Result<(T, usize), bincode::error::DecodeError> {
    use bincode::config::standard;
    let need = body.len().saturating_mul(16).max(4096);
    macro_rules! tiers {
        ($($n:expr),*) => {
            $(if need <= $n {
                return bincode::serde::decode_from_slice(body, standard().with_limit::<{ $n }>());
            })*
        };
    }
    tiers!(4096, 64 << 10, 1 << 20, 8 << 20, 64 << 20);
    bincode::serde::decode_from_slice(body, standard().with_limit::<{ 1 << 30 }>())
}

fn decode_with<T: DeserializeOwned>(bytes: &[u8], limit: usize) -> Result<T, WireError> {
    if bytes.len() > limit {
        return Err(WireError::TooLarge { len: bytes.len(), limit });
    }
    match bytes {
        [] | [_] => return Err(WireError::Truncated(format!("{} bytes, header needs 2", bytes.len()))),
        [tag, ..] if *tag != WIRE_TAG => return Err(WireError::BadTag(*tag)),
        [_, v, ..] if *v != WIRE_VERSION => return Err(WireError::BadVersion { got: *v }),
        _ => {}
    }
    let body = &bytes[2..];
    let (msg, used): (T, usize) = decode_sized(body).map_err(|e| match e {
        bincode::error::DecodeError::UnexpectedEnd { additional } => {
            WireError::Truncated(format!("needs at least {additional} more bytes"))
        }
        // A length inside the message claims more than it can hold (the message itself was within `limit`).
        other => WireError::Malformed(describe_decode_error(&other)),
    })?;
    if used != body.len() {
        return Err(WireError::TrailingBytes(body.len() - used));
    }
    Ok(msg)
}

/// Encodes a rover control message (anything but a frame: those go on their own stream).
pub fn encode_rover(msg: &RoverMessage) -> Result<Vec<u8>, WireError> {
    encode_with(msg, CONTROL_CONFIG, MAX_CONTROL_MESSAGE)
}

/// Decodes a rover control message (datagram or one length-prefixed record).
pub fn decode_rover(bytes: &[u8]) -> Result<RoverMessage, WireError> {
    decode_with(bytes, MAX_CONTROL_MESSAGE)
}

/// Encodes a station message (datagram or one length-prefixed record).
pub fn encode_station(msg: &StationMessage) -> Result<Vec<u8>, WireError> {
    encode_with(msg, CONTROL_CONFIG, MAX_CONTROL_MESSAGE)
}

/// Decodes a station message.
pub fn decode_station(bytes: &[u8]) -> Result<StationMessage, WireError> {
    decode_with(bytes, MAX_CONTROL_MESSAGE)
}

/// Encodes a frame as the whole content of one uni stream.
pub fn encode_frame_stream(frame: &CloudFrame) -> Result<Vec<u8>, WireError> {
    // Serialize through the enum so the stream is self-describing, without cloning the payload.
    #[derive(Serialize)]
    enum Borrowed<'a> {
        #[allow(dead_code)]
        Hello(()),
        Frame(&'a CloudFrame),
    }
    encode_with(&Borrowed::Frame(frame), FRAME_CONFIG, MAX_FRAME_MESSAGE)
}

/// Decodes the content of one frame stream; anything but a frame is an error.
pub fn decode_frame_stream(bytes: &[u8]) -> Result<CloudFrame, WireError> {
    match decode_with::<RoverMessage>(bytes, MAX_FRAME_MESSAGE)? {
        RoverMessage::Frame(f) => Ok(f),
        _ => Err(WireError::NotAFrame),
    }
}

/// Prefixes an encoded control message with its length (u32 little-endian),
/// for the control bi-stream.
pub fn length_prefixed(encoded: &[u8]) -> Vec<u8> {
    let mut out = Vec::with_capacity(encoded.len() + 4);
    out.extend_from_slice(&(encoded.len() as u32).to_le_bytes());
    out.extend_from_slice(encoded);
    out
}

/// Sans-IO splitter for the control bi-stream: feed it whatever bytes arrive,
/// take whole records out. Bounded: a length prefix over
/// [`MAX_CONTROL_MESSAGE`] is an error, and it never buffers more than one record.
#[derive(Debug, Default)]
pub struct FrameReader {
    buf: Vec<u8>,
}

impl FrameReader {
    pub fn new() -> Self {
        Self::default()
    }

    /// Appends received bytes.
    pub fn push(&mut self, bytes: &[u8]) {
        self.buf.extend_from_slice(bytes);
    }

    /// The next complete record (without its prefix), `Ok(None)` if more bytes are needed.
    pub fn next_record(&mut self) -> Result<Option<Vec<u8>>, WireError> {
        if self.buf.len() < 4 {
            return Ok(None);
        }
        let len = u32::from_le_bytes([self.buf[0], self.buf[1], self.buf[2], self.buf[3]]) as usize;
        if len > MAX_CONTROL_MESSAGE {
            return Err(WireError::TooLarge { len, limit: MAX_CONTROL_MESSAGE });
        }
        if self.buf.len() < 4 + len {
            return Ok(None);
        }
        let record = self.buf[4..4 + len].to_vec();
        self.buf.drain(..4 + len);
        Ok(Some(record))
    }

    /// Bytes held that do not yet form a record (a stream that ends with some is truncated).
    pub fn pending(&self) -> usize {
        self.buf.len()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::camera::{Extrinsics, Intrinsics};
    use crate::messages::*;
    use rand::{Rng, SeedableRng};

    fn frame(payload_len: usize) -> CloudFrame {
        CloudFrame {
            sequence: 7,
            capture_us: 1_000_000,
            source_us: 1_000_000,
            sent_us: 1_000_500,
            codec: CodecId::Raw16,
            width: 4,
            height: 2,
            intrinsics: Intrinsics::from_fov(4, 2, 1.5, 1.0),
            odometry: Some(Pose2D { x_m: 1.0, y_m: -2.0, yaw_rad: 0.5 }),
            payload: (0..payload_len).map(|i| i as u8).collect(),
        }
    }

    fn rover_messages() -> Vec<RoverMessage> {
        vec![
            RoverMessage::Hello(Hello {
                protocol_version: PROTOCOL_VERSION,
                rover_id: "rover-1".into(),
                camera_model: "D435".into(),
                intrinsics: Intrinsics::d435_848x480(),
                extrinsics: Extrinsics::default(),
                depth_unit_m: 0.001,
                codecs: vec![CodecId::DepthLossless, CodecId::Raw16],
            }),
            RoverMessage::Telemetry(Telemetry {
                time_us: 5,
                drive_state: DriveState::WatchdogStop,
                applied: Twist::STOP,
                battery_v: Some(12.1),
                link: LinkStats { frames_sent: 3, ..Default::default() },
                last_latency: Some(FrameLatency { frame_sequence: 2, ..Default::default() }),
                degradation_level: 2,
            }),
            RoverMessage::Ping(Ping { nonce: 9, sent_us: 123 }),
            RoverMessage::Pong(Pong { nonce: 9, ping_sent_us: 123, reply_us: 456 }),
        ]
    }

    fn station_messages() -> Vec<StationMessage> {
        vec![
            StationMessage::HelloReply(HelloReply::Accepted {
                protocol_version: PROTOCOL_VERSION,
                station_id: "station".into(),
                codec: CodecId::DepthLossless,
                command_timeout_us: 250_000,
            }),
            StationMessage::HelloReply(HelloReply::Rejected { reason: "no".into() }),
            StationMessage::Steer(SteerCommand {
                sequence: 1,
                frame_sequence: 2,
                issued_us: 3,
                expires_rover_us: 4,
                twist: Twist { linear_mps: 0.5, angular_radps: -0.2 },
                reason: SteerReason::Obstacle,
            }),
            StationMessage::Ping(Ping { nonce: 1, sent_us: 2 }),
            StationMessage::Pong(Pong { nonce: 1, ping_sent_us: 2, reply_us: 3 }),
            StationMessage::FrameTiming(FrameTiming { frame_sequence: 4, received_us: 5, processed_us: 6, obstacles: 2 }),
        ]
    }

    #[test]
    fn round_trips_every_message() {
        for m in rover_messages() {
            assert_eq!(decode_rover(&encode_rover(&m).unwrap()).unwrap(), m);
        }
        for m in station_messages() {
            assert_eq!(decode_station(&encode_station(&m).unwrap()).unwrap(), m);
        }
        let f = frame(1000);
        assert_eq!(decode_frame_stream(&encode_frame_stream(&f).unwrap()).unwrap(), f);
    }

    #[test]
    fn every_truncation_is_an_error() {
        for m in rover_messages() {
            let bytes = encode_rover(&m).unwrap();
            for cut in 0..bytes.len() {
                assert!(decode_rover(&bytes[..cut]).is_err(), "{m:?} cut at {cut} decoded");
            }
        }
        for m in station_messages() {
            let bytes = encode_station(&m).unwrap();
            for cut in 0..bytes.len() {
                assert!(decode_station(&bytes[..cut]).is_err(), "{m:?} cut at {cut} decoded");
            }
        }
        let f = encode_frame_stream(&frame(300)).unwrap();
        for cut in 0..f.len() {
            assert!(decode_frame_stream(&f[..cut]).is_err(), "frame cut at {cut} decoded");
        }
    }

    #[test]
    fn trailing_bytes_rejected() {
        let mut b = encode_station(&station_messages()[2]).unwrap();
        b.push(0);
        assert_eq!(decode_station(&b), Err(WireError::TrailingBytes(1)));
    }

    #[test]
    fn wrong_tag_and_version_rejected() {
        let mut b = encode_rover(&rover_messages()[2]).unwrap();
        b[0] = 0x00;
        assert_eq!(decode_rover(&b), Err(WireError::BadTag(0)));
        b[0] = WIRE_TAG;
        b[1] = 99;
        assert_eq!(decode_rover(&b), Err(WireError::BadVersion { got: 99 }));
    }

    #[test]
    fn oversize_input_rejected_before_decoding() {
        let big = vec![WIRE_TAG; MAX_CONTROL_MESSAGE + 1];
        assert!(matches!(decode_station(&big), Err(WireError::TooLarge { .. })));
        // A control message that would exceed the limit cannot be encoded either.
        let hello = Hello {
            protocol_version: 1,
            rover_id: "x".repeat(MAX_CONTROL_MESSAGE),
            camera_model: String::new(),
            intrinsics: Intrinsics::d435_848x480(),
            extrinsics: Extrinsics::default(),
            depth_unit_m: 0.001,
            codecs: vec![],
        };
        assert!(matches!(encode_rover(&RoverMessage::Hello(hello)), Err(WireError::TooLarge { .. })));
    }

    #[test]
    fn huge_length_prefix_inside_body_is_rejected_without_allocating() {
        // RoverMessage::Hello (variant 0), version 1, then a rover_id claiming u64::MAX bytes.
        let mut b = vec![WIRE_TAG, WIRE_VERSION, 0, 1, 0xFF];
        b.extend_from_slice(&u64::MAX.to_le_bytes());
        assert!(decode_rover(&b).is_err());
        // Same on the frame path with a payload length just over the limit.
        let mut f = encode_frame_stream(&frame(0)).unwrap();
        f.pop(); // drop the empty payload's length byte 0
        f.push(0xFC);
        f.extend_from_slice(&((MAX_FRAME_MESSAGE as u32) + 1).to_le_bytes());
        assert!(decode_frame_stream(&f).is_err());
    }

    #[test]
    fn frame_stream_rejects_other_messages() {
        let hello = encode_rover(&rover_messages()[0]).unwrap();
        assert_eq!(decode_frame_stream(&hello), Err(WireError::NotAFrame));
    }

    #[test]
    fn random_garbage_never_panics_and_mostly_errors() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(42);
        let mut accepted = 0;
        for i in 0..20_000 {
            let len = rng.gen_range(0..200);
            let mut b: Vec<u8> = (0..len).map(|_| rng.gen()).collect();
            // Half of the cases get a valid header so the body decoder is exercised.
            if i % 2 == 0 && b.len() >= 2 {
                b[0] = WIRE_TAG;
                b[1] = WIRE_VERSION;
            }
            accepted += decode_rover(&b).is_ok() as u32;
            accepted += decode_station(&b).is_ok() as u32;
            accepted += decode_frame_stream(&b).is_ok() as u32;
        }
        // Random bytes occasionally form a valid tiny message (e.g. a Ping); they must not often.
        assert!(accepted < 400, "{accepted} garbage inputs decoded");
    }

    #[test]
    fn frame_reader_splits_and_bounds_records() {
        let msgs = station_messages();
        let mut stream = Vec::new();
        for m in &msgs {
            stream.extend(length_prefixed(&encode_station(m).unwrap()));
        }
        let mut r = FrameReader::new();
        let mut out = Vec::new();
        // Feed one byte at a time: records must come out whole and in order.
        for b in &stream {
            r.push(std::slice::from_ref(b));
            while let Some(rec) = r.next_record().unwrap() {
                out.push(decode_station(&rec).unwrap());
            }
        }
        assert_eq!(out, msgs);
        assert_eq!(r.pending(), 0);
        let mut r = FrameReader::new();
        r.push(&((MAX_CONTROL_MESSAGE as u32) + 1).to_le_bytes());
        assert!(matches!(r.next_record(), Err(WireError::TooLarge { .. })));
    }
}
