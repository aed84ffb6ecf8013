//! Frames as QUIC datagrams with Reed–Solomon forward error correction.
//!
//! Why: a frame on a reliable stream that loses one packet waits a
//! retransmission round trip, and a lost tail waits a probe timeout. At 5 %
//! loss nearly every 100-packet frame loses a packet, so stream frames arrive
//! one or two round trips late. Sent instead as `k` original shards plus `r`
//! recovery shards, a frame is rebuilt from any `k` of them: loss costs bytes,
//! not round trips, and a frame is never retransmitted (a late frame is
//! worthless anyway).
//!
//! - [`shard_frame`] (rover) cuts a frame's bytes into [`FrameChunk`]s;
//! - [`recovery_count`] sizes `r` for a measured loss rate ([`LossEstimate`])
//!   so that a frame fails with at most [`FecParams::target_frame_loss`];
//! - [`FrameAssembler`] (station) collects chunks of the newest few frames,
//!   rebuilds each as soon as it has `k` shards, and drops older partial frames
//!   once a newer one is complete (latest frame wins). It is bounded and treats
//!   every chunk as hostile input.
//!
//! The erasure code is `reed-solomon-simd` (GF(2^16) Leopard-RS, O(n log n)).

use crate::config::{in_range, ConfigError};
use reed_solomon_simd::{ReedSolomonDecoder, ReedSolomonEncoder};
use serde::{Deserialize, Serialize};

use crate::messages::FrameChunk;

/// Largest frame sent as datagrams (bytes); larger frames go on a stream.
/// Bounds what a partial frame may hold at the station.
pub const MAX_FRAME_BYTES: usize = 4 * 1024 * 1024;
/// Most shards (original + recovery) of one frame.
pub const MAX_SHARDS: usize = 8192;
/// Bytes a chunk's header adds to its shard on the wire (wire tag, message
/// kind and the varint fields, at their largest); see [`shard_bytes_for`].
pub const CHUNK_OVERHEAD: usize = 32;
/// Smallest shard worth sending: below this the headers dominate.
pub const MIN_SHARD_BYTES: usize = 256;
/// Largest shard: a chunk must fit a control message.
pub const MAX_SHARD_BYTES: usize = crate::wire::MAX_CONTROL_MESSAGE - CHUNK_OVERHEAD;

/// Why a frame could not be sharded or a chunk was refused.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum FecError {
    #[error("frame of {len} bytes exceeds the {MAX_FRAME_BYTES}-byte datagram frame limit")]
    FrameTooLarge { len: usize },
    #[error("empty frame")]
    EmptyFrame,
    #[error("shard size {0} must be even and in {MIN_SHARD_BYTES}..={MAX_SHARD_BYTES}")]
    BadShardSize(usize),
    #[error("{originals} original + {recoveries} recovery shards: {why}")]
    BadShardCount { originals: usize, recoveries: usize, why: &'static str },
    #[error("chunk {index} of frame {frame}: {why}")]
    BadChunk { frame: u64, index: usize, why: String },
    #[error("reed-solomon: {0}")]
    Code(String),
}

/// How much redundancy frames get.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FecParams {
    /// Recovery shards every frame gets, even on a clean link (one lost packet then costs nothing).
    pub min_recovery: u16,
    /// Most recovery shards, as a fraction of the original shards (caps the
    /// overhead when loss is heavy: past that, degrading is the answer).
    pub max_recovery_fraction: f32,
    /// Wanted probability that a frame cannot be rebuilt, at the measured loss rate.
    pub target_frame_loss: f64,
    /// Loss rate assumed before measurements and never assumed lower than.
    pub loss_floor: f64,
    /// Size the recovery shards for how bursty the measured losses are
    /// ([`LossEstimate::correlation`]); false assumes independent losses,
    /// which under bursts fails far more frames than `target_frame_loss`.
    pub plan_for_bursts: bool,
}

impl Default for FecParams {
    fn default() -> Self {
        FecParams { min_recovery: 2, max_recovery_fraction: 0.5, target_frame_loss: 1e-3, loss_floor: 0.01, plan_for_bursts: true }
    }
}

impl FecParams {
    /// Checks every value; keys are relative to the `fec` table.
    pub fn validate(&self) -> Result<(), ConfigError> {
        in_range("min_recovery", self.min_recovery, 0, 1024)?;
        if !(self.max_recovery_fraction.is_finite() && (0.0..=1.0).contains(&self.max_recovery_fraction)) {
            return Err(ConfigError::new("max_recovery_fraction", format!("must be in 0..=1 (got {})", self.max_recovery_fraction)));
        }
        if !(self.target_frame_loss.is_finite() && self.target_frame_loss > 0.0 && self.target_frame_loss < 1.0) {
            return Err(ConfigError::new("target_frame_loss", format!("must be in (0, 1) (got {})", self.target_frame_loss)));
        }
        if !(self.loss_floor.is_finite() && (0.0..0.5).contains(&self.loss_floor)) {
            return Err(ConfigError::new("loss_floor", format!("must be in 0..0.5 (got {})", self.loss_floor)));
        }
        Ok(())
    }
}

