//! MCAP write and read speed on a 50-episode recording (5000 steps with
//! 160x160 PNG frames and 256 tracked points), side by side with the `mcap`
//! crate's bare message stream (no decoding) as the reference.

use std::collections::BTreeMap;
use std::path::Path;

use criterion::{Criterion, Throughput, criterion_group};
use kubm::recording::{ReadConfig, TopicMap, encode_recording, read_recording_bytes};
use kubm::sim::{self, SimConfig, tasks::TaskKind};

fn bench_recording(c: &mut Criterion) {
    let mut cfg = SimConfig::new(TaskKind::Relocate);
    cfg.episodes = 50;
    let episodes = sim::generate(&cfg, |_| {}).unwrap();
    let bytes = encode_recording(&episodes, &TopicMap::default(), &BTreeMap::new()).unwrap();

    let mut g = c.benchmark_group("mcap_50_episodes");
    g.sample_size(10);
    g.throughput(Throughput::Bytes(bytes.len() as u64));
    g.bench_function("write_kubm", |b| {
        b.iter(|| encode_recording(&episodes, &TopicMap::default(), &BTreeMap::new()).unwrap())
    });
    g.bench_function("read_kubm_episodes", |b| {
        b.iter(|| {
            read_recording_bytes(&bytes, Path::new("bench.mcap"), &ReadConfig::default()).unwrap()
        })
    });
    g.bench_function("read_mcap_stream_reference", |b| {
        b.iter(|| {
            let mut n = 0usize;
            for m in mcap::MessageStream::new(&bytes).unwrap() {
                n += m.unwrap().data.len();
            }
            n
        })
    });
    g.finish();
}

criterion_group!(benches, bench_recording);
