//! Fuzz harness for every decoder of hostile or damaged bytes: link messages,
//! the control-stream splitter, frame streams, the depth and points codecs,
//! the frame-FEC assembler, PCD files, recordings and both config files.
//!
//! Each [`Target`] starts from a corpus of valid encodings made with the
//! crates' own encoders and feeds its decoder inputs made by a small
//! deterministic [`Mutator`] (seeded ChaCha8): bit flips, bytes set to
//! interesting values, truncation, extension, chunk duplication and deletion,
//! splicing two seeds, little-endian integers overwritten with boundary
//! values, numbers in text replaced, dictionary tokens inserted, and pure
//! random bytes. [`run`] checks every input for
//!
//! - no panic (caught with `catch_unwind`, the default hook silenced);
//! - an allocation peak within the target's stated bound, a formula of the
//!   input length and, for formats whose header legitimately declares an
//!   output larger than the input (compressed depth, points, FEC frames), that
//!   declared size, capped by the decoder's own hard limit;
//! - a clear error: non-empty `Display` text without bincode `Debug`
//!   artefacts and without one phrase printed twice in a row.
//!
//! Each target also lists regression inputs (reproducers of findings), decoded
//! first in every run. Before a run, a warm-up of 500 unmeasured inputs builds
//! the process-wide tables some decoders create on first use.
//!
//! Allocation is measured by [`CountingAlloc`], which the test or binary
//! installs as its `#[global_allocator]` (a library must not choose it):
//!
//! ```ignore
//! #[global_allocator]
//! static A: integration_tests::fuzz::CountingAlloc = integration_tests::fuzz::CountingAlloc::new();
//! ```
//!
//! Its counters are process-wide, so a run must be the only thing allocating
//! (one thread; the `fuzz_decoders` test file has a single test function).
//! Allocations inside C libraries (zstd's own contexts) do not go through it.

use std::alloc::{GlobalAlloc, Layout, System};
use std::fmt::Write as _;
use std::panic::{self, AssertUnwindSafe};
use std::path::PathBuf;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Mutex;
use std::time::Instant;

use protocol::camera::{DepthImage, Extrinsics, Intrinsics, MAX_PIXELS};
use protocol::depth_codec::{self, DepthDecoder};
use protocol::frame_fec::{self, FrameAssembler};
use protocol::messages::*;
use protocol::pcd;
use protocol::wire;
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

const KIB: u64 = 1024;
const MIB: u64 = 1024 * 1024;

// ---------------------------------------------------------------------------
// Counting allocator

static CURRENT: AtomicUsize = AtomicUsize::new(0);
static PEAK: AtomicUsize = AtomicUsize::new(0);
static CALLS: AtomicUsize = AtomicUsize::new(0);

/// A `#[global_allocator]` wrapping [`System`] that tracks the bytes currently
/// allocated and their peak (process-wide atomics).
pub struct CountingAlloc;

impl CountingAlloc {
    pub const fn new() -> Self {
        CountingAlloc
    }

    /// Bytes allocated now.
    pub fn current(&self) -> usize {
        CURRENT.load(Ordering::Relaxed)
    }

    /// Highest [`CountingAlloc::current`] since the last [`CountingAlloc::reset_peak`].
    pub fn peak(&self) -> usize {
        PEAK.load(Ordering::Relaxed)
    }

    /// Starts a new peak from the current allocation.
    pub fn reset_peak(&self) {
        PEAK.store(CURRENT.load(Ordering::Relaxed), Ordering::Relaxed);
    }

    fn add(size: usize) {
        let now = CURRENT.fetch_add(size, Ordering::Relaxed) + size;
        PEAK.fetch_max(now, Ordering::Relaxed);
        CALLS.fetch_add(1, Ordering::Relaxed);
    }

    fn sub(size: usize) {
        CURRENT.fetch_sub(size, Ordering::Relaxed);
    }
}

impl Default for CountingAlloc {
    fn default() -> Self {
        Self::new()
    }
}

unsafe impl GlobalAlloc for CountingAlloc {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        let p = System.alloc(layout);
        if !p.is_null() {
            Self::add(layout.size());
        }
        p
    }

    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        let p = System.alloc_zeroed(layout);
        if !p.is_null() {
            Self::add(layout.size());
        }
        p
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        System.dealloc(ptr, layout);
        Self::sub(layout.size());
    }

    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        let p = System.realloc(ptr, layout, new_size);
        if !p.is_null() {
            if new_size >= layout.size() {
                Self::add(new_size - layout.size());
            } else {
                Self::sub(layout.size() - new_size);
            }
        }
        p
    }
}

const ALLOC: CountingAlloc = CountingAlloc::new();

/// Whether a [`CountingAlloc`] is this process's global allocator.
pub fn counting_alloc_installed() -> bool {
    let before = CALLS.load(Ordering::Relaxed);
    let b = std::hint::black_box(Box::new([0u8; 64]));
    drop(b);
    CALLS.load(Ordering::Relaxed) != before
}

// ---------------------------------------------------------------------------
// Mutator

/// Numbers that break parsers, spelled as text (replace digit runs in text formats).
const TEXT_NUMBERS: &[&str] = &[
    "0", "1", "-1", "-0", "0.0", "255", "256", "65535", "65536", "2147483647", "2147483648", "4294967295", "4294967296",
    "16777216", "16777217", "9223372036854775807", "18446744073709551615", "18446744073709551616",
    "99999999999999999999999999", "1e308", "1e999", "-1e999", "nan", "NaN", "inf", "-inf", "0x10", "1_000", "",
];

/// Generic tokens inserted at random places (targets add their own).
const GENERIC_TOKENS: &[&[u8]] = &[b"\n", b"\r\n", b" ", b"\t", b"\0", b"\xff", b"\xc3\xa9", b"\xef\xbb\xbf", b"\xed\xa0\x80"];

/// Deterministic input generator over a seed corpus.
pub struct Mutator {
    rng: ChaCha8Rng,
    dict: Vec<Vec<u8>>,
    max_len: usize,
}

impl Mutator {
    pub fn new(seed: u64) -> Self {
        Mutator { rng: ChaCha8Rng::seed_from_u64(seed), dict: GENERIC_TOKENS.iter().map(|t| t.to_vec()).collect(), max_len: 1 << 20 }
    }

    /// Adds tokens that [`Mutator::mutate`] inserts or overwrites with.
    pub fn add_dict(&mut self, tokens: &[&[u8]]) {
        self.dict.extend(tokens.iter().map(|t| t.to_vec()));
    }

    /// Longest input produced.
    pub fn set_max_len(&mut self, n: usize) {
        self.max_len = n.max(16);
    }

    pub fn rng(&mut self) -> &mut ChaCha8Rng {
        &mut self.rng
    }

    /// An input from `seeds` and the index of the seed it came from (for random
    /// bytes, an arbitrary one): 2 % seeds as they are, 3 % pure random bytes, the
    /// rest a seed with 1 to 8 stacked mutations.
    pub fn generate(&mut self, seeds: &[Vec<u8>]) -> (Vec<u8>, usize) {
        assert!(!seeds.is_empty());
        let i = self.rng.gen_range(0..seeds.len());
        let roll = self.rng.gen_range(0..100);
        if roll < 2 {
            return (seeds[i].clone(), i);
        }
        if roll < 5 {
            let len = if self.rng.gen_bool(0.5) { self.rng.gen_range(0..64) } else { self.rng.gen_range(0..=seeds[i].len().max(1) * 2) };
            let mut v = vec![0u8; len.min(self.max_len)];
            self.rng.fill(&mut v[..]);
            return (v, i);
        }
        let mut v = seeds[i].clone();
        self.mutate(&mut v, seeds);
        (v, i)
    }

    /// Applies 1 to 8 (geometrically fewer) mutations to `v`, splicing with `seeds`.
    pub fn mutate(&mut self, v: &mut Vec<u8>, seeds: &[Vec<u8>]) {
        let mut n = 1;
        while n < 8 && self.rng.gen_bool(0.5) {
            n += 1;
        }
        for _ in 0..n {
            self.mutate_once(v, seeds);
        }
        v.truncate(self.max_len);
    }

    fn pos(&mut self, len: usize) -> usize {
        if len == 0 {
            0
        } else {
            self.rng.gen_range(0..len)
        }
    }

