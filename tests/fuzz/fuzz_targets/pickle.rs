//! The pickle VM on arbitrary bytes: must return Ok or Err, never panic, hang or blow up.
#![no_main]
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let _ = bicmp::weights::fuzz_pickle(data);
});
