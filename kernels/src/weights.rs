//! Weights: safetensors header parsing and validation, memory-mapped or copied storage.
//!
//! [`Model::load`] maps the file and views every tensor in place (`&[f32]` / ndarray views over
//! the mapped bytes, no copy). [`Model::read`] and [`Model::from_bytes`] copy into an owned,
//! aligned buffer (tests, tools, embedded weights). Both run the same validation.
//!
//! [`Vars`] hands out a model's tensors by scoped name at the shape the caller states
//! (`vars.pp("enc").pp("stem").get("weight", &[c0, 3, 3, 3])`); `crate::layers` spells every
//! tensor of the network once through it.
#![expect(
    unsafe_code,
    reason = "mapping the weights file and viewing its aligned bytes as f32 need unsafe"
)]

use std::cell::RefCell;
use std::collections::BTreeMap;
use std::convert::Infallible;
use std::path::{Path, PathBuf};

use memmap2::Mmap;

use crate::{ModelConfig, WeightsError};

/// The largest JSON header accepted (the safetensors reference uses the same bound).
pub const MAX_HEADER_BYTES: u64 = 100 * 1024 * 1024;

/// One tensor entry of a safetensors header.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TensorEntry {
    /// Tensor name.
    pub name: String,
    /// Dtype string as written (`"F32"`, ...).
    pub dtype: String,
    /// Shape.
    pub shape: Vec<usize>,
    /// First byte, relative to the data section.
    pub begin: u64,
    /// One past the last byte, relative to the data section.
    pub end: u64,
}

/// A parsed and structurally checked safetensors header.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Header {
    /// `__metadata__` (string to string).
    pub metadata: BTreeMap<String, String>,
    /// Tensors sorted by name.
    pub tensors: Vec<TensorEntry>,
    /// Absolute file offset of the data section (`8 + header length`).
    pub data_start: u64,
}