    fn mutate_once(&mut self, v: &mut Vec<u8>, seeds: &[Vec<u8>]) {
        let len = v.len();
        match self.rng.gen_range(0..14) {
            // Bit flip.
            0 | 1 if len > 0 => {
                let p = self.pos(len);
                v[p] ^= 1 << self.rng.gen_range(0..8);
            }
            // Byte set to an interesting value (bincode varint markers 251..=254 included).
            2 if len > 0 => {
                const B: [u8; 10] = [0, 1, 0xff, 0xfe, 0x7f, 0x80, 251, 252, 253, 254];
                let p = self.pos(len);
                v[p] = B[self.rng.gen_range(0..B.len())];
            }
            // Random byte.
            3 if len > 0 => {
                let p = self.pos(len);
                v[p] = self.rng.gen();
            }
            // Truncation.
            4 => {
                let p = self.pos(len + 1);
                v.truncate(p);
            }
            // Extension with random bytes.
            5 => {
                let k = self.rng.gen_range(1..=64);
                let at = if self.rng.gen_bool(0.5) { len } else { self.pos(len + 1) };
                let mut extra = vec![0u8; k];
                self.rng.fill(&mut extra[..]);
                v.splice(at..at, extra);
            }
            // Chunk duplication.
            6 if len > 0 => {
                let a = self.pos(len);
                let k = self.rng.gen_range(1..=(len - a).min(256));
                let chunk = v[a..a + k].to_vec();
                let at = self.pos(len + 1);
                v.splice(at..at, chunk);
            }
            // Chunk deletion.
            7 if len > 0 => {
                let a = self.pos(len);
                let k = self.rng.gen_range(1..=(len - a).min(256));
                v.drain(a..a + k);
            }
            // Splice: a prefix of this input and a suffix of another seed.
            8 => {
                let other = &seeds[self.rng.gen_range(0..seeds.len())];
                let cut = self.pos(len + 1);
                let from = self.pos(other.len() + 1);
                v.truncate(cut);
                v.extend_from_slice(&other[from..]);
            }
            // Little-endian integer overwritten with a boundary value.
            9 | 10 if len > 0 => {
                let w = [1usize, 2, 4, 8][self.rng.gen_range(0..4)];
                let p = self.pos(len);
                let bits = 8 * w as u32;
                let max = if w == 8 { u64::MAX } else { (1u64 << bits) - 1 };
                let vals = [
                    0,
                    1,
                    max,
                    max - 1,
                    1u64 << (bits - 1),
                    (1u64 << (bits - 1)) - 1,
                    len as u64,
                    (len - p) as u64,
                    (len - p) as u64 + 1,
                    MAX_PIXELS,
                    MAX_PIXELS + 1,
                    64 * KIB,
                    64 * KIB + 1,
                    4 * MIB,
                    1 << 31,
                    self.rng.gen_range(0..300),
                ];
                let x = vals[self.rng.gen_range(0..vals.len())] & max;
                let bytes = x.to_le_bytes();
                let end = (p + w).min(len);
                v[p..end].copy_from_slice(&bytes[..end - p]);
            }
            // A run of ASCII digits replaced by an interesting number.
            11 if len > 0 => {
                let start = self.pos(len);
                if let Some(a) = v[start..].iter().position(|b| b.is_ascii_digit()).map(|i| start + i) {
                    let b = v[a..].iter().position(|c| !(c.is_ascii_digit() || *c == b'.')).map_or(len, |i| a + i);
                    let t = TEXT_NUMBERS[self.rng.gen_range(0..TEXT_NUMBERS.len())].as_bytes().to_vec();
                    v.splice(a..b, t);
                } else {
                    let p = self.pos(len);
                    v[p] ^= 0x80;
                }
            }
            // Dictionary token inserted or overwritten.
            12 | 13 => {
                let t = self.dict[self.rng.gen_range(0..self.dict.len())].clone();
                let p = self.pos(len + 1);
                if self.rng.gen_bool(0.5) || p + t.len() > len {
                    v.splice(p..p, t);
                } else {
                    v[p..p + t.len()].copy_from_slice(&t);
                }
            }
            _ => {
                // An empty input grows.
                let b: u8 = self.rng.gen();
                v.push(b);
            }
        }
    }
}

// ---------------------------------------------------------------------------
// Targets

/// What one decode did.
#[derive(Debug, Default)]
pub struct Outcome {
    /// The decoder accepted the input.
    pub ok: bool,
    /// `Display` text of every error the decoders reported (checked for clarity).
    pub errors: Vec<String>,
    /// Output bytes the input's header declares (see [`Target::bound`]), 0 if none.
    pub claim: u64,
}

impl Outcome {
    fn ok() -> Self {
        Outcome { ok: true, ..Default::default() }
    }
    fn err(e: impl std::fmt::Display) -> Self {
        Outcome { ok: false, errors: vec![e.to_string()], claim: 0 }
    }
    fn from<T, E: std::fmt::Display>(r: Result<T, E>) -> Self {
        match r {
            Ok(_) => Self::ok(),
            Err(e) => Self::err(e),
        }
    }
}

/// The state a target keeps while it runs (corpus, temp files, assembler).
pub trait Harness {
    /// The next input (not measured).
    fn next_input(&mut self, m: &mut Mutator) -> Vec<u8>;
    /// Work before decoding that is not the decoder's (writing the input to a file).
    fn prepare(&mut self, _input: &[u8]) {}
    /// Decodes `input` (measured: time and allocation).
    fn decode(&mut self, input: &[u8]) -> Outcome;
    /// Valid seeds, as encoded.
    fn seeds(&self) -> &[Vec<u8>];
    /// For [`replay`]: the image size of a depth payload (other targets ignore it).
    fn set_dims(&mut self, _width: u32, _height: u32) {}
}

/// One decoder under test.
pub struct Target {
    pub name: &'static str,
    /// What is decoded, for the table.
    pub about: &'static str,
    /// The allocation bound as a formula (`n` = input bytes).
    pub bound_formula: &'static str,
    /// The bound: most bytes a decode may allocate beyond what was live before
    /// it, for an input of `n` bytes whose header declares `claim` output bytes.
    pub bound: fn(n: u64, claim: u64) -> u64,
    /// Seeds are fed as they are now and then, so valid inputs must decode.
    pub seeds_as_is: bool,
    /// Extra dictionary tokens for the mutator.
    pub dict: &'static [&'static [u8]],
    /// Inputs (hex) that once broke a rule, decoded first in every run.
    pub regressions: &'static [&'static str],
    pub make: fn() -> Box<dyn Harness>,
}

/// The depth decoders' bound, from `depth_codec::lossless::decode_packed`
/// and its scratch: the output (c = 2·w·h bytes), the packed variant's index
/// image (c), the valid runs of the hole mask (8 B per run, at most one per two
/// pixels, ×2 for Vec growth: 4c), the decoding tables (288 KiB rANS + 128 KiB
/// value table) and the row context (14 B per column, inside the MiB at the
/// sizes fuzzed here), plus the 8n every target gets.
const DEPTH_BOUND: &str = "8n + 6c + 1 MiB, c = 2·w·h";

fn depth_bound(n: u64, c: u64) -> u64 {
    8 * n + 6 * c + MIB
}

