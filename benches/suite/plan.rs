//! One plan step at the paper's size (d_q 28, 128-d flow feature, lift 256, so
//! d_z = 412), amortised over a 100-step plan: the step-by-step rollout
//! `z_{t+1} = K z_t` next to the spectral form (whole plan as two matrix
//! products), for actions with features and for actions alone.

use criterion::{Criterion, Throughput, criterion_group};
use kubm::plan::spectral::SpectralPlanner;
use kubm::plan::{Plan, Planner};
use kubm::rng::Rng;
use nalgebra::{DMatrix, DVector};

const D_Q: usize = 28;
const D_FEAT: usize = 128;
const LIFT: usize = 256;
const HORIZON: usize = 100;

fn random(rows: usize, cols: usize, scale: f64, rng: &mut Rng) -> DMatrix<f32> {
    DMatrix::from_fn(rows, cols, |_, _| (rng.uniform(-1.0, 1.0) * scale) as f32)
}

fn paper_size_planner() -> Planner {
    let mut rng = Rng::new(42);
    let d_xi = D_Q + D_FEAT;
    let dims = [(d_xi, 128), (128, 256), (256, LIFT)];
    let layers = dims
        .iter()
        .map(|&(i, o)| {
            (
                random(o, i, 1.0 / (i as f64).sqrt(), &mut rng),
                DVector::from_fn(o, |_, _| 0.01),
            )
        })
        .collect();
    // A trained K sits near the identity.
    let d_z = d_xi + LIFT;
    let k = DMatrix::<f32>::identity(d_z, d_z) * 0.98 + random(d_z, d_z, 0.002, &mut rng);
    Planner::from_parts(D_Q, D_FEAT, 0, 1.0, layers, k)
}

fn bench_plan(c: &mut Criterion) {
    let planner = paper_size_planner();
    let xi0: Vec<f32> = (0..D_Q + D_FEAT).map(|i| (i as f32 * 0.37).sin()).collect();
    let z0 = planner.latent(&xi0);
    let with_features = SpectralPlanner::from_planner(&planner).unwrap();
    let actions_only = SpectralPlanner::new(planner.koopman(), D_Q, 0, 1.0).unwrap();

    let mut g = c.benchmark_group("plan_100_steps_d_z_412");
    g.throughput(Throughput::Elements(HORIZON as u64));
    let mut plan = Plan::default();
    let mut scratch = planner.scratch();
    g.bench_function("rollout_K_z", |b| {
        b.iter(|| planner.rollout_into(&z0, HORIZON, &mut plan, &mut scratch))
    });
    g.bench_function("spectral_actions_and_features", |b| {
        b.iter(|| with_features.plan(&z0, HORIZON))
    });
    g.bench_function("spectral_actions_only", |b| {
        b.iter(|| actions_only.plan(&z0, HORIZON))
    });
    g.bench_function("encode_initial_state", |b| b.iter(|| planner.latent(&xi0)));
    g.finish();
}

criterion_group!(benches, bench_plan);
