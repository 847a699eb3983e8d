//! Safetensors bytes through the streamed header parser, the expected-keys validation and
//! the loader (Keep::All), never panicking.
#![no_main]
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let _ = bicmp::weights::fuzz_safetensors(data);
});
