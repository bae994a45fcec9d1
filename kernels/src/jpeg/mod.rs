//! Baseline JPEG (JFIF) encoding of 8-bit images, for logging input frames cheaply.
//!
//! Contract: grey images become one-channel JPEGs; RGB and BGR become YCbCr (JFIF / BT.601
//! full-range coefficients) with both chroma planes subsampled 2x2 (4:2:0, each chroma sample
//! the mean of its four pixels). Quantisation uses the ITU-T T.81 Annex K example tables scaled
//! by the IJG quality rule (`quality` 1..=100, 50 = the tables as printed); entropy coding uses
//! the Annex K Huffman tables; edges are padded by repeating the last column and row. The output
//! is one sequential baseline frame (no restart markers) that any baseline decoder reads.
//!
//! The forward DCT is the Arai-Agui-Nakajima factorisation in f32, with its output scale folded
//! into the quantiser; it matches the textbook DCT-II within rounding (`tests/jpeg.rs` compares it
//! with a naive transform written from the definition and checks that every tier writes the same
//! bytes). The per-row work (colour conversion, subsampling, DCT, quantisation, Huffman
//! coding) runs in the vector tier chosen at run time ([`Isa`]): plain fixed-width array loops
//! that each tier's compiler target vectorises, except the block transform, which the x86 tiers
//! write with AVX2 intrinsics (the `x86` child; eight rows of eight lanes and a register
//! transpose) in the same operations and order as the portable one. The Huffman coder stores
//! the pending bits after every code without branching on how full they are, into a scan
//! buffer without byte stuffing; the stuffed bytes are inserted when the scan is copied out.
//!
//! An encoder keeps its working rows between images of the same width, so encoding a stream
//! of equal-size frames allocates only the output.

mod entropy;
#[cfg(target_arch = "x86_64")]
mod x86;

use crate::simd::{Portable, dispatch};
use crate::{ImageRef, Isa, PixelFormat};
use entropy::BitWriter;

/// Why an image could not be encoded.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[non_exhaustive]
pub enum JpegError {
    /// Baseline JPEG stores width and height in 16 bits.
    #[error("a {width}x{height} image is too large for JPEG (at most 65535 pixels a side)")]
    TooLarge {
        /// Image width, pixels.
        width: usize,
        /// Image height, pixels.
        height: usize,
    },
    /// Quality outside 1..=100.
    #[error("JPEG quality {quality} is outside 1..=100")]
    Quality {
        /// The quality asked for.
        quality: u8,
    },
}

/// Zig-zag order: entry `k` is the natural (row-major) index of the k-th coefficient.
pub const ZIGZAG: [usize; 64] = zigzag();

/// Entry `k`: where the k-th zig-zag coefficient sits in the DCT's output, which holds natural
/// index `v·8 + u` at `u·8 + v`.
const ZIGZAG_FROM_DCT: [u8; 64] = {
    let mut t = [0u8; 64];
    let mut k = 0;
    while k < 64 {
        let n = ZIGZAG[k];
        #[expect(clippy::cast_possible_truncation, reason = "indices below 64")]
        {
            t[k] = ((n % 8) * 8 + n / 8) as u8;
        }
        k += 1;
    }
    t
};

const fn zigzag() -> [usize; 64] {
    let mut order = [0usize; 64];
    let mut k = 0;
    let mut s: usize = 0;
    while s < 15 {
        // Anti-diagonal s: rows max(0, s-7) ..= min(s, 7); even diagonals go up, odd ones down.
        let lo = s.saturating_sub(7);
        let hi = if s < 7 { s } else { 7 };
        let mut i = 0;
        while i <= hi - lo {
            let row = if s.is_multiple_of(2) { hi - i } else { lo + i };
            order[k] = row * 8 + (s - row);
            k += 1;
            i += 1;
        }
        s += 1;
    }
    order
}

/// T.81 Table K.1, luminance quantisation (natural order).
const LUMA_QUANT: [u16; 64] = [
    16, 11, 10, 16, 24, 40, 51, 61, 12, 12, 14, 19, 26, 58, 60, 55, 14, 13, 16, 24, 40, 57, 69, 56,
    14, 17, 22, 29, 51, 87, 80, 62, 18, 22, 37, 56, 68, 109, 103, 77, 24, 35, 55, 64, 81, 104, 113,
    92, 49, 64, 78, 87, 103, 121, 120, 101, 72, 92, 95, 98, 112, 100, 103, 99,
];

/// T.81 Table K.2, chrominance quantisation (natural order).
const CHROMA_QUANT: [u16; 64] = [
    17, 18, 24, 47, 99, 99, 99, 99, 18, 21, 26, 66, 99, 99, 99, 99, 24, 26, 56, 99, 99, 99, 99, 99,
    47, 66, 99, 99, 99, 99, 99, 99, 99, 99, 99, 99, 99, 99, 99, 99, 99, 99, 99, 99, 99, 99, 99, 99,
    99, 99, 99, 99, 99, 99, 99, 99, 99, 99, 99, 99, 99, 99, 99, 99,
];

