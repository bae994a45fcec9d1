//! An append-only file written with `O_DIRECT`: from the process's memory to the disk, past
//! the page cache.
//!
//! A buffered write of a recording costs the writing thread a copy into the page cache, the
//! allocation of its pages and their block mapping, and later the kernel's writeback threads
//! the disk writes; all of it on the cores the engine runs on. A direct write hands the buffer
//! to the disk, for a fraction of that kernel time. [`DirectFile`] gathers what is written into one block-aligned buffer and writes it in
//! whole blocks; on [`flush`](std::io::Write::flush) the last, partial block is written
//! padded and the file cut back to its true length, and the next write rewrites that block, so
//! the file's contents are always exactly what was written and flushed.
//!
//! Where the filesystem refuses `O_DIRECT` (at open or at the first write), the file is
//! written through the page cache instead, the same way.

use std::fs::{File, OpenOptions};
use std::io;
use std::path::{Path, PathBuf};

/// Alignment of the buffer's address, of every write's length and of its file offset: the
/// largest logical block size of common disks (512 and 4096 bytes).
const BLOCK_BYTES: usize = 4096;
/// Bytes gathered before they are written.
const BUFFER_BYTES: usize = 1 << 20;
/// Bytes per `pwrite` call: the writer offers its core to other threads between them.
const WRITE_PIECE_BYTES: usize = 256 << 10;

/// How the file reaches the disk.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum WriteMode {
    /// `O_DIRECT`.
    Direct,
    /// Through the page cache.
    Buffered,
}

/// An append-only file that writes whole, aligned blocks (see the module's documentation).
pub struct DirectFile {
    file: File,
    path: PathBuf,
    mode: WriteMode,
    /// `BUFFER_BYTES + BLOCK_BYTES`; its aligned part starts at `start`.
    buffer: Vec<u8>,
    start: usize,
    /// Bytes held in the aligned part, not yet written as whole blocks.
    held: usize,
    /// Where the first held byte goes in the file (a multiple of [`BLOCK_BYTES`]).
    file_offset: u64,
    /// Called after each `pwrite` (between pieces of at most [`WRITE_PIECE_BYTES`]).
    pause: fn(),
}

impl DirectFile {
    /// Creates (or truncates) `path`, with `O_DIRECT` where the filesystem allows it
    /// (`WriteMode::Direct` asked) or through the page cache.
    pub fn create(path: &Path, mode: WriteMode, pause: fn()) -> io::Result<Self> {
        let (file, mode) = match mode {
            WriteMode::Direct => match open(path, true) {
                Ok(file) => (file, WriteMode::Direct),
                Err(err) if err.kind() == io::ErrorKind::InvalidInput => {
                    (open(path, false)?, WriteMode::Buffered)
                }
                Err(err) => return Err(err),
            },
            WriteMode::Buffered => (open(path, false)?, WriteMode::Buffered),
        };
        let buffer = vec![0u8; BUFFER_BYTES + BLOCK_BYTES];
        let start = buffer.as_ptr().align_offset(BLOCK_BYTES);
        Ok(Self {
            file,
            path: path.to_owned(),
            mode,
            buffer,
            start,
            held: 0,
            file_offset: 0,
            pause,
        })
    }

    /// How the file is being written (after any fallback).
    #[cfg_attr(not(test), expect(dead_code, reason = "only the tests ask"))]
    pub fn mode(&self) -> WriteMode {
        self.mode
    }

    /// Writes `bytes` (whole blocks, block-aligned in memory) at `offset`, in pieces; on the
    /// first refusal of a direct write, goes on through the page cache.
    fn write_blocks_at(&mut self, from: usize, to: usize, offset: u64) -> io::Result<()> {
        let mut at = from;
        while at < to {
            let end = (at + WRITE_PIECE_BYTES).min(to);
            let piece_offset = offset + (at - from) as u64;
            match write_all_at(&self.file, &self.buffer[at..end], piece_offset) {
                Ok(()) => {}
                Err(err)
                    if self.mode == WriteMode::Direct
                        && err.kind() == io::ErrorKind::InvalidInput =>
                {
                    // The filesystem took O_DIRECT at open but refuses its writes.
                    self.file = OpenOptions::new().write(true).open(&self.path)?;
                    self.mode = WriteMode::Buffered;
                    continue;
                }
                Err(err) => return Err(err),
            }
            (self.pause)();
            at = end;
        }
        Ok(())
    }

    /// Writes the held whole blocks and moves the partial rest to the buffer's start.
    fn write_whole_blocks(&mut self) -> io::Result<()> {
        let whole = self.held / BLOCK_BYTES * BLOCK_BYTES;
        if whole == 0 {
            return Ok(());
        }
        let (from, to) = (self.start, self.start + whole);
        self.write_blocks_at(from, to, self.file_offset)?;
        self.file_offset += whole as u64;
        self.buffer
            .copy_within(self.start + whole..self.start + self.held, self.start);
        self.held -= whole;
        Ok(())
    }
}

