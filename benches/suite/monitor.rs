//! The monitor's costs: a threshold sweep over stored error traces (100
//! episodes x 100 steps, 60 thresholds x 4 debounce values), which the GUI runs
//! on every slider move, and one live monitor step on the sim tasks' model
//! size (9 joints, 128-d flow feature, lift 256; cosine metric on a given
//! feature, replanning on every trigger).

use criterion::{Criterion, criterion_group};
use kubm::eval::tune::{ErrorTrace, sweep, threshold_grid};
use kubm::monitor::{ErrorMetric, Monitor, MonitorConfig, MonitorInput, TriggerRule};
use kubm::plan::Planner;
use kubm::rng::Rng;
use nalgebra::{DMatrix, DVector};

fn traces(n: usize, steps: usize, perturbed: bool, rng: &mut Rng) -> Vec<ErrorTrace> {
    (0..n)
        .map(|_| {
            let p = 15;
            let errors = (0..steps)
                .map(|t| {
                    let base = 0.1 * t as f64 + rng.uniform(0.0, 2.0);
                    let jump = if perturbed && t >= p { 10.0 } else { 0.0 };
                    if (40..45).contains(&t) {
                        None
                    } else {
                        Some(base + jump)
                    }
                })
                .collect();
            ErrorTrace {
                errors,
                event_step: perturbed.then_some(p),
            }
        })
        .collect()
}

fn bench_sweep(c: &mut Criterion) {
    let mut rng = Rng::new(1);
    let nominal = traces(50, 100, false, &mut rng);
    let perturbed = traces(50, 100, true, &mut rng);
    let all: Vec<ErrorTrace> = nominal.iter().chain(&perturbed).cloned().collect();
    let grid = threshold_grid(&all, 60);
    c.bench_function("tune_sweep_100eps_60thr_4deb", |b| {
        b.iter(|| sweep(&nominal, &perturbed, &grid, &[1, 2, 3, 5], 10))
    });
}

fn random(rows: usize, cols: usize, scale: f64, rng: &mut Rng) -> DMatrix<f32> {
    DMatrix::from_fn(rows, cols, |_, _| (rng.uniform(-1.0, 1.0) * scale) as f32)
}

fn bench_monitor_step(c: &mut Criterion) {
    let (d_q, d_feat, lift) = (9, 128, 256);
    let mut rng = Rng::new(2);
    let d_xi = d_q + d_feat;
    let layers = [(d_xi, 128), (128, 256), (256, lift)]
        .iter()
        .map(|&(i, o)| {
            (
                random(o, i, 1.0 / (i as f64).sqrt(), &mut rng),
                DVector::from_element(o, 0.01),
            )
        })
        .collect();
    let d_z = d_xi + lift;
    let k = DMatrix::<f32>::identity(d_z, d_z) * 0.98 + random(d_z, d_z, 0.002, &mut rng);
    let planner = Planner::from_parts(d_q, d_feat, 0, 1.0, layers, k);
    let features: Vec<Vec<f32>> = (0..100)
        .map(|_| (0..d_feat).map(|_| rng.uniform(0.0, 1.0) as f32).collect())
        .collect();
    let q = vec![0.0; d_q];
    let input = |t: usize| MonitorInput {
        step: t,
        q: &q,
        points_px: &[],
        visible: &[],
        feature: Some(&features[t]),
        goal: &[],
    };
    for (name, threshold) in [
        ("monitor_step_no_replan", 10.0),
        ("monitor_step_replan_every_10", 0.0),
    ] {
        let cfg = MonitorConfig {
            metric: ErrorMetric::Cosine,
            rule: TriggerRule {
                threshold,
                debounce: 1,
                cooldown_steps: 9,
            },
            horizon: 100,
            ..MonitorConfig::default()
        };
        c.bench_function(name, |b| {
            b.iter(|| {
                let mut m = Monitor::start(&planner, cfg.clone(), &input(0)).unwrap();
                for t in 0..100 {
                    m.step(&input(t)).unwrap();
                }
                m.into_trace().replans.len()
            })
        });
    }
}

criterion_group!(benches, bench_sweep, bench_monitor_step);