/// P(X > r) for X ~ Binomial(n, p): the chance more than `r` of `n` shards are lost.
fn binomial_tail(n: usize, p: f64, r: usize) -> f64 {
    if r >= n || p <= 0.0 {
        return 0.0;
    }
    if p >= 1.0 {
        return 1.0;
    }
    // Sum the pmf up to r in log space ((1-p)^n underflows for large n).
    let (lp, lq) = (p.ln(), (1.0 - p).ln());
    let mut log_pmf = n as f64 * lq;
    let mut cdf = log_pmf.exp();
    for i in 0..r {
        log_pmf += ((n - i) as f64).ln() - ((i + 1) as f64).ln() + lp - lq;
        cdf += log_pmf.exp();
    }
    (1.0 - cdf).max(0.0)
}

/// P(X > r) for X ~ BetaBinomial(n, α, β) with mean `p` and intra-frame
/// correlation `rho` (α = p(1/ρ − 1), β = (1 − p)(1/ρ − 1)): losses that come
/// in bursts, whose count over n packets varies more than a binomial's,
/// `n p (1 − p) (1 + (n − 1) ρ)`. `rho` = 0 is the binomial.
fn beta_binomial_tail(n: usize, p: f64, rho: f64, r: usize) -> f64 {
    if rho < 1e-9 {
        return binomial_tail(n, p, r);
    }
    if r >= n || p <= 0.0 {
        return 0.0;
    }
    if p >= 1.0 {
        return 1.0;
    }
    let m = 1.0 / rho.min(0.999) - 1.0;
    let (a, b) = (p * m, (1.0 - p) * m);
    // pmf(0) = Π (b + i) / (a + b + i); pmf(x + 1) = pmf(x) · (n − x)/(x + 1) · (a + x)/(b + n − x − 1).
    let mut log_pmf: f64 = (0..n).map(|i| ((b + i as f64) / (a + b + i as f64)).ln()).sum();
    let mut cdf = log_pmf.exp();
    for x in 0..r {
        let (x, nf) = (x as f64, n as f64);
        log_pmf += ((nf - x) / (x + 1.0)).ln() + ((a + x) / (b + nf - x - 1.0)).ln();
        cdf += log_pmf.exp();
    }
    (1.0 - cdf).max(0.0)
}

/// Recovery shards for a frame of `originals` shards at loss rate `loss` with
/// intra-frame loss correlation `burst` (0: independent losses; see
/// [`LossEstimate::correlation`]): the fewest that keep the frame's failure
/// chance under the target, within `min_recovery ..= max_recovery_fraction ·
/// originals` (and the code's limits).
pub fn recovery_count(originals: usize, loss: f64, burst: f64, params: &FecParams) -> usize {
    let loss = if loss.is_finite() { loss.max(params.loss_floor).min(0.5) } else { 0.5 };
    let burst = match (params.plan_for_bursts, burst.is_finite()) {
        (false, _) => 0.0,
        (true, true) => burst.clamp(0.0, MAX_CORRELATION),
        (true, false) => MAX_CORRELATION,
    };
    let fails = |r: usize| beta_binomial_tail(originals + r, loss, burst, r) > params.target_frame_loss;
    let cap = ((originals as f64 * params.max_recovery_fraction as f64).ceil() as usize).min(MAX_SHARDS.saturating_sub(originals));
    let lo = (params.min_recovery as usize).min(cap);
    if !fails(lo) {
        return lo;
    }
    // The tail falls as r grows (for loss < 1/2): bisect for the first r that meets the target.
    let (mut bad, mut good) = (lo, cap);
    if fails(cap) {
        return cap;
    }
    while good - bad > 1 {
        let mid = (bad + good) / 2;
        if fails(mid) {
            bad = mid;
        } else {
            good = mid;
        }
    }
    good
}

/// The most intra-frame loss correlation [`recovery_count`] plans for.
const MAX_CORRELATION: f64 = 0.5;

/// The shard size that fits a datagram of `max_datagram` bytes (None if too small to bother).
pub fn shard_bytes_for(max_datagram: usize) -> Option<usize> {
    let s = max_datagram.checked_sub(CHUNK_OVERHEAD)? & !1;
    check_shard_size(s).ok().map(|()| s)
}

/// Shards must be even (the code works on 16-bit words) and within the limits.
fn check_shard_size(shard_bytes: usize) -> Result<(), FecError> {
    if (MIN_SHARD_BYTES..=MAX_SHARD_BYTES).contains(&shard_bytes) && shard_bytes % 2 == 0 {
        Ok(())
    } else {
        Err(FecError::BadShardSize(shard_bytes))
    }
}

