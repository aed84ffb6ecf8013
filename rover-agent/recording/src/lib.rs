//! Crash-safe, append-only capture files (`.rvrcap`): the format, its writer
//! and its reader. The rover agent records and replays them
//! (`rover-agent record`, its replay source); the station replays them
//! offline (`ground-station replay`). Depends only on `protocol`.
//!
//! Layout (all integers little-endian):
//!
//! ```text
//! file    = header frame* end?
//! header  = MAGIC(8) version:u16 len:u32 crc32:u32 body[len]     body = bincode(RecordingHeader)
//! frame   = FRAME_MARK(4) len:u32 crc32:u32 body[len]            body = bincode(FrameRecord)
//! end     = END_MARK(4) len:u32 crc32:u32 body[len]              body = bincode(EndRecord)
//! ```
//!
//! The end record is written by [`RecordingWriter::finish`] (format 2): a file
//! without one was not closed by its writer (killed, power cut, or cut at a
//! frame boundary), which the reader reports even when every frame is intact.
//! Format 1 files (no end records) are still read.
//!
//! Each frame is assembled in memory and handed to the kernel in one
//! `write`, with no user-space buffering, so a killed process (`kill -9`, a
//! panic elsewhere) loses at most the frame being written. Against power
//! loss the writer calls `sync_data` every [`SyncPolicy::every_frames`]
//! frames (default 1): at most that many frames are lost. Earlier bytes are
//! never rewritten (the header is written once, at creation).
//!
//! The reader checks every length and CRC and stops at the first damaged or
//! incomplete frame, reporting its byte offset, its index and why; every
//! frame before it replays normally.

use std::fs::{File, OpenOptions};
use std::io::{self, Read, Write};
use std::path::{Path, PathBuf};
use std::time::Duration;

use protocol::camera::{DepthImage, Extrinsics, Intrinsics};
use protocol::depth_codec::{self, CodecError};
use protocol::messages::{CodecId, Pose2D};
use serde::{Deserialize, Serialize};

/// One depth frame as a source delivers it (and a recording holds it).
#[derive(Debug, Clone, PartialEq)]
pub struct Frame {
    /// Per-source sequence number, from 0, without gaps unless frames were lost.
    pub sequence: u64,
    /// Capture time on the rover's clock (µs). Replays keep the recorded times.
    pub capture_us: u64,
    pub intrinsics: Intrinsics,
    pub extrinsics: Extrinsics,
    pub depth: DepthImage,
    /// The rover's odometry pose at capture, where the source knows it (simulator, recordings of it).
    pub odometry: Option<Pose2D>,
}

/// What a source says about itself (goes into Hello and recording headers).
#[derive(Debug, Clone, PartialEq)]
pub struct SourceInfo {
    pub camera_model: String,
    pub intrinsics: Intrinsics,
    pub extrinsics: Extrinsics,
    pub depth_unit_m: f32,
    /// Nominal frame rate, if the source has one.
    pub fps: Option<f32>,
}

/// First bytes of every capture file (the CR LF catches text-mode mangling, like PNG's).
pub const MAGIC: [u8; 8] = *b"RVRCAP\r\n";
/// Marks the start of each frame record.
pub const FRAME_MARK: [u8; 4] = *b"FRM1";
/// Marks the end record a clean close writes.
pub const END_MARK: [u8; 4] = *b"END1";
/// Format version written by this code.
pub const FORMAT_VERSION: u16 = 2;
/// Oldest format version the reader accepts (1: no end records).
pub const OLDEST_FORMAT_VERSION: u16 = 1;
/// Largest frame record the reader accepts (a 16 Mpx raw frame is 32 MiB).
pub const MAX_RECORD: u32 = 64 << 20;
const MAX_HEADER: u32 = 1 << 20;
const HEADER_PREFIX: usize = 8 + 2 + 4 + 4;
const FRAME_PREFIX: usize = 4 + 4 + 4;

/// What the file says about its camera, written once at the start.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RecordingHeader {
    pub camera_model: String,
    pub intrinsics: Intrinsics,
    pub extrinsics: Extrinsics,
    pub depth_unit_m: f32,
    pub fps: Option<f32>,
    /// Codec of the frames (each frame also names its own).
    pub codec: CodecId,
    /// Wall-clock creation time (ms since the Unix epoch), for humans only.
    pub created_unix_ms: u64,
}

