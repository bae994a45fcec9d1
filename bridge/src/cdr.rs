//! OMG CDR (XCDR1, plain little-endian), the encoding ROS 2 puts on the wire: a 4-byte
//! encapsulation header (`00 01 00 00`), then every primitive aligned to its own size counted
//! from the end of that header, strings as a `u32` length including the NUL, sequences as a
//! `u32` element count followed by the elements.

use thiserror::Error;

/// The encapsulation header of plain CDR, little-endian (`CDR_LE`).
pub const ENCAPSULATION_CDR_LE: [u8; 4] = [0x00, 0x01, 0x00, 0x00];

/// Writes one CDR message into a buffer it reuses (cleared by [`CdrWriter::begin`]).
#[derive(Debug, Default)]
pub struct CdrWriter {
    buf: Vec<u8>,
}

impl CdrWriter {
    /// A writer around `buf` (its capacity is kept; its contents are replaced).
    pub fn with_buffer(buf: Vec<u8>) -> Self {
        Self { buf }
    }

    /// Starts a message: clears the buffer and writes the encapsulation header.
    pub fn begin(&mut self) {
        self.buf.clear();
        self.buf.extend_from_slice(&ENCAPSULATION_CDR_LE);
    }

    fn align(&mut self, to: usize) {
        // Alignment counts from the end of the encapsulation header.
        let offset = self.buf.len() - ENCAPSULATION_CDR_LE.len();
        let pad = (to - offset % to) % to;
        self.buf.resize(self.buf.len() + pad, 0);
    }

    /// `bool` (one byte, 0 or 1).
    pub fn bool(&mut self, v: bool) {
        self.buf.push(u8::from(v));
    }

    /// `uint8`.
    pub fn u8(&mut self, v: u8) {
        self.buf.push(v);
    }

    /// A primitive of `N` bytes, aligned to its size (CDR's rule), little-endian.
    fn primitive<const N: usize>(&mut self, le_bytes: [u8; N]) {
        self.align(N);
        self.buf.extend_from_slice(&le_bytes);
    }

    /// `int32`.
    pub fn i32(&mut self, v: i32) {
        self.primitive(v.to_le_bytes());
    }

    /// `uint32`.
    pub fn u32(&mut self, v: u32) {
        self.primitive(v.to_le_bytes());
    }

    /// `float32`.
    pub fn f32(&mut self, v: f32) {
        self.primitive(v.to_le_bytes());
    }

    /// `float64`.
    pub fn f64(&mut self, v: f64) {
        self.primitive(v.to_le_bytes());
    }

    /// `string`: length with the NUL, the UTF-8 bytes, the NUL.
    pub fn string(&mut self, s: &str) {
        self.u32(s.len() as u32 + 1);
        self.buf.extend_from_slice(s.as_bytes());
        self.buf.push(0);
    }

    /// `float64[N]` (fixed array: no count).
    pub fn f64_array(&mut self, values: &[f64]) {
        for &v in values {
            self.f64(v);
        }
    }

    /// `float64[]`.
    pub fn f64_sequence(&mut self, values: &[f64]) {
        self.u32(values.len() as u32);
        self.f64_array(values);
    }

    /// The count of a sequence whose elements the caller writes next.
    pub fn sequence_len(&mut self, len: usize) {
        self.u32(len as u32);
    }

    /// `uint8[]` given as the bytes themselves.
    pub fn u8_sequence(&mut self, bytes: &[u8]) {
        self.u32(bytes.len() as u32);
        self.buf.extend_from_slice(bytes);
    }

    /// `uint8[]` of `f32` values, little-endian, as ROS images and point clouds carry them.
    pub fn f32_bytes_sequence(&mut self, values: &[f32]) {
        self.u32((values.len() * 4) as u32);
        extend_f32_le(&mut self.buf, values);
    }

    /// The message written so far.
    pub fn bytes(&self) -> &[u8] {
        &self.buf
    }

    /// Gives the buffer away (the next message then starts from an empty one).
    pub fn take(&mut self) -> Vec<u8> {
        std::mem::take(&mut self.buf)
    }