fn check_counts(originals: usize, recoveries: usize) -> Result<(), FecError> {
    let bad = |why| Err(FecError::BadShardCount { originals, recoveries, why });
    if originals == 0 {
        return bad("no original shards");
    }
    if originals + recoveries > MAX_SHARDS {
        return bad("more shards than MAX_SHARDS");
    }
    if recoveries > originals {
        return bad("more recovery than original shards");
    }
    if recoveries > 0 && !ReedSolomonEncoder::supports(originals, recoveries) {
        return bad("unsupported by the code");
    }
    Ok(())
}

/// Cuts `frame` (the bytes of one frame message) into `ceil(len / shard_bytes)`
/// original shards and `recoveries` recovery shards, originals first.
pub fn shard_frame(frame_sequence: u64, frame: &[u8], shard_bytes: usize, recoveries: usize) -> Result<Vec<FrameChunk>, FecError> {
    if frame.is_empty() {
        return Err(FecError::EmptyFrame);
    }
    if frame.len() > MAX_FRAME_BYTES {
        return Err(FecError::FrameTooLarge { len: frame.len() });
    }
    check_shard_size(shard_bytes)?;
    let originals = frame.len().div_ceil(shard_bytes);
    check_counts(originals, recoveries)?;
    let chunk = |index: usize, shard: Vec<u8>| FrameChunk {
        frame_sequence,
        frame_bytes: frame.len() as u32,
        originals: originals as u16,
        recoveries: recoveries as u16,
        index: index as u16,
        shard,
    };
    let mut out: Vec<FrameChunk> = frame
        .chunks(shard_bytes)
        .enumerate()
        .map(|(i, c)| {
            let mut s = c.to_vec();
            s.resize(shard_bytes, 0);
            chunk(i, s)
        })
        .collect();
    if recoveries > 0 {
        let code = |e: reed_solomon_simd::Error| FecError::Code(e.to_string());
        let mut enc = ReedSolomonEncoder::new(originals, recoveries, shard_bytes).map_err(code)?;
        for c in &out {
            enc.add_original_shard(&c.shard).map_err(code)?;
        }
        let result = enc.encode().map_err(code)?;
        let recovery: Vec<Vec<u8>> = result.recovery_iter().map(<[u8]>::to_vec).collect();
        out.extend(recovery.into_iter().enumerate().map(|(i, s)| chunk(originals + i, s)));
    }
    Ok(out)
}

/// Running estimate of the packet loss rate from a transport's cumulative
/// sent/lost packet counters (quinn's path stats), weighted by packets so a
/// few hundred recent packets dominate. It starts from 0 rather than from its
/// first sample, so a handful of handshake packets cannot set it.
///
/// Fed once a frame, each update's packets are about one frame's worth of
/// consecutive packets, so how much the losses per update vary beyond a
/// binomial's variance measures how bursty they are: the intra-window
/// correlation ρ of a beta-binomial, `Var = n p (1 − p) (1 + (n − 1) ρ)`
/// (method of moments, averaged over updates). Radio losses come in bursts
/// (a fade, a neighbour's transmission); sized for independent losses, the
/// recovery shards then fail a frame in a burst far more often than planned.
#[derive(Debug, Clone, Default)]
pub struct LossEstimate {
    rate: Option<f64>,
    last: Option<(u64, u64)>,
    correlation: f64,
}

impl LossEstimate {
    /// Packets of memory: a sample of this many packets moves the estimate halfway.
    const MEMORY_PACKETS: f64 = 300.0;
    /// Weight of one update in the correlation's average (about 2 s of frames).
    const CORRELATION_WEIGHT: f64 = 1.0 / 64.0;
    /// Fewer packets in an update say too little of their spread.
    const MIN_WINDOW: u64 = 16;

    /// Feeds the counters' current totals; returns the estimate (None before any packets).
    pub fn update(&mut self, sent_total: u64, lost_total: u64) -> Option<f64> {
        let (sent0, lost0) = self.last.unwrap_or((0, 0));
        // Counters only grow on one connection; a reset (new connection) starts over.
        let (sent, lost) = if sent_total < sent0 || lost_total < lost0 { (sent_total, lost_total) } else { (sent_total - sent0, lost_total - lost0) };
        self.last = Some((sent_total, lost_total));
        if sent > 0 {
            let sample = (lost as f64 / sent as f64).min(1.0);
            let r = self.rate.unwrap_or(0.0);
            // The spread against the rate known before this window (judged by itself, a window always looks average).
            if sent >= Self::MIN_WINDOW && r > 0.0 && r < 1.0 {
                let n = sent as f64;
                let binomial = n * r * (1.0 - r);
                let excess = ((lost as f64 - n * r).powi(2) - binomial) / (binomial * (n - 1.0));
                self.correlation += Self::CORRELATION_WEIGHT * (excess.clamp(-1.0, 1.0) - self.correlation);
            }
            let w = sent as f64 / (sent as f64 + Self::MEMORY_PACKETS);
            self.rate = Some(r + w * (sample - r));
        }
        self.rate
    }