fn open(path: &Path, direct: bool) -> io::Result<File> {
    let mut options = OpenOptions::new();
    options.write(true).create(true).truncate(true);
    #[cfg(target_os = "linux")]
    if direct {
        use std::os::unix::fs::OpenOptionsExt as _;
        options.custom_flags(libc::O_DIRECT);
    }
    #[cfg(not(target_os = "linux"))]
    let _ = direct;
    options.open(path)
}

#[cfg(unix)]
fn write_all_at(file: &File, bytes: &[u8], offset: u64) -> io::Result<()> {
    use std::os::unix::fs::FileExt as _;
    file.write_all_at(bytes, offset)
}

#[cfg(not(unix))]
fn write_all_at(mut file: &File, bytes: &[u8], offset: u64) -> io::Result<()> {
    use std::io::{Seek as _, SeekFrom, Write as _};
    file.seek(SeekFrom::Start(offset))?;
    file.write_all(bytes)
}

impl io::Write for DirectFile {
    fn write(&mut self, bytes: &[u8]) -> io::Result<usize> {
        let mut taken = 0;
        while taken < bytes.len() {
            if self.held == BUFFER_BYTES {
                self.write_whole_blocks()?;
            }
            let n = (BUFFER_BYTES - self.held).min(bytes.len() - taken);
            let at = self.start + self.held;
            self.buffer[at..at + n].copy_from_slice(&bytes[taken..taken + n]);
            self.held += n;
            taken += n;
        }
        Ok(taken)
    }

    /// Writes everything held: the whole blocks, then the partial last one padded with zeros,
    /// and cuts the file back to the bytes written.
    fn flush(&mut self) -> io::Result<()> {
        self.write_whole_blocks()?;
        if self.held == 0 {
            return Ok(());
        }
        let (from, to) = (self.start, self.start + BLOCK_BYTES);
        self.buffer[from + self.held..to].fill(0);
        self.write_blocks_at(from, to, self.file_offset)?;
        self.file.set_len(self.file_offset + self.held as u64)
    }
}

impl Drop for DirectFile {
    /// Writes what is held, as `BufWriter` does; a failure here has no one to report to.
    fn drop(&mut self) {
        io::Write::flush(self).ok();
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::io::Write as _;

    fn temp_path(name: &str) -> PathBuf {
        let dir =
            std::env::temp_dir().join(format!("scv-direct-file-{}-{name}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        dir.join("out.bin")
    }

    /// Pseudo-random bytes and piece lengths, from a fixed seed.
    fn lcg(state: &mut u64) -> u64 {
        *state = state
            .wrapping_mul(6_364_136_223_846_793_005)
            .wrapping_add(1_442_695_040_888_963_407);
        *state >> 33
    }

    /// Pieces of many sizes (1 byte to 3 MB, across block and buffer boundaries), flushes in
    /// between: after each flush and at the end the file holds exactly the bytes written.
    fn round_trip(mode: WriteMode, name: &str) {
        let path = temp_path(name);
        let mut file = DirectFile::create(&path, mode, || {}).unwrap();
        if mode == WriteMode::Buffered {
            assert_eq!(file.mode(), WriteMode::Buffered);
        }
        let mut expected = Vec::new();
        let mut state = 7;
        for i in 0..60 {
            let len = match i % 5 {
                0 => 1 + (lcg(&mut state) % 10) as usize,
                1 => BLOCK_BYTES - 1 + (lcg(&mut state) % 3) as usize,
                2 => (lcg(&mut state) % 3_000_000) as usize,
                3 => BUFFER_BYTES - expected.len() % BUFFER_BYTES,
                _ => (lcg(&mut state) % 100_000) as usize,
            };
            let piece: Vec<u8> = (0..len).map(|_| lcg(&mut state) as u8).collect();
            file.write_all(&piece).unwrap();
            expected.extend_from_slice(&piece);
            if i % 7 == 3 {
                file.flush().unwrap();
                assert_eq!(std::fs::read(&path).unwrap(), expected, "after piece {i}");
            }
        }
        drop(file);
        assert_eq!(std::fs::read(&path).unwrap(), expected);
        std::fs::remove_dir_all(path.parent().unwrap()).ok();
    }

    #[test]
    fn direct_writes_hold_exactly_the_bytes_written() {
        round_trip(WriteMode::Direct, "direct");
    }

    #[test]
    fn buffered_writes_hold_exactly_the_bytes_written() {
        round_trip(WriteMode::Buffered, "buffered");
    }

    #[test]
    fn an_empty_file_stays_empty() {
        let path = temp_path("empty");
        let mut file = DirectFile::create(&path, WriteMode::Direct, || {}).unwrap();
        file.flush().unwrap();
        drop(file);
        assert_eq!(std::fs::metadata(&path).unwrap().len(), 0);
        std::fs::remove_dir_all(path.parent().unwrap()).ok();
    }

    #[test]
    fn a_file_that_cannot_be_created_is_an_error() {
        let path = Path::new("/nonexistent-scv-dir/out.rrd");
        assert!(DirectFile::create(path, WriteMode::Direct, || {}).is_err());
    }
}