/// A Huffman table as JPEG stores it: code counts per length 1..=16, then the symbols.
struct HuffmanSpec {
    counts: [u8; 16],
    symbols: &'static [u8],
}

/// T.81 Table K.3.
const DC_LUMA: HuffmanSpec = HuffmanSpec {
    counts: [0, 1, 5, 1, 1, 1, 1, 1, 1, 0, 0, 0, 0, 0, 0, 0],
    symbols: &[0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11],
};

/// T.81 Table K.4.
const DC_CHROMA: HuffmanSpec = HuffmanSpec {
    counts: [0, 3, 1, 1, 1, 1, 1, 1, 1, 1, 1, 0, 0, 0, 0, 0],
    symbols: &[0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11],
};

/// T.81 Table K.5.
const AC_LUMA: HuffmanSpec = HuffmanSpec {
    counts: [0, 2, 1, 3, 3, 2, 4, 3, 5, 5, 4, 4, 0, 0, 1, 0x7d],
    symbols: &[
        0x01, 0x02, 0x03, 0x00, 0x04, 0x11, 0x05, 0x12, 0x21, 0x31, 0x41, 0x06, 0x13, 0x51, 0x61,
        0x07, 0x22, 0x71, 0x14, 0x32, 0x81, 0x91, 0xa1, 0x08, 0x23, 0x42, 0xb1, 0xc1, 0x15, 0x52,
        0xd1, 0xf0, 0x24, 0x33, 0x62, 0x72, 0x82, 0x09, 0x0a, 0x16, 0x17, 0x18, 0x19, 0x1a, 0x25,
        0x26, 0x27, 0x28, 0x29, 0x2a, 0x34, 0x35, 0x36, 0x37, 0x38, 0x39, 0x3a, 0x43, 0x44, 0x45,
        0x46, 0x47, 0x48, 0x49, 0x4a, 0x53, 0x54, 0x55, 0x56, 0x57, 0x58, 0x59, 0x5a, 0x63, 0x64,
        0x65, 0x66, 0x67, 0x68, 0x69, 0x6a, 0x73, 0x74, 0x75, 0x76, 0x77, 0x78, 0x79, 0x7a, 0x83,
        0x84, 0x85, 0x86, 0x87, 0x88, 0x89, 0x8a, 0x92, 0x93, 0x94, 0x95, 0x96, 0x97, 0x98, 0x99,
        0x9a, 0xa2, 0xa3, 0xa4, 0xa5, 0xa6, 0xa7, 0xa8, 0xa9, 0xaa, 0xb2, 0xb3, 0xb4, 0xb5, 0xb6,
        0xb7, 0xb8, 0xb9, 0xba, 0xc2, 0xc3, 0xc4, 0xc5, 0xc6, 0xc7, 0xc8, 0xc9, 0xca, 0xd2, 0xd3,
        0xd4, 0xd5, 0xd6, 0xd7, 0xd8, 0xd9, 0xda, 0xe1, 0xe2, 0xe3, 0xe4, 0xe5, 0xe6, 0xe7, 0xe8,
        0xe9, 0xea, 0xf1, 0xf2, 0xf3, 0xf4, 0xf5, 0xf6, 0xf7, 0xf8, 0xf9, 0xfa,
    ],
};

/// T.81 Table K.6.
const AC_CHROMA: HuffmanSpec = HuffmanSpec {
    counts: [0, 2, 1, 2, 4, 4, 3, 4, 7, 5, 4, 4, 0, 1, 2, 0x77],
    symbols: &[
        0x00, 0x01, 0x02, 0x03, 0x11, 0x04, 0x05, 0x21, 0x31, 0x06, 0x12, 0x41, 0x51, 0x07, 0x61,
        0x71, 0x13, 0x22, 0x32, 0x81, 0x08, 0x14, 0x42, 0x91, 0xa1, 0xb1, 0xc1, 0x09, 0x23, 0x33,
        0x52, 0xf0, 0x15, 0x62, 0x72, 0xd1, 0x0a, 0x16, 0x24, 0x34, 0xe1, 0x25, 0xf1, 0x17, 0x18,
        0x19, 0x1a, 0x26, 0x27, 0x28, 0x29, 0x2a, 0x35, 0x36, 0x37, 0x38, 0x39, 0x3a, 0x43, 0x44,
        0x45, 0x46, 0x47, 0x48, 0x49, 0x4a, 0x53, 0x54, 0x55, 0x56, 0x57, 0x58, 0x59, 0x5a, 0x63,
        0x64, 0x65, 0x66, 0x67, 0x68, 0x69, 0x6a, 0x73, 0x74, 0x75, 0x76, 0x77, 0x78, 0x79, 0x7a,
        0x82, 0x83, 0x84, 0x85, 0x86, 0x87, 0x88, 0x89, 0x8a, 0x92, 0x93, 0x94, 0x95, 0x96, 0x97,
        0x98, 0x99, 0x9a, 0xa2, 0xa3, 0xa4, 0xa5, 0xa6, 0xa7, 0xa8, 0xa9, 0xaa, 0xb2, 0xb3, 0xb4,
        0xb5, 0xb6, 0xb7, 0xb8, 0xb9, 0xba, 0xc2, 0xc3, 0xc4, 0xc5, 0xc6, 0xc7, 0xc8, 0xc9, 0xca,
        0xd2, 0xd3, 0xd4, 0xd5, 0xd6, 0xd7, 0xd8, 0xd9, 0xda, 0xe2, 0xe3, 0xe4, 0xe5, 0xe6, 0xe7,
        0xe8, 0xe9, 0xea, 0xf2, 0xf3, 0xf4, 0xf5, 0xf6, 0xf7, 0xf8, 0xf9, 0xfa,
    ],
};