/// The last record of a cleanly closed file.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct EndRecord {
    /// Frames the writer wrote (the reader checks it read as many).
    pub frames: u64,
}

/// One stored frame: capture metadata and the compressed depth.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FrameRecord {
    pub sequence: u64,
    pub capture_us: u64,
    pub intrinsics: Intrinsics,
    pub extrinsics: Extrinsics,
    pub depth_unit_m: f32,
    pub codec: CodecId,
    pub width: u32,
    pub height: u32,
    pub odometry: Option<Pose2D>,
    // serde_bytes: the same bytes in the file as a plain Vec<u8>, without serde pre-sizing from the length.
    #[serde(with = "serde_bytes")]
    pub payload: Vec<u8>,
}

impl FrameRecord {
    /// Compresses `frame` with `codec`.
    pub fn encode(frame: &Frame, codec: CodecId) -> Result<FrameRecord, CodecError> {
        let mut payload = Vec::new();
        depth_codec::encode(codec, &frame.depth, &mut payload)?;
        Ok(FrameRecord {
            sequence: frame.sequence,
            capture_us: frame.capture_us,
            intrinsics: frame.intrinsics,
            extrinsics: frame.extrinsics,
            depth_unit_m: frame.depth.depth_unit_m,
            codec,
            width: frame.depth.width,
            height: frame.depth.height,
            odometry: frame.odometry,
            payload,
        })
    }

    /// Decompresses into a source frame.
    pub fn decode(&self) -> Result<Frame, CodecError> {
        let data = depth_codec::decode(self.codec, &self.payload, self.width, self.height)?;
        Ok(Frame {
            sequence: self.sequence,
            capture_us: self.capture_us,
            intrinsics: self.intrinsics,
            extrinsics: self.extrinsics,
            depth: DepthImage {
                width: self.width,
                height: self.height,
                depth_unit_m: self.depth_unit_m,
                data,
            },
            odometry: self.odometry,
        })
    }
}

/// Errors of writing or opening a capture file.
#[derive(Debug, thiserror::Error)]
pub enum RecordingError {
    // The io::Error is in the message, not a `source`: a chain printer would repeat it.
    #[error("{path}: {err}")]
    Io { path: String, err: io::Error },
    #[error("{path}: not a capture file: {detail}")]
    BadHeader { path: String, detail: String },
    #[error("{path}: capture format version {version} is not supported (this build reads {OLDEST_FORMAT_VERSION}..={FORMAT_VERSION})")]
    Version { path: String, version: u16 },
    #[error("encoding a frame: {0}")]
    Codec(CodecError),
    #[error("invalid recording parameter: {0}")]
    Invalid(String),
}

impl From<CodecError> for RecordingError {
    fn from(e: CodecError) -> Self {
        RecordingError::Codec(e)
    }
}

/// Why a reader stopped before the end of the file.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum DamageKind {
    /// The file ends inside a frame (a crash while writing it).
    Truncated { needed: u64, available: u64 },
    /// The bytes where a frame should start are not a frame marker.
    BadMarker,
    /// A frame claims an impossible length.
    BadLength(u32),
    /// The frame's CRC32 does not match its bytes.
    Checksum { stored: u32, computed: u32 },
    /// The CRC matched but the frame does not parse (written by another version?).
    Undecodable(String),
    /// The frame parses but contradicts the header (e.g. another depth unit).
    Inconsistent(String),
    /// An end record whose frame count disagrees with the frames before it.
    BadEnd { recorded: u64, read: u64 },
    /// Bytes follow the end record.
    AfterEnd,
}

/// Where and why a reader stopped early.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Damage {
    /// Byte offset of the damaged frame's first byte.
    pub offset: u64,
    /// Index (from 0) of the damaged frame: this many frames were complete.
    pub frame_index: u64,
    pub kind: DamageKind,
}

impl std::fmt::Display for Damage {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "frame {} at byte {}: ", self.frame_index, self.offset)?;
        match &self.kind {
            DamageKind::Truncated { needed, available } => {
                write!(
                    f,
                    "file ends inside the frame ({available} of {needed} bytes present)"
                )
            }
            DamageKind::BadMarker => write!(f, "no frame marker (corrupt bytes)"),
            DamageKind::BadLength(n) => write!(f, "impossible frame length {n}"),
            DamageKind::Checksum { stored, computed } => {
                write!(
                    f,
                    "checksum mismatch (stored {stored:08x}, computed {computed:08x})"
                )
            }
            DamageKind::Undecodable(d) => write!(f, "frame does not parse: {d}"),
            DamageKind::Inconsistent(d) => write!(f, "frame contradicts the file header: {d}"),
            DamageKind::BadEnd { recorded, read } => write!(f, "end record counts {recorded} frames, but {read} precede it"),
            DamageKind::AfterEnd => write!(f, "bytes after the end record"),
        }
    }
}