/// Parses the header of a safetensors file held in `file` (the whole file, or at least its
/// header and data). Checks the length prefix, JSON structure, dtype strings, shapes against byte
/// ranges, bounds against the file length and overlaps. Never panics on any input.
pub fn parse_header(file: &[u8], path: &Path) -> Result<Header, WeightsError> {
    let header_err = |reason: String| WeightsError::Header {
        reason,
        path: path.to_owned(),
    };
    let file_len = file.len() as u64;
    let Some(prefix) = file.get(..8) else {
        return Err(WeightsError::Truncated {
            what: "the 8-byte header length",
            expected: 8,
            found: file_len,
            path: path.to_owned(),
        });
    };
    let mut len_bytes = [0u8; 8];
    len_bytes.copy_from_slice(prefix);
    let header_len = u64::from_le_bytes(len_bytes);
    if header_len > MAX_HEADER_BYTES {
        return Err(header_err(format!(
            "header length {header_len} exceeds the limit {MAX_HEADER_BYTES}"
        )));
    }
    let data_start = 8 + header_len;
    if data_start > file_len {
        return Err(WeightsError::Truncated {
            what: "the JSON header",
            expected: data_start,
            found: file_len,
            path: path.to_owned(),
        });
    }
    let Some(json) = file.get(8..data_start as usize) else {
        return Err(WeightsError::Truncated {
            what: "the JSON header",
            expected: data_start,
            found: file_len,
            path: path.to_owned(),
        });
    };
    let text = std::str::from_utf8(json).map_err(|e| header_err(format!("not UTF-8: {e}")))?;
    let value: serde_json::Value =
        serde_json::from_str(text.trim_end_matches(' ')).map_err(|e| header_err(e.to_string()))?;
    let serde_json::Value::Object(map) = value else {
        return Err(header_err("the header is not a JSON object".to_owned()));
    };
    let data_len = file_len - data_start;
    let mut metadata = BTreeMap::new();
    let mut tensors = Vec::new();
    for (name, entry) in map {
        if name == "__metadata__" {
            let serde_json::Value::Object(meta) = entry else {
                return Err(header_err("__metadata__ is not an object".to_owned()));
            };
            for (k, v) in meta {
                let serde_json::Value::String(s) = v else {
                    return Err(header_err(format!("__metadata__[{k:?}] is not a string")));
                };
                metadata.insert(k, s);
            }
            continue;
        }
        let serde_json::Value::Object(fields) = entry else {
            return Err(header_err(format!("tensor {name:?} is not an object")));
        };
        let dtype = match fields.get("dtype") {
            Some(serde_json::Value::String(s)) => s.clone(),
            _ => return Err(header_err(format!("tensor {name:?} has no string dtype"))),
        };
        let Some(serde_json::Value::Array(shape_json)) = fields.get("shape") else {
            return Err(header_err(format!("tensor {name:?} has no shape array")));
        };
        let mut shape = Vec::with_capacity(shape_json.len().min(16));
        for dim in shape_json {
            let Some(d) = dim.as_u64().and_then(|d| usize::try_from(d).ok()) else {
                return Err(header_err(format!(
                    "tensor {name:?} has a shape entry {dim} that is not a size"
                )));
            };
            shape.push(d);
        }
        let offsets = match fields.get("data_offsets") {
            Some(serde_json::Value::Array(a)) if a.len() == 2 => (a[0].as_u64(), a[1].as_u64()),
            _ => {
                return Err(header_err(format!(
                    "tensor {name:?} has no data_offsets pair"
                )));
            }
        };
        let (Some(begin), Some(end)) = offsets else {
            return Err(header_err(format!(
                "tensor {name:?} has non-integer data_offsets"
            )));
        };
        let off_err = |reason: String| WeightsError::Offsets {
            name: name.clone(),
            begin,
            end,
            reason,
            path: path.to_owned(),
        };
        if end < begin {
            return Err(off_err("end before begin".to_owned()));
        }
        if end > data_len {
            return Err(off_err(format!(
                "beyond the {data_len}-byte data section (file truncated?)"
            )));
        }
        let elem_bytes: u64 = match dtype.as_str() {
            "F64" | "I64" | "U64" => 8,
            "F32" | "I32" | "U32" => 4,
            "F16" | "BF16" | "I16" | "U16" => 2,
            "BOOL" | "U8" | "I8" | "F8_E5M2" | "F8_E4M3" => 1,
            other => {
                return Err(header_err(format!(
                    "tensor {name:?} has unknown dtype {other:?}"
                )));
            }
        };
        let numel = shape
            .iter()
            .try_fold(1u64, |acc, &d| acc.checked_mul(d as u64))
            .and_then(|n| n.checked_mul(elem_bytes));
        if numel != Some(end - begin) {
            return Err(off_err(format!(
                "shape {shape:?} of {dtype} needs {} bytes",
                numel.map_or_else(|| "overflowing".to_owned(), |n| n.to_string())
            )));
        }
        tensors.push(TensorEntry {
            name,
            dtype,
            shape,
            begin,
            end,
        });
    }
    let mut by_offset: Vec<&TensorEntry> = tensors.iter().filter(|t| t.end > t.begin).collect();
    by_offset.sort_by_key(|t| (t.begin, t.end));
    for pair in by_offset.windows(2) {
        if pair[1].begin < pair[0].end {
            return Err(WeightsError::Offsets {
                name: pair[1].name.clone(),
                begin: pair[1].begin,
                end: pair[1].end,
                reason: format!("overlaps tensor {:?}", pair[0].name),
                path: path.to_owned(),
            });
        }
    }
    tensors.sort_by(|a, b| a.name.cmp(&b.name));
    Ok(Header {
        metadata,
        tensors,
        data_start,
    })
}

/// Where one validated tensor lives inside the model's f32 data.
#[derive(Debug, Clone)]
struct TensorSlot {
    shape: Vec<usize>,
    start: usize,
    len: usize,
}

enum Storage {
    /// The mapped file; `data_start` is 4-byte aligned in memory (checked at load).
    Mapped { map: Mmap, data_start: usize },
    /// The data section copied into f32s.
    Owned(Vec<f32>),
}

/// A loaded, validated network: configuration plus every tensor of docs/model.md.
///
/// Share one `Model` (in an `Arc`) between all engines.
pub struct Model {
    storage: Storage,
    config: ModelConfig,
    name: String,
    input_scale: crate::InputScale,
    metadata: BTreeMap<String, String>,
    tensors: BTreeMap<String, TensorSlot>,
    path: PathBuf,
}

