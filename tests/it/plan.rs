//! Planning: the runtime planner (nalgebra, no candle) reproduces the trained
//! model's latent and rollout.

use crate::common;

use candle_core::{DType, Device, Tensor};
use candle_nn::VarBuilder;
use kubm::model::{FeatureSource, Kubm, ModelMeta, TrainConfig, load_model, save_model};
use kubm::plan::Planner;
use kubm::recording::Episode;
use kubm::sim::tasks::TaskKind;

fn trained_model_dir(features: FeatureSource) -> (tempfile::TempDir, Vec<Episode>) {
    let mut cfg = kubm::sim::SimConfig::new(TaskKind::Open);
    cfg.episodes = 3;
    cfg.steps = 25;
    cfg.render = false;
    let mut eps = kubm::sim::generate(&cfg, |_| {}).unwrap();
    for e in &mut eps {
        e.features = Some(common::with_features(e.clone(), 3).features.unwrap());
    }
    let refs: Vec<&Episode> = eps.iter().collect();
    let mut tc = TrainConfig {
        features,
        ..TrainConfig::default()
    };
    tc.kubm.hidden = vec![16];
    tc.kubm.lift_dim = 12;
    tc.kubm.horizon = 4;
    tc.kubm.epochs = 3;
    tc.kubm.identity_init = false;
    // The trained K: these tests are about planning from it.
    tc.kubm.koopman_refit = kubm::model::RefitMode::Off;
    tc.flow_ae.epochs = 2;
    tc.flow_ae.must_beat_mean_frame = false;
    let out = kubm::model::train(&refs, &[], &tc, |_| {}).unwrap();
    let d_xi = out.d_q + out.d_feat + out.d_goal;
    let meta = ModelMeta {
        format: kubm::model::checkpoint::MODEL_FORMAT,
        kubm_version: "test".into(),
        seed: 0,
        features,
        kubm: tc.kubm.clone(),
        flow_ae: (features == FeatureSource::Flow).then(|| tc.flow_ae.clone()),
        d_q: out.d_q,
        d_feat: out.d_feat,
        d_goal: out.d_goal,
        d_xi,
        d_z: tc.kubm.d_z(d_xi),
        scale: out.scale,
        image_width_px: Some(160),
        image_height_px: Some(160),
        joint_names: eps[0].meta.joints.iter().map(|j| j.name.clone()).collect(),
        task: "open".into(),
        dt_secs: 0.05,
        trained_on: vec![],
        command: String::new(),
        epochs_done: 3,
        final_train_loss: None,
        final_val_loss: None,
        selected_epoch: None,
        flow_ae_final_mse: None,
        flow_ae_baseline_mse: None,
        koopman_refit: None,
        koopman_selection: None,
    };
    let dir = tempfile::tempdir().unwrap();
    save_model(dir.path(), &out, &meta).unwrap();
    (dir, eps)
}

#[test]
fn planner_matches_the_candle_model() {
    let (dir, eps) = trained_model_dir(FeatureSource::External);
    let m = load_model(dir.path()).unwrap();
    let planner = Planner::from_model(&m).unwrap();
    let xi0 = kubm::plan::initial_state(&m.meta, &planner, &eps[1]).unwrap();
    assert_eq!(xi0.len(), 9 + 3);
    let z = planner.latent(&xi0);

    // The same model through candle.
    let vm = candle_nn::VarMap::new();
    for (k, v) in &m.kubm {
        kubm::features::init::insert(&vm, k, v.clone()).unwrap();
    }
    let model = Kubm::new(
        m.meta.d_xi,
        &m.meta.kubm,
        VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu),
    )
    .unwrap();
    let xi_t = Tensor::from_slice(&xi0, (1, xi0.len()), &Device::Cpu).unwrap();
    let zc = model
        .latent(&xi_t)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1::<f32>()
        .unwrap();
    for (a, b) in z.iter().zip(&zc) {
        assert!((a - b).abs() < 1e-5 * b.abs().max(1.0), "latent {a} vs {b}");
    }
    let horizon = 30;
    let plan = planner.plan(&xi0, horizon);
    assert_eq!(plan.actions.len(), horizon * 9);
    let kt = model.koopman().t().unwrap();
    let mut zt = model.latent(&xi_t).unwrap();
    for t in 0..horizon {
        zt = zt.matmul(&kt).unwrap();
        let v = zt.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        for (j, (&a, &b)) in plan.action(t).iter().zip(&v[..9]).enumerate() {
            assert!(
                (a - b).abs() < 1e-4 * b.abs().max(1.0),
                "step {t} joint {j}: {a} vs {b}"
            );
        }
        for (&a, &b) in plan.feature(t).iter().zip(&v[9..12]) {
            assert!((a - b / planner.scale).abs() < 1e-4 * (b / planner.scale).abs().max(1.0));
        }
    }
}