/// How often the writer forces data to stable storage.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SyncPolicy {
    /// `sync_data` after every this many frames; a power cut loses at most
    /// this many frames. 1 = every frame.
    pub every_frames: u32,
}

impl Default for SyncPolicy {
    fn default() -> Self {
        SyncPolicy { every_frames: 1 }
    }
}

impl SyncPolicy {
    pub fn validate(&self) -> Result<(), RecordingError> {
        if self.every_frames == 0 {
            return Err(RecordingError::Invalid(
                "sync every_frames must be ≥ 1".into(),
            ));
        }
        Ok(())
    }
}

fn bincode_cfg() -> impl bincode::config::Config {
    bincode::config::standard().with_limit::<{ MAX_RECORD as usize }>()
}

/// Appends frames to a new capture file.
pub struct RecordingWriter {
    file: File,
    path: PathBuf,
    codec: CodecId,
    sync: SyncPolicy,
    frames: u64,
    unsynced: u32,
    bytes: u64,
    buf: Vec<u8>,
}

impl RecordingWriter {
    /// Creates `path` (refusing to overwrite an existing file) and writes the header.
    pub fn create(
        path: &Path,
        info: &SourceInfo,
        codec: CodecId,
        sync: SyncPolicy,
    ) -> Result<Self, RecordingError> {
        sync.validate()?;
        if codec == CodecId::QuantizedPoints {
            return Err(RecordingError::Codec(CodecError::NotADepthCodec(codec)));
        }
        let io_err = |source| RecordingError::Io {
            path: path.display().to_string(),
            err: source,
        };
        let mut file = OpenOptions::new()
            .write(true)
            .create_new(true)
            .open(path)
            .map_err(io_err)?;
        let header = RecordingHeader {
            camera_model: info.camera_model.clone(),
            intrinsics: info.intrinsics,
            extrinsics: info.extrinsics,
            depth_unit_m: info.depth_unit_m,
            fps: info.fps,
            codec,
            created_unix_ms: std::time::SystemTime::now()
                .duration_since(std::time::UNIX_EPOCH)
                .map(|d| d.as_millis() as u64)
                .unwrap_or(0),
        };
        let body = bincode::serde::encode_to_vec(&header, bincode_cfg())
            .map_err(|e| RecordingError::Invalid(format!("header: {e}")))?;
        let mut buf = Vec::with_capacity(HEADER_PREFIX + body.len());
        buf.extend_from_slice(&MAGIC);
        buf.extend_from_slice(&FORMAT_VERSION.to_le_bytes());
        buf.extend_from_slice(&(body.len() as u32).to_le_bytes());
        buf.extend_from_slice(&crc32fast::hash(&body).to_le_bytes());
        buf.extend_from_slice(&body);
        file.write_all(&buf).map_err(io_err)?;
        file.sync_all().map_err(io_err)?;
        // The new directory entry must survive a power cut too.
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            if let Ok(d) = File::open(dir) {
                let _ = d.sync_all();
            }
        }
        Ok(RecordingWriter {
            file,
            path: path.to_path_buf(),
            codec,
            sync,
            frames: 0,
            unsynced: 0,
            bytes: buf.len() as u64,
            buf: Vec::new(),
        })
    }

    /// Compresses and appends one frame; returns the bytes written.
    pub fn append(&mut self, frame: &Frame) -> Result<u64, RecordingError> {
        let rec = FrameRecord::encode(frame, self.codec)?;
        self.append_record(&rec)
    }

    /// Appends an already compressed frame; returns the bytes written.
    pub fn append_record(&mut self, rec: &FrameRecord) -> Result<u64, RecordingError> {
        let body = bincode::serde::encode_to_vec(rec, bincode_cfg())
            .map_err(|e| RecordingError::Invalid(format!("frame: {e}")))?;
        if body.len() as u64 > MAX_RECORD as u64 {
            return Err(RecordingError::Invalid(format!(
                "frame of {} bytes exceeds {MAX_RECORD}",
                body.len()
            )));
        }
        self.write_record(FRAME_MARK, &body)?;
        let io_err = |source| RecordingError::Io {
            path: self.path.display().to_string(),
            err: source,
        };
        self.frames += 1;
        self.unsynced += 1;
        if self.unsynced >= self.sync.every_frames {
            self.file.sync_data().map_err(io_err)?;
            self.unsynced = 0;
        }
        self.bytes += self.buf.len() as u64;
        Ok(self.buf.len() as u64)
    }

    /// Writes `mark len crc body` in one `write`: a killed process leaves whole
    /// records plus at most one partial.
    fn write_record(&mut self, mark: [u8; 4], body: &[u8]) -> Result<(), RecordingError> {
        self.buf.clear();
        self.buf.extend_from_slice(&mark);
        self.buf.extend_from_slice(&(body.len() as u32).to_le_bytes());
        self.buf.extend_from_slice(&crc32fast::hash(body).to_le_bytes());
        self.buf.extend_from_slice(body);
        self.file.write_all(&self.buf).map_err(|err| RecordingError::Io { path: self.path.display().to_string(), err })
    }

    /// Frames written so far.
    pub fn frames(&self) -> u64 {
        self.frames
    }

    /// File size so far.
    pub fn bytes(&self) -> u64 {
        self.bytes
    }

    /// Appends the end record (a clean close), syncs and closes the file.
    pub fn finish(mut self) -> Result<(), RecordingError> {
        let body = bincode::serde::encode_to_vec(EndRecord { frames: self.frames }, bincode_cfg())
            .map_err(|e| RecordingError::Invalid(format!("end record: {e}")))?;
        self.write_record(END_MARK, &body)?;
        self.file.sync_data().map_err(|err| RecordingError::Io { path: self.path.display().to_string(), err })
    }
}

