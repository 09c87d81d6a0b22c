//! The monitor's costs: a threshold sweep over stored error traces (100
//! episodes x 100 steps, 60 thresholds x 4 debounce values), which the GUI runs
//! on every slider move, and one live monitor step on the sim tasks' model
//! size (9 joints, 256 tracked points, 128-d flow feature, lift 256; centroid
//! and motion metrics; replanning on every trigger, with each splice shape),
//! next to the path the monitor took before: the flow network written loop by
//! loop and plans by rollout.

use criterion::{BatchSize, Criterion, criterion_group};
use kubm::eval::tune::{ErrorTrace, sweep, threshold_grid};
use kubm::features::flow::{GRID_LEN, grid_from_points, points_from_grid};
use kubm::monitor::PlanSource;
use kubm::monitor::{
    BlendShape, ErrorMetric, Monitor, MonitorConfig, MonitorInput, SpliceConfig, TriggerRule,
};
use kubm::plan::flow_net::FlowNet;
use kubm::plan::{Plan, Planner};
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

/// A planner at the sim tasks' size (9 joints, 128-d flow feature, lift 256,
/// d_z 393) with a flow autoencoder of `hidden` channels for 160 px images.
/// K is a stable matrix with a well-conditioned eigenbasis, as trained
/// models without the radius projection have.
fn flow_planner(hidden: usize, rng: &mut Rng) -> (Planner, FlowNet) {
    let (d_q, d_feat, lift) = (9, 128, 256);
    let d_xi = d_q + d_feat;
    let layers = [(d_xi, 128), (128, 256), (256, lift)]
        .iter()
        .map(|&(i, o)| {
            (
                random(o, i, 1.0 / (i as f64).sqrt(), rng),
                DVector::from_element(o, 0.01),
            )
        })
        .collect();
    let d_z = d_xi + lift;
    let k = DMatrix::<f32>::identity(d_z, d_z) * 0.98 + random(d_z, d_z, 0.002, rng);
    let mut values = |n: usize, scale: f64| -> Vec<f32> {
        (0..n)
            .map(|_| (rng.uniform(-1.0, 1.0) * scale) as f32)
            .collect()
    };
    let h = hidden;
    let mut weights = std::collections::HashMap::new();
    weights.insert("encoder.0.weight", values(h * 32, 0.2));
    weights.insert("encoder.0.bias", values(h, 0.1));
    weights.insert("encoder.2.weight", values(2 * h, 0.3));
    weights.insert("encoder.2.bias", values(2, 0.1));
    weights.insert("decoder.0.weight", values(2 * h, 0.5));
    weights.insert("decoder.0.bias", values(h, 0.1));
    weights.insert("decoder.2.weight", values(h * 32, 0.2));
    weights.insert("decoder.2.bias", vec![0.5, 0.5]);
    let flow = FlowNet::from_values(|n| Ok(weights[n].clone()), h).unwrap();
    let planner =
        Planner::from_parts(d_q, d_feat, 0, 1.0, layers, k).with_flow(flow.clone(), (160.0, 160.0));
    (planner, flow)
}

/// The fast forms with every plan made whole when it is made (actions and
/// all feature rows), as the monitor planned before it left the feature rows
/// to the steps that read them.
struct Whole<'a>(&'a Planner);

impl PlanSource for Whole<'_> {
    fn d_q(&self) -> usize {
        self.0.d_q
    }
    fn observe_feature(&self, points_px: &[[f32; 2]]) -> Option<Vec<f32>> {
        self.0.observe_feature(points_px)
    }
    fn plan_from(&self, q: &[f64], feature: &[f32], goal: &[f64], horizon: usize) -> Plan {
        self.0.plan_from(q, feature, goal, horizon)
    }
    fn predicted_points(&self, feature: &[f32]) -> Option<Vec<[f32; 2]>> {
        self.0.predicted_points(feature)
    }
}

/// The monitor's path before the fast forms: flow network written loop by
/// loop, plans by the plain rollout `z <- K z`.
struct Direct<'a>(&'a Planner, &'a FlowNet);

impl PlanSource for Direct<'_> {
    fn d_q(&self) -> usize {
        self.0.d_q
    }
    fn observe_feature(&self, points_px: &[[f32; 2]]) -> Option<Vec<f32>> {
        let mut grid = vec![0.0; GRID_LEN];
        grid_from_points(points_px, 160.0, 160.0, &mut grid);
        Some(self.1.encode_direct(&grid))
    }
    fn plan_from(&self, q: &[f64], feature: &[f32], goal: &[f64], horizon: usize) -> Plan {
        let q: Vec<f32> = q.iter().map(|&v| v as f32).collect();
        let goal: Vec<f32> = goal.iter().map(|&v| v as f32).collect();
        self.0
            .plan(&self.0.behavioral_state(&q, feature, &goal), horizon)
    }
    fn predicted_points(&self, feature: &[f32]) -> Option<Vec<[f32; 2]>> {
        Some(points_from_grid(
            &self.1.decode_direct(feature),
            160.0,
            160.0,
        ))
    }
}

