//! Torch zip checkpoints on arbitrary bytes, end to end (zip, pickle, state dict, every
//! tensor's data). The first input byte chooses the mode: odd bytes wrap the rest as
//! `archive/data.pkl` in a valid zip (so mutations reach the pickle past the zip CRC) with
//! two small storages; even bytes feed the rest as the raw file.
#![no_main]
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let Some((&mode, rest)) = data.split_first() else { return };
    if mode & 1 == 1 {
        let storages: [(&str, &[u8]); 2] = [("0", &[0u8; 64]), ("1", &[1u8; 16])];
        let bytes = bicmp::weights::fuzz_wrap_pickle(rest, &storages);
        let _ = bicmp::weights::fuzz_pth(&bytes);
    } else {
        let _ = bicmp::weights::fuzz_pth(rest);
    }
});