/// Every target, in table order.
pub fn targets() -> Vec<Target> {
    vec![
        Target {
            name: "wire-rover",
            about: "wire::decode_rover (datagram / control record, rover → station)",
            bound_formula: "8n + 64 KiB",
            bound: |n, _| 8 * n + 64 * KIB,
            seeds_as_is: true,
            dict: &[],
            regressions: &[REG_HELLO_STRING_LIMIT, REG_HELLO_CODECS_1MIB],
            make: || Box::new(Plain::new(wire_rover_seeds(), |b| Outcome::from(wire::decode_rover(b)))),
        },
        Target {
            name: "wire-station",
            about: "wire::decode_station (station → rover)",
            bound_formula: "8n + 64 KiB",
            bound: |n, _| 8 * n + 64 * KIB,
            seeds_as_is: true,
            dict: &[],
            regressions: &[REG_REJECTED_REASON_LIMIT],
            make: || Box::new(Plain::new(wire_station_seeds(), |b| Outcome::from(wire::decode_station(b)))),
        },
        Target {
            name: "control-stream",
            about: "wire::FrameReader split in 3 pushes, each record decode_station/decode_rover",
            bound_formula: "8n + 64 KiB",
            bound: |n, _| 8 * n + 64 * KIB,
            seeds_as_is: true,
            dict: &[],
            regressions: &[],
            make: || Box::new(Plain::new(control_stream_seeds(), decode_control_stream)),
        },
        Target {
            name: "frame-stream",
            about: "wire::decode_frame_stream (one frame per uni stream)",
            bound_formula: "8n + 64 KiB",
            bound: |n, _| 8 * n + 64 * KIB,
            seeds_as_is: true,
            dict: &[],
            regressions: &[REG_FRAME_STREAM_HELLO_32MIB, REG_FRAME_PAYLOAD_32MIB],
            make: || Box::new(Plain::new(frame_stream_seeds(), |b| Outcome::from(wire::decode_frame_stream(b)))),
        },
        Target {
            name: "frame-decode",
            about: "decode_frame_stream then depth_codec::decode_frame_into (fresh decoder), as the station does",
            bound_formula: "8n + 6c + 1 MiB, c = 2·w·h declared (≤ 32 MiB)",
            bound: depth_bound,
            seeds_as_is: true,
            dict: &[],
            regressions: &[REG_FRAME_PAYLOAD_32MIB],
            make: || Box::new(Plain::new(frame_stream_seeds(), decode_frame_target)),
        },
        Target {
            name: "depth-raw16",
            about: "DepthDecoder::decode Raw16, known w×h",
            bound_formula: DEPTH_BOUND,
            bound: depth_bound,
            seeds_as_is: true,
            dict: &[],
            regressions: &[],
            make: || Box::new(Depth::new(CodecId::Raw16)),
        },
        Target {
            name: "depth-lossless",
            about: "DepthDecoder::decode DepthLossless, known w×h",
            bound_formula: DEPTH_BOUND,
            bound: depth_bound,
            seeds_as_is: true,
            dict: &[],
            regressions: &[],
            make: || Box::new(Depth::new(CodecId::DepthLossless)),
        },
        Target {
            name: "depth-sensor",
            about: "DepthDecoder::decode DepthSensorPrecision, known w×h",
            bound_formula: DEPTH_BOUND,
            bound: depth_bound,
            seeds_as_is: true,
            dict: &[],
            regressions: &[],
            make: || Box::new(Depth::new(CodecId::DepthSensorPrecision)),
        },
        Target {
            name: "points",
            about: "depth_codec::decode_points (QuantizedPoints)",
            bound_formula: "8n + 3c + 64 KiB, c = 12·count declared (≤ 192 MiB)",
            bound: |n, c| 8 * n + 3 * c + 64 * KIB,
            seeds_as_is: true,
            dict: &[],
            regressions: &[REG_POINTS_COUNT_16M],
            make: || Box::new(Plain::new(points_seeds(), decode_points_target)),
        },
        Target {
            name: "frame-fec",
            about: "decode_rover → FrameChunk → FrameAssembler::push (one assembler per 1000 inputs)",
            bound_formula: "8n + 4c + 64 KiB, c = (originals+recoveries)·(shard bytes + 32) declared",
            bound: |n, c| 8 * n + 4 * c + 64 * KIB,
            seeds_as_is: true,
            dict: &[],
            regressions: &[],
            make: || Box::new(Fec::new()),
        },
        Target {
            name: "pcd",
            about: "pcd::parse (ascii, binary, binary_compressed)",
            bound_formula: "200n + 1 MiB (LZF ≤ 88× + points; hard cap 256 MiB)",
            bound: |n, _| 200 * n + MIB,
            seeds_as_is: true,
            dict: &[
                b"VERSION 0.7\n", b"FIELDS x y z\n", b"SIZE 4 4 4\n", b"SIZE 8 8 8\n", b"TYPE F F F\n", b"COUNT 1 1 1\n",
                b"WIDTH ", b"HEIGHT ", b"POINTS ", b"VIEWPOINT 0 0 0 1 0 0 0\n", b"DATA ascii\n", b"DATA binary\n",
                b"DATA binary_compressed\n", b" x", b" rgb", b"#", b" U", b" I", b" F", b" 8", b" 1048576",
            ],
            regressions: &[],
            make: || Box::new(Plain::new(pcd_seeds(), |b| Outcome::from(pcd::parse(b)))),
        },
        Target {
            name: "recording",
            about: "RecordingReader::open + next_record until None, damage(), then summarize (temp file)",
            bound_formula: "4n + 2 MiB + 4c, c = 2·w·h of the largest frame read (≤ 32 MiB)",
            bound: |n, c| 4 * n + 2 * MIB + 4 * c,
            seeds_as_is: true,
            dict: &[b"FRM1", b"END1", b"RVRCAP\r\n"],
            regressions: &[REG_RECORDING_HEADER_STRING_63MIB, REG_RECORDING_PAYLOAD_1MIB],
            make: || Box::new(Recording::new()),
        },
        Target {
            name: "config-rover",
            about: "rover_agent::config::RoverConfig::parse of a temp file's text",
            bound_formula: "64n + 1 MiB",
            bound: |n, _| 64 * n + MIB,
            seeds_as_is: true,
            dict: TOML_DICT,
            regressions: &[],
            make: || Box::new(Config::rover()),
        },
        Target {
            name: "config-station",
            about: "ground_station::config::StationConfig::parse of a temp file's text, and its [link] text as a ServerConfig",
            bound_formula: "64n + 1 MiB",
            bound: |n, _| 64 * n + MIB,
            seeds_as_is: true,
            dict: TOML_DICT,
            regressions: &[],
            make: || Box::new(Config::station()),
        },
    ]
}

// Reproducers of findings (see each): decoded first in every run, so the run
// fails on them until the decoder is fixed.

/// decode_rover, Hello whose rover_id claims 65,535 bytes: bincode's
/// LimitExceeded is reported as "message of 7 bytes exceeds the 65536-byte limit".
const REG_HELLO_STRING_LIMIT: &str = "d4020002fbffff";
/// decode_rover, Hello whose `codecs` claims 1,048,576 entries: serde's Vec
/// visitor preallocates 1 MiB (bincode does not check sequence lengths against
/// its limit on the serde path), from 78 bytes.
const REG_HELLO_CODECS_1MIB: &str = "d4020002000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000fc00001000";
/// decode_station, HelloReply::Rejected whose reason claims 65,535 bytes: the
/// same misleading "message of 7 bytes exceeds the 65536-byte limit".
const REG_REJECTED_REASON_LIMIT: &str = "d4020001fbffff";
/// decode_frame_stream, a Hello whose rover_id claims 32 MiB: bincode allocates
/// the claimed length (`vec![0; len]`) before checking the input holds it.
const REG_FRAME_STREAM_HELLO_32MIB: &str = "d4020002fc00000002";
/// decode_frame_stream, a 54-byte frame whose payload claims 32 MiB: allocated before the check.
const REG_FRAME_PAYLOAD_32MIB: &str = "d4020100000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000fc00000002";
/// decode_points, 10 bytes claiming 16 Mi points: zstd's output buffer (15 B
/// per point, 240 MiB) is reserved before the stream is checked (within the
/// stated claim-based bound, kept for the record).
const REG_POINTS_COUNT_16M: &str = "010000803f0000000100";
/// A 23-byte capture file whose header's camera_model claims 63 MiB: the
/// header is decoded with the 64 MiB record limit and bincode allocates the claim.
const REG_RECORDING_HEADER_STRING_63MIB: &str = "5256524341500d0a02000500000046fa53c6fc0000f003";
/// A frame record whose payload (a plain Vec<u8>, not serde_bytes) claims 1 Mi
/// bytes: serde preallocates 1 MiB (within the bound, next to the 1 MiB BufReader).
const REG_RECORDING_PAYLOAD_1MIB: &str = "5256524341500d0a020047000000745b1897000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000006f12833a00000046524d314e00000080c2ffdf00000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000006f12833a00000000fc00001000";

const TOML_DICT: &[&[u8]] = &[
    b"[link]\n", b"[link.tls]\n", b"[link.session]\n", b"[[link]]\n", b"[", b"]", b"{", b"}", b"=", b"\"", b"'", b"\"\"\"", b"'''",
    b",", b".", b"#", b"\\u0000", b"\\U0010FFFF", b"\\", b"true", b"1979-05-27T07:32:00Z", b"x = [[[[[[[[1]]]]]]]]\n",
    b"codecs = []\n", b"codecs = [\"QuantizedPoints\"]\n", b"levels = [{}]\n", b"a.b.c.d = 1\n", b"listen = \"[::1]:0\"\n",
];

/// Feeds each input as it is to `decode`.
struct Plain {
    seeds: Vec<Vec<u8>>,
    decode: fn(&[u8]) -> Outcome,
}

impl Plain {
    fn new(seeds: Vec<Vec<u8>>, decode: fn(&[u8]) -> Outcome) -> Self {
        Plain { seeds, decode }
    }
}

impl Harness for Plain {
    fn next_input(&mut self, m: &mut Mutator) -> Vec<u8> {
        m.generate(&self.seeds).0
    }
    fn decode(&mut self, input: &[u8]) -> Outcome {
        (self.decode)(input)
    }
    fn seeds(&self) -> &[Vec<u8>] {
        &self.seeds
    }
}

// --- wire -------------------------------------------------------------------

fn hello(rover_id: &str, codecs: Vec<CodecId>) -> Hello {
    Hello {
        protocol_version: PROTOCOL_VERSION,
        rover_id: rover_id.into(),
        camera_model: "Intel RealSense D435".into(),
        intrinsics: Intrinsics::d435_848x480(),
        extrinsics: Extrinsics::default(),
        depth_unit_m: 0.001,
        codecs,
    }
}

