//! The entropy coder of the scan: Huffman codes of the zig-zag coefficients packed MSB first,
//! and the byte stuffing of the finished scan.

use super::{ComponentTables, HuffmanCodes};

/// Bits set where `zz[k] != 0`, bit k for coefficient k (zig-zag order).
#[inline(always)]
fn nonzero_mask(zz: &[i32; 64]) -> u64 {
    let mut flags = [0u8; 64];
    for (f, &c) in flags.iter_mut().zip(zz) {
        *f = u8::from(c != 0);
    }
    let mut mask = 0u64;
    for (i, group) in flags.chunks_exact(8).enumerate() {
        let mut bytes = [0u8; 8];
        bytes.copy_from_slice(group);
        // Bytes of 0 or 1: the product gathers byte i's bit into bit 56 + i.
        let packed = u64::from_le_bytes(bytes).wrapping_mul(0x0102_0408_1020_4080) >> 56;
        mask |= packed << (8 * i);
    }
    mask
}

/// Bits of `|v|` (the JPEG magnitude category).
#[inline(always)]
fn category(v: i32) -> u32 {
    32 - v.unsigned_abs().leading_zeros()
}

/// Bytes one block can add to the scan, with room for the 8-byte store that follows the last
/// code: at most 11 + 11 bits of DC and 63 x (16 + 10) bits of AC codes, under 216 bytes.
const BLOCK_MAX_BYTES: usize = 256;
/// The part of the scan buffer a block is coded into: positions below [`BLOCK_MAX_BYTES`] and
/// the 8-byte store at each. Indexing it at `pos % BLOCK_MAX_BYTES` (which is `pos`) needs no
/// bounds check.
const WINDOW_BYTES: usize = BLOCK_MAX_BYTES + 8;
type Window = [u8; WINDOW_BYTES];

/// MSB-first bit packer writing the entropy-coded scan into a scratch buffer, without byte
/// stuffing ([`stuff_bytes`] inserts it when the scan is copied into the file).
///
/// Every code is followed by an unconditional 8-byte store of the pending bits, of which the
/// whole bytes are kept: no branch depends on how full the accumulator is, so the coding loop
/// does not stall on mispredicted flushes.
pub(super) struct BitWriter<'a> {
    buf: &'a mut Vec<u8>,
    /// Bytes of `buf` that hold finished scan bytes.
    pos: usize,
    bits: Bits,
}

/// Pending bits, left-aligned in `acc`: the top `count` (< 8 between codes) bits. Kept apart
/// from the buffer so that the hot loop holds it in registers.
#[derive(Clone, Copy)]
struct Bits {
    acc: u64,
    count: u32,
}

impl Bits {
    /// Appends the low `len` (1..=32) bits of `bits` and stores the whole bytes at
    /// `window[*pos..]` (`*pos` < [`BLOCK_MAX_BYTES`]).
    #[inline(always)]
    fn put(&mut self, window: &mut Window, pos: &mut usize, bits: u32, len: u32) {
        // `count` < 8 and 1 <= `len` <= 32: the shift is in 25..=63.
        self.acc |= u64::from(bits) << (64 - self.count - len);
        self.count += len;
        let at = *pos % BLOCK_MAX_BYTES;
        window[at..at + 8].copy_from_slice(&self.acc.to_be_bytes());
        let whole = self.count / 8;
        *pos += whole as usize;
        // `whole` <= 4: the shift stays below 64.
        self.acc <<= whole * 8;
        self.count -= whole * 8;
    }

    /// A Huffman code followed by `size` extra bits for `value`.
    #[inline(always)]
    fn code_and_value(
        &mut self,
        buf: &mut Window,
        pos: &mut usize,
        codes: &HuffmanCodes,
        symbol: usize,
        value: i32,
        size: u32,
    ) {
        // Negative values are sent as value − 1 in `size` bits (T.81 F.1.2.1).
        #[expect(clippy::cast_sign_loss, reason = "two's complement bits are wanted")]
        let extra = (value - i32::from(value < 0)) as u32 & ((1u32 << size) - 1);
        let len = u32::from(codes.len[symbol]);
        self.put(
            buf,
            pos,
            (u32::from(codes.code[symbol]) << size) | extra,
            len + size,
        );
    }
}