/// Reads a capture file frame by frame, stopping at the first damage.
pub struct RecordingReader {
    file: io::BufReader<File>,
    path: PathBuf,
    header: RecordingHeader,
    file_len: u64,
    offset: u64,
    index: u64,
    damage: Option<Damage>,
    version: u16,
    /// The end record was read: the writer closed the file.
    closed: bool,
}

/// Reads until `buf` is full or the input ends; returns the bytes read.
fn read_full(r: &mut impl Read, buf: &mut [u8]) -> io::Result<usize> {
    let mut n = 0;
    while n < buf.len() {
        match r.read(&mut buf[n..]) {
            Ok(0) => break,
            Ok(k) => n += k,
            Err(e) if e.kind() == io::ErrorKind::Interrupted => {}
            Err(e) => return Err(e),
        }
    }
    Ok(n)
}

impl RecordingReader {
    /// Opens `path` and reads its header. A damaged header is an error (nothing is readable).
    pub fn open(path: &Path) -> Result<Self, RecordingError> {
        let p = path.display().to_string();
        let io_err = |source| RecordingError::Io {
            path: p.clone(),
            err: source,
        };
        let bad = |detail: String| RecordingError::BadHeader {
            path: p.clone(),
            detail,
        };
        let f = File::open(path).map_err(io_err)?;
        let file_len = f.metadata().map_err(io_err)?.len();
        let mut file = io::BufReader::with_capacity(1 << 20, f);
        let mut pre = [0u8; HEADER_PREFIX];
        let n = read_full(&mut file, &mut pre).map_err(io_err)?;
        if n < 8 || pre[..8] != MAGIC {
            return Err(bad("wrong magic bytes".into()));
        }
        if n < HEADER_PREFIX {
            return Err(bad(format!("file ends inside the header ({n} bytes)")));
        }
        let version = u16::from_le_bytes([pre[8], pre[9]]);
        if !(OLDEST_FORMAT_VERSION..=FORMAT_VERSION).contains(&version) {
            return Err(RecordingError::Version {
                path: p.clone(),
                version,
            });
        }
        let len = u32::from_le_bytes(pre[10..14].try_into().unwrap());
        let crc = u32::from_le_bytes(pre[14..18].try_into().unwrap());
        if len > MAX_HEADER {
            return Err(bad(format!("header length {len} is impossible")));
        }
        let mut body = vec![0u8; len as usize];
        let n = read_full(&mut file, &mut body).map_err(io_err)?;
        if n < body.len() {
            return Err(bad(format!(
                "file ends inside the header ({} of {len} bytes)",
                n
            )));
        }
        if crc32fast::hash(&body) != crc {
            return Err(bad("header checksum mismatch".into()));
        }
        let (header, used): (RecordingHeader, usize) =
            protocol::wire::decode_sized(&body)
                .map_err(|e| bad(format!("header: {}", protocol::wire::describe_decode_error(&e))))?;
        if used != body.len() {
            return Err(bad("header has trailing bytes".into()));
        }
        Ok(RecordingReader {
            file,
            path: path.to_path_buf(),
            header,
            file_len,
            offset: (HEADER_PREFIX + body.len()) as u64,
            index: 0,
            damage: None,
            version,
            closed: false,
        })
    }