fn small_frame(codec: CodecId, seq: u64, w: u32, h: u32, odometry: bool) -> CloudFrame {
    let img = depth_codec::synthetic_frame(w, h, seq + 1);
    let mut payload = Vec::new();
    depth_codec::encode(codec, &img, &mut payload).expect("encode seed frame");
    CloudFrame {
        sequence: seq,
        capture_us: 1_000_000 + seq * 33_333,
        source_us: seq * 33_333,
        sent_us: 1_002_000 + seq * 33_333,
        codec,
        width: w,
        height: h,
        intrinsics: Intrinsics::from_fov(w, h, 87f32.to_radians(), 58f32.to_radians()),
        odometry: odometry.then_some(Pose2D { x_m: 1.5, y_m: -0.25, yaw_rad: 0.1 }),
        payload,
    }
}

fn rover_messages() -> Vec<RoverMessage> {
    let frame_bytes = wire::encode_frame_stream(&small_frame(CodecId::DepthLossless, 3, 16, 12, true)).unwrap();
    let chunks = frame_fec::shard_frame(3, &frame_bytes, 256, 2).unwrap();
    let mut v = vec![
        RoverMessage::Hello(hello("rover-1", vec![CodecId::DepthLossless, CodecId::DepthSensorPrecision, CodecId::Raw16])),
        RoverMessage::Hello(hello("r", vec![])),
        RoverMessage::Telemetry(Telemetry {
            time_us: 123_456_789,
            drive_state: DriveState::Driving,
            applied: Twist { linear_mps: 0.5, angular_radps: -0.25 },
            battery_v: Some(12.4),
            link: LinkStats { frames_sent: 1000, frames_dropped: 3, frames_reset: 1, commands_applied: 990, commands_rejected: 2, rtt_us: 4100 },
            last_latency: Some(FrameLatency {
                frame_sequence: 999,
                capture_us: 1,
                received_us: 2,
                processed_us: 3,
                command_issued_us: 4,
                command_applied_us: 5,
            }),
            degradation_level: 3,
        }),
        RoverMessage::Telemetry(Telemetry {
            time_us: 0,
            drive_state: DriveState::WatchdogStop,
            applied: Twist::STOP,
            battery_v: None,
            link: LinkStats::default(),
            last_latency: None,
            degradation_level: 0,
        }),
        RoverMessage::Ping(Ping { nonce: 42, sent_us: 1_000 }),
        RoverMessage::Pong(Pong { nonce: u64::MAX, ping_sent_us: 7, reply_us: 9 }),
        RoverMessage::Frame(small_frame(CodecId::Raw16, 1, 4, 3, false)),
    ];
    v.extend(chunks.into_iter().take(2).map(RoverMessage::FrameChunk));
    v
}

fn station_messages() -> Vec<StationMessage> {
    vec![
        StationMessage::HelloReply(HelloReply::Accepted {
            protocol_version: PROTOCOL_VERSION,
            station_id: "station".into(),
            codec: CodecId::DepthLossless,
            command_timeout_us: 250_000,
        }),
        StationMessage::HelloReply(HelloReply::Rejected { reason: "rover id not in its certificate".into() }),
        StationMessage::Steer(SteerCommand {
            sequence: 17,
            frame_sequence: 16,
            issued_us: 5_000_000,
            expires_rover_us: 5_300_000,
            twist: Twist { linear_mps: 0.4, angular_radps: 0.3 },
            reason: SteerReason::Obstacle,
        }),
        StationMessage::Steer(SteerCommand {
            sequence: 1,
            frame_sequence: 0,
            issued_us: 0,
            expires_rover_us: 0,
            twist: Twist::STOP,
            reason: SteerReason::StaleFrame,
        }),
        StationMessage::Ping(Ping { nonce: 1, sent_us: 2 }),
        StationMessage::Pong(Pong { nonce: 1, ping_sent_us: 2, reply_us: 3 }),
        StationMessage::FrameTiming(FrameTiming { frame_sequence: 4, received_us: 5, processed_us: 6, obstacles: 2 }),
    ]
}

fn wire_rover_seeds() -> Vec<Vec<u8>> {
    rover_messages().iter().map(|m| wire::encode_rover(m).expect("encode rover seed")).collect()
}

fn wire_station_seeds() -> Vec<Vec<u8>> {
    station_messages().iter().map(|m| wire::encode_station(m).expect("encode station seed")).collect()
}

fn control_stream_seeds() -> Vec<Vec<u8>> {
    let st = wire_station_seeds();
    let ro = wire_rover_seeds();
    let mut out = Vec::new();
    // The rover's control stream opens with Hello then telemetry/pings; the station's with HelloReply.
    let cat = |recs: &[&Vec<u8>]| recs.iter().flat_map(|r| wire::length_prefixed(r)).collect::<Vec<u8>>();
    out.push(cat(&[&ro[0], &ro[2], &ro[4], &ro[5]]));
    out.push(cat(&[&st[0], &st[2], &st[4], &st[6], &st[3]]));
    out.push(cat(&[&st[1]]));
    out.push(cat(&[&ro[1], &ro[3]]));
    out
}

fn decode_control_stream(input: &[u8]) -> Outcome {
    let mut r = wire::FrameReader::new();
    let (a, b) = (input.len() / 3, 2 * input.len() / 3);
    let mut out = Outcome::ok();
    for piece in [&input[..a], &input[a..b], &input[b..]] {
        r.push(piece);
        loop {
            match r.next_record() {
                Ok(Some(rec)) => match wire::decode_station(&rec) {
                    Ok(_) => {}
                    Err(e1) => {
                        if let Err(e2) = wire::decode_rover(&rec) {
                            out.ok = false;
                            out.errors.push(e1.to_string());
                            out.errors.push(e2.to_string());
                        }
                    }
                },
                Ok(None) => break,
                Err(e) => {
                    out.ok = false;
                    out.errors.push(e.to_string());
                    return out;
                }
            }
        }
    }
    out
}

fn frame_stream_seeds() -> Vec<Vec<u8>> {
    let mut v = Vec::new();
    for (i, codec) in [CodecId::Raw16, CodecId::DepthLossless, CodecId::DepthSensorPrecision].into_iter().enumerate() {
        for (w, h) in [(16, 12), (5, 3)] {
            v.push(wire::encode_frame_stream(&small_frame(codec, i as u64, w, h, i % 2 == 0)).expect("encode frame seed"));
        }
    }
    v
}

fn decode_frame_target(input: &[u8]) -> Outcome {
    let frame = match wire::decode_frame_stream(input) {
        Ok(f) => f,
        Err(e) => return Outcome::err(e),
    };
    let claim = if frame.width as u64 * frame.height as u64 <= MAX_PIXELS { 2 * frame.width as u64 * frame.height as u64 } else { 0 };
    let mut img = DepthImage { width: 0, height: 0, depth_unit_m: 0.001, data: Vec::new() };
    let r = depth_codec::decode_frame_into(&mut DepthDecoder::new(), &frame, 0.001, &mut img);
    Outcome { claim, ..Outcome::from(r) }
}

// --- depth codecs -------------------------------------------------------------

fn depth_seed_images() -> Vec<DepthImage> {
    let img = |w: u32, h: u32, data: Vec<u16>| DepthImage { width: w, height: h, depth_unit_m: 0.001, data };
    vec![
        depth_codec::synthetic_frame(32, 24, 1),
        depth_codec::synthetic_frame(7, 5, 2),
        depth_codec::synthetic_frame(1, 1, 3),
        depth_codec::synthetic_frame(64, 2, 4),
        img(16, 8, vec![0; 128]),
        img(9, 3, vec![65535; 27]),
        img(3, 3, vec![65535, 1, 65535, 0, 1, 2, 0, 0, 40000]),
        img(8, 4, (0..32).map(|i| if i % 3 == 0 { 0 } else { 1000 + (i % 4) * 7 }).collect()),
    ]
}

/// One depth codec with the frame size known from the seed the input came from.
struct Depth {
    codec: CodecId,
    seeds: Vec<Vec<u8>>,
    dims: Vec<(u32, u32)>,
    next_dims: (u32, u32),
}

impl Depth {
    fn new(codec: CodecId) -> Self {
        let mut seeds = Vec::new();
        let mut dims = Vec::new();
        for img in depth_seed_images() {
            let mut out = Vec::new();
            depth_codec::encode(codec, &img, &mut out).expect("encode depth seed");
            seeds.push(out);
            dims.push((img.width, img.height));
        }
        Depth { codec, seeds, dims, next_dims: (1, 1) }
    }
}

impl Harness for Depth {
    fn next_input(&mut self, m: &mut Mutator) -> Vec<u8> {
        let (v, i) = m.generate(&self.seeds);
        let (w, h) = self.dims[i];
        self.next_dims = match m.rng().gen_range(0..100) {
            0..=2 => (m.rng().gen_range(1..=64), m.rng().gen_range(1..=64)),
            3 => (h, w),
            4 => (w + 1, h),
            5 => (w, h.saturating_sub(1)),
            _ => (w, h),
        };
        v
    }
    fn set_dims(&mut self, width: u32, height: u32) {
        self.next_dims = (width, height);
    }
    fn decode(&mut self, input: &[u8]) -> Outcome {
        let (w, h) = self.next_dims;
        // A fresh decoder, so its scratch tables count in every input's allocation.
        let r = DepthDecoder::new().decode(self.codec, input, w, h);
        Outcome { claim: 2 * w as u64 * h as u64, ..Outcome::from(r) }
    }
    fn seeds(&self) -> &[Vec<u8>] {
        &self.seeds
    }
}