/// Codes and lengths by symbol (T.81 Annex C), for encoding.
#[derive(Clone)]
struct HuffmanCodes {
    code: [u16; 256],
    len: [u8; 256],
}

impl HuffmanCodes {
    fn new(spec: &HuffmanSpec) -> Self {
        let mut codes = Self {
            code: [0; 256],
            len: [0; 256],
        };
        let mut next = 0u16;
        let mut symbols = spec.symbols.iter();
        for (length, &count) in (1u8..=16).zip(&spec.counts) {
            for symbol in symbols.by_ref().take(usize::from(count)) {
                codes.code[usize::from(*symbol)] = next;
                codes.len[usize::from(*symbol)] = length;
                next += 1;
            }
            next <<= 1;
        }
        codes
    }
}

/// One component's quantiser and Huffman tables.
#[derive(Clone)]
struct ComponentTables {
    /// The quantiser steps in natural order, as written to the file.
    steps: [u8; 64],
    /// `1 / (8 · aᵤ · aᵥ · step)` in the DCT's output order (transposed natural order).
    scale: [f32; 64],
    dc: HuffmanCodes,
    ac: HuffmanCodes,
}

impl ComponentTables {
    fn new(base: &[u16; 64], quality: u8, dc: &HuffmanSpec, ac: &HuffmanSpec) -> Self {
        // IJG quality scaling: below 50 the tables grow as 50/q, above they shrink linearly.
        let q = u32::from(quality.clamp(1, 100));
        let percent = if q < 50 { 5000 / q } else { 200 - 2 * q };
        let mut steps = [0u8; 64];
        for (step, &b) in steps.iter_mut().zip(base) {
            let scaled = ((u32::from(b) * percent + 50) / 100).clamp(1, 255);
            *step = u8::try_from(scaled).unwrap_or(u8::MAX);
        }
        let aan = aan_scale();
        let mut scale = [0f32; 64];
        for v in 0..8 {
            for u in 0..8 {
                // Natural index v·8 + u (v: vertical frequency); the DCT leaves it at u·8 + v.
                let step = f32::from(steps[v * 8 + u]);
                scale[u * 8 + v] = 1.0 / (8.0 * aan[u] * aan[v] * step);
            }
        }
        Self {
            steps,
            scale,
            dc: HuffmanCodes::new(dc),
            ac: HuffmanCodes::new(ac),
        }
    }
}

/// The AAN output scale of frequency k: 1, then `√2 · cos(kπ/16)`.
fn aan_scale() -> [f32; 8] {
    let mut a = [1f32; 8];
    for (k, a) in a.iter_mut().enumerate().skip(1) {
        #[expect(clippy::cast_precision_loss, reason = "k < 8")]
        let angle = k as f64 * std::f64::consts::PI / 16.0;
        #[expect(clippy::cast_possible_truncation, reason = "a scale factor near 1")]
        {
            *a = (std::f64::consts::SQRT_2 * angle.cos()) as f32;
        }
    }
    a
}

/// The tier [`JpegEncoder::new`] asks for (see there why not AVX-512).
const DEFAULT_ISA: Isa = Isa::Avx2Fma;

/// A baseline JPEG encoder with fixed quality; reuse it for a stream of frames.
pub struct JpegEncoder {
    quality: u8,
    isa: Isa,
    luma: ComponentTables,
    chroma: ComponentTables,
    rows: StripRows,
    /// The entropy-coded scan of the image being encoded, before byte stuffing.
    scan: Vec<u8>,
}