    pub fn header(&self) -> &RecordingHeader {
        &self.header
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Where reading stopped early, once `next_record` has returned `None` because of it.
    pub fn damage(&self) -> Option<&Damage> {
        self.damage.as_ref()
    }

    /// Byte offset of the next frame.
    pub fn offset(&self) -> u64 {
        self.offset
    }

    /// True once the end record was read: the writer closed the file cleanly.
    pub fn closed(&self) -> bool {
        self.closed
    }

    /// The next complete, checksummed frame; `None` at the end of the file or at damage
    /// (see [`RecordingReader::damage`]). `Err` only for I/O failures.
    pub fn next_record(&mut self) -> Result<Option<FrameRecord>, RecordingError> {
        if self.damage.is_some() {
            return Ok(None);
        }
        let io_err = |source| RecordingError::Io {
            path: self.path.display().to_string(),
            err: source,
        };
        if self.closed {
            return Ok(None);
        }
        let mut pre = [0u8; FRAME_PREFIX];
        let n = read_full(&mut self.file, &mut pre).map_err(io_err)?;
        if n == 0 {
            return Ok(None);
        }
        let marker = &pre[..n.min(4)];
        let is_end = self.version >= 2 && marker == &END_MARK[..marker.len()];
        let stop = |s: &mut Self, kind| {
            s.damage = Some(Damage {
                offset: s.offset,
                frame_index: s.index,
                kind,
            });
            Ok(None)
        };
        if !is_end && marker != &FRAME_MARK[..marker.len()] {
            return stop(self, DamageKind::BadMarker);
        }
        if n < FRAME_PREFIX {
            return stop(
                self,
                DamageKind::Truncated {
                    needed: FRAME_PREFIX as u64,
                    available: n as u64,
                },
            );
        }
        let len = u32::from_le_bytes(pre[4..8].try_into().unwrap());
        let crc = u32::from_le_bytes(pre[8..12].try_into().unwrap());
        if len > MAX_RECORD {
            return stop(self, DamageKind::BadLength(len));
        }
        let needed = (FRAME_PREFIX as u64) + len as u64;
        let available = self.file_len.saturating_sub(self.offset);
        if available < needed {
            // Known from the file size: no need to allocate what a corrupt length claims.
            return stop(self, DamageKind::Truncated { needed, available });
        }
        let mut body = vec![0u8; len as usize];
        let got = read_full(&mut self.file, &mut body).map_err(io_err)?;
        if got < body.len() {
            return stop(
                self,
                DamageKind::Truncated {
                    needed,
                    available: (FRAME_PREFIX + got) as u64,
                },
            );
        }
        let computed = crc32fast::hash(&body);
        if computed != crc {
            return stop(
                self,
                DamageKind::Checksum {
                    stored: crc,
                    computed,
                },
            );
        }
        if is_end {
            let end: EndRecord = match protocol::wire::decode_sized(&body) {
                Ok((end, used)) if used == body.len() => end,
                _ => return stop(self, DamageKind::Undecodable("end record does not parse".into())),
            };
            if end.frames != self.index {
                return stop(self, DamageKind::BadEnd { recorded: end.frames, read: self.index });
            }
            self.offset += needed;
            if self.offset < self.file_len {
                return stop(self, DamageKind::AfterEnd);
            }
            self.closed = true;
            return Ok(None);
        }
        let rec: FrameRecord = match protocol::wire::decode_sized(&body) {
            Ok((rec, used)) if used == body.len() => rec,
            Ok(_) => return stop(self, DamageKind::Undecodable("trailing bytes".into())),
            Err(e) => return stop(self, DamageKind::Undecodable(protocol::wire::describe_decode_error(&e))),
        };
        // Replayed frames carry their own unit; one the header does not state is refused, not guessed.
        let (unit, header_unit) = (rec.depth_unit_m, self.header.depth_unit_m);
        if !(unit.is_finite() && unit > 0.0 && (unit - header_unit).abs() <= header_unit.abs() * 1e-6) {
            return stop(self, DamageKind::Inconsistent(format!("depth unit {unit} m, the header says {header_unit} m")));
        }
        self.offset += needed;
        self.index += 1;
        Ok(Some(rec))
    }
}

/// What `rover-agent info` prints about a capture file.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Summary {
    pub path: String,
    pub camera_model: String,
    pub width: u32,
    pub height: u32,
    pub depth_unit_m: f32,
    pub codecs: Vec<String>,
    pub frames: u64,
    pub first_capture_us: Option<u64>,
    pub last_capture_us: Option<u64>,
    pub duration_s: f64,
    /// Mean frame rate over the recording ((frames − 1) / duration).
    pub fps: Option<f64>,
    pub file_bytes: u64,
    pub payload_bytes: u64,
    /// Frames whose sequence number is not the previous one + 1.
    pub sequence_gaps: u64,
    /// Frames whose payload does not decode (the container was intact).
    pub undecodable_frames: u64,
    /// Where and why reading stopped early, if it did.
    pub damage: Option<String>,
    /// True if the file ends with the writer's end record (a clean close);
    /// false for a file whose writer was killed or that was cut, even at a frame boundary.
    pub closed_cleanly: bool,
    /// Bytes after the last complete frame.
    pub unreadable_bytes: u64,
}