fn points_seeds() -> Vec<Vec<u8>> {
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let clouds: Vec<Vec<[f32; 3]>> = vec![
        (0..50).map(|i| [i as f32 * 0.01, -(i as f32) * 0.02, 1.0 + (i % 5) as f32 * 0.1]).collect(),
        (0..20).map(|_| [rng.gen_range(-5.0..5.0), rng.gen_range(-5.0..5.0), rng.gen_range(0.0..10.0)]).collect(),
        vec![[0.0; 3]; 100],
        vec![[1.0, 2.0, 3.0]],
        vec![],
        vec![[2000.0, -2000.0, 0.5], [-2000.0, 2000.0, 0.5]],
    ];
    let mut v = Vec::new();
    for (i, c) in clouds.iter().enumerate() {
        let mut out = Vec::new();
        depth_codec::encode_points(c, [0.001, 0.01, 0.005, 1.0, 0.001, 0.5][i], &mut out).expect("encode points seed");
        v.push(out);
    }
    v
}

fn decode_points_target(input: &[u8]) -> Outcome {
    let claim = match input {
        [1, _, _, _, _, c0, c1, c2, c3, ..] => {
            let count = u32::from_le_bytes([*c0, *c1, *c2, *c3]) as u64;
            if count <= MAX_PIXELS {
                12 * count
            } else {
                0
            }
        }
        _ => 0,
    };
    Outcome { claim, ..Outcome::from(depth_codec::decode_points(input)) }
}

// --- frame FEC ------------------------------------------------------------------

/// Chunks of real frames, re-sequenced into a plausible arrival order (some
/// lost, some duplicated, some mutated), into one assembler per 1000 inputs.
struct Fec {
    /// Every seed datagram (for plain mutation and splicing).
    seeds: Vec<Vec<u8>>,
    /// Seed frames as their chunks.
    frames: Vec<Vec<FrameChunk>>,
    queue: Vec<Vec<u8>>,
    seq: u64,
    assembler: FrameAssembler,
    inputs: u64,
}

impl Fec {
    fn new() -> Self {
        let mut frames = Vec::new();
        for (i, (codec, w, h, shard, rec)) in [
            (CodecId::Raw16, 16, 12, 256, 2),
            (CodecId::DepthLossless, 32, 24, 256, 3),
            (CodecId::Raw16, 24, 20, 512, 1),
            (CodecId::Raw16, 8, 8, 1024, 0),
            (CodecId::DepthSensorPrecision, 32, 24, 256, 1),
            (CodecId::Raw16, 40, 30, 256, 10),
        ]
        .into_iter()
        .enumerate()
        {
            let bytes = wire::encode_frame_stream(&small_frame(codec, i as u64, w, h, true)).unwrap();
            frames.push(frame_fec::shard_frame(i as u64, &bytes, shard, rec).expect("shard seed frame"));
        }
        let seeds = frames.iter().flatten().map(|c| wire::encode_rover(&RoverMessage::FrameChunk(c.clone())).unwrap()).collect();
        Fec { seeds, frames, queue: Vec::new(), seq: 0, assembler: FrameAssembler::new(4), inputs: 0 }
    }

    fn plan_frame(&mut self, m: &mut Mutator) {
        let rng = m.rng();
        let f = &self.frames[rng.gen_range(0..self.frames.len())];
        // Mostly newer frames; sometimes an old or the same sequence again.
        self.seq = match rng.gen_range(0..20) {
            0 => self.seq.saturating_sub(rng.gen_range(1..4)),
            1 => self.seq,
            2 => self.seq + rng.gen_range(2..1000),
            _ => self.seq + 1,
        };
        let mut chunks: Vec<FrameChunk> = f.clone();
        chunks.shuffle(rng);
        let recoveries = chunks[0].recoveries as usize;
        // Lose up to all recovery shards' worth (rebuilds), now and then one more (never completes).
        let lose = rng.gen_range(0..=recoveries + 1).min(chunks.len() - 1);
        chunks.truncate(chunks.len() - lose);
        if rng.gen_bool(0.2) {
            let d = chunks[rng.gen_range(0..chunks.len())].clone();
            chunks.push(d);
        }
        for c in &mut chunks {
            c.frame_sequence = self.seq;
        }
        // Popped from the back.
        self.queue = chunks.into_iter().rev().map(|c| wire::encode_rover(&RoverMessage::FrameChunk(c)).unwrap()).collect();
    }
}

impl Harness for Fec {
    fn next_input(&mut self, m: &mut Mutator) -> Vec<u8> {
        if m.rng().gen_range(0..10) == 0 {
            return m.generate(&self.seeds).0;
        }
        if self.queue.is_empty() {
            self.plan_frame(m);
        }
        let mut v = self.queue.pop().unwrap();
        if m.rng().gen_range(0..5) == 0 {
            m.mutate(&mut v, &self.seeds);
        }
        v
    }
    fn prepare(&mut self, _input: &[u8]) {
        if self.inputs % 1000 == 0 {
            self.assembler = FrameAssembler::new(4);
        }
        self.inputs += 1;
    }
    fn decode(&mut self, input: &[u8]) -> Outcome {
        let chunk = match wire::decode_rover(input) {
            Ok(RoverMessage::FrameChunk(c)) => c,
            Ok(_) => return Outcome::ok(),
            Err(e) => return Outcome::err(e),
        };
        let claim = (chunk.originals as u64 + chunk.recoveries as u64) * (chunk.shard.len() as u64 + 32);
        // A rebuilt frame goes to decode_frame_stream next: the frame-stream target's job.
        Outcome { claim, ..Outcome::from(self.assembler.push(chunk)) }
    }
    fn seeds(&self) -> &[Vec<u8>] {
        &self.seeds
    }
}

// --- PCD --------------------------------------------------------------------------

/// Greedy LZF compression (liblzf's format): literal runs and back-references.
fn lzf_compress(data: &[u8]) -> Vec<u8> {
    let mut out = Vec::new();
    let mut lit: Vec<u8> = Vec::new();
    let flush = |lit: &mut Vec<u8>, out: &mut Vec<u8>| {
        for c in lit.chunks(32) {
            out.push((c.len() - 1) as u8);
            out.extend_from_slice(c);
        }
        lit.clear();
    };
    let mut i = 0;
    while i < data.len() {
        let (mut best_len, mut best_off) = (0usize, 0usize);
        for off in 1..=i.min(8192) {
            let mut l = 0;
            while i + l < data.len() && l < 264 && data[i + l] == data[i + l - off] {
                l += 1;
            }
            if l > best_len {
                (best_len, best_off) = (l, off);
            }
        }
        if best_len >= 3 {
            flush(&mut lit, &mut out);
            let len = best_len - 2;
            let off = best_off - 1;
            if len < 7 {
                out.push(((len << 5) | (off >> 8)) as u8);
            } else {
                out.push(((7 << 5) | (off >> 8)) as u8);
                out.push((len - 7) as u8);
            }
            out.push(off as u8);
            i += best_len;
        } else {
            lit.push(data[i]);
            i += 1;
        }
    }
    flush(&mut lit, &mut out);
    out
}