/// Working rows for one strip (16 image rows for colour, 8 for grey), level-shifted f32.
#[derive(Default)]
struct StripRows {
    /// Padded width (a multiple of 16) the rows were sized for.
    padded_width: usize,
    /// Luma, 16 rows x padded width.
    y: Vec<f32>,
    /// Full-resolution chroma before subsampling, 16 rows x padded width each.
    cb_full: Vec<f32>,
    cr_full: Vec<f32>,
    /// Subsampled chroma, 8 rows x padded width / 2 each.
    cb: Vec<f32>,
    cr: Vec<f32>,
}

impl StripRows {
    fn fit(&mut self, padded_width: usize, colour: bool) {
        if self.padded_width == padded_width && (!colour || !self.cb.is_empty()) {
            return;
        }
        self.padded_width = padded_width;
        self.y = vec![0.0; 16 * padded_width];
        if colour {
            self.cb_full = vec![0.0; 16 * padded_width];
            self.cr_full = vec![0.0; 16 * padded_width];
            self.cb = vec![0.0; 8 * padded_width / 2];
            self.cr = vec![0.0; 8 * padded_width / 2];
        } else {
            for v in [
                &mut self.cb_full,
                &mut self.cr_full,
                &mut self.cb,
                &mut self.cr,
            ] {
                v.clear();
            }
        }
    }
}

impl JpegEncoder {
    /// An encoder at `quality` (1..=100) with AVX2 where the CPU has it, else portable code.
    ///
    /// The encoder's loops are eight lanes wide, which AVX2 registers hold exactly; the AVX-512
    /// build measured slower (`benches/src/bin/jpeg.rs`), so it is only used when asked for.
    pub fn new(quality: u8) -> Result<Self, JpegError> {
        Self::with_isa(quality, DEFAULT_ISA)
    }

    /// An encoder at `quality` with the vector tier `isa`; a tier this CPU lacks falls back to
    /// [`Isa::Scalar`] (see [`JpegEncoder::isa`]).
    pub fn with_isa(quality: u8, isa: Isa) -> Result<Self, JpegError> {
        if !(1..=100).contains(&quality) {
            return Err(JpegError::Quality { quality });
        }
        let mut encoder = Self::with_clamped_quality(quality);
        encoder.isa = if isa.is_available() { isa } else { Isa::Scalar };
        Ok(encoder)
    }

    /// An encoder at `quality` clamped to 1..=100, AVX2 where the CPU has it (as
    /// [`JpegEncoder::new`]).
    pub fn with_clamped_quality(quality: u8) -> Self {
        let quality = quality.clamp(1, 100);
        Self {
            quality,
            isa: if DEFAULT_ISA.is_available() {
                DEFAULT_ISA
            } else {
                Isa::Scalar
            },
            luma: ComponentTables::new(&LUMA_QUANT, quality, &DC_LUMA, &AC_LUMA),
            chroma: ComponentTables::new(&CHROMA_QUANT, quality, &DC_CHROMA, &AC_CHROMA),
            rows: StripRows::default(),
            scan: Vec::new(),
        }
    }

    /// The quality the encoder was made with.
    pub fn quality(&self) -> u8 {
        self.quality
    }

    /// The vector tier in use.
    pub fn isa(&self) -> Isa {
        self.isa
    }

    /// Encodes `image` as a complete JFIF file appended to `out`.
    pub fn encode(&mut self, image: ImageRef<'_>, out: &mut Vec<u8>) -> Result<(), JpegError> {
        self.encode_pausing(image, out, || {})
    }

    /// As [`JpegEncoder::encode`], calling `pause` after each strip of 16 rows (8 for grey):
    /// a low-priority caller can hand the CPU back there (`std::thread::yield_now`), so that
    /// one encoding never holds a core for long.
    pub fn encode_pausing(
        &mut self,
        image: ImageRef<'_>,
        out: &mut Vec<u8>,
        mut pause: impl FnMut(),
    ) -> Result<(), JpegError> {
        let (width, height) = (image.width(), image.height());
        let too_large = JpegError::TooLarge { width, height };
        let w16 = u16::try_from(width).map_err(|_| too_large.clone())?;
        let h16 = u16::try_from(height).map_err(|_| too_large)?;
        let colour = image.format() != PixelFormat::Gray8;
        out.reserve(width * height / 8 + 1024);
        self.write_headers(out, w16, h16, colour);
        let mcu = if colour { 16 } else { 8 };
        self.rows.fit(width.next_multiple_of(16), colour);
        let mut job = StripJob {
            image,
            luma: &self.luma,
            chroma: &self.chroma,
            rows: &mut self.rows,
            bits: BitWriter::new(&mut self.scan),
            dc_pred: [0; 3],
            y0: 0,
        };
        for y0 in (0..height).step_by(mcu) {
            job.y0 = y0;
            encode_strip_entry(self.isa)(&mut job);
            pause();
        }
        job.bits.finish(out);
        out.extend_from_slice(&[0xFF, 0xD9]);
        Ok(())
    }

