//! Opening a 1 GB recording in the viewer: the time from starting the app on
//! the file until the first episode is listed and its first camera frame is
//! decoded into a texture (the loader opens the file through its summary
//! indexes and reads episodes one at a time), next to reading the whole file
//! with `read_recording` (the reference: what the viewer did before).
//!
//! The recording (about 1 GB, 2100 episodes of 100 steps with 160x160 PNG
//! frames and 256 tracked points) is written once to the temporary folder as
//! `kubm-bench-1gb.mcap` and reused.

use std::path::PathBuf;
use std::time::{Duration, Instant};

use criterion::{Criterion, criterion_group};
use egui_kittest::Harness;
use kubm::app::{UiState, ViewerApp};
use kubm::recording::{ReadConfig, TopicMap, read_recording, write_recording};
use kubm::sim::{self, SimConfig, tasks::TaskKind};

const TARGET_BYTES: u64 = 1_000_000_000;

fn large_recording() -> PathBuf {
    let path = std::env::temp_dir().join("kubm-bench-1gb.mcap");
    if std::fs::metadata(&path).is_ok_and(|m| m.len() >= TARGET_BYTES) {
        return path;
    }
    let mut cfg = SimConfig::new(TaskKind::Relocate);
    cfg.episodes = 20;
    let base = sim::generate(&cfg, |_| {}).expect("sim");
    let per_episode =
        kubm::recording::encode_recording(&base, &TopicMap::default(), &Default::default())
            .expect("encode")
            .len() as u64
            / base.len() as u64;
    // A little over the target: per-episode sizes vary with the scene.
    let n = (TARGET_BYTES / per_episode * 102 / 100 + 1) as usize;
    // Copies of the 20 scenes, each shifted to its own time slot.
    let slot_ns = 100 * 50_000_000 + 1_000_000_000;
    let episodes: Vec<_> = (0..n)
        .map(|k| {
            let mut e = base[k % base.len()].clone();
            let shift = (k as u64) * slot_ns - (k % base.len()) as u64 * slot_ns;
            for s in &mut e.stamps_ns {
                *s += shift;
            }
            e
        })
        .collect();
    write_recording(&path, &episodes, &TopicMap::default(), &Default::default()).expect("write");
    path
}

fn bench_open(c: &mut Criterion) {
    let path = large_recording();
    let size = std::fs::metadata(&path).map_or(0, |m| m.len());
    let mut g = c.benchmark_group(format!("open_recording_{}_mb", size / 1_000_000));
    g.sample_size(10);
    g.bench_function("viewer_first_frame", |b| {
        b.iter_custom(|iters| {
            let mut total = Duration::ZERO;
            for _ in 0..iters {
                let started = Instant::now();
                let ctx = egui::Context::default();
                let app = ViewerApp::new(&ctx, UiState::default(), vec![path.clone()], None);
                let mut h = Harness::builder()
                    .with_size(egui::Vec2::new(1280.0, 800.0))
                    .build_ui_state(|ui, app: &mut ViewerApp| app.show(ui), app);
                loop {
                    h.step();
                    let shown = h.state().session().is_some_and(|s| !s.episodes.is_empty())
                        && h.state().cached_frames() > 0;
                    if shown {
                        break;
                    }
                    assert!(
                        started.elapsed() < Duration::from_secs(60),
                        "no frame after 60 s: {:?}",
                        h.state().load_error()
                    );
                }
                total += started.elapsed();
                // Dropping the app stops the loader at its next episode.
            }
            total
        })
    });
    g.bench_function("read_whole_file_reference", |b| {
        b.iter(|| {
            read_recording(&path, &ReadConfig::default())
                .expect("read")
                .episodes
                .len()
        })
    });
    g.finish();
}

criterion_group!(benches, bench_open);
