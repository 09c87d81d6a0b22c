//! Generation speed of the built-in simulator: 50 episodes of 100 steps, with
//! and without rendered frames, per task.

use criterion::{Criterion, criterion_group};
use kubm::sim::{self, SimConfig, tasks::TaskKind};

fn bench_generate(c: &mut Criterion) {
    let mut g = c.benchmark_group("sim_generate_50x100");
    g.sample_size(10);
    for task in TaskKind::ALL {
        for render in [true, false] {
            let mut cfg = SimConfig::new(task);
            cfg.episodes = 50;
            cfg.steps = 100;
            cfg.render = render;
            let name = format!(
                "{}/{}",
                task.name(),
                if render { "frames" } else { "no_frames" }
            );
            g.bench_function(name, |b| b.iter(|| sim::generate(&cfg, |_| {}).unwrap()));
        }
    }
    g.finish();
}

criterion_group!(benches, bench_generate);