impl std::fmt::Debug for Model {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Model")
            .field("name", &self.name)
            .field("path", &self.path)
            .field("mapped", &matches!(self.storage, Storage::Mapped { .. }))
            .field("config", &self.config)
            .finish_non_exhaustive()
    }
}

impl Model {
    /// Memory-maps `path` and validates it; tensors are viewed in place, not copied.
    ///
    /// The file is treated as a read-only artefact: it must not be truncated or rewritten while
    /// the model is alive (doing so is outside what any mapping can protect against). Use
    /// [`Model::read`] where that cannot be guaranteed.
    pub fn load(path: impl AsRef<Path>) -> Result<Self, WeightsError> {
        let path = path.as_ref();
        if cfg!(target_endian = "big") {
            return Self::read(path);
        }
        let io = |source| WeightsError::Io {
            path: path.to_owned(),
            source,
        };
        let file = std::fs::File::open(path).map_err(io)?;
        if !file.metadata().map_err(io)?.is_file() {
            return Err(WeightsError::NotAFile {
                path: path.to_owned(),
            });
        }
        // SAFETY: the mapping is read-only and private to this process; the documented contract
        // of `Model::load` is that the model file is not modified or truncated while mapped.
        let map = unsafe { Mmap::map(&file) }.map_err(io)?;
        let header = parse_header(&map, path)?;
        let data_start = usize::try_from(header.data_start).unwrap_or(usize::MAX);
        let base = map.as_ptr() as usize;
        if !(base + data_start).is_multiple_of(4) {
            return Err(WeightsError::Misaligned {
                name: "(data section)".to_owned(),
                file_offset: header.data_start,
                path: path.to_owned(),
            });
        }
        Self::from_header(Storage::Mapped { map, data_start }, header, path)
    }

    /// Reads `path` into memory (a copy) and validates it.
    pub fn read(path: impl AsRef<Path>) -> Result<Self, WeightsError> {
        let path = path.as_ref();
        if path.is_dir() {
            return Err(WeightsError::NotAFile {
                path: path.to_owned(),
            });
        }
        let bytes = std::fs::read(path).map_err(|source| WeightsError::Io {
            path: path.to_owned(),
            source,
        })?;
        Self::from_bytes(&bytes, path)
    }

    /// Validates a safetensors file held in memory and copies its data; `path` labels errors.
    pub fn from_bytes(bytes: &[u8], path: impl AsRef<Path>) -> Result<Self, WeightsError> {
        let path = path.as_ref();
        let header = parse_header(bytes, path)?;
        let data = bytes.get(header.data_start as usize..).unwrap_or_default();
        let floats = data
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect();
        Self::from_header(Storage::Owned(floats), header, path)
    }

