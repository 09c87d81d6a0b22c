//! Any bytes `kubm serve` is given as a recording must transcode to an
//! uncompressed MCAP or give an error, never a panic, an abort or an
//! unbounded allocation; a recording the reader reads must read back from
//! its transcoded copy as the same episodes and stored runs.
#![no_main]

use libfuzzer_sys::fuzz_target;
use std::path::Path;

fuzz_target!(|data: &[u8]| {
    let path = Path::new("fuzz.mcap");
    let Ok(copy) = kubm::recording::transcode::uncompressed_mcap(data, path) else {
        return;
    };
    let cfg = kubm::recording::ReadConfig::default();
    if let Ok(rec) = kubm::recording::read_recording_bytes(data, path, &cfg) {
        let back = kubm::recording::read_recording_bytes(&copy, path, &cfg)
            .expect("the transcoded copy of a readable recording reads");
        assert_eq!(back.episodes, rec.episodes);
        assert_eq!(back.runs, rec.runs);
    }
});