impl<'a> BitWriter<'a> {
    /// A writer that starts the scan at the beginning of `buf` (its contents are overwritten).
    pub(super) fn new(buf: &'a mut Vec<u8>) -> Self {
        Self {
            buf,
            pos: 0,
            bits: Bits { acc: 0, count: 0 },
        }
    }

    /// Huffman-codes one quantised block (zig-zag order); `dc_pred` is the component's last DC.
    #[inline(always)]
    pub(super) fn block(&mut self, zz: &[i32; 64], dc_pred: &mut i32, tables: &ComponentTables) {
        let mut bits = self.bits;
        let buf = self.window();
        let mut pos = 0;
        let diff = zz[0] - *dc_pred;
        *dc_pred = zz[0];
        let size = category(diff);
        bits.code_and_value(buf, &mut pos, &tables.dc, size as usize, diff, size);
        let mut nonzero = nonzero_mask(zz) & !1;
        let mut last = 0u32;
        while nonzero != 0 {
            let k = nonzero.trailing_zeros();
            nonzero &= nonzero - 1;
            let mut run = k - last - 1;
            while run > 15 {
                // ZRL: sixteen zeros.
                bits.put(
                    buf,
                    &mut pos,
                    u32::from(tables.ac.code[0xF0]),
                    u32::from(tables.ac.len[0xF0]),
                );
                run -= 16;
            }
            let value = zz[k as usize];
            let size = category(value);
            bits.code_and_value(
                buf,
                &mut pos,
                &tables.ac,
                ((run << 4) | size) as usize,
                value,
                size,
            );
            last = k;
        }
        if last != 63 {
            // EOB.
            bits.put(
                buf,
                &mut pos,
                u32::from(tables.ac.code[0]),
                u32::from(tables.ac.len[0]),
            );
        }
        self.bits = bits;
        self.pos += pos;
    }

    /// The buffer from the current position, grown to hold a block.
    #[inline(always)]
    fn window(&mut self) -> &mut Window {
        if self.buf.len() < self.pos + WINDOW_BYTES {
            let grown = (2 * self.buf.len()).max(self.pos + WINDOW_BYTES);
            self.buf.resize(grown, 0);
        }
        self.buf[self.pos..]
            .first_chunk_mut::<WINDOW_BYTES>()
            .expect("the scan buffer was just grown to hold a block")
    }

    /// Pads the last byte with ones and appends the scan, byte-stuffed, to `out`.
    pub(super) fn finish(mut self, out: &mut Vec<u8>) {
        if self.bits.count > 0 {
            let pad = 8 - self.bits.count;
            let mut bits = self.bits;
            let mut pos = 0;
            bits.put(self.window(), &mut pos, (1 << pad) - 1, pad);
            self.pos += pos;
        }
        stuff_bytes(&self.buf[..self.pos], out);
    }
}

/// Appends `scan` to `out` with a 0x00 after every 0xFF, so that no scan byte reads as a marker
/// (T.81 F.1.2.3).
fn stuff_bytes(scan: &[u8], out: &mut Vec<u8>) {
    out.reserve(scan.len() + scan.len() / 64);
    for piece in scan.split_inclusive(|&b| b == 0xFF) {
        out.extend_from_slice(piece);
        if piece.last() == Some(&0xFF) {
            out.push(0);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nonzero_mask_marks_every_pattern() {
        let mut rng = 0x9E37_79B9_7F4A_7C15u64;
        for _ in 0..2000 {
            rng ^= rng << 13;
            rng ^= rng >> 7;
            rng ^= rng << 17;
            let mut zz = [0i32; 64];
            for (k, z) in zz.iter_mut().enumerate() {
                if rng >> k & 1 == 1 {
                    *z = if k % 3 == 0 { -1 } else { 300 };
                }
            }
            assert_eq!(nonzero_mask(&zz), rng);
        }
    }
}