    fn write_headers(&self, out: &mut Vec<u8>, width: u16, height: u16, colour: bool) {
        // SOI, then APP0 "JFIF" 1.01, no density units, 1:1 aspect, no thumbnail.
        out.extend_from_slice(&[0xFF, 0xD8, 0xFF, 0xE0, 0, 16]);
        out.extend_from_slice(b"JFIF\0");
        out.extend_from_slice(&[1, 1, 0, 0, 1, 0, 1, 0, 0]);
        let tables: &[&ComponentTables] = if colour {
            &[&self.luma, &self.chroma]
        } else {
            &[&self.luma]
        };
        // DQT: 8-bit steps in zig-zag order.
        for (id, t) in (0u8..).zip(tables) {
            out.extend_from_slice(&[0xFF, 0xDB, 0, 67, id]);
            out.extend(ZIGZAG.iter().map(|&n| t.steps[n]));
        }
        // SOF0: 8-bit precision; colour is Y 2x2 + Cb, Cr 1x1.
        let components: u8 = if colour { 3 } else { 1 };
        out.extend_from_slice(&[0xFF, 0xC0, 0, 8 + 3 * components, 8]);
        out.extend_from_slice(&height.to_be_bytes());
        out.extend_from_slice(&width.to_be_bytes());
        out.push(components);
        if colour {
            out.extend_from_slice(&[1, 0x22, 0, 2, 0x11, 1, 3, 0x11, 1]);
        } else {
            out.extend_from_slice(&[1, 0x11, 0]);
        }
        // DHT: DC then AC per table id.
        let specs: &[(u8, &HuffmanSpec)] = if colour {
            &[
                (0x00, &DC_LUMA),
                (0x10, &AC_LUMA),
                (0x01, &DC_CHROMA),
                (0x11, &AC_CHROMA),
            ]
        } else {
            &[(0x00, &DC_LUMA), (0x10, &AC_LUMA)]
        };
        for &(class_id, spec) in specs {
            let len = u16::try_from(2 + 1 + 16 + spec.symbols.len()).unwrap_or(u16::MAX);
            out.extend_from_slice(&[0xFF, 0xC4]);
            out.extend_from_slice(&len.to_be_bytes());
            out.push(class_id);
            out.extend_from_slice(&spec.counts);
            out.extend_from_slice(spec.symbols);
        }
        // SOS: all components in one scan, spectral 0..63, no approximation.
        out.extend_from_slice(&[0xFF, 0xDA, 0, 6 + 2 * components, components]);
        if colour {
            out.extend_from_slice(&[1, 0x00, 2, 0x11, 3, 0x11]);
        } else {
            out.extend_from_slice(&[1, 0x00]);
        }
        out.extend_from_slice(&[0, 63, 0]);
    }
}

/// The state of one image's encoding, advanced one strip at a time by [`encode_strip`].
struct StripJob<'a> {
    image: ImageRef<'a>,
    luma: &'a ComponentTables,
    chroma: &'a ComponentTables,
    rows: &'a mut StripRows,
    bits: BitWriter<'a>,
    dc_pred: [i32; 3],
    /// First image row of the strip.
    y0: usize,
}

/// The forward DCT, quantisation and zig-zag of one block, as a vector tier implements it.
trait BlockTransform: Copy {
    /// Transforms the 8x8 block of level-shifted samples whose top-left sample is
    /// `rows[row0 * row_len + col0]` (rows `row_len` long) with the quantiser of `tables`,
    /// writing the coefficients in zig-zag order. Panics if the block is not inside `rows`.
    fn transform(
        self,
        rows: &[f32],
        row_len: usize,
        row0: usize,
        col0: usize,
        tables: &ComponentTables,
        zz: &mut [i32; 64],
    );
}

/// The portable tier's transform: plain array loops ([`transform`]) that the compiler target
/// vectorises what it can of.
impl BlockTransform for Portable {
    #[inline(always)]
    fn transform(
        self,
        rows: &[f32],
        row_len: usize,
        row0: usize,
        col0: usize,
        tables: &ComponentTables,
        zz: &mut [i32; 64],
    ) {
        let mut block = [0f32; 64];
        gather(rows, row_len, row0, col0, &mut block);
        transform(&block, tables, zz);
    }
}

