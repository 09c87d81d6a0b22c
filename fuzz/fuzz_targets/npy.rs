//! Any bytes given to the .npy / .npz readers must give an array or an error.
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    if let Ok(a) = kubm::recording::npy::parse_npy(data) {
        assert_eq!(a.data.len(), a.shape.iter().product::<usize>());
    }
    let _ = kubm::recording::npy::npz_member(data, "tracks");
});
