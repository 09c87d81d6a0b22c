//! Any bytes given to the recording reader must give episodes or an error, never
//! a panic, an abort or an unbounded allocation.
#![no_main]

use libfuzzer_sys::fuzz_target;
use std::path::Path;

fuzz_target!(|data: &[u8]| {
    let cfg = kubm::recording::ReadConfig::default();
    if let Ok(rec) = kubm::recording::read_recording_bytes(data, Path::new("fuzz.mcap"), &cfg) {
        for e in &rec.episodes {
            assert!(e.validate().is_ok());
        }
    }
});