    /// Hands a buffer back to be reused.
    pub fn give(&mut self, buf: Vec<u8>) {
        if buf.capacity() > self.buf.capacity() {
            self.buf = buf;
        }
    }
}

/// Appends `values` little-endian (sized once, then filled in place: the compiler turns this
/// into a plain copy on little-endian hosts).
pub fn extend_f32_le(buf: &mut Vec<u8>, values: &[f32]) {
    let start = buf.len();
    buf.resize(start + values.len() * 4, 0);
    for (dst, v) in buf[start..].chunks_exact_mut(4).zip(values) {
        dst.copy_from_slice(&v.to_le_bytes());
    }
}

/// What was wrong with a CDR message that could not be read.
#[derive(Debug, Error, PartialEq, Eq)]
pub enum CdrError {
    /// The message ended inside a field.
    #[error(
        "the CDR message ends at byte {len} inside field {field:?} (it needs {needed} more bytes)"
    )]
    Truncated {
        /// The field being read.
        field: &'static str,
        /// The message's length in bytes.
        len: usize,
        /// Bytes missing.
        needed: usize,
    },
    /// The encapsulation header is not plain little-endian CDR.
    #[error("the CDR encapsulation header is {0:02x?}, not plain little-endian CDR (00 01 00 00)")]
    Encapsulation([u8; 4]),
    /// A string without its NUL or not UTF-8.
    #[error("CDR string field {0:?} is not NUL-terminated UTF-8")]
    BadString(&'static str),
    /// A count larger than the rest of the message.
    #[error("CDR field {field:?} claims {count} elements, more than the {left} bytes left")]
    BadCount {
        /// The field being read.
        field: &'static str,
        /// The claimed element count.
        count: u32,
        /// Bytes left in the message.
        left: usize,
    },
}

/// Reads a CDR message in place.
#[derive(Debug)]
pub struct CdrReader<'a> {
    data: &'a [u8],
    pos: usize,
}

impl<'a> CdrReader<'a> {
    /// Checks the encapsulation header (plain CDR, little-endian) and starts after it.
    pub fn new(data: &'a [u8]) -> Result<Self, CdrError> {
        let head: [u8; 4] = match data.get(..4) {
            Some(h) => [h[0], h[1], h[2], h[3]],
            None => {
                return Err(CdrError::Truncated {
                    field: "encapsulation header",
                    len: data.len(),
                    needed: 4 - data.len(),
                });
            }
        };
        // Byte 2-3 are options, ignored by readers.
        if head[0] != 0 || head[1] != 1 {
            return Err(CdrError::Encapsulation(head));
        }
        Ok(Self { data, pos: 4 })
    }