fn pcd_seeds() -> Vec<Vec<u8>> {
    let mut v = Vec::new();
    let cloud = pcd::PointCloud {
        width: 3,
        height: 2,
        viewpoint: [0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0],
        points: vec![[1.0, 2.0, 3.0], [f32::NAN; 3], [-0.5, 0.25, 4.0], [7.0, 8.0, 9.0], [0.0; 3], [1e-3, -1e3, 5.5]],
    };
    let mut b = Vec::new();
    pcd::write_pcd_binary(&cloud, &mut b);
    v.push(b);
    let mut b = Vec::new();
    pcd::write_pcd_binary(&pcd::PointCloud::unorganized(vec![[0.5, 0.5, 0.5]; 4]), &mut b);
    v.push(b);
    v.push(
        b"# .PCD v0.7\nVERSION 0.7\nFIELDS rgb x normal y z\nSIZE 4 4 4 8 4\nTYPE U F F F F\nCOUNT 1 1 3 1 1\n\
          WIDTH 2\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS 2\nDATA ascii\n5 1.5 0 0 1 2.5 3.5\n6 nan 1 1 1 nan nan\n"
            .to_vec(),
    );
    v.push(b"VERSION .7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nWIDTH 3\nDATA ascii\n1 2 3\n4 5 6\n\n-1e3 0 1e-3\n".to_vec());
    // Binary with skipped fields: rgba (U4), x (F4), pad (U1 ×3), y (F8), z (F4).
    let mut b = b"VERSION 0.7\nFIELDS rgba x pad y z\nSIZE 4 4 1 8 4\nTYPE U F U F F\nCOUNT 1 1 3 1 1\nWIDTH 2\nHEIGHT 1\nPOINTS 2\nDATA binary\n".to_vec();
    for k in 0..2 {
        b.extend_from_slice(&0xdeadbeefu32.to_le_bytes());
        b.extend_from_slice(&(1.25f32 + k as f32).to_le_bytes());
        b.extend_from_slice(&[9, 9, 9]);
        b.extend_from_slice(&(-2.5f64).to_le_bytes());
        b.extend_from_slice(&3.75f32.to_le_bytes());
    }
    v.push(b);
    // binary_compressed, planar: x y z planes then rgba, with repeats for back-references.
    for (pts, extra) in [(vec![[1.0f32, 2.0, 3.0], [4.0, 5.0, 6.0]], true), (vec![[0.25f32, 0.25, 0.25]; 12], false)] {
        let mut raw = Vec::new();
        for axis in 0..3 {
            for p in &pts {
                raw.extend_from_slice(&p[axis].to_le_bytes());
            }
        }
        if extra {
            for _ in &pts {
                raw.extend_from_slice(&[1, 2, 3, 4]);
            }
        }
        let comp = lzf_compress(&raw);
        assert_eq!(pcd::lzf_decompress(&comp, raw.len()).expect("own LZF"), raw);
        let fields = if extra { "FIELDS x y z rgba\nSIZE 4 4 4 4\nTYPE F F F U\nCOUNT 1 1 1 1\n" } else { "FIELDS x y z\nSIZE 4 4 4\nTYPE F F F\n" };
        let mut b = format!("VERSION 0.7\n{fields}WIDTH {}\nHEIGHT 1\nPOINTS {}\nDATA binary_compressed\n", pts.len(), pts.len()).into_bytes();
        b.extend_from_slice(&(comp.len() as u32).to_le_bytes());
        b.extend_from_slice(&(raw.len() as u32).to_le_bytes());
        b.extend_from_slice(&comp);
        v.push(b);
    }
    for s in &v {
        pcd::parse(s).expect("PCD seed parses");
    }
    v
}

// --- recordings -------------------------------------------------------------------

/// CRC-32 (IEEE, as crc32fast computes it).
fn crc32(data: &[u8]) -> u32 {
    static TABLE: std::sync::OnceLock<[u32; 256]> = std::sync::OnceLock::new();
    let t = TABLE.get_or_init(|| {
        let mut t = [0u32; 256];
        for (i, e) in t.iter_mut().enumerate() {
            let mut c = i as u32;
            for _ in 0..8 {
                c = if c & 1 != 0 { 0xEDB8_8320 ^ (c >> 1) } else { c >> 1 };
            }
            *e = c;
        }
        t
    });
    let mut c = !0u32;
    for &b in data {
        c = t[((c ^ b as u32) & 0xff) as usize] ^ (c >> 8);
    }
    !c
}

/// Rewrites the CRC of every complete header/record in a capture file, so
/// mutations reach the record parsers rather than stopping at the checksum.
fn fix_recording_crcs(v: &mut [u8]) {
    use rover_agent::recording::MAGIC;
    if v.len() < 18 || v[..8] != MAGIC {
        return;
    }
    let len = u32::from_le_bytes(v[10..14].try_into().unwrap()) as usize;
    if 18 + len > v.len() {
        return;
    }
    let c = crc32(&v[18..18 + len]);
    v[14..18].copy_from_slice(&c.to_le_bytes());
    let mut pos = 18 + len;
    while pos + 12 <= v.len() {
        let len = u32::from_le_bytes(v[pos + 4..pos + 8].try_into().unwrap()) as usize;
        if pos + 12 + len > v.len() {
            return;
        }
        let c = crc32(&v[pos + 12..pos + 12 + len]);
        v[pos + 8..pos + 12].copy_from_slice(&c.to_le_bytes());
        pos += 12 + len;
    }
}

struct Recording {
    _dir: tempfile::TempDir,
    path: PathBuf,
    seeds: Vec<Vec<u8>>,
}

fn temp_dir() -> tempfile::TempDir {
    // tmpfs where there is one: a million small files are written.
    let shm = std::path::Path::new("/dev/shm");
    if shm.is_dir() {
        if let Ok(d) = tempfile::Builder::new().prefix("fuzz-decoders").tempdir_in(shm) {
            return d;
        }
    }
    tempfile::Builder::new().prefix("fuzz-decoders").tempdir().expect("temp dir")
}

impl Recording {
    fn new() -> Self {
        use rover_agent::recording::{RecordingWriter, SyncPolicy};
        use rover_agent::source::{Frame, SourceInfo};
        let dir = temp_dir();
        let mut seeds = Vec::new();
        for (k, (codec, w, h, frames, finish)) in [
            (CodecId::DepthLossless, 16, 12, 3, true),
            (CodecId::Raw16, 6, 4, 2, true),
            (CodecId::DepthSensorPrecision, 12, 9, 2, false),
            (CodecId::DepthLossless, 8, 8, 0, true),
        ]
        .into_iter()
        .enumerate()
        {
            let path = dir.path().join(format!("seed{k}.rcap"));
            let intrinsics = Intrinsics::from_fov(w, h, 87f32.to_radians(), 58f32.to_radians());
            let info = SourceInfo {
                camera_model: "synthetic".into(),
                intrinsics,
                extrinsics: Extrinsics::default(),
                depth_unit_m: 0.001,
                fps: Some(30.0),
            };
            let mut wr = RecordingWriter::create(&path, &info, codec, SyncPolicy { every_frames: 1000 }).expect("create seed recording");
            for i in 0..frames {
                let depth = depth_codec::synthetic_frame(w, h, i + 1);
                let f = Frame {
                    sequence: i,
                    capture_us: i * 33_333,
                    intrinsics,
                    extrinsics: Extrinsics::default(),
                    depth,
                    odometry: (i % 2 == 1).then_some(Pose2D { x_m: i as f32, y_m: 0.0, yaw_rad: 0.0 }),
                };
                wr.append(&f).expect("append seed frame");
            }
            if finish {
                wr.finish().expect("finish seed recording");
            } else {
                drop(wr);
            }
            let mut bytes = std::fs::read(&path).expect("read seed recording");
            if !finish {
                // An unfinished file of format 1 (before end records) is also a valid file.
                let mut v1 = bytes.clone();
                v1[8..10].copy_from_slice(&1u16.to_le_bytes());
                seeds.push(v1);
            }
            seeds.push(std::mem::take(&mut bytes));
        }
        let path = dir.path().join("input.rcap");
        Recording { _dir: dir, path, seeds }
    }
}

impl Harness for Recording {
    fn next_input(&mut self, m: &mut Mutator) -> Vec<u8> {
        let mut v = m.generate(&self.seeds).0;
        if m.rng().gen_range(0..4) != 0 {
            fix_recording_crcs(&mut v);
        }
        v
    }
    fn prepare(&mut self, input: &[u8]) {
        std::fs::write(&self.path, input).expect("write input recording");
    }
    fn decode(&mut self, _input: &[u8]) -> Outcome {
        use rover_agent::recording::{summarize, RecordingReader};
        let mut out = Outcome::ok();
        match RecordingReader::open(&self.path) {
            Err(e) => {
                out = Outcome::err(e);
            }
            Ok(mut r) => loop {
                match r.next_record() {
                    Ok(Some(rec)) => {
                        let px = rec.width as u64 * rec.height as u64;
                        if px <= MAX_PIXELS {
                            out.claim = out.claim.max(2 * px);
                        }
                    }
                    Ok(None) => {
                        if let Some(d) = r.damage() {
                            out.ok = false;
                            out.errors.push(d.to_string());
                        }
                        break;
                    }
                    Err(e) => {
                        out.ok = false;
                        out.errors.push(e.to_string());
                        break;
                    }
                }
            },
        }
        match summarize(&self.path) {
            Ok(s) => {
                if let Some(d) = s.damage {
                    out.errors.push(d);
                }
            }
            Err(e) => {
                out.ok = false;
                out.errors.push(e.to_string());
            }
        }
        out
    }
    fn seeds(&self) -> &[Vec<u8>] {
        &self.seeds
    }
}

// --- configs ------------------------------------------------------------------------

const ROVER_TOML: &str = include_str!("../../deploy/rover.toml");
const STATION_TOML: &str = include_str!("../../deploy/station.toml");

struct Config {
    rover: bool,
    _dir: tempfile::TempDir,
    path: PathBuf,
    seeds: Vec<Vec<u8>>,
}