/// Converts, transforms and codes one strip (16 rows for colour, 8 for grey) with the block
/// transform `dct`. Inlined into each vector tier's entry point so that the array loops compile
/// for that tier.
#[inline(always)]
fn encode_strip(dct: impl BlockTransform, job: &mut StripJob<'_>) {
    let image = job.image;
    let colour = image.format() != PixelFormat::Gray8;
    let rows_per_strip = if colour { 16 } else { 8 };
    let padded = job.rows.padded_width;
    let (width, height) = (image.width(), image.height());
    let stride = image.row_stride_bytes();
    let bytes = image.bytes();
    for r in 0..rows_per_strip {
        let y = (job.y0 + r).min(height - 1);
        let row = &bytes[y * stride..];
        let y_row = &mut job.rows.y[r * padded..(r + 1) * padded];
        match image.format() {
            PixelFormat::Gray8 => luma_from_gray(&row[..width], &mut y_row[..width]),
            format => {
                let swap = format == PixelFormat::Bgr8;
                let cb_row = &mut job.rows.cb_full[r * padded..(r + 1) * padded];
                let cr_row = &mut job.rows.cr_full[r * padded..(r + 1) * padded];
                ycbcr_from_rgb(
                    &row[..3 * width],
                    swap,
                    &mut y_row[..width],
                    &mut cb_row[..width],
                    &mut cr_row[..width],
                );
                pad_row(cb_row, width);
                pad_row(cr_row, width);
            }
        }
        pad_row(y_row, width);
    }
    let mut coefficients = [0i32; 64];
    if colour {
        let half = padded / 2;
        subsample(&job.rows.cb_full, padded, &mut job.rows.cb);
        subsample(&job.rows.cr_full, padded, &mut job.rows.cr);
        for mx in 0..padded / 16 {
            for (by, bx) in [(0, 0), (0, 1), (1, 0), (1, 1)] {
                let col0 = mx * 16 + bx * 8;
                dct.transform(
                    &job.rows.y,
                    padded,
                    by * 8,
                    col0,
                    job.luma,
                    &mut coefficients,
                );
                job.bits.block(&coefficients, &mut job.dc_pred[0], job.luma);
            }
            dct.transform(&job.rows.cb, half, 0, mx * 8, job.chroma, &mut coefficients);
            job.bits
                .block(&coefficients, &mut job.dc_pred[1], job.chroma);
            dct.transform(&job.rows.cr, half, 0, mx * 8, job.chroma, &mut coefficients);
            job.bits
                .block(&coefficients, &mut job.dc_pred[2], job.chroma);
        }
    } else {
        for bx in 0..width.div_ceil(8) {
            dct.transform(&job.rows.y, padded, 0, bx * 8, job.luma, &mut coefficients);
            job.bits.block(&coefficients, &mut job.dc_pred[0], job.luma);
        }
    }
}

