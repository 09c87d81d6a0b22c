//! Any bytes opened through the summary indexes must give episodes, "not
//! indexed" or an error, never a panic, an abort or an unbounded allocation.
#![no_main]

use libfuzzer_sys::fuzz_target;
use std::path::Path;

fuzz_target!(|data: &[u8]| {
    let cfg = kubm::recording::ReadConfig::default();
    let cursor = std::io::Cursor::new(data);
    if let Ok(Some(mut rec)) =
        kubm::recording::IndexedRecording::from_reader(cursor, Path::new("fuzz.mcap"), &cfg)
    {
        for i in 0..rec.len().min(4) {
            if let Ok(e) = rec.episode(i) {
                assert!(e.validate().is_ok());
            }
        }
    }
});
