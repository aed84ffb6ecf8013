//! Bit streams and varints: the MSB-first bit writer and reader (with
//! Golomb-Rice and Exp-Golomb codes) of the hole mask and the residual bits,
//! and the LEB128-style varints of the value and frequency tables.

use crate::depth_codec::CodecError;

/// Quotients at or beyond this escape to a raw value (run lengths).
const LIMIT: u32 = 24;

#[derive(Default)]
pub(super) struct BitWriter {
    pub(super) out: Vec<u8>,
    pub(super) acc: u64,
    pub(super) n: u32,
}

impl BitWriter {
    /// Appends the low `len` (≤ 32) bits of `v` (which has no higher bits), most significant first.
    #[inline(always)]
    pub(super) fn put(&mut self, v: u32, len: u32) {
        // n < 32 on entry, so n + len < 64.
        self.acc = (self.acc << len) | v as u64;
        self.n += len;
        if self.n >= 32 {
            self.n -= 32;
            self.out
                .extend_from_slice(&((self.acc >> self.n) as u32).to_be_bytes());
        }
    }
    /// Golomb-Rice code of `m` with parameter `k`, escaping large quotients to `raw` bits.
    pub(super) fn rice(&mut self, m: u32, k: u32, raw: u32) {
        let q = m >> k;
        if q < LIMIT && q + 1 + k <= 32 {
            // The unary part's closing 1 and the low bits in one write.
            self.put((1 << k) | (m & ((1 << k) - 1)), q + 1 + k);
        } else if q < LIMIT {
            self.put(1, q + 1);
            self.put(m & ((1 << k) - 1), k);
        } else {
            self.put(1, LIMIT + 1);
            self.put(m, raw);
        }
    }
    pub(super) fn finish(mut self) -> Vec<u8> {
        while self.n >= 8 {
            self.n -= 8;
            self.out.push((self.acc >> self.n) as u8);
        }
        if self.n > 0 {
            self.out.push((self.acc << (8 - self.n)) as u8);
        }
        self.out
    }
}

/// MSB-first bit reader with a 64-bit buffer; past the end it reads zeros
/// (and `overrun` says so).
#[derive(Clone, Copy)]
pub(super) struct BitReader<'a> {
    buf: &'a [u8],
    /// Next byte of `buf` to load (counts the zeros loaded past the end too).
    next: usize,
    /// Unread bits, most significant first: `cnt` valid ones, zeros below.
    acc: u64,
    cnt: u32,
}

impl<'a> BitReader<'a> {
    pub(super) fn new(buf: &'a [u8]) -> BitReader<'a> {
        let mut r = BitReader {
            buf,
            next: 0,
            acc: 0,
            cnt: 0,
        };
        r.refill();
        r.refill();
        r
    }
    /// Makes at least 33 bits available.
    #[inline(always)]
    pub(super) fn refill(&mut self) {
        if self.cnt <= 32 {
            let w = match self.buf.get(self.next..self.next + 4) {
                Some(b) => u32::from_be_bytes(b.try_into().unwrap()),
                None => tail_word(self.buf, self.next),
            };
            self.acc |= (w as u64) << (32 - self.cnt);
            self.cnt += 32;
            self.next += 4;
        }
    }

    /// Drops `len` (≤ cnt) bits.
    #[inline(always)]
    pub(super) fn skip(&mut self, len: u32) {
        self.acc <<= len;
        self.cnt -= len;
    }
    /// The next `len` (≤ 32, ≤ cnt) bits; 0 for `len` 0.
    #[inline(always)]
    pub(super) fn get(&mut self, len: u32) -> u32 {
        self.get_below(len, 63 - len)
    }
    /// [`BitReader::get`] with `63 − len` given: where `len` is one of a few
    /// constants, the caller keeps both.
    #[inline(always)]
    pub(super) fn get_below(&mut self, len: u32, below: u32) -> u32 {
        let v = ((self.acc >> 1) >> below) as u32;
        self.skip(len);
        v
    }
    /// A Golomb-Rice value of parameter `k` (past [`LIMIT`] ones, `raw` bits).
    /// Inlined: the hole mask's readers call it once or twice per run, where
    /// a call's spills cost about as much as the read.
    #[inline(always)]
    pub(super) fn rice(&mut self, k: u32, raw: u32) -> u32 {
        self.refill();
        let lz = self.acc.leading_zeros();
        if lz < LIMIT {
            self.skip(lz + 1);
            self.refill();
            (lz << k) | self.get(k)
        } else {
            self.skip(LIMIT + 1);
            self.refill();
            self.get(raw)
        }
    }
    /// Exp-Golomb value, leaving at least 33 bits available.
    #[inline(always)]
    pub(super) fn exp_golomb(&mut self) -> Result<u32, CodecError> {
        self.refill();
        let lz = self.acc.leading_zeros();
        if lz > 20 {
            return Err(CodecError::Corrupt("escape code too long"));
        }
        self.skip(lz);
        self.refill();
        let v = self.get(lz + 1) - 1;
        self.refill();
        Ok(v)
    }
    /// Bits read so far.
    pub(super) fn pos(&self) -> u64 {
        self.next as u64 * 8 - self.cnt as u64
    }
    pub(super) fn overrun(&self) -> bool {
        self.pos() > self.buf.len() as u64 * 8
    }
}

/// The (zero-padded) big-endian word at `buf[next..]`, near or past the end.
/// A free function with plain arguments, so the reader stays in registers.
#[cold]
fn tail_word(buf: &[u8], next: usize) -> u32 {
    let mut t = [0u8; 4];
    let tail = buf.get(next..).unwrap_or(&[]);
    t[..tail.len()].copy_from_slice(tail);
    u32::from_be_bytes(t)
}

pub(super) fn put_varint(out: &mut Vec<u8>, mut v: u32) {
    while v >= 0x80 {
        out.push(v as u8 | 0x80);
        v >>= 7;
    }
    out.push(v as u8);
}

pub(super) fn get_varint(data: &[u8], pos: &mut usize) -> Result<u32, CodecError> {
    let mut v = 0u32;
    for shift in (0..35).step_by(7) {
        let &b = data
            .get(*pos)
            .ok_or(CodecError::Truncated("frequency tables"))?;
        *pos += 1;
        v |= ((b & 0x7f) as u32).checked_shl(shift).unwrap_or(0);
        if b & 0x80 == 0 {
            return Ok(v);
        }
    }
    Err(CodecError::Corrupt("varint too long"))
}