dispatch!(
    /// The strip encoder of `isa`. On the x86 tiers it is also compiled with BMI1, BMI2 and
    /// LZCNT, taken where the CPU has them (every AVX2 CPU in practice; a virtual machine may
    /// hide them): the bit packer's variable shifts become `shlx`/`shrx` and the magnitude
    /// categories `lzcnt`.
    fn encode_strip_entry(job: &mut StripJob<'_>) = encode_strip, also ["bmi1", "bmi2", "lzcnt"]
);

#[inline(always)]
fn luma_from_gray(row: &[u8], y: &mut [f32]) {
    for (y, &g) in y.iter_mut().zip(row) {
        *y = f32::from(g) - 128.0;
    }
}

/// JFIF colour conversion, level-shifted by −128 (chroma centred on 0).
#[inline(always)]
fn ycbcr_from_rgb(row: &[u8], swap: bool, y: &mut [f32], cb: &mut [f32], cr: &mut [f32]) {
    let (ri, bi) = if swap { (2, 0) } else { (0, 2) };
    for (((px, y), cb), cr) in row
        .chunks_exact(3)
        .zip(y.iter_mut())
        .zip(cb.iter_mut())
        .zip(cr.iter_mut())
    {
        let (r, g, b) = (f32::from(px[ri]), f32::from(px[1]), f32::from(px[bi]));
        *y = 0.299 * r + 0.587 * g + 0.114 * b - 128.0;
        *cb = -0.168_736 * r - 0.331_264 * g + 0.5 * b;
        *cr = 0.5 * r - 0.418_688 * g - 0.081_312 * b;
    }
}

/// Repeats the last real sample of a row into its padding.
#[inline(always)]
fn pad_row(row: &mut [f32], width: usize) {
    let last = row[width - 1];
    row[width..].fill(last);
}

/// 2x2 means of 16 full rows into 8 half-width rows.
#[inline(always)]
fn subsample(full: &[f32], padded: usize, half: &mut [f32]) {
    let half_width = padded / 2;
    for (r, out) in half.chunks_exact_mut(half_width).enumerate() {
        let top = &full[2 * r * padded..(2 * r + 1) * padded];
        let bottom = &full[(2 * r + 1) * padded..(2 * r + 2) * padded];
        for ((o, t), b) in out
            .iter_mut()
            .zip(top.chunks_exact(2))
            .zip(bottom.chunks_exact(2))
        {
            *o = 0.25 * ((t[0] + t[1]) + (b[0] + b[1]));
        }
    }
}

/// The 8x8 block at (`row0`, `col0`) of rows `row_len` wide.
#[inline(always)]
fn gather(rows: &[f32], row_len: usize, row0: usize, col0: usize, block: &mut [f32; 64]) {
    for (r, dst) in block.chunks_exact_mut(8).enumerate() {
        let start = (row0 + r) * row_len + col0;
        dst.copy_from_slice(&rows[start..start + 8]);
    }
}

/// One AAN pass down the columns: `rows[k][x]` for all eight x at once.
#[inline(always)]
fn aan_columns(rows: &mut [[f32; 8]; 8]) {
    const C4: f32 = std::f32::consts::FRAC_1_SQRT_2;
    const C6: f32 = 0.382_683_43; // cos(6π/16)
    const C2_MINUS_C6: f32 = 0.541_196_1; // cos(2π/16) − cos(6π/16)
    const C2_PLUS_C6: f32 = 1.306_562_9; // cos(2π/16) + cos(6π/16)
    let [d0, d1, d2, d3, d4, d5, d6, d7] = *rows;
    let mut out = [[0f32; 8]; 8];
    for x in 0..8 {
        let s07 = d0[x] + d7[x];
        let t07 = d0[x] - d7[x];
        let s16 = d1[x] + d6[x];
        let t16 = d1[x] - d6[x];
        let s25 = d2[x] + d5[x];
        let t25 = d2[x] - d5[x];
        let s34 = d3[x] + d4[x];
        let t34 = d3[x] - d4[x];
        // Even half.
        let e0 = s07 + s34;
        let e3 = s07 - s34;
        let e1 = s16 + s25;
        let e2 = s16 - s25;
        out[0][x] = e0 + e1;
        out[4][x] = e0 - e1;
        let z1 = (e2 + e3) * C4;
        out[2][x] = e3 + z1;
        out[6][x] = e3 - z1;
        // Odd half.
        let o0 = t34 + t25;
        let o1 = t25 + t16;
        let o2 = t16 + t07;
        let z5 = (o0 - o2) * C6;
        let z2 = C2_MINUS_C6 * o0 + z5;
        let z4 = C2_PLUS_C6 * o2 + z5;
        let z3 = o1 * C4;
        let z11 = t07 + z3;
        let z13 = t07 - z3;
        out[5][x] = z13 + z2;
        out[3][x] = z13 - z2;
        out[1][x] = z11 + z4;
        out[7][x] = z11 - z4;
    }
    *rows = out;
}

/// Forward DCT, quantisation and zig-zag of one level-shifted block.
#[inline(always)]
fn transform(block: &[f32; 64], tables: &ComponentTables, zz: &mut [i32; 64]) {
    let mut rows = [[0f32; 8]; 8];
    for (dst, src) in rows.iter_mut().zip(block.chunks_exact(8)) {
        dst.copy_from_slice(src);
    }
    aan_columns(&mut rows);
    let mut t = [[0f32; 8]; 8];
    for (y, row) in rows.iter().enumerate() {
        for (x, &v) in row.iter().enumerate() {
            t[x][y] = v;
        }
    }
    aan_columns(&mut t);
    // t[u][v] now holds horizontal frequency u, vertical v: natural index v·8 + u.
    let mut q = [0i32; 64];
    for ((q, &c), &s) in q.iter_mut().zip(t.as_flattened()).zip(tables.scale.iter()) {
        *q = round_to_i32(c * s);
    }
    zigzag_from_dct(&q, zz);
}

/// Reorders quantised coefficients from the DCT's output order into zig-zag order.
#[inline(always)]
fn zigzag_from_dct(q: &[i32; 64], zz: &mut [i32; 64]) {
    for (z, &i) in zz.iter_mut().zip(&ZIGZAG_FROM_DCT) {
        *z = q[usize::from(i)];
    }
}

/// `v` rounded to the nearest integer (ties to even) for `|v| < 2²²`, without a float-to-int
/// conversion: adding 1.5·2²³ leaves the integer in the low mantissa bits. Plain float and
/// integer lane operations, so the quantisation loop vectorises on every tier.
#[inline(always)]
fn round_to_i32(v: f32) -> i32 {
    const MAGIC: f32 = 12_582_912.0; // 1.5 · 2^23
    #[expect(
        clippy::cast_possible_wrap,
        reason = "the biased value's bits are below 2^31"
    )]
    let biased = (v + MAGIC).to_bits() as i32;
    biased - 0x4B40_0000
}