    pub fn rate(&self) -> Option<f64> {
        self.rate
    }

    /// How bursty the losses are: the estimated correlation ρ of losses
    /// within a window of packets, 0 for independent losses (never below).
    pub fn correlation(&self) -> f64 {
        self.correlation.max(0.0)
    }
}

/// Counters of a [`FrameAssembler`].
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct AssemblerStats {
    /// Frames rebuilt.
    pub frames_completed: u64,
    /// Of those, frames that needed recovery shards (some original was lost).
    pub frames_recovered: u64,
    /// Partial frames given up: a newer frame completed first, or too many were open.
    pub frames_abandoned: u64,
    /// Chunks of frames already complete or abandoned.
    pub chunks_stale: u64,
    pub chunks_duplicate: u64,
}

struct Partial {
    frame_sequence: u64,
    frame_bytes: usize,
    originals: usize,
    recoveries: usize,
    shard_bytes: usize,
    shards: Vec<Option<Vec<u8>>>,
    have_originals: usize,
    have: usize,
}

impl Partial {
    fn rebuild(mut self) -> Result<(Vec<u8>, bool), FecError> {
        let recovered = self.have_originals < self.originals;
        if recovered {
            let code = |e: reed_solomon_simd::Error| FecError::Code(e.to_string());
            let mut dec = ReedSolomonDecoder::new(self.originals, self.recoveries, self.shard_bytes).map_err(code)?;
            for (i, s) in self.shards.iter().enumerate() {
                if let Some(s) = s {
                    if i < self.originals {
                        dec.add_original_shard(i, s).map_err(code)?;
                    } else {
                        dec.add_recovery_shard(i - self.originals, s).map_err(code)?;
                    }
                }
            }
            let result = dec.decode().map_err(code)?;
            for (i, s) in result.restored_original_iter() {
                self.shards[i] = Some(s.to_vec());
            }
        }
        let mut out = Vec::with_capacity(self.originals * self.shard_bytes);
        for s in &self.shards[..self.originals] {
            let s = s.as_ref().ok_or_else(|| FecError::Code("original shard missing after decode".into()))?;
            out.extend_from_slice(s);
        }
        out.truncate(self.frame_bytes);
        Ok((out, recovered))
    }
}

/// Station side: rebuilds frames from their chunks.
pub struct FrameAssembler {
    max_open: usize,
    open: Vec<Partial>,
    newest_done: Option<u64>,
    stats: AssemblerStats,
}

impl Default for FrameAssembler {
    fn default() -> Self {
        Self::new(4)
    }
}

impl FrameAssembler {
    /// Keeps at most `max_open` partial frames (at least 1).
    pub fn new(max_open: usize) -> Self {
        FrameAssembler { max_open: max_open.max(1), open: Vec::new(), newest_done: None, stats: AssemblerStats::default() }
    }

    pub fn stats(&self) -> AssemblerStats {
        self.stats
    }