fn bench_monitor_step(c: &mut Criterion) {
    let mut rng = Rng::new(2);
    let hidden = 8;
    let (planner, flow_net) = flow_planner(hidden, &mut rng);
    assert!(planner.spectral().is_some(), "the bench's K must decompose");
    let frames: Vec<Vec<[f32; 2]>> = (0..101)
        .map(|t| {
            (0..256)
                .map(|k| {
                    let (gx, gy) = ((k % 16) as f64, (k / 16) as f64);
                    [
                        (40.0 + 4.0 * gx + 0.3 * t as f64 + rng.uniform(-0.5, 0.5)) as f32,
                        (40.0 + 4.0 * gy + rng.uniform(-0.5, 0.5)) as f32,
                    ]
                })
                .collect()
        })
        .collect();
    let visible: Vec<bool> = (0..256).map(|k| k % 7 != 0).collect();
    let q = vec![0.0; 9];
    let input = |t: usize| MonitorInput {
        step: t,
        q: &q,
        points_px: &frames[t],
        visible: &visible,
        feature: None,
        goal: &[],
    };
    let direct = Direct(&planner, &flow_net);
    // 100 monitored steps after the first plan (made outside the timing).
    let mut steps = |id: &str, source: &dyn PlanSource, cfg: &MonitorConfig| {
        c.bench_function(id, |b| {
            b.iter_batched_ref(
                || Monitor::start(source, cfg.clone(), &input(0)).unwrap(),
                |m| {
                    for t in 1..=100 {
                        m.step(&input(t)).unwrap();
                    }
                },
                BatchSize::SmallInput,
            )
        });
    };
    for (name, threshold) in [("no_replan", 1e9), ("replan_every_10", 0.0)] {
        let cfg = MonitorConfig {
            metric: ErrorMetric::Centroid,
            rule: TriggerRule {
                threshold,
                debounce: 1,
                cooldown_steps: 9,
            },
            horizon: 100,
            ..MonitorConfig::default()
        };
        // The motion metric keeps a window of past steps and decodes a
        // replanned plan's prediction once more: side by side with the
        // centroid on the fast path.
        let motion = MonitorConfig {
            metric: ErrorMetric::Motion,
            ..cfg.clone()
        };
        steps(
            &format!("monitor_100_steps_{name}_fast_motion"),
            &planner,
            &motion,
        );
        steps(
            &format!("monitor_100_steps_{name}_fast_motion_whole_plans"),
            &Whole(&planner),
            &motion,
        );
        if name == "replan_every_10" {
            // The splice shapes on the motion metric's replans, beside the
            // default (smooth, 10 steps) above: the least-jerk quintic, and
            // both over the 30 steps the scripts keep.
            for (shape, blend, blend_steps) in [
                ("min_jerk", BlendShape::MinJerk, 10),
                ("smooth", BlendShape::Smooth, 30),
                ("min_jerk", BlendShape::MinJerk, 30),
            ] {
                let spliced = MonitorConfig {
                    splice: SpliceConfig {
                        blend_steps,
                        blend,
                        ..SpliceConfig::default()
                    },
                    ..motion.clone()
                };
                let id =
                    format!("monitor_100_steps_{name}_fast_motion_{shape}_blend_{blend_steps}");
                steps(&id, &planner, &spliced);
            }
        }
        let whole = Whole(&planner);
        let sources: [(&str, &dyn PlanSource); 3] = [
            ("fast", &planner),
            ("fast_whole_plans", &whole),
            ("direct", &direct),
        ];
        for (path, source) in sources {
            steps(&format!("monitor_100_steps_{name}_{path}"), source, &cfg);
        }
    }
    // The parts of one step and of one replan, fast next to direct.
    let feature = planner.flow_feature(&frames[0]).unwrap();
    let mut grid = vec![0.0; GRID_LEN];
    grid_from_points(&frames[0], 160.0, 160.0, &mut grid);
    c.bench_function("flow_encode_fast", |b| b.iter(|| flow_net.encode(&grid)));
    c.bench_function("flow_encode_direct", |b| {
        b.iter(|| flow_net.encode_direct(&grid))
    });
    c.bench_function("flow_decode_fast", |b| b.iter(|| flow_net.decode(&feature)));
    c.bench_function("flow_decode_direct", |b| {
        b.iter(|| flow_net.decode_direct(&feature))
    });
    let xi = planner.behavioral_state(&[0.0; 9], &feature, &[]);
    c.bench_function("replan_100_steps_spectral", |b| {
        b.iter(|| planner.plan_fast(&xi, 100))
    });
    c.bench_function("replan_100_steps_rollout", |b| {
        b.iter(|| planner.plan(&xi, 100))
    });
    // What a replan in the monitor computes now: the latent, the actions and
    // the bound; then one block of feature rows, as a step reads them.
    c.bench_function("replan_100_steps_spectral_actions", |b| {
        b.iter(|| planner.plan_actions(&xi, 100))
    });
    c.bench_function("replan_latent", |b| b.iter(|| planner.latent(&xi)));
    c.bench_function("replan_feature_block", |b| {
        b.iter_batched_ref(
            || planner.plan_actions(&xi, 100),
            |(plan, pending)| {
                if let Some(p) = pending {
                    p.fill(plan, 10);
                }
            },
            BatchSize::SmallInput,
        )
    });
}
criterion_group!(benches, bench_sweep, bench_monitor_step);