impl Config {
    fn rover() -> Self {
        let seeds = vec![
            ROVER_TOML.as_bytes().to_vec(),
            b"[link]\nrover_id = \"rover-2\"\n[link.tls]\nca_cert = \"/etc/rover/ca.pem\"\ncert = \"c.pem\"\nkey = \"k.key\"\n".to_vec(),
            b"[link]\nrover_id = \"r\"\nstation = \"[::1]:4433\"\ncodecs = [\"Raw16\"]\nframe_transport = \"stream\"\ntls = { ca_cert = \"a\", cert = \"b\", key = \"c\" }\nfec = { min_recovery = 0 }\n".to_vec(),
        ];
        Self::new(true, seeds)
    }

    fn station() -> Self {
        let seeds = vec![
            STATION_TOML.as_bytes().to_vec(),
            b"[link]\nlisten = \"127.0.0.1:0\"\n[link.tls]\nca_cert = \"ca.pem\"\ncert = \"station.pem\"\nkey = \"station.key\"\n".to_vec(),
            b"[link]\ntls = { ca_cert = \"a\", cert = \"b\", key = \"c\" }\nsession = { codecs = [\"Raw16\"], command_interval_ms = 20 }\n[processor]\ndecimation = 2\n".to_vec(),
        ];
        Self::new(false, seeds)
    }

    fn new(rover: bool, seeds: Vec<Vec<u8>>) -> Self {
        let dir = temp_dir();
        let path = dir.path().join(if rover { "rover.toml" } else { "station.toml" });
        let c = Config { rover, _dir: dir, path, seeds };
        for s in &c.seeds {
            std::fs::write(&c.path, s).unwrap();
            let o = c.load();
            assert!(o.ok, "config seed does not load: {:?}", o.errors);
        }
        c
    }

    fn load(&self) -> Outcome {
        let text = match std::fs::read_to_string(&self.path) {
            Ok(t) => t,
            Err(e) => return Outcome::from(Err::<(), _>(e)),
        };
        if self.rover {
            return Outcome::from(rover_agent::config::RoverConfig::parse(&text, &self.path));
        }
        let mut out = Outcome::from(ground_station::config::StationConfig::parse(&text, &self.path));
        // The same [link] table on its own (what `ServerConfig` is parsed from).
        {
            if let Err(e) = link_io::config_file::parse_toml::<ground_station::link::ServerConfig>(&link_table_text(&text)) {
                if out.ok {
                    out.ok = false;
                }
                out.errors.push(e.to_string());
            }
        }
        out
    }
}

/// The `[link]` table of a station.toml as a document of its own: its header
/// dropped, `[link.x]` headers renamed `[x]`, other tables left out (a textual
/// cut, so it also applies to mutated files).
fn link_table_text(text: &str) -> String {
    let mut out = String::new();
    let mut inside = false;
    for line in text.lines() {
        let t = line.trim_start();
        if t.starts_with('[') {
            let (open, close) = if t.starts_with("[[") { ("[[", "]]") } else { ("[", "]") };
            let name = t[open.len()..].split(']').next().unwrap_or("").trim();
            if name == "link" {
                inside = true;
                continue;
            }
            if let Some(rest) = name.strip_prefix("link.") {
                inside = true;
                let _ = writeln!(out, "{open}{rest}{close}");
                continue;
            }
            inside = false;
        }
        if inside {
            out.push_str(line);
            out.push('\n');
        }
    }
    out
}

impl Harness for Config {
    fn next_input(&mut self, m: &mut Mutator) -> Vec<u8> {
        m.generate(&self.seeds).0
    }
    fn prepare(&mut self, input: &[u8]) {
        std::fs::write(&self.path, input).expect("write input config");
    }
    fn decode(&mut self, _input: &[u8]) -> Outcome {
        self.load()
    }
    fn seeds(&self) -> &[Vec<u8>] {
        &self.seeds
    }
}

// ---------------------------------------------------------------------------
// Runner

/// One failing input, kept for the report.
#[derive(Debug, Clone, Serialize)]
pub struct Sample {
    pub index: u64,
    pub input_len: usize,
    /// The input in hex, the first 256 bytes.
    pub input_hex: String,
    pub detail: String,
}

/// What a run of one target found.
#[derive(Debug, Clone, Serialize)]
pub struct Report {
    pub target: String,
    pub bound_formula: String,
    pub inputs: u64,
    pub ok: u64,
    pub errors: u64,
    pub panics: u64,
    pub over_bound: u64,
    pub bad_messages: u64,
    /// Largest allocation peak of one decode (bytes beyond what was live before it).
    pub max_peak: u64,
    /// The input length of that decode.
    pub max_peak_input_len: usize,
    /// Largest peak / max(input length, 1) over all inputs.
    pub max_peak_ratio: f64,
    /// Largest peak / bound over all inputs (≤ 1 when within bounds).
    pub max_peak_of_bound: f64,
    /// Largest peak of a decode that ended in an error, and its input length.
    pub max_error_peak: u64,
    pub max_error_peak_input_len: usize,
    pub median_us: f64,
    /// Time in the decoder, summed over inputs.
    pub total_s: f64,
    /// Wall time of the run, with input generation and temp-file writes.
    pub wall_s: f64,
    pub panic_samples: Vec<Sample>,
    pub over_bound_samples: Vec<Sample>,
    pub bad_message_samples: Vec<Sample>,
}

impl Report {
    /// True when nothing is wrong: no panic, no allocation over bound, no bad message.
    pub fn clean(&self) -> bool {
        self.panics == 0 && self.over_bound == 0 && self.bad_messages == 0
    }
}

const SAMPLES: usize = 5;
/// Inputs decoded, unmeasured, before a run.
const WARM_UP: u64 = 500;

/// The input as hex, the first 256 bytes.
pub fn hex(b: &[u8]) -> String {
    let mut s = String::with_capacity(2 * b.len().min(256) + 8);
    for x in b.iter().take(256) {
        let _ = write!(s, "{x:02x}");
    }
    if b.len() > 256 {
        let _ = write!(s, "…(+{} bytes)", b.len() - 256);
    }
    s
}

/// Why an error text is not clear, or None if it is.
pub fn message_problem(msg: &str) -> Option<String> {
    if msg.trim().is_empty() {
        return Some("empty error text".into());
    }
    for artefact in ["OtherString(", "UnexpectedEnd {", "InvalidIntegerType", "LimitExceeded", "UnexpectedVariant {", "Utf8 {"] {
        if msg.contains(artefact) {
            return Some(format!("bincode Debug artefact {artefact:?}"));
        }
    }
    // The same phrase twice in a row ("x: x: …", or a line printed twice).
    let parts: Vec<&str> = msg.split(": ").collect();
    for w in parts.windows(2) {
        if w[0].len() >= 8 && w[0] == w[1] {
            return Some(format!("phrase printed twice: {:?}", w[0]));
        }
    }
    // A chain printer repeating the inner error as a suffix: "A: B: B".
    for i in 1..parts.len() {
        let tail = parts[i..].join(": ");
        let head = parts[..i].join(": ");
        if tail.len() >= 8 && head.ends_with(&tail) {
            return Some(format!("phrase printed twice: {tail:?}"));
        }
    }
    // A limit message that contradicts itself ("message of 7 bytes exceeds the 65536-byte limit").
    if let Some(at) = msg.find("exceeds the ") {
        let before = msg[..at].rsplit(|c: char| !c.is_ascii_digit()).find(|w| !w.is_empty()).and_then(|w| w.parse::<u128>().ok());
        let after = msg[at..].split(|c: char| !c.is_ascii_digit()).find(|w| !w.is_empty()).and_then(|w| w.parse::<u128>().ok());
        if let (Some(a), Some(b)) = (before, after) {
            if a <= b {
                return Some(format!("says {a} exceeds {b}"));
            }
        }
    }
    let lines: Vec<&str> = msg.lines().filter(|l| l.trim().len() >= 8).collect();
    for w in lines.windows(2) {
        if w[0] == w[1] {
            return Some(format!("line printed twice: {:?}", w[0]));
        }
    }
    None
}

static PANIC_MESSAGE: Mutex<Option<String>> = Mutex::new(None);