    /// Takes one chunk. Returns the frame's bytes when this chunk completes it;
    /// `Ok(None)` while it is incomplete or for stale and duplicate chunks;
    /// an error for a chunk no honest rover sends (the frame it names is dropped).
    pub fn push(&mut self, chunk: FrameChunk) -> Result<Option<Vec<u8>>, FecError> {
        let seq = chunk.frame_sequence;
        if self.newest_done.is_some_and(|d| seq <= d) {
            self.stats.chunks_stale += 1;
            return Ok(None);
        }
        let originals = chunk.originals as usize;
        let recoveries = chunk.recoveries as usize;
        let index = chunk.index as usize;
        let bad = |why: String| FecError::BadChunk { frame: seq, index, why };
        let pos = match self.open.iter().position(|p| p.frame_sequence == seq) {
            Some(pos) => {
                let p = &self.open[pos];
                if (p.frame_bytes, p.originals, p.recoveries, p.shard_bytes)
                    != (chunk.frame_bytes as usize, originals, recoveries, chunk.shard.len())
                {
                    self.drop_open(pos);
                    return Err(bad("header or shard size differs from the frame's other chunks".into()));
                }
                pos
            }
            None => {
                Self::check_first(&chunk).map_err(bad)?;
                if self.open.len() >= self.max_open {
                    // Make room by giving up the oldest; a chunk older than all open frames is not worth it.
                    let (oldest, _) = self.open.iter().enumerate().min_by_key(|(_, p)| p.frame_sequence).expect("open is not empty");
                    if self.open[oldest].frame_sequence > seq {
                        self.stats.chunks_stale += 1;
                        return Ok(None);
                    }
                    self.drop_open(oldest);
                }
                self.open.push(Partial {
                    frame_sequence: seq,
                    frame_bytes: chunk.frame_bytes as usize,
                    originals,
                    recoveries,
                    shard_bytes: chunk.shard.len(),
                    shards: vec![None; originals + recoveries],
                    have_originals: 0,
                    have: 0,
                });
                self.open.len() - 1
            }
        };
        if index >= originals + recoveries {
            self.drop_open(pos);
            return Err(bad(format!("index beyond the frame's {} shards", originals + recoveries)));
        }
        let p = &mut self.open[pos];
        if p.shards[index].is_some() {
            self.stats.chunks_duplicate += 1;
            return Ok(None);
        }
        p.shards[index] = Some(chunk.shard);
        p.have += 1;
        if index < originals {
            p.have_originals += 1;
        }
        if p.have < p.originals {
            return Ok(None);
        }
        let p = self.open.swap_remove(pos);
        let (bytes, recovered) = p.rebuild()?;
        // Latest frame wins: anything older still open will never be processed.
        let before = self.open.len();
        self.open.retain(|o| o.frame_sequence > seq);
        self.stats.frames_abandoned += (before - self.open.len()) as u64;
        self.newest_done = Some(seq);
        self.stats.frames_completed += 1;
        self.stats.frames_recovered += recovered as u64;
        Ok(Some(bytes))
    }

    fn drop_open(&mut self, pos: usize) {
        self.open.swap_remove(pos);
        self.stats.frames_abandoned += 1;
    }

    /// Checks the header of the first chunk seen of a frame.
    fn check_first(c: &FrameChunk) -> Result<(), String> {
        let (originals, recoveries, len, shard) = (c.originals as usize, c.recoveries as usize, c.frame_bytes as usize, c.shard.len());
        check_counts(originals, recoveries).map_err(|e| e.to_string())?;
        check_shard_size(shard).map_err(|e| e.to_string())?;
        if len == 0 || len > MAX_FRAME_BYTES {
            return Err(format!("frame length {len} not in 1..={MAX_FRAME_BYTES}"));
        }
        if len.div_ceil(shard) != originals {
            return Err(format!("frame length {len} needs {} shards of {shard} bytes, header says {originals}", len.div_ceil(shard)));
        }
        if c.index as usize >= originals + recoveries {
            return Err(format!("index beyond the frame's {} shards", originals + recoveries));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::messages::RoverMessage;
    use crate::wire;
    use rand::seq::SliceRandom;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn frame_bytes(n: usize, seed: u64) -> Vec<u8> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        (0..n).map(|_| rng.gen()).collect()
    }

    #[test]
    fn binomial_tail_matches_closed_forms() {
        // P(X > 0) = 1 - (1-p)^n.
        assert!((binomial_tail(10, 0.1, 0) - (1.0 - 0.9f64.powi(10))).abs() < 1e-12);
        // P(X > 1) for n = 3, p = 0.5: P(2) + P(3) = 3/8 + 1/8.
        assert!((binomial_tail(3, 0.5, 1) - 0.5).abs() < 1e-12);
        assert_eq!(binomial_tail(5, 0.3, 5), 0.0);
        assert_eq!(binomial_tail(5, 0.0, 0), 0.0);
        // Large n does not underflow to nonsense.
        let t = binomial_tail(5000, 0.05, 300);
        assert!(t > 0.0 && t < 0.05, "{t}");
    }

    #[test]
    fn beta_binomial_tail_matches_closed_forms_and_the_binomial() {
        // Two packets, mean p, correlation ρ: P(both lost) = E[π²] = p² + ρ p (1 − p).
        let (p, rho) = (0.1, 0.3);
        assert!((beta_binomial_tail(2, p, rho, 1) - (p * p + rho * p * (1.0 - p))).abs() < 1e-12);
        // One packet is lost with p whatever the correlation.
        assert!((beta_binomial_tail(1, p, rho, 0) - p).abs() < 1e-12);
        // No correlation is the binomial; a little is close to it; more widens the tail.
        assert_eq!(beta_binomial_tail(130, 0.05, 0.0, 15), binomial_tail(130, 0.05, 15));
        let (b, near, wide) = (binomial_tail(130, 0.05, 15), beta_binomial_tail(130, 0.05, 1e-6, 15), beta_binomial_tail(130, 0.05, 0.02, 15));
        assert!((near - b).abs() < 1e-3 * b + 1e-9, "{near} vs {b}");
        assert!(wide > 10.0 * b, "{wide} vs {b}");
        assert_eq!(beta_binomial_tail(5, 0.3, 0.2, 5), 0.0);
    }

    /// Gilbert–Elliott losses (bursts of ~5 packets, 5 % on average) over
    /// windows of 130 consecutive packets, as frames see them.
    fn bursty_windows(seed: u64, windows: usize) -> Vec<u64> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        // In the bad state a share 0.05 / 0.6 of the time, left after 5 packets on average.
        let (to_good, loss_bad) = (1.0 / 5.0, 0.6);
        let pi_bad: f64 = 0.05 / loss_bad;
        let to_bad = pi_bad * to_good / (1.0 - pi_bad);
        let mut bad = false;
        (0..windows)
            .map(|_| {
                (0..130)
                    .filter(|_| {
                        bad = if bad { !rng.gen_bool(to_good) } else { rng.gen_bool(to_bad) };
                        bad && rng.gen_bool(loss_bad)
                    })
                    .count() as u64
            })
            .collect()
    }

