//! Loading and validating weights files: every failure is an error naming the tensor/file.

use std::path::Path;

use scv_kernels::testing::{metadata, serialize, synthetic_model_bytes, synthetic_tensors};
use scv_kernels::{Model, ModelConfig, WeightsError};

fn cfg() -> ModelConfig {
    ModelConfig::FAST
}

fn load_bytes(bytes: &[u8]) -> Result<Model, WeightsError> {
    Model::from_bytes(bytes, "test.safetensors")
}

#[test]
fn mapped_and_copied_loads_agree() {
    let bytes = synthetic_model_bytes(&cfg(), 1);
    let dir = std::env::temp_dir().join(format!("scv-weights-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("m.safetensors");
    std::fs::write(&path, &bytes).unwrap();
    let mapped = Model::load(&path).unwrap();
    let copied = Model::read(&path).unwrap();
    assert!(mapped.is_mapped() && !copied.is_mapped());
    assert_eq!(mapped.config(), &cfg());
    assert_eq!(mapped.name(), "synthetic");
    let expected = synthetic_tensors(&cfg(), 1);
    assert_eq!(mapped.tensor_names().count(), expected.len());
    for (name, (shape, values)) in &expected {
        assert_eq!(
            mapped.tensor_data(name).unwrap(),
            values.as_slice(),
            "{name}"
        );
        assert_eq!(
            copied.tensor_data(name).unwrap(),
            values.as_slice(),
            "{name}"
        );
        assert_eq!(mapped.tensor(name).unwrap().shape(), shape.as_slice());
    }
    assert_eq!(
        mapped.tensor_data("enc.stem.weight").unwrap().len(),
        16 * 27
    );
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn accurate_preset_loads() {
    let c = ModelConfig::ACCURATE;
    let m = load_bytes(&synthetic_model_bytes(&c, 2)).unwrap();
    assert_eq!(m.config(), &c);
    assert!(m.tensor_data("enc.res1.conv2.weight").is_some());
}

#[test]
fn missing_file_is_an_io_error() {
    let err = Model::load("/nonexistent/x.safetensors").unwrap_err();
    assert!(matches!(err, WeightsError::Io { .. }), "{err}");
    assert!(err.to_string().contains("/nonexistent/x.safetensors"));
}

#[test]
fn a_directory_is_named_as_not_a_file() {
    let dir = std::env::temp_dir();
    for err in [
        Model::load(&dir).unwrap_err(),
        Model::read(&dir).unwrap_err(),
    ] {
        assert!(matches!(err, WeightsError::NotAFile { .. }), "{err}");
        assert!(err.to_string().contains("is not a file"), "{err}");
    }
}

#[test]
fn wrong_format_version_is_rejected() {
    let mut meta = metadata(&cfg(), "fast");
    meta.insert("format_version".into(), "2".into());
    let err = load_bytes(&serialize(&synthetic_tensors(&cfg(), 1), &meta)).unwrap_err();
    assert!(
        matches!(&err, WeightsError::Metadata { key, found, .. } if key == "format_version" && found == "\"2\""),
        "{err}"
    );
}

/// `input_scale` in the metadata is the model's serving scale (1 when absent); a malformed one
/// is refused by name.
#[test]
fn input_scale_metadata_is_read_and_checked() {
    let m = load_bytes(&synthetic_model_bytes(&cfg(), 1)).unwrap();
    assert_eq!(m.input_scale(), scv_kernels::InputScale::ONE);
    let mut meta = metadata(&cfg(), "fast");
    meta.insert("input_scale".into(), "1.5".into());
    let m = load_bytes(&serialize(&synthetic_tensors(&cfg(), 1), &meta)).unwrap();
    assert_eq!(m.input_scale().quarters(), 6);
    for bad in ["1.3", "8", "x"] {
        meta.insert("input_scale".into(), bad.into());
        let err = load_bytes(&serialize(&synthetic_tensors(&cfg(), 1), &meta)).unwrap_err();
        assert!(
            matches!(&err, WeightsError::Metadata { key, .. } if key == "input_scale"),
            "{err}"
        );
        assert!(err.to_string().contains(bad), "{err}");
    }
}

#[test]
fn missing_metadata_is_rejected() {
    let mut meta = metadata(&cfg(), "fast");
    meta.remove("config");
    let err = load_bytes(&serialize(&synthetic_tensors(&cfg(), 1), &meta)).unwrap_err();
    assert!(
        matches!(&err, WeightsError::Metadata { key, .. } if key == "config"),
        "{err}"
    );
}

#[test]
fn bad_config_is_rejected() {
    for (json, key) in [
        (r#"{"stem_channels":16}"#, "missing"),
        ("[1,2]", "(json)"),
        ("{not json", "(json)"),
    ] {
        let mut meta = metadata(&cfg(), "fast");
        meta.insert("config".into(), json.into());
        let err = load_bytes(&serialize(&synthetic_tensors(&cfg(), 1), &meta)).unwrap_err();
        assert!(matches!(err, WeightsError::Config { .. }), "{json}: {err}");
        let _ = key;
    }
    let mut bad = cfg();
    bad.gru_kernel = 2;
    let mut meta = metadata(&cfg(), "fast");
    meta.insert("config".into(), bad.to_json());
    let err = load_bytes(&serialize(&synthetic_tensors(&cfg(), 1), &meta)).unwrap_err();
    assert!(
        matches!(&err, WeightsError::Config { key, .. } if key == "gru_kernel"),
        "{err}"
    );
}

#[test]
fn missing_and_extra_tensors_are_rejected() {
    let mut t = synthetic_tensors(&cfg(), 1);
    t.remove("upd.gru.q.bias");
    let err = load_bytes(&serialize(&t, &metadata(&cfg(), "fast"))).unwrap_err();
    assert!(
        matches!(&err, WeightsError::Missing { name, expected, .. } if name == "upd.gru.q.bias" && expected == &vec![32]),
        "{err}"
    );
    let mut t = synthetic_tensors(&cfg(), 1);
    t.insert("extra.weight".into(), (vec![2], vec![0.0, 1.0]));
    let err = load_bytes(&serialize(&t, &metadata(&cfg(), "fast"))).unwrap_err();
    assert!(
        matches!(&err, WeightsError::Unexpected { name, .. } if name == "extra.weight"),
        "{err}"
    );
}

#[test]
fn wrong_shape_names_tensor_expected_and_found() {
    let mut t = synthetic_tensors(&cfg(), 1);
    t.insert(
        "enc.head.weight".into(),
        (vec![32, 32, 3, 3], vec![0.0; 32 * 32 * 9]),
    );
    let err = load_bytes(&serialize(&t, &metadata(&cfg(), "fast"))).unwrap_err();
    let msg = err.to_string();
    assert!(
        matches!(&err, WeightsError::Shape { name, expected, found, .. }
            if name == "enc.head.weight" && expected == &vec![32, 32, 1, 1] && found == &vec![32, 32, 3, 3]),
        "{msg}"
    );
    assert!(msg.contains("test.safetensors"), "{msg}");
}

#[test]
fn non_finite_weight_is_rejected() {
    let mut t = synthetic_tensors(&cfg(), 1);
    t.get_mut("upd.head2.weight").unwrap().1[5] = f32::NAN;
    let err = load_bytes(&serialize(&t, &metadata(&cfg(), "fast"))).unwrap_err();
    assert!(
        matches!(&err, WeightsError::NonFinite { name, index: 5, .. } if name == "upd.head2.weight"),
        "{err}"
    );
}

/// Builds a file by hand: header JSON, padding to 8, data.
fn raw_file(header: &str, data: &[u8]) -> Vec<u8> {
    let mut h = header.as_bytes().to_vec();
    while !h.len().is_multiple_of(8) {
        h.push(b' ');
    }
    let mut out = (h.len() as u64).to_le_bytes().to_vec();
    out.extend_from_slice(&h);
    out.extend_from_slice(data);
    out
}

#[test]
fn wrong_dtype_is_rejected() {
    let bytes = synthetic_model_bytes(&cfg(), 1);
    let header_len = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    let text = std::str::from_utf8(&bytes[8..8 + header_len]).unwrap();
    // Re-type one tensor as I32 (same element size, so offsets stay consistent).
    let patched = text.replacen(
        r#""cost.log_scale":{"dtype":"F32""#,
        r#""cost.log_scale":{"dtype":"I32""#,
        1,
    );
    assert_ne!(patched, text, "header layout changed");
    let mut out = bytes[..8].to_vec();
    out.extend_from_slice(patched.as_bytes());
    out.extend_from_slice(&bytes[8 + header_len..]);
    let err = load_bytes(&out).unwrap_err();
    assert!(
        matches!(&err, WeightsError::Dtype { name, found, .. } if name == "cost.log_scale" && found == "I32"),
        "{err}"
    );
}

#[test]
fn misaligned_tensor_is_rejected() {
    // Header of 7 bytes + 8-byte prefix = data at offset 15: not 4-byte aligned.
    let meta = metadata(&cfg(), "x");
    let meta_json = serde_json_like(&meta);
    let header = format!(
        r#"{{"__metadata__":{meta_json},"cost.log_scale":{{"dtype":"F32","shape":[1],"data_offsets":[1,5]}}}}"#
    );
    let bytes = raw_file(&header, &[0, 0, 0, 0x20, 0x41]);
    let err = load_bytes(&bytes).unwrap_err();
    assert!(
        matches!(&err, WeightsError::Misaligned { name, .. } if name == "cost.log_scale"),
        "{err}"
    );
}

fn serde_json_like(meta: &std::collections::BTreeMap<String, String>) -> String {
    let parts: Vec<String> = meta
        .iter()
        .map(|(k, v)| format!("{:?}:{:?}", k, v))
        .collect();
    format!("{{{}}}", parts.join(","))
}

#[test]
fn truncated_files_are_errors_not_panics() {
    let bytes = synthetic_model_bytes(&cfg(), 1);
    for len in [0, 3, 8, 9, 100, bytes.len() / 2, bytes.len() - 1] {
        let err = load_bytes(&bytes[..len]).unwrap_err();
        assert!(
            matches!(
                err,
                WeightsError::Truncated { .. }
                    | WeightsError::Offsets { .. }
                    | WeightsError::Header { .. }
            ),
            "len {len}: {err}"
        );
    }
}

#[test]
fn hostile_headers_are_errors_not_panics() {
    let cases: Vec<Vec<u8>> = vec![
        u64::MAX.to_le_bytes().to_vec(),
        raw_file("not json at all", &[]),
        raw_file("[]", &[]),
        raw_file(
            r#"{"a":{"dtype":"F32","shape":[2],"data_offsets":[0,4]}}"#,
            &[0; 8],
        ),
        raw_file(
            r#"{"a":{"dtype":"F32","shape":[4294967296,4294967296,16],"data_offsets":[0,4]}}"#,
            &[0; 8],
        ),
        raw_file(
            r#"{"a":{"dtype":"F32","shape":[1],"data_offsets":[8,4]}}"#,
            &[0; 8],
        ),
        raw_file(
            r#"{"a":{"dtype":"F32","shape":[1],"data_offsets":[0,4]},"b":{"dtype":"F32","shape":[1],"data_offsets":[2,6]}}"#,
            &[0; 8],
        ),
        raw_file(
            r#"{"a":{"dtype":"WAT","shape":[1],"data_offsets":[0,4]}}"#,
            &[0; 8],
        ),
        raw_file(
            r#"{"a":{"dtype":"F32","shape":[-1],"data_offsets":[0,4]}}"#,
            &[0; 8],
        ),
        raw_file(r#"{"__metadata__":{"format":5}}"#, &[]),
        raw_file(&"[".repeat(100_000), &[]),
        raw_file("\u{0}\u{1}\u{2}", &[]),
    ];
    for (i, bytes) in cases.iter().enumerate() {
        let err = load_bytes(bytes).unwrap_err();
        let _ = err.to_string();
        let parsed = scv_kernels::parse_header(bytes, Path::new("x"));
        if i != 9 {
            assert!(parsed.is_err(), "case {i} parsed");
        }
    }
}