/// Runs `iterations` inputs of `target` from mutator seed `seed`.
///
/// Needs [`CountingAlloc`] as the global allocator and nothing else
/// allocating meanwhile (run targets one after another on one thread).
pub fn run(target: &Target, iterations: u64, seed: u64) -> Report {
    assert!(counting_alloc_installed(), "fuzz::run needs CountingAlloc as the #[global_allocator]");
    let wall = Instant::now();
    let mut harness = (target.make)();
    let mutator = |seed: u64, harness: &dyn Harness| {
        let mut m = Mutator::new(seed ^ fxhash(target.name));
        m.add_dict(target.dict);
        let max_seed = harness.seeds().iter().map(Vec::len).max().unwrap_or(0);
        m.set_max_len(max_seed * 4 + 4096);
        m
    };
    // Warm-up, not measured: process-wide tables built on first use (the
    // Reed–Solomon multiplication tables, CPU feature detection) are not a
    // per-input allocation. Then a fresh harness.
    {
        let mut m = mutator(!seed, harness.as_ref());
        let prev = panic::take_hook();
        panic::set_hook(Box::new(|_| {}));
        for _ in 0..WARM_UP.min(iterations) {
            let input = harness.next_input(&mut m);
            harness.prepare(&input);
            let _ = panic::catch_unwind(AssertUnwindSafe(|| harness.decode(&input)));
        }
        panic::set_hook(prev);
        harness = (target.make)();
    }
    let mut m = mutator(seed, harness.as_ref());
    let mut r = Report {
        target: target.name.into(),
        bound_formula: target.bound_formula.into(),
        inputs: 0,
        ok: 0,
        errors: 0,
        panics: 0,
        over_bound: 0,
        bad_messages: 0,
        max_peak: 0,
        max_peak_input_len: 0,
        max_peak_ratio: 0.0,
        max_peak_of_bound: 0.0,
        max_error_peak: 0,
        max_error_peak_input_len: 0,
        median_us: 0.0,
        total_s: 0.0,
        wall_s: 0.0,
        panic_samples: Vec::new(),
        over_bound_samples: Vec::new(),
        bad_message_samples: Vec::new(),
    };
    let mut times_ns: Vec<u32> = Vec::with_capacity(iterations as usize);
    let prev_hook = panic::take_hook();
    panic::set_hook(Box::new(|info| {
        let msg = match info.payload().downcast_ref::<&str>() {
            Some(s) => s.to_string(),
            None => info.payload().downcast_ref::<String>().cloned().unwrap_or_else(|| "non-string panic payload".into()),
        };
        let at = info.location().map(|l| format!(" at {}:{}", l.file(), l.line())).unwrap_or_default();
        *PANIC_MESSAGE.lock().unwrap_or_else(|e| e.into_inner()) = Some(format!("{msg}{at}"));
    }));
    let sample = |index: u64, input: &[u8], detail: String| Sample { index, input_len: input.len(), input_hex: hex(input), detail };
    let regressions: Vec<Vec<u8>> = target.regressions.iter().map(|h| from_hex(h).expect("regression hex")).collect();
    for i in 0..iterations {
        let input = match regressions.get(i as usize) {
            Some(r) => r.clone(),
            None => harness.next_input(&mut m),
        };
        harness.prepare(&input);
        ALLOC.reset_peak();
        let base = ALLOC.current();
        let t = Instant::now();
        let res = panic::catch_unwind(AssertUnwindSafe(|| harness.decode(&input)));
        let dt = t.elapsed();
        let peak = ALLOC.peak().saturating_sub(base) as u64;
        times_ns.push(dt.as_nanos().min(u32::MAX as u128) as u32);
        r.inputs += 1;
        let outcome = match res {
            Ok(o) => o,
            Err(_) => {
                r.panics += 1;
                let msg = PANIC_MESSAGE.lock().unwrap_or_else(|e| e.into_inner()).take().unwrap_or_default();
                if r.panic_samples.len() < SAMPLES {
                    r.panic_samples.push(sample(i, &input, msg));
                }
                // Its state may be half-updated: start the target afresh.
                harness = (target.make)();
                continue;
            }
        };
        if outcome.ok {
            r.ok += 1;
        } else {
            r.errors += 1;
            if peak > r.max_error_peak {
                r.max_error_peak = peak;
                r.max_error_peak_input_len = input.len();
            }
        }
        if !outcome.ok && outcome.errors.is_empty() {
            r.bad_messages += 1;
            if r.bad_message_samples.len() < SAMPLES {
                r.bad_message_samples.push(sample(i, &input, "an error without any text".into()));
            }
        }
        for e in &outcome.errors {
            if let Some(p) = message_problem(e) {
                r.bad_messages += 1;
                if r.bad_message_samples.len() < SAMPLES {
                    r.bad_message_samples.push(sample(i, &input, format!("{p}: {e:?}")));
                }
                break;
            }
        }
        let n = input.len() as u64;
        let bound = (target.bound)(n, outcome.claim);
        if peak > r.max_peak {
            r.max_peak = peak;
            r.max_peak_input_len = input.len();
        }
        r.max_peak_ratio = r.max_peak_ratio.max(peak as f64 / n.max(1) as f64);
        r.max_peak_of_bound = r.max_peak_of_bound.max(peak as f64 / bound as f64);
        if peak > bound {
            r.over_bound += 1;
            if r.over_bound_samples.len() < SAMPLES {
                r.over_bound_samples.push(sample(
                    i,
                    &input,
                    format!("allocated {peak} bytes, bound {bound} ({}; n = {n}, c = {})", target.bound_formula, outcome.claim),
                ));
            }
        }
    }
    panic::set_hook(prev_hook);
    r.wall_s = wall.elapsed().as_secs_f64();
    r.total_s = times_ns.iter().map(|&t| t as f64).sum::<f64>() / 1e9;
    if !times_ns.is_empty() {
        let mid = times_ns.len() / 2;
        let (_, m, _) = times_ns.select_nth_unstable(mid);
        r.median_us = *m as f64 / 1000.0;
    }
    r
}

/// One input through `target` (after a warm-up on its seeds), for reproducing
/// a finding: the outcome, the allocation peak and the bound. `dims` is the
/// image size for the depth targets.
pub fn replay(target: &Target, input: &[u8], dims: Option<(u32, u32)>) -> (Outcome, u64, u64) {
    assert!(counting_alloc_installed(), "fuzz::replay needs CountingAlloc as the #[global_allocator]");
    let mut harness = (target.make)();
    let seeds = harness.seeds().to_vec();
    for s in &seeds {
        harness.prepare(s);
        let _ = harness.decode(s);
    }
    if let Some((w, h)) = dims {
        harness.set_dims(w, h);
    }
    harness.prepare(input);
    ALLOC.reset_peak();
    let base = ALLOC.current();
    let out = harness.decode(input);
    let peak = ALLOC.peak().saturating_sub(base) as u64;
    let bound = (target.bound)(input.len() as u64, out.claim);
    (out, peak, bound)
}

/// Parses hex (whitespace ignored).
pub fn from_hex(s: &str) -> Result<Vec<u8>, String> {
    let digits: Vec<u8> = s.bytes().filter(|b| !b.is_ascii_whitespace()).collect();
    if digits.len() % 2 != 0 {
        return Err("odd number of hex digits".into());
    }
    digits
        .chunks(2)
        .map(|p| u8::from_str_radix(std::str::from_utf8(p).unwrap_or("zz"), 16).map_err(|_| format!("not hex: {:?}", String::from_utf8_lossy(p))))
        .collect()
}

fn fxhash(s: &str) -> u64 {
    s.bytes().fold(0xcbf2_9ce4_8422_2325u64, |h, b| (h ^ b as u64).wrapping_mul(0x100_0000_01b3))
}

/// Bytes in KiB/MiB for the table.
pub fn human_bytes(b: u64) -> String {
    if b >= 10 * MIB {
        format!("{:.0} MiB", b as f64 / MIB as f64)
    } else if b >= MIB {
        format!("{:.1} MiB", b as f64 / MIB as f64)
    } else if b >= 10 * KIB {
        format!("{:.0} KiB", b as f64 / KIB as f64)
    } else {
        format!("{b} B")
    }
}

/// The reports as a plain-text table, then their samples.
pub fn table(reports: &[Report]) -> String {
    let mut s = String::new();
    let _ = writeln!(
        s,
        "{:<15} {:>9} {:>9} {:>9} {:>6} {:>6} {:>6} {:>22} {:>9} {:>15} {:>8} {:>8}  bound",
        "target", "inputs", "ok", "errors", "panic", "over", "badmsg", "peak max (input, ×)", "peak/bnd", "err peak (in)", "µs med", "wall s"
    );
    for r in reports {
        let ratio = r.max_peak as f64 / r.max_peak_input_len.max(1) as f64;
        let _ = writeln!(
            s,
            "{:<15} {:>9} {:>9} {:>9} {:>6} {:>6} {:>6} {:>22} {:>9.3} {:>15} {:>8.2} {:>8.1}  {}",
            r.target,
            r.inputs,
            r.ok,
            r.errors,
            r.panics,
            r.over_bound,
            r.bad_messages,
            format!("{} ({} B, {:.0}×)", human_bytes(r.max_peak), r.max_peak_input_len, ratio),
            r.max_peak_of_bound,
            format!("{} ({} B)", human_bytes(r.max_error_peak), r.max_error_peak_input_len),
            r.median_us,
            r.wall_s,
            r.bound_formula
        );
    }
    for r in reports {
        for (kind, list) in [("PANIC", &r.panic_samples), ("OVER BOUND", &r.over_bound_samples), ("BAD MESSAGE", &r.bad_message_samples)] {
            for x in list.iter() {
                let _ = writeln!(s, "{} {kind} input #{} ({} B): {}\n    hex {}", r.target, x.index, x.input_len, x.detail, x.input_hex);
            }
        }
    }
    s
}
