//! The bound of a received sample: how much memory is really mapped after an address.
//!
//! The length of an iceoryx2 slice sample is a number the sender wrote into shared memory; a
//! hostile or broken sender can claim any length. [`Mappings`] answers, from the kernel's own
//! table (`/proc/self/maps`), where the mapping that holds an address ends, so a receiver can
//! refuse a sample whose claimed bytes run past the memory it was given, before it reads any of
//! them.

use std::fs::File;
use std::io::{Read, Seek, SeekFrom};

/// The kernel's table of this process's mappings.
pub const MAPS_PATH: &str = "/proc/self/maps";

/// Errors of [`Mappings`].
#[derive(Debug, thiserror::Error)]
pub enum MappingsError {
    /// The mapping table cannot be opened or read.
    #[error(
        "cannot read {MAPS_PATH} (needed to check each sample against the memory mapped for it): {source}"
    )]
    Read {
        /// What the OS said.
        #[source]
        source: std::io::Error,
    },
}

/// A readable mapping `[start, end)` of this process.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Mapping {
    /// First address.
    pub start: usize,
    /// One past the last address.
    pub end: usize,
}

/// Reads this process's mapping table on demand. It keeps the file open and one buffer, so a
/// lookup allocates nothing once the buffer has grown to the table's size.
#[derive(Debug)]
pub struct Mappings {
    file: File,
    text: Vec<u8>,
}

impl Mappings {
    /// Opens [`MAPS_PATH`].
    pub fn open() -> Result<Self, MappingsError> {
        let file = File::open(MAPS_PATH).map_err(|source| MappingsError::Read { source })?;
        Ok(Self {
            file,
            text: Vec::with_capacity(64 * 1024),
        })
    }

    /// The readable mapping that contains `address` now, or `None` when no readable mapping
    /// does. The table is read afresh on every call (one read of a few tens of kilobytes).
    pub fn containing(&mut self, address: usize) -> Result<Option<Mapping>, MappingsError> {
        self.text.clear();
        self.file
            .seek(SeekFrom::Start(0))
            .and_then(|_| self.file.read_to_end(&mut self.text))
            .map_err(|source| MappingsError::Read { source })?;
        Ok(find_containing(&self.text, address))
    }
}

/// Finds the readable mapping containing `address` in a `/proc/<pid>/maps` text: lines of
/// `start-end perms offset dev inode [path]`, addresses in hexadecimal. Lines that do not parse
/// are skipped.
pub fn find_containing(text: &[u8], address: usize) -> Option<Mapping> {
    text.split(|&b| b == b'\n').find_map(|line| {
        let mut fields = line.split(|&b| b == b' ');
        let range = fields.next()?;
        let perms = fields.next()?;
        let dash = range.iter().position(|&b| b == b'-')?;
        let start = parse_hex(&range[..dash])?;
        let end = parse_hex(&range[dash + 1..])?;
        let readable = perms.first() == Some(&b'r');
        (readable && start <= address && address < end).then_some(Mapping { start, end })
    })
}

fn parse_hex(digits: &[u8]) -> Option<usize> {
    if digits.is_empty() || digits.len() > 16 {
        return None;
    }
    digits.iter().try_fold(0usize, |acc, &b| {
        let digit = (b as char).to_digit(16)?;
        Some((acc << 4) | digit as usize)
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    const TABLE: &[u8] = b"\
55d0c0a00000-55d0c0a21000 r--p 00000000 08:01 1234 /usr/bin/scvd
7f0000000000-7f0000010000 rw-s 00000000 00:19 77 /dev/shm/scv_abc.data
7f0000010000-7f0000020000 ---p 00000000 00:00 0
7f0000020000-7f0000030000 rw-s 00000000 00:19 78 /dev/shm/scv_def.data
garbage line
ffffffffff600000-ffffffffff601000 --xp 00000000 00:00 0 [vsyscall]
";

    #[test]
    fn finds_the_mapping_that_holds_an_address() {
        let m = find_containing(TABLE, 0x7f0000000100).expect("mapped");
        assert_eq!((m.start, m.end), (0x7f0000000000, 0x7f0000010000));
        assert_eq!(
            find_containing(TABLE, 0x7f000002ffff).map(|m| m.start),
            Some(0x7f0000020000)
        );
    }

    #[test]
    fn unreadable_and_unmapped_addresses_have_no_mapping() {
        // A guard page (no permissions) and a hole between mappings.
        assert_eq!(find_containing(TABLE, 0x7f0000010000), None);
        assert_eq!(find_containing(TABLE, 0x7f0000030000), None);
        assert_eq!(find_containing(TABLE, 0), None);
        assert_eq!(find_containing(TABLE, 0xffffffffff600000), None);
    }

    #[test]
    fn this_process_maps_its_own_heap_and_nothing_at_zero() {
        let mut maps = Mappings::open().expect("/proc/self/maps");
        let data = vec![7u8; 1 << 20];
        let (start, end) = (data.as_ptr() as usize, data.as_ptr() as usize + data.len());
        let mapping = maps.containing(start).expect("read").expect("mapped");
        assert!(mapping.start <= start && end <= mapping.end, "{mapping:?}");
        assert_eq!(maps.containing(0).expect("read"), None);
    }
}