/// A naive reference: the DCT-II of one level-shifted 8x8 block from its definition, quantised
/// with the encoder's steps at `quality` (luma tables if `luma`), in zig-zag order.
#[cfg(any(test, feature = "reference"))]
pub fn reference_block(block: &[f32; 64], quality: u8, luma: bool) -> [i32; 64] {
    let base = if luma { &LUMA_QUANT } else { &CHROMA_QUANT };
    let tables = ComponentTables::new(base, quality, &DC_LUMA, &AC_LUMA);
    let mut natural = [0i32; 64];
    for v in 0..8 {
        for u in 0..8 {
            let cu = if u == 0 {
                std::f64::consts::FRAC_1_SQRT_2
            } else {
                1.0
            };
            let cv = if v == 0 {
                std::f64::consts::FRAC_1_SQRT_2
            } else {
                1.0
            };
            let mut sum = 0f64;
            for y in 0..8 {
                for x in 0..8 {
                    #[expect(clippy::cast_precision_loss, reason = "indices below 16")]
                    let (fx, fy, fu, fv) = (x as f64, y as f64, u as f64, v as f64);
                    sum += f64::from(block[y * 8 + x])
                        * ((2.0 * fx + 1.0) * fu * std::f64::consts::PI / 16.0).cos()
                        * ((2.0 * fy + 1.0) * fv * std::f64::consts::PI / 16.0).cos();
                }
            }
            let f = 0.25 * cu * cv * sum;
            #[expect(
                clippy::cast_possible_truncation,
                reason = "quantised coefficients are small"
            )]
            {
                natural[v * 8 + u] = (f / f64::from(tables.steps[v * 8 + u])).round() as i32;
            }
        }
    }
    let mut zz = [0i32; 64];
    for (z, &n) in zz.iter_mut().zip(&ZIGZAG) {
        *z = natural[n];
    }
    zz
}

/// The encoder's own transform of one block, as it runs on `isa` (the portable one where this
/// CPU lacks `isa`), for comparison with [`reference_block`].
#[cfg(any(test, feature = "reference"))]
pub fn transform_block_with(isa: Isa, block: &[f32; 64], quality: u8, luma: bool) -> [i32; 64] {
    let base = if luma { &LUMA_QUANT } else { &CHROMA_QUANT };
    let tables = ComponentTables::new(base, quality, &DC_LUMA, &AC_LUMA);
    let mut zz = [0i32; 64];
    transform_block_entry(isa)(block, &tables, &mut zz);
    zz
}

/// One whole block through the block transform of a tier's strips.
#[cfg(any(test, feature = "reference"))]
#[inline(always)]
fn transform_one(
    dct: impl BlockTransform,
    block: &[f32; 64],
    tables: &ComponentTables,
    zz: &mut [i32; 64],
) {
    dct.transform(block, 8, 0, 0, tables, zz);
}

dispatch!(
    /// The block transform of `isa`'s strips.
    #[cfg(any(test, feature = "reference"))]
    fn transform_block_entry(
        block: &[f32; 64],
        tables: &ComponentTables,
        zz: &mut [i32; 64],
    ) = transform_one
);

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn zigzag_is_the_standard_order() {
        assert_eq!(&ZIGZAG[..10], &[0, 1, 8, 16, 9, 2, 3, 10, 17, 24]);
        assert_eq!(&ZIGZAG[54..], &[39, 46, 53, 60, 61, 54, 47, 55, 62, 63]);
        let mut seen = [false; 64];
        for &n in &ZIGZAG {
            seen[n] = true;
        }
        assert!(seen.iter().all(|&s| s));
    }

    #[test]
    fn huffman_specs_are_complete_prefix_codes() {
        for spec in [&DC_LUMA, &DC_CHROMA, &AC_LUMA, &AC_CHROMA] {
            let total: usize = spec.counts.iter().map(|&c| usize::from(c)).sum();
            assert_eq!(total, spec.symbols.len());
            // Kraft sum below 1 (JPEG keeps the all-ones code free).
            let kraft: f64 = (1..=16)
                .zip(&spec.counts)
                .map(|(l, &c)| f64::from(c) / f64::from(1u32 << l))
                .sum();
            assert!(kraft < 1.0);
        }
        assert_eq!(AC_LUMA.symbols.len(), 162);
    }

    #[test]
    fn rounding_is_to_nearest() {
        for (v, r) in [
            (0.4, 0),
            (0.6, 1),
            (-0.6, -1),
            (-2.4, -2),
            (2047.7, 2048),
            (-3000.2, -3000),
        ] {
            assert_eq!(round_to_i32(v), r, "{v}");
        }
    }

    #[test]
    fn quality_scaling_follows_the_ijg_rule() {
        let t50 = ComponentTables::new(&LUMA_QUANT, 50, &DC_LUMA, &AC_LUMA);
        assert_eq!(t50.steps[0], 16);
        let t100 = ComponentTables::new(&LUMA_QUANT, 100, &DC_LUMA, &AC_LUMA);
        assert!(t100.steps.iter().all(|&s| s == 1));
        let t10 = ComponentTables::new(&LUMA_QUANT, 10, &DC_LUMA, &AC_LUMA);
        assert_eq!(t10.steps[0], 80);
        assert_eq!(t10.steps[63], 255); // 99·5 clamps to 255
    }
}