#[test]
fn flow_models_encode_and_decode_points() {
    let (dir, eps) = trained_model_dir(FeatureSource::Flow);
    let m = load_model(dir.path()).unwrap();
    assert!(m.flow_ae.is_some());
    let planner = Planner::from_model(&m).unwrap();
    let pts = eps[0].tracks.as_ref().unwrap().points_at(0);
    let f = planner.flow_feature(pts).unwrap();
    assert_eq!(f.len(), 128);
    let back = planner.decode_points(&f).unwrap();
    assert_eq!(back.len(), 256);
    let xi0 = kubm::plan::initial_state(&m.meta, &planner, &eps[0]).unwrap();
    assert_eq!(xi0.len(), 9 + 128);
    let plan = planner.plan(&xi0, 10);
    assert!(
        plan.actions
            .iter()
            .chain(&plan.features)
            .all(|v| v.is_finite())
    );
    // A model without the flow weights is refused by name.
    std::fs::remove_file(dir.path().join("flow_ae.safetensors")).unwrap();
    let e = load_model(dir.path()).unwrap_err().to_string();
    assert!(e.contains("flow_ae.safetensors"), "{e}");
}

#[test]
fn rollout_into_reuses_its_buffers() {
    let (dir, eps) = trained_model_dir(FeatureSource::External);
    let m = load_model(dir.path()).unwrap();
    let planner = Planner::from_model(&m).unwrap();
    let xi0 = kubm::plan::initial_state(&m.meta, &planner, &eps[0]).unwrap();
    let z0 = planner.latent(&xi0);
    let mut plan = kubm::plan::Plan::default();
    let mut scratch = planner.scratch();
    planner.rollout_into(&z0, 50, &mut plan, &mut scratch);
    let ptr = plan.actions.as_ptr();
    let first = plan.clone();
    planner.rollout_into(&z0, 50, &mut plan, &mut scratch);
    assert_eq!(
        plan.actions.as_ptr(),
        ptr,
        "no reallocation for the same horizon"
    );
    assert_eq!(plan, first);
}

#[test]
fn spectral_form_agrees_with_the_rollout() {
    let (dir, eps) = trained_model_dir(FeatureSource::External);
    let m = load_model(dir.path()).unwrap();
    let planner = Planner::from_model(&m).unwrap();
    let spectral = kubm::plan::spectral::SpectralPlanner::from_planner(&planner).unwrap();
    let xi0 = kubm::plan::initial_state(&m.meta, &planner, &eps[2]).unwrap();
    let z0 = planner.latent(&xi0);
    let horizon = 60;
    let rollout = planner.plan(&xi0, horizon);
    let batch = spectral.plan(&z0, horizon);
    let coeffs = spectral.coefficients(&z0);
    let mut a = vec![0.0; 9];
    let mut f = vec![0.0; 3];
    let mut worst = 0.0f32;
    for t in 0..horizon {
        spectral.at(&coeffs, t + 1, &mut a, &mut f);
        for ((&r, &b), &d) in rollout.action(t).iter().zip(batch.action(t)).zip(&a) {
            let tol = 1e-3 * r.abs().max(1.0);
            worst = worst.max((r - b).abs()).max((r - d).abs());
            assert!(
                (r - b).abs() < tol && (r - d).abs() < tol,
                "step {t}: rollout {r}, batch {b}, direct {d}"
            );
        }
        for ((&r, &b), &d) in rollout.feature(t).iter().zip(batch.feature(t)).zip(&f) {
            let tol = 1e-3 * r.abs().max(1.0);
            assert!(
                (r - b).abs() < tol && (r - d).abs() < tol,
                "feature at step {t}: {r}, {b}, {d}"
            );
        }
    }
    assert!(worst < 1e-3, "{worst}");
    // The spectral radius is the largest eigenvalue modulus.
    let rho = spectral
        .eigenvalues()
        .iter()
        .map(|c| c.norm())
        .fold(0.0, f64::max);
    let k = Tensor::from_slice(
        planner.koopman().transpose().as_slice(),
        (m.meta.d_z, m.meta.d_z),
        &Device::Cpu,
    )
    .unwrap();
    let rho2 = kubm::model::train::spectral_radius(&k).unwrap();
    assert!((rho - rho2).abs() < 1e-9, "{rho} vs {rho2}");
}