    fn from_header(storage: Storage, header: Header, path: &Path) -> Result<Self, WeightsError> {
        let meta = |key: &str, expected: &str| -> Result<String, WeightsError> {
            match header.metadata.get(key) {
                Some(v) if expected.is_empty() || v == expected => Ok(v.clone()),
                found => Err(WeightsError::Metadata {
                    key: key.to_owned(),
                    expected: if expected.is_empty() {
                        "present".to_owned()
                    } else {
                        format!("{expected:?}")
                    },
                    found: found.map_or_else(|| "missing".to_owned(), |v| format!("{v:?}")),
                    path: path.to_owned(),
                }),
            }
        };
        meta("format", "scv-stereo")?;
        meta("format_version", "1")?;
        let name = meta("name", "")?;
        let config = ModelConfig::from_json(&meta("config", "")?, path)?;
        let input_scale = match header.metadata.get("input_scale") {
            None => crate::InputScale::ONE,
            Some(text) => text.parse().map_err(|_| WeightsError::Metadata {
                key: "input_scale".to_owned(),
                expected: "a multiple of 0.25 from 1 to 4".to_owned(),
                found: format!("{text:?}"),
                path: path.to_owned(),
            })?,
        };

        let mut expected: BTreeMap<String, Vec<usize>> =
            config.tensor_shapes().into_iter().collect();
        let mut tensors = BTreeMap::new();
        for entry in &header.tensors {
            let Some(shape) = expected.remove(&entry.name) else {
                return Err(WeightsError::Unexpected {
                    name: entry.name.clone(),
                    path: path.to_owned(),
                });
            };
            if entry.dtype != "F32" {
                return Err(WeightsError::Dtype {
                    name: entry.name.clone(),
                    found: entry.dtype.clone(),
                    path: path.to_owned(),
                });
            }
            if entry.shape != shape {
                return Err(WeightsError::Shape {
                    name: entry.name.clone(),
                    expected: shape,
                    found: entry.shape.clone(),
                    path: path.to_owned(),
                });
            }
            let file_offset = header.data_start + entry.begin;
            if !file_offset.is_multiple_of(4) {
                return Err(WeightsError::Misaligned {
                    name: entry.name.clone(),
                    file_offset,
                    path: path.to_owned(),
                });
            }
            tensors.insert(
                entry.name.clone(),
                TensorSlot {
                    shape,
                    start: (entry.begin / 4) as usize,
                    len: ((entry.end - entry.begin) / 4) as usize,
                },
            );
        }
        if let Some((name, shape)) = expected.into_iter().next() {
            return Err(WeightsError::Missing {
                name,
                expected: shape,
                path: path.to_owned(),
            });
        }
        let model = Self {
            storage,
            config,
            name,
            input_scale,
            metadata: header.metadata,
            tensors,
            path: path.to_owned(),
        };
        for (name, slot) in &model.tensors {
            let values = model.slot_values(name, slot)?;
            if let Some(index) = values.iter().position(|v| !v.is_finite()) {
                return Err(WeightsError::NonFinite {
                    name: name.clone(),
                    index,
                    path: path.to_owned(),
                });
            }
        }
        Ok(model)
    }

    fn data(&self) -> &[f32] {
        match &self.storage {
            Storage::Owned(v) => v,
            Storage::Mapped { map, data_start } => {
                let bytes = map.get(*data_start..).unwrap_or_default();
                // SAFETY: `bytes` starts at a 4-byte aligned address (checked in `load`), the
                // length is rounded down to whole f32s, every bit pattern is a valid f32, the
                // target is little-endian (big-endian hosts take the copying path), and the
                // slice borrows `self`, which owns the mapping.
                unsafe { std::slice::from_raw_parts(bytes.as_ptr().cast::<f32>(), bytes.len() / 4) }
            }
        }
    }

    fn slot_data(&self, slot: &TensorSlot) -> Option<&[f32]> {
        self.data().get(slot.start..slot.start + slot.len)
    }

    /// [`Self::slot_data`], or an error naming the tensor when its values lie outside the data.
    fn slot_values(&self, name: &str, slot: &TensorSlot) -> Result<&[f32], WeightsError> {
        self.slot_data(slot).ok_or_else(|| WeightsError::Offsets {
            name: name.to_owned(),
            begin: (slot.start * 4) as u64,
            end: ((slot.start + slot.len) * 4) as u64,
            reason: "the values lie outside the data section".to_owned(),
            path: self.path.clone(),
        })
    }

    /// The configuration from `__metadata__["config"]`.
    pub fn config(&self) -> &ModelConfig {
        &self.config
    }

    /// The model name from `__metadata__["name"]`.
    pub fn name(&self) -> &str {
        &self.name
    }

    /// The input scale this model is served at by default, from `__metadata__["input_scale"]`
    /// (1 when absent): the scale its evaluation chose (docs/accuracy.md).
    pub fn input_scale(&self) -> crate::InputScale {
        self.input_scale
    }

    /// All of `__metadata__`.
    pub fn metadata(&self) -> &BTreeMap<String, String> {
        &self.metadata
    }

    /// The file the model came from (or the label given to [`Model::from_bytes`]).
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Whether the tensors are viewed in a memory-mapped file (as opposed to a copy).
    pub fn is_mapped(&self) -> bool {
        matches!(self.storage, Storage::Mapped { .. })
    }

    /// Names of all tensors, sorted.
    pub fn tensor_names(&self) -> impl Iterator<Item = &str> {
        self.tensors.keys().map(String::as_str)
    }