/// Reads a whole capture file (decoding every payload) and summarises it.
pub fn summarize(path: &Path) -> Result<Summary, RecordingError> {
    let mut r = RecordingReader::open(path)?;
    let h = r.header().clone();
    let (mut frames, mut payload_bytes, mut gaps, mut bad) = (0u64, 0u64, 0u64, 0u64);
    let (mut first, mut last, mut prev_seq) = (None, None, None::<u64>);
    let mut codecs: Vec<String> = Vec::new();
    while let Some(rec) = r.next_record()? {
        frames += 1;
        payload_bytes += rec.payload.len() as u64;
        first.get_or_insert(rec.capture_us);
        last = Some(rec.capture_us);
        if prev_seq.is_some_and(|p| rec.sequence != p.wrapping_add(1)) {
            gaps += 1;
        }
        prev_seq = Some(rec.sequence);
        if !codecs.iter().any(|c| c == rec.codec.name()) {
            codecs.push(rec.codec.name().to_string());
        }
        if rec.decode().is_err() {
            bad += 1;
        }
    }
    let file_bytes = r.file_len;
    let duration_s = match (first, last) {
        (Some(a), Some(b)) => b.saturating_sub(a) as f64 / 1e6,
        _ => 0.0,
    };
    Ok(Summary {
        path: path.display().to_string(),
        camera_model: h.camera_model,
        width: h.intrinsics.width,
        height: h.intrinsics.height,
        depth_unit_m: h.depth_unit_m,
        codecs,
        frames,
        first_capture_us: first,
        last_capture_us: last,
        duration_s,
        fps: (frames > 1 && duration_s > 0.0).then(|| (frames - 1) as f64 / duration_s),
        file_bytes,
        payload_bytes,
        sequence_gaps: gaps,
        undecodable_frames: bad,
        damage: r.damage().map(|d| d.to_string()),
        closed_cleanly: r.closed(),
        unreadable_bytes: file_bytes - r.offset(),
    })
}

/// Longest wait between two frames of a real-time replay: a jump in the
/// recorded capture times (a paused capture, a corrupt or hostile stamp of
/// u64::MAX) is replayed as this gap, not slept through.
pub const MAX_REPLAY_GAP: Duration = Duration::from_secs(1);

/// The wall-clock wait between frames captured at `prev_us` and `next_us`:
/// their gap, clamped to [`MAX_REPLAY_GAP`]; none when time runs backwards.
pub fn replay_gap(prev_us: u64, next_us: u64) -> Duration {
    Duration::from_micros(next_us.saturating_sub(prev_us)).min(MAX_REPLAY_GAP)
}