#[test]
fn monitor_plans_in_the_eigenbasis_only_when_it_reproduces_the_rollout() {
    let (dir, eps) = trained_model_dir(FeatureSource::External);
    let m = load_model(dir.path()).unwrap();
    let planner = Planner::from_model(&m).unwrap();
    let xi0 = kubm::plan::initial_state(&m.meta, &planner, &eps[1]).unwrap();
    assert!(planner.spectral().is_some());
    let mismatch = planner.spectral_mismatch().unwrap();
    assert!(mismatch <= kubm::plan::SPECTRAL_TOLERANCE, "{mismatch}");
    let (slow, fast) = (planner.plan(&xi0, 150), planner.plan_fast(&xi0, 150));
    let scale = slow.actions.iter().fold(1.0f32, |m, v| m.max(v.abs()));
    for (a, b) in slow
        .actions
        .iter()
        .chain(&slow.features)
        .zip(fast.actions.iter().chain(&fast.features))
    {
        assert!((a - b).abs() <= 1e-3 * scale, "{a} vs {b}");
    }
    assert_ne!(slow, fast, "the fast plan must come from the eigenbasis");

    // K with a Jordan block (eigenvalue 0.99 twice, one eigenvector): no
    // eigenbasis can reproduce its rollout, so plans come from the rollout.
    let d = 4;
    let mut k = nalgebra::DMatrix::<f32>::identity(d, d) * 0.99;
    k[(0, 1)] = 1.0;
    k[(2, 3)] = 0.5;
    k[(3, 3)] = 0.9;
    let layers = vec![(
        nalgebra::DMatrix::from_element(1, 3, 0.1),
        nalgebra::DVector::from_element(1, 0.2),
    )];
    let jordan = Planner::from_parts(2, 1, 0, 1.0, layers, k);
    assert!(jordan.spectral().is_none());
    let xi = [0.3, -0.2, 0.5];
    assert!(
        jordan
            .spectral_mismatch()
            .is_none_or(|m| m > kubm::plan::SPECTRAL_TOLERANCE)
    );
    assert_eq!(jordan.plan_fast(&xi, 80), jordan.plan(&xi, 80));
}