    /// A tensor's values in place (row-major, PyTorch layout), or `None` if there is no such
    /// tensor.
    pub fn tensor_data(&self, name: &str) -> Option<&[f32]> {
        self.tensors.get(name).and_then(|slot| self.slot_data(slot))
    }

    /// A tensor as an ndarray view over the stored bytes (no copy).
    pub fn tensor(&self, name: &str) -> Option<ndarray::ArrayViewD<'_, f32>> {
        let slot = self.tensors.get(name)?;
        ndarray::ArrayViewD::from_shape(slot.shape.as_slice(), self.slot_data(slot)?).ok()
    }
}

/// Where a [`Vars`] takes its tensors from.
pub(crate) trait TensorSource<'s> {
    /// What a tensor is handed out as.
    type Tensor;
    /// Why a tensor cannot be handed out.
    type Error;

    /// The tensor `name`, which must have shape `shape`.
    fn tensor(&'s self, name: &str, shape: &[usize]) -> Result<Self::Tensor, Self::Error>;
}

/// A validated model's tensors, in place.
impl<'m> TensorSource<'m> for Model {
    type Tensor = &'m [f32];
    type Error = WeightsError;

    /// The values of `name`; [`WeightsError::Missing`] when the model has no such tensor,
    /// [`WeightsError::Shape`] when it has another shape.
    fn tensor(&'m self, name: &str, shape: &[usize]) -> Result<&'m [f32], WeightsError> {
        let Some(slot) = self.tensors.get(name) else {
            return Err(WeightsError::Missing {
                name: name.to_owned(),
                expected: shape.to_vec(),
                path: self.path.clone(),
            });
        };
        if slot.shape != shape {
            return Err(WeightsError::Shape {
                name: name.to_owned(),
                expected: shape.to_vec(),
                found: slot.shape.clone(),
                path: self.path.clone(),
            });
        }
        self.slot_values(name, slot)
    }
}

/// A source with no values that lists every tensor asked of it, with its shape, in the order
/// asked: what a network of some configuration needs.
#[derive(Debug, Default)]
pub(crate) struct ShapeList {
    shapes: RefCell<Vec<(String, Vec<usize>)>>,
}

impl ShapeList {
    /// The tensors asked for, in order.
    pub(crate) fn into_shapes(self) -> Vec<(String, Vec<usize>)> {
        self.shapes.into_inner()
    }
}

impl<'s> TensorSource<'s> for ShapeList {
    type Tensor = ();
    type Error = Infallible;

    fn tensor(&'s self, name: &str, shape: &[usize]) -> Result<(), Infallible> {
        self.shapes
            .borrow_mut()
            .push((name.to_owned(), shape.to_vec()));
        Ok(())
    }
}

/// Scoped, shape-checked access to the tensors of a [`TensorSource`] (candle's `VarBuilder`):
/// [`Vars::pp`] descends into a dotted name scope, [`Vars::get`] hands out one tensor of it at
/// the shape stated.
#[derive(Debug)]
pub(crate) struct Vars<'s, S> {
    source: &'s S,
    /// The scope's dotted name, empty at the root.
    prefix: String,
}

impl<'s, S: TensorSource<'s>> Vars<'s, S> {
    /// The root scope of `source`.
    pub(crate) fn new(source: &'s S) -> Self {
        Self {
            source,
            prefix: String::new(),
        }
    }

    /// The scope `name` inside this one (`"enc"` then `"stem"` is `enc.stem`).
    pub(crate) fn pp(&self, name: impl std::fmt::Display) -> Self {
        Self {
            source: self.source,
            prefix: self.full_name(&name.to_string()),
        }
    }

    /// The tensor `name` of this scope, which must have shape `shape`.
    pub(crate) fn get(&self, name: &str, shape: &[usize]) -> Result<S::Tensor, S::Error> {
        self.source.tensor(&self.full_name(name), shape)
    }

    fn full_name(&self, name: &str) -> String {
        if self.prefix.is_empty() {
            name.to_owned()
        } else {
            format!("{}.{name}", self.prefix)
        }
    }
}
