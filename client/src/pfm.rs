//! Portable float map (`.pfm`, grey `Pf`) files for disparity maps.
//!
//! PFM stores rows bottom to top; [`write_pfm`] and [`read_pfm`] take and
//! give row-major top-to-bottom data.

use std::io::{BufRead, BufReader, Read, Write};
use std::path::Path;

/// PFM read/write failures.
#[derive(Debug, thiserror::Error)]
pub enum PfmError {
    /// The file could not be read or written.
    #[error("cannot access {path}: {source}")]
    Io {
        /// The file.
        path: String,
        /// The OS error.
        source: std::io::Error,
    },
    /// The file is not a grey PFM.
    #[error("{path} is not a grey PFM file: {reason}")]
    Format {
        /// The file.
        path: String,
        /// What is wrong.
        reason: String,
    },
    /// The data does not match the size.
    #[error("{values} values do not fill a {width}x{height} map")]
    Size {
        /// Values given.
        values: usize,
        /// Width.
        width: usize,
        /// Height.
        height: usize,
    },
}

/// Writes `data` (`width * height`, top row first) as a little-endian grey PFM.
pub fn write_pfm(path: &Path, width: usize, height: usize, data: &[f32]) -> Result<(), PfmError> {
    if data.len() != width * height {
        return Err(PfmError::Size {
            values: data.len(),
            width,
            height,
        });
    }
    let io = |source| PfmError::Io {
        path: path.display().to_string(),
        source,
    };
    let file = std::fs::File::create(path).map_err(io)?;
    let mut out = std::io::BufWriter::new(file);
    write!(out, "Pf\n{width} {height}\n-1.0\n").map_err(io)?;
    for row in data.chunks_exact(width.max(1)).rev() {
        for value in row {
            out.write_all(&value.to_le_bytes()).map_err(io)?;
        }
    }
    out.flush().map_err(io)
}

/// Reads a grey PFM; returns `(width, height, data)` with the top row first.
pub fn read_pfm(path: &Path) -> Result<(usize, usize, Vec<f32>), PfmError> {
    let name = path.display().to_string();
    let file = std::fs::File::open(path).map_err(|source| PfmError::Io {
        path: name.clone(),
        source,
    })?;
    let mut reader = BufReader::new(file);
    let format = |reason: &str| PfmError::Format {
        path: name.clone(),
        reason: reason.to_owned(),
    };
    let mut tokens = Vec::new();
    while tokens.len() < 4 {
        let mut line = String::new();
        let read = reader.read_line(&mut line).map_err(|source| PfmError::Io {
            path: name.clone(),
            source,
        })?;
        if read == 0 {
            return Err(format("header ends early"));
        }
        tokens.extend(line.split_whitespace().map(str::to_owned));
    }
    if tokens[0] != "Pf" {
        return Err(format("magic is not Pf (only grey maps are supported)"));
    }
    let width: usize = tokens[1].parse().map_err(|_| format("bad width"))?;
    let height: usize = tokens[2].parse().map_err(|_| format("bad height"))?;
    let scale: f32 = tokens[3].parse().map_err(|_| format("bad scale"))?;
    let mut bytes = Vec::new();
    reader
        .read_to_end(&mut bytes)
        .map_err(|source| PfmError::Io {
            path: name.clone(),
            source,
        })?;
    if bytes.len() < width * height * 4 {
        return Err(format("data ends early"));
    }
    let mut data = vec![0f32; width * height];
    for (row_index, row) in bytes
        .chunks_exact(width.max(1) * 4)
        .take(height)
        .enumerate()
    {
        let y = height - 1 - row_index;
        for (x, value) in row.chunks_exact(4).enumerate() {
            let raw = [value[0], value[1], value[2], value[3]];
            data[y * width + x] = if scale < 0.0 {
                f32::from_le_bytes(raw)
            } else {
                f32::from_be_bytes(raw)
            };
        }
    }
    Ok((width, height, data))
}

#[cfg(test)]
mod tests {
    #[test]
    fn round_trips() {
        let dir = std::env::temp_dir().join(format!("scv-pfm-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("temp dir");
        let path = dir.join("d.pfm");
        let data: Vec<f32> = (0..12).map(|i| i as f32 * 0.5).collect();
        super::write_pfm(&path, 4, 3, &data).expect("write");
        let (w, h, back) = super::read_pfm(&path).expect("read");
        assert_eq!((w, h), (4, 3));
        assert_eq!(back, data);
        std::fs::remove_dir_all(&dir).ok();
    }
}