    fn take(&mut self, field: &'static str, align: usize, n: usize) -> Result<&'a [u8], CdrError> {
        let offset = self.pos - 4;
        let pad = (align - offset % align) % align;
        let start = self.pos + pad;
        let end = start.checked_add(n).ok_or(CdrError::Truncated {
            field,
            len: self.data.len(),
            needed: n,
        })?;
        if end > self.data.len() {
            return Err(CdrError::Truncated {
                field,
                len: self.data.len(),
                needed: end - self.data.len(),
            });
        }
        self.pos = end;
        Ok(&self.data[start..end])
    }

    /// `uint8` / `bool`.
    pub fn u8(&mut self, field: &'static str) -> Result<u8, CdrError> {
        Ok(self.take(field, 1, 1)?[0])
    }

    /// A primitive of `N` bytes, aligned to its size, as little-endian bytes.
    fn primitive<const N: usize>(&mut self, field: &'static str) -> Result<[u8; N], CdrError> {
        let mut bytes = [0u8; N];
        bytes.copy_from_slice(self.take(field, N, N)?);
        Ok(bytes)
    }

    /// `int32`.
    pub fn i32(&mut self, field: &'static str) -> Result<i32, CdrError> {
        self.primitive(field).map(i32::from_le_bytes)
    }

    /// `uint32`.
    pub fn u32(&mut self, field: &'static str) -> Result<u32, CdrError> {
        self.primitive(field).map(u32::from_le_bytes)
    }

    /// `float64`.
    pub fn f64(&mut self, field: &'static str) -> Result<f64, CdrError> {
        self.primitive(field).map(f64::from_le_bytes)
    }

    /// `string`, borrowed from the message.
    pub fn string(&mut self, field: &'static str) -> Result<&'a str, CdrError> {
        let len = self.u32(field)?;
        let left = self.data.len() - self.pos;
        if len as usize > left {
            return Err(CdrError::BadCount {
                field,
                count: len,
                left,
            });
        }
        let bytes = self.take(field, 1, len as usize)?;
        match bytes.split_last() {
            Some((0, text)) => std::str::from_utf8(text).map_err(|_| CdrError::BadString(field)),
            _ => Err(CdrError::BadString(field)),
        }
    }

    /// `uint8[]`, borrowed from the message.
    pub fn u8_sequence(&mut self, field: &'static str) -> Result<&'a [u8], CdrError> {
        let len = self.u32(field)?;
        let left = self.data.len() - self.pos;
        if len as usize > left {
            return Err(CdrError::BadCount {
                field,
                count: len,
                left,
            });
        }
        self.take(field, 1, len as usize)
    }

    /// `float64[N]`.
    pub fn f64_array<const N: usize>(&mut self, field: &'static str) -> Result<[f64; N], CdrError> {
        let mut out = [0.0; N];
        for v in &mut out {
            *v = self.f64(field)?;
        }
        Ok(out)
    }

    /// `float64[]`.
    pub fn f64_sequence(&mut self, field: &'static str) -> Result<Vec<f64>, CdrError> {
        let len = self.u32(field)?;
        let left = self.data.len() - self.pos;
        if (len as usize).saturating_mul(8) > left + 7 {
            return Err(CdrError::BadCount {
                field,
                count: len,
                left,
            });
        }
        (0..len).map(|_| self.f64(field)).collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn primitives_align_from_the_end_of_the_encapsulation_header() {
        let mut w = CdrWriter::default();
        w.begin();
        w.u8(7);
        w.u32(0x0102_0304);
        w.u8(1);
        w.f64(1.5);
        w.string("ab");
        let b = w.bytes();
        assert_eq!(&b[..4], &ENCAPSULATION_CDR_LE);
        assert_eq!(b[4], 7);
        assert_eq!(&b[5..8], &[0, 0, 0]);
        assert_eq!(&b[8..12], &[4, 3, 2, 1]);
        assert_eq!(b[12], 1);
        // 9 bytes of body so far: the f64 starts at body offset 16.
        assert_eq!(&b[13..20], &[0; 7]);
        assert_eq!(&b[20..28], &1.5f64.to_le_bytes());
        assert_eq!(&b[28..32], &3u32.to_le_bytes());
        assert_eq!(&b[32..35], b"ab\0");

        let mut r = CdrReader::new(b).unwrap();
        assert_eq!(r.u8("a").unwrap(), 7);
        assert_eq!(r.u32("b").unwrap(), 0x0102_0304);
        assert_eq!(r.u8("c").unwrap(), 1);
        assert_eq!(r.f64("d").unwrap(), 1.5);
        assert_eq!(r.string("e").unwrap(), "ab");
        assert!(matches!(
            r.u8("f"),
            Err(CdrError::Truncated { field: "f", .. })
        ));
    }

    #[test]
    fn malformed_messages_are_refused_with_the_field_named() {
        assert!(matches!(
            CdrReader::new(&[0, 1]),
            Err(CdrError::Truncated { .. })
        ));
        assert_eq!(
            CdrReader::new(&[0, 0, 0, 0]).unwrap_err(),
            CdrError::Encapsulation([0, 0, 0, 0])
        );
        // A sequence claiming more bytes than the message has.
        let mut w = CdrWriter::default();
        w.begin();
        w.u32(1_000_000);
        let mut r = CdrReader::new(w.bytes()).unwrap();
        let e = r.u8_sequence("data").unwrap_err();
        assert!(e.to_string().contains("\"data\""), "{e}");
        // A string without its NUL.
        let mut w = CdrWriter::default();
        w.begin();
        w.u32(2);
        w.u8(b'a');
        w.u8(b'b');
        let mut r = CdrReader::new(w.bytes()).unwrap();
        assert_eq!(r.string("encoding"), Err(CdrError::BadString("encoding")));
    }
}
