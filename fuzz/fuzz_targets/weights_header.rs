//! The safetensors header parser and the full model validation on arbitrary bytes: every input
//! must give `Ok` or an error, never a panic, and an accepted header must describe byte ranges
//! inside the input.
#![no_main]

use std::path::Path;

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    if let Ok(header) = scv_kernels::parse_header(data, Path::new("fuzz")) {
        let data_len = data.len() as u64 - header.data_start;
        for t in &header.tensors {
            assert!(t.begin <= t.end && t.end <= data_len);
        }
    }
    if let Ok(model) = scv_kernels::Model::from_bytes(data, "fuzz") {
        for name in model.tensor_names() {
            assert!(model.tensor(name).is_some());
        }
    }
});