#[test]
fn mode_sizes_follow_each_eigenvalue() {
    // K = diag(0.9, 1.05) with a rotation by 0.3 rad scaled by 0.98: every
    // coordinate is read out (2 actions, 2 features, scale 1), so each mode's
    // part of z_t is its own block of z_0 times |lambda|^t.
    let (c, s) = (0.98f32 * 0.3f32.cos(), 0.98f32 * 0.3f32.sin());
    let k = nalgebra::DMatrix::from_row_slice(
        4,
        4,
        &[
            0.9, 0.0, 0.0, 0.0, //
            0.0, 1.05, 0.0, 0.0, //
            0.0, 0.0, c, -s, //
            0.0, 0.0, s, c,
        ],
    );
    let spectral = kubm::plan::spectral::SpectralPlanner::new(&k, 2, 2, 1.0).unwrap();
    let z0 = nalgebra::DVector::from_vec(vec![1.0, 2.0, 0.3, 0.4]);
    let horizon = 20;
    let modes = spectral.mode_sizes(&z0, horizon);
    assert_eq!(modes.len(), 3, "two real modes and one pair");
    for m in &modes {
        assert_eq!(m.size.len(), horizon + 1);
    }
    // Largest at the end first: the growing mode, then the pair, then the decaying one.
    let r = |m: &kubm::plan::spectral::ModeSize| m.eigenvalue.norm();
    assert!(
        (r(&modes[0]) - 1.05).abs() < 1e-6,
        "{:?}",
        modes[0].eigenvalue
    );
    assert!(
        (r(&modes[1]) - 0.98).abs() < 1e-6,
        "{:?}",
        modes[1].eigenvalue
    );
    assert!(
        (r(&modes[2]) - 0.9).abs() < 1e-6,
        "{:?}",
        modes[2].eigenvalue
    );
    for t in 0..=horizon {
        let want = [
            2.0 * 1.05f64.powi(t as i32),
            0.5 * 0.98f64.powi(t as i32),
            0.9f64.powi(t as i32),
        ];
        for (m, w) in modes.iter().zip(want) {
            assert!(
                (m.size[t] - w).abs() < 1e-4 * w.max(1.0),
                "step {t}: {} vs {w}",
                m.size[t]
            );
        }
    }
}

/// A plan made with its actions only: the actions are the spectral plan's,
/// the features NaN until filled, each fill computes the row read and the
/// unfilled ones after it up to a block, and the completed plan is the
/// spectral plan to the bit. The eigenvalues' bound vouches for a stable K
/// and not for one that overflows.
#[test]
fn feature_rows_are_computed_when_read() {
    use kubm::plan::spectral::FEATURE_BLOCK;
    let (dir, eps) = trained_model_dir(FeatureSource::External);
    let m = load_model(dir.path()).unwrap();
    let planner = Planner::from_model(&m).unwrap();
    let xi0 = kubm::plan::initial_state(&m.meta, &planner, &eps[1]).unwrap();
    let whole = planner.plan_fast(&xi0, 50);
    let (mut plan, pending) = planner.plan_actions(&xi0, 50);
    let mut pending = pending.expect("the model plans in its eigenbasis");
    assert_eq!(plan.actions, whole.actions);
    assert!(plan.features.iter().all(|v| v.is_nan()));
    assert!(pending.bounded());
    let d = plan.d_feat;
    let filled = |p: &kubm::plan::Plan| -> Vec<usize> {
        (0..p.horizon)
            .filter(|&t| p.feature(t).iter().all(|v| v.is_finite()))
            .collect()
    };
    pending.fill(&mut plan, 5);
    assert_eq!(filled(&plan), (5..5 + FEATURE_BLOCK).collect::<Vec<_>>());
    pending.fill(&mut plan, 3);
    let mut want: Vec<usize> = (3..5 + FEATURE_BLOCK).collect();
    assert_eq!(filled(&plan), want, "a fill stops at the next filled row");
    pending.fill(&mut plan, 49);
    want.push(49);
    assert_eq!(filled(&plan), want, "and at the plan's end");
    assert_eq!(plan.feature(6), &whole.features[6 * d..7 * d]);
    assert!(!pending.is_complete());
    pending.complete(&mut plan);
    assert!(pending.is_complete());
    assert_eq!(plan, whole);

    // Eigenvalue 1.5 over 300 steps: 1.5^300 is 1e52, past f32.
    let k = nalgebra::DMatrix::<f32>::from_diagonal(&nalgebra::DVector::from_vec(vec![
        1.5, 0.5, 0.9, 0.2,
    ]));
    let layers = vec![(
        nalgebra::DMatrix::from_element(1, 3, 0.1),
        nalgebra::DVector::from_element(1, 0.2),
    )];
    let growing = Planner::from_parts(2, 1, 0, 1.0, layers, k);
    let xi = [0.3, -0.2, 0.5];
    let (_, short) = growing.plan_actions(&xi, 50);
    assert!(short.unwrap().bounded(), "1.5^50 is 6e8");
    let (mut plan, long) = growing.plan_actions(&xi, 300);
    let mut long = long.unwrap();
    assert!(!long.bounded());
    long.complete(&mut plan);
    assert!(plan.check_finite().is_err());
}