    #[test]
    fn loss_estimate_sees_bursts_and_not_independent_losses() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let feed = |losses: &[u64]| {
            let mut e = LossEstimate::default();
            let (mut sent, mut lost) = (0, 0);
            for &l in losses {
                sent += 130;
                lost += l;
                e.update(sent, lost);
            }
            e
        };
        let independent: Vec<u64> = (0..3000).map(|_| (0..130).filter(|_| rng.gen_bool(0.05)).count() as u64).collect();
        let e = feed(&independent);
        assert!((e.rate().unwrap() - 0.05).abs() < 0.02, "{:?}", e.rate());
        assert!(e.correlation() < 0.005, "independent losses read as bursty: {}", e.correlation());
        let bursty = bursty_windows(4, 3000);
        let mean = bursty.iter().sum::<u64>() as f64 / (130.0 * bursty.len() as f64);
        assert!((0.03..0.07).contains(&mean), "{mean}");
        let e = feed(&bursty);
        assert!(e.correlation() > 0.01, "bursts not seen: {}", e.correlation());
    }

    #[test]
    fn recovery_sized_for_bursts_keeps_bursty_frames_whole() {
        let p = FecParams::default();
        let k = 113;
        let windows = bursty_windows(5, 20_000);
        let rate = windows.iter().sum::<u64>() as f64 / (130.0 * windows.len() as f64);
        let mut e = LossEstimate::default();
        let (mut sent, mut lost) = (0, 0);
        for &l in &windows[..3000] {
            sent += 130;
            lost += l;
            e.update(sent, lost);
        }
        let (independent, bursty) = (recovery_count(k, rate, 0.0, &p), recovery_count(k, rate, e.correlation(), &p));
        assert!(bursty > independent, "{bursty} vs {independent}");
        let no_plan = FecParams { plan_for_bursts: false, ..p.clone() };
        assert_eq!(recovery_count(k, rate, e.correlation(), &no_plan), independent);
        // How often a frame of k + r consecutive packets loses more than r (windows of 130 stand in for k + r).
        let failed = |r: usize| windows[3000..].iter().filter(|&&l| l as usize > r).count() as f64 / (windows.len() - 3000) as f64;
        assert!(failed(independent) > 0.01, "independent sizing already holds: {}", failed(independent));
        assert!(failed(bursty) < 0.01 && failed(bursty) < failed(independent) / 5.0, "{} vs {}", failed(bursty), failed(independent));
    }

    #[test]
    fn recovery_count_meets_the_target_with_the_fewest_shards() {
        let p = FecParams::default();
        for (k, loss) in [(113usize, 0.05), (113, 0.01), (30, 0.05), (500, 0.1), (1, 0.05)] {
            let r = recovery_count(k, loss, 0.0, &p);
            assert!(r >= p.min_recovery as usize || r == (k as f64 * 0.5).ceil() as usize, "k={k} r={r}");
            assert!(binomial_tail(k + r, loss, r) <= p.target_frame_loss || r == (k as f64 * 0.5).ceil() as usize, "k={k} loss={loss} r={r}");
            if r > p.min_recovery as usize {
                assert!(binomial_tail(k + r - 1, loss, r - 1) > p.target_frame_loss, "k={k} loss={loss}: r={r} is not the fewest");
            }
        }
        // 113 shards at 5 % loss need a dozen or more; the floor keeps a clean link cheap.
        let r5 = recovery_count(113, 0.05, 0.0, &p);
        assert!((12..=20).contains(&r5), "{r5}");
        assert!(recovery_count(113, 0.0, 0.0, &p) <= 6);
        // Capped at max_recovery_fraction, and hostile loss values are clamped.
        assert_eq!(recovery_count(100, 0.45, 0.0, &p), 50);
        assert_eq!(recovery_count(100, f64::NAN, 0.0, &p), 50);
        assert_eq!(recovery_count(100, 0.05, 0.0, &FecParams { max_recovery_fraction: 0.0, ..p.clone() }), 0);
    }

    #[test]
    fn params_validate() {
        assert!(FecParams::default().validate().is_ok());
        for bad in [
            FecParams { max_recovery_fraction: 1.5, ..Default::default() },
            FecParams { max_recovery_fraction: f32::NAN, ..Default::default() },
            FecParams { target_frame_loss: 0.0, ..Default::default() },
            FecParams { loss_floor: 0.7, ..Default::default() },
            FecParams { min_recovery: 5000, ..Default::default() },
        ] {
            let e = bad.validate().unwrap_err();
            assert!(!e.key.is_empty() && e.to_string().starts_with(&e.key), "{e}");
        }
    }

    #[test]
    fn shard_size_leaves_room_for_the_header() {
        assert_eq!(shard_bytes_for(1200), Some(1168));
        assert_eq!(shard_bytes_for(1201), Some(1168));
        assert_eq!(shard_bytes_for(100), None);
        // A chunk with the largest header values still fits the datagram.
        let c = FrameChunk {
            frame_sequence: u64::MAX,
            frame_bytes: u32::MAX,
            originals: u16::MAX,
            recoveries: u16::MAX,
            index: u16::MAX,
            shard: vec![0; 1168],
        };
        assert!(wire::encode_rover(&RoverMessage::FrameChunk(c)).unwrap().len() <= 1200);
    }

    /// Shards a frame, loses `lost` random chunks, shuffles the rest, and rebuilds.
    fn roundtrip(len: usize, shard: usize, r: usize, lost: usize, seed: u64) -> (Option<Vec<u8>>, Vec<u8>, AssemblerStats) {
        let f = frame_bytes(len, seed);
        let mut chunks = shard_frame(7, &f, shard, r).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        chunks.shuffle(&mut rng);
        chunks.truncate(chunks.len() - lost);
        let mut a = FrameAssembler::default();
        let mut out = None;
        for c in chunks {
            // Every chunk survives the wire.
            let bytes = wire::encode_rover(&RoverMessage::FrameChunk(c)).unwrap();
            let RoverMessage::FrameChunk(c) = wire::decode_rover(&bytes).unwrap() else { panic!() };
            if let Some(b) = a.push(c).unwrap() {
                assert!(out.is_none(), "completed twice");
                out = Some(b);
            }
        }
        (out, f, a.stats())
    }

    #[test]
    fn rebuilds_from_any_k_shards() {
        for (len, shard, r, lost, seed) in [
            (136_000, 1168, 16, 0, 1),
            (136_000, 1168, 16, 16, 2),
            (136_000, 1168, 16, 9, 3),
            (1, 256, 1, 1, 4),
            (257, 256, 2, 2, 5),
            (5000, 1000, 0, 0, 6),
            (MAX_FRAME_BYTES, MAX_SHARD_BYTES, 8, 8, 7),
        ] {
            let (out, f, stats) = roundtrip(len, shard, r, lost, seed);
            assert_eq!(out.as_deref(), Some(&f[..]), "len={len} r={r} lost={lost}");
            assert_eq!(stats.frames_completed, 1);
        }
    }

    #[test]
    fn one_loss_too_many_leaves_the_frame_incomplete() {
        let (out, _, stats) = roundtrip(50_000, 1000, 5, 6, 9);
        assert!(out.is_none());
        assert_eq!(stats.frames_completed, 0);
    }

    #[test]
    fn shard_frame_refuses_bad_input() {
        assert_eq!(shard_frame(1, &[], 1000, 2), Err(FecError::EmptyFrame));
        assert!(matches!(shard_frame(1, &vec![0; MAX_FRAME_BYTES + 1], 60_000, 2), Err(FecError::FrameTooLarge { .. })));
        assert_eq!(shard_frame(1, &[1; 10], 1001, 2), Err(FecError::BadShardSize(1001)));
        assert_eq!(shard_frame(1, &[1; 10], 100, 2), Err(FecError::BadShardSize(100)));
        assert!(matches!(shard_frame(1, &[1; 10], 256, 2), Err(FecError::BadShardCount { .. })), "more recovery than originals");
        assert!(matches!(shard_frame(1, &vec![1; 9000 * 256], 256, 0), Err(FecError::BadShardCount { .. })));
    }

    #[test]
    fn newest_complete_frame_wins_and_older_partials_are_dropped() {
        let f1 = frame_bytes(10_000, 1);
        let f2 = frame_bytes(10_000, 2);
        let c1 = shard_frame(1, &f1, 1000, 2).unwrap();
        let c2 = shard_frame(2, &f2, 1000, 2).unwrap();
        let mut a = FrameAssembler::default();
        // Half of frame 1, then all of frame 2.
        for c in c1.iter().take(5) {
            assert_eq!(a.push(c.clone()).unwrap(), None);
        }
        let mut done = None;
        for c in &c2 {
            if let Some(b) = a.push(c.clone()).unwrap() {
                done = Some(b);
            }
        }
        assert_eq!(done.as_deref(), Some(&f2[..]));
        // The rest of frame 1 is stale now, as are frame 2's leftovers.
        for c in c1.iter().skip(5) {
            assert_eq!(a.push(c.clone()).unwrap(), None);
        }
        let s = a.stats();
        assert_eq!((s.frames_completed, s.frames_abandoned), (1, 1));
        assert_eq!(s.chunks_stale, 7 + 2);
        // Duplicates are counted, not errors.
        let c3 = shard_frame(3, &f1, 1000, 2).unwrap();
        a.push(c3[0].clone()).unwrap();
        assert_eq!(a.push(c3[0].clone()).unwrap(), None);
        assert_eq!(a.stats().chunks_duplicate, 1);
    }

    #[test]
    fn open_frames_are_bounded() {
        let mut a = FrameAssembler::new(2);
        for seq in 10..20 {
            let c = shard_frame(seq, &frame_bytes(3000, seq), 1000, 1).unwrap();
            a.push(c[0].clone()).unwrap();
        }
        assert!(a.open.len() <= 2);
        assert_eq!(a.stats().frames_abandoned, 8);
        // A chunk older than every open frame is not let in.
        let c = shard_frame(5, &frame_bytes(3000, 5), 1000, 1).unwrap();
        assert_eq!(a.push(c[0].clone()).unwrap(), None);
        assert!(a.open.iter().all(|p| p.frame_sequence >= 18));
    }

    #[test]
    fn hostile_chunks_are_refused_without_panics() {
        let good = shard_frame(1, &frame_bytes(5000, 1), 1000, 2).unwrap();
        let base = good[0].clone();
        let cases: Vec<(FrameChunk, &str)> = vec![
            (FrameChunk { originals: 0, ..base.clone() }, "no original shards"),
            (FrameChunk { recoveries: 9, ..base.clone() }, "more recovery"),
            (FrameChunk { originals: 9000, ..base.clone() }, "MAX_SHARDS"),
            (FrameChunk { shard: vec![0; 999], ..base.clone() }, "shard size"),
            (FrameChunk { shard: vec![0; 10], ..base.clone() }, "shard size"),
            (FrameChunk { frame_bytes: 0, ..base.clone() }, "frame length"),
            (FrameChunk { frame_bytes: 9000, ..base.clone() }, "needs 9 shards"),
            (FrameChunk { frame_bytes: u32::MAX, ..base.clone() }, "frame length"),
            (FrameChunk { index: 7, ..base.clone() }, "index beyond"),
        ];
        for (c, want) in cases {
            let mut a = FrameAssembler::default();
            let e = a.push(c).unwrap_err().to_string();
            assert!(e.contains(want), "{e:?} should mention {want:?}");
            assert!(e.contains("frame 1"), "{e}");
        }
        // A later chunk that disagrees with the first drops the frame.
        let mut a = FrameAssembler::default();
        a.push(base.clone()).unwrap();
        let e = a.push(FrameChunk { index: 1, frame_bytes: 4500, ..base.clone() }).unwrap_err();
        assert!(e.to_string().contains("differs"), "{e}");
        assert_eq!(a.stats().frames_abandoned, 1);
        // Random garbage never panics.
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let mut a = FrameAssembler::default();
        for _ in 0..2000 {
            let c = FrameChunk {
                frame_sequence: rng.gen_range(0..4),
                frame_bytes: rng.gen_range(0..20_000),
                originals: rng.gen_range(0..40),
                recoveries: rng.gen_range(0..40),
                index: rng.gen_range(0..80),
                shard: vec![rng.gen(); [256, 512, 1000][rng.gen_range(0..3)]],
            };
            let _ = a.push(c);
        }
    }

    #[test]
    fn loss_estimate_tracks_counters() {
        let mut e = LossEstimate::default();
        assert_eq!(e.update(0, 0), None);
        // Three handshake packets, one lost, barely move it.
        let r = e.update(3, 1).unwrap();
        assert!(r < 0.005, "{r}");
        // A long stretch at 5 % converges on 5 %.
        for i in 1..=20 {
            e.update(3 + i * 1000, 1 + i * 50);
        }
        let r = e.rate().unwrap();
        assert!((r - 0.05).abs() < 0.002, "{r}");
        // A clean stretch pulls it down, weighted by packets: 300 packets move it halfway.
        let r = e.update(20_303, 1001).unwrap();
        assert!((r - 0.025).abs() < 0.002, "{r}");
        // New connection: counters restart.
        let r = e.update(100, 10).unwrap();
        assert!(r > 0.025 && r < 0.1, "{r}");
    }
}
