//! K-UBM: the modified data set, the multi-step loss, the training recipe,
//! divergence handling and checkpoints.

use crate::common;

use candle_core::{DType, Device, Tensor};
use candle_nn::VarBuilder;
use kubm::model::dataset::DemoSet;
use kubm::model::kubm::KOOPMAN_NAME;
use kubm::model::train::clip_grad_norm;
use kubm::model::{
    FeatureSource, Kubm, KubmConfig, ModelMeta, TrainConfig, TrainOutcome, load_model, save_model,
};
use kubm::recording::Episode;
use kubm::sim::tasks::TaskKind;

/// Episodes with a small external feature so tests train fast.
fn external_episodes(n: usize, steps: usize) -> Vec<Episode> {
    common::small_episodes(TaskKind::Relocate, n, steps)
        .into_iter()
        .map(|mut e| {
            let mut f = kubm::recording::Series::new(4);
            let tr = e.tracks.clone().unwrap();
            for t in 0..e.len() {
                let c = tr.points_at(t).iter().fold([0.0f64; 2], |acc, p| {
                    [acc[0] + p[0] as f64, acc[1] + p[1] as f64]
                });
                let n = tr.n_points as f64;
                f.push(&[
                    c[0] / n / 64.0,
                    c[1] / n / 64.0,
                    (t as f64 * 0.1).sin(),
                    1.0,
                ]);
            }
            e.features = Some(f);
            e
        })
        .collect()
}

fn small_cfg() -> TrainConfig {
    let mut cfg = TrainConfig {
        features: FeatureSource::External,
        ..TrainConfig::default()
    };
    cfg.kubm.hidden = vec![16, 16];
    cfg.kubm.lift_dim = 8;
    cfg.kubm.horizon = 5;
    cfg.kubm.epochs = 8;
    cfg.kubm.batch_size = 16;
    cfg.kubm.lr_lift = 3e-3;
    cfg.kubm.lr_koopman = 3e-4;
    cfg
}

#[test]
fn modified_data_set_prepends_q0_and_duplicates_the_first_frame() {
    let eps = external_episodes(2, 10);
    let refs: Vec<&Episode> = eps.iter().collect();
    let set = DemoSet::from_episodes(&refs, FeatureSource::External, None).unwrap();
    assert_eq!((set.d_q, set.d_feat, set.d_goal), (9, 4, 2));
    let d = &set.demos[0];
    assert_eq!(d.steps, 11);
    let q0: Vec<f32> = eps[0].q.row(0).iter().map(|&x| x as f32).collect();
    let a0: Vec<f32> = eps[0].a.row(0).iter().map(|&x| x as f32).collect();
    assert_eq!(&d.actions[..9], &q0[..]);
    assert_eq!(&d.actions[9..18], &a0[..]);
    let dv = set.d_v();
    assert_eq!(
        d.visual[..dv],
        d.visual[dv..2 * dv],
        "first frame duplicated"
    );
    let goal: Vec<f32> = eps[0]
        .meta
        .goal
        .as_ref()
        .unwrap()
        .iter()
        .map(|&g| g as f32)
        .collect();
    assert_eq!(&d.visual[4..6], &goal[..]);
    // Windows of H + 1 = 4 states: 11 - 3 = 8 per demo.
    let (count, data) = set.windows(1.0, 3);
    assert_eq!(count, 16);
    assert_eq!(data.len(), 16 * 4 * set.d_xi());
    // Scale: mean action norm over mean visual norm.
    let s = set.scale();
    let mut na = 0.0;
    let mut nv = 0.0;
    for d in &set.demos {
        for t in 0..d.steps {
            na += d.actions[t * 9..(t + 1) * 9]
                .iter()
                .map(|&x| (x as f64).powi(2))
                .sum::<f64>()
                .sqrt();
            nv += d.visual[t * dv..(t + 1) * dv]
                .iter()
                .map(|&x| (x as f64).powi(2))
                .sum::<f64>()
                .sqrt();
        }
    }
    assert!((s - na / nv).abs() < 1e-12);
}

#[test]
fn loss_is_the_sum_over_steps_of_squared_latent_errors() {
    let cfg = KubmConfig {
        hidden: vec![5],
        lift_dim: 3,
        identity_init: false,
        ..KubmConfig::default()
    };
    let d_xi = 4;
    let map = Kubm::init(d_xi, &cfg, 1).unwrap();
    let model = Kubm::new(
        d_xi,
        &cfg,
        VarBuilder::from_varmap(&map, DType::F32, &Device::Cpu),
    )
    .unwrap();
    let (b, len) = (2, 4);
    let w: Vec<f32> = (0..b * len * d_xi)
        .map(|i| ((i * 13) % 7) as f32 * 0.1 - 0.3)
        .collect();
    let windows = Tensor::from_slice(&w, (b, len, d_xi), &Device::Cpu).unwrap();
    let loss = model
        .loss(&windows, false)
        .unwrap()
        .to_scalar::<f32>()
        .unwrap() as f64;

    // The same by hand in f64 with nalgebra.
    let z = model
        .latent(&windows.reshape((b * len, d_xi)).unwrap())
        .unwrap()
        .to_vec2::<f32>()
        .unwrap();
    let k = model.koopman().to_vec2::<f32>().unwrap();
    let d_z = d_xi + 3;
    let km = nalgebra::DMatrix::from_fn(d_z, d_z, |i, j| k[i][j] as f64);
    let mut expect = 0.0;
    for w in 0..b {
        let mut pred = nalgebra::DVector::from_fn(d_z, |i, _| z[w * len][i] as f64);
        for l in 1..len {
            pred = &km * pred;
            let target = nalgebra::DVector::from_fn(d_z, |i, _| z[w * len + l][i] as f64);
            expect += (&pred - target).norm_squared();
        }
    }
    expect /= b as f64;
    assert!(
        (loss - expect).abs() < 1e-4 * expect.max(1.0),
        "{loss} vs {expect}"
    );
}

/// The loss and its gradients by plain autodiff over elementary candle ops
/// (broadcast bias add, ReLU, the chain of products): the reference the fused
/// operations must reproduce.
fn autodiff_loss(
    map: &candle_nn::VarMap,
    cfg: &KubmConfig,
    windows: &Tensor,
    stop: bool,
    weights: Option<&Tensor>,
) -> Tensor {
    let data = map.data().lock().unwrap();
    let get = |n: &str| data[n].as_tensor().clone();
    let (b, len, d) = windows.dims3().unwrap();
    let xi = windows.reshape((b * len, d)).unwrap();
    let mut x = xi.clone();
    let names = cfg.layer_names();
    for (i, name) in names.iter().enumerate() {
        let w = get(&format!("{name}.weight"));
        let bias = get(&format!("{name}.bias"));
        x = x
            .matmul(&w.t().unwrap())
            .unwrap()
            .broadcast_add(&bias)
            .unwrap();
        if i + 1 < names.len() {
            x = x.relu().unwrap();
        }
    }
    let z = Tensor::cat(&[&xi, &x], 1)
        .unwrap()
        .reshape((b, len, ()))
        .unwrap();
    let kt = get(KOOPMAN_NAME).t().unwrap();
    let mut pred = z.narrow(1, 0, 1).unwrap().squeeze(1).unwrap();
    let mut total = Tensor::zeros((), DType::F32, &Device::Cpu).unwrap();
    for l in 1..len {
        pred = pred.matmul(&kt).unwrap();
        let mut target = z.narrow(1, l, 1).unwrap().squeeze(1).unwrap();
        if stop {
            target = target.detach();
        }
        let mut sq = pred.sub(&target).unwrap().sqr().unwrap();
        if let Some(w) = weights {
            sq = sq.broadcast_mul(w).unwrap();
        }
        total = (total + sq.sum_all().unwrap()).unwrap();
    }
    (total / b as f64).unwrap()
}

#[test]
fn fused_loss_and_layers_match_plain_autodiff() {
    let cfg = KubmConfig {
        hidden: vec![6, 5],
        lift_dim: 3,
        identity_init: false,
        ..KubmConfig::default()
    };
    let d_xi = 4;
    let map = Kubm::init(d_xi, &cfg, 3).unwrap();
    let (b, len) = (3, 5);
    let w: Vec<f32> = (0..b * len * d_xi)
        .map(|i| ((i * 17) % 11) as f32 * 0.15 - 0.7)
        .collect();
    let windows = Tensor::from_slice(&w, (b, len, d_xi), &Device::Cpu).unwrap();
    // The first 2 coordinates are actions; with `action_weight` 7.5 they count 7.5 times.
    let d_z = cfg.d_z(d_xi);
    let weights = Tensor::from_vec(
        (0..d_z).map(|i| if i < 2 { 7.5f32 } else { 1.0 }).collect(),
        d_z,
        &Device::Cpu,
    )
    .unwrap();
    for (stop, action_weight) in [(false, 1.0), (true, 1.0), (false, 7.5), (true, 7.5)] {
        let model = Kubm::new(
            d_xi,
            &cfg,
            VarBuilder::from_varmap(&map, DType::F32, &Device::Cpu),
        )
        .unwrap()
        .with_action_weight(2, action_weight)
        .unwrap();
        let fused = model.loss(&windows, stop).unwrap();
        let plain = autodiff_loss(
            &map,
            &cfg,
            &windows,
            stop,
            (action_weight != 1.0).then_some(&weights),
        );
        let (lf, lp) = (
            fused.to_scalar::<f32>().unwrap(),
            plain.to_scalar::<f32>().unwrap(),
        );
        assert!((lf - lp).abs() <= 1e-5 * lp.abs().max(1.0), "{lf} vs {lp}");
        let (gf, gp) = (fused.backward().unwrap(), plain.backward().unwrap());
        for var in map.all_vars() {
            let a = gf.get(&var).expect("fused gradient").flatten_all().unwrap();
            let e = gp
                .get(&var)
                .expect("autodiff gradient")
                .flatten_all()
                .unwrap();
            let diff = (&a - &e)
                .unwrap()
                .abs()
                .unwrap()
                .max(0)
                .unwrap()
                .to_scalar::<f32>()
                .unwrap();
            let scale = e
                .abs()
                .unwrap()
                .max(0)
                .unwrap()
                .to_scalar::<f32>()
                .unwrap()
                .max(1e-3);
            assert!(
                diff <= 1e-4 * scale,
                "stop {stop}: gradient off by {diff} (scale {scale})"
            );
        }
    }
}

/// The largest difference between two equally long slices, over the largest
/// magnitude in `want` (at least 1e-3).
fn relative_gap(got: &[f32], want: &[f32]) -> f32 {
    assert_eq!(got.len(), want.len());
    let scale = want.iter().fold(1e-3f32, |m, v| m.max(v.abs()));
    got.iter()
        .zip(want)
        .fold(0.0f32, |m, (a, b)| m.max((a - b).abs()))
        / scale
}

fn var_values(map: &candle_nn::VarMap, name: &str) -> Vec<f32> {
    map.data().lock().unwrap()[name]
        .as_tensor()
        .flatten_all()
        .unwrap()
        .to_vec1::<f32>()
        .unwrap()
}

/// `count` windows of `len` states of `d_xi` values in [-0.7, 0.74].
fn toy_windows(count: usize, len: usize, d_xi: usize) -> Vec<f32> {
    (0..count * len * d_xi)
        .map(|i| ((i * 29) % 13) as f32 * 0.12 - 0.7)
        .collect()
}

#[test]
fn training_steps_match_autodiff_clipping_and_adam() {
    use candle_nn::Optimizer;
    use kubm::model::step::Trainer;
    let (count, len, d_xi) = (7, 5, 4);
    let windows = toy_windows(count, len, d_xi);
    let all = Tensor::from_slice(&windows, (count, len, d_xi), &Device::Cpu).unwrap();
    let batches: [&[u32]; 3] = [&[6, 0, 3, 2], &[5, 1, 4], &[2, 2, 6, 1]];
    // No hidden layer and two; the targets trained through and detached;
    // plain and weighted actions; clipping that bites (0.05) and none (0).
    for (hidden, stop, action_weight, clip, threads) in [
        (vec![6, 5], false, 1.0, 0.05, 1),
        (vec![6, 5], true, 7.5, 0.0, 2),
        (vec![], false, 7.5, 0.05, 2),
        (vec![3], true, 1.0, 1.0, 1),
    ] {
        let cfg = KubmConfig {
            hidden: hidden.clone(),
            lift_dim: 3,
            horizon: len - 1,
            batch_size: 4,
            identity_init: false,
            stop_gradient_targets: stop,
            clip_grad_norm: clip,
            lr_lift: 1e-2,
            lr_koopman: 3e-3,
            ..KubmConfig::default()
        };
        let case = format!("hidden {hidden:?}, stop {stop}, weight {action_weight}, clip {clip}");
        let weights = vec![action_weight; 2];
        let map = Kubm::init(d_xi, &cfg, 5).unwrap();
        let reference = Kubm::init(d_xi, &cfg, 5).unwrap();
        let model = Kubm::new(
            d_xi,
            &cfg,
            VarBuilder::from_varmap(&reference, DType::F32, &Device::Cpu),
        )
        .unwrap()
        .with_action_weights(&weights)
        .unwrap();
        let (mut lift_vars, mut k_vars) = (Vec::new(), Vec::new());
        for (name, var) in reference.data().lock().unwrap().iter() {
            if name == KOOPMAN_NAME {
                k_vars.push(var.clone());
            } else {
                lift_vars.push(var.clone());
            }
        }
        let all_vars: Vec<_> = lift_vars.iter().chain(&k_vars).cloned().collect();
        let adam = |lr| candle_nn::ParamsAdamW {
            lr,
            weight_decay: 0.0,
            ..Default::default()
        };
        let mut opt_lift = candle_nn::AdamW::new(lift_vars, adam(cfg.lr_lift)).unwrap();
        let mut opt_k = candle_nn::AdamW::new(k_vars, adam(cfg.lr_koopman)).unwrap();
        let mut trainer = Trainer::new(&map, d_xi, &cfg, &weights, threads).unwrap();
        for (step, idx) in batches.iter().enumerate() {
            let batch = all
                .index_select(&Tensor::new(*idx, &Device::Cpu).unwrap(), 0)
                .unwrap();
            let loss = model.loss(&batch, stop).unwrap();
            let want = f64::from(loss.to_scalar::<f32>().unwrap());
            let (got, grads) = trainer.gradients(&windows, idx).unwrap();
            assert!(
                (got - want).abs() <= 1e-5 * want.abs().max(1.0),
                "{case}, step {step}: loss {got} vs {want}"
            );
            let mut reference_grads = loss.backward().unwrap();
            for (name, g) in &grads {
                let var = reference.data().lock().unwrap()[name].clone();
                let e = reference_grads
                    .get(&var)
                    .unwrap()
                    .flatten_all()
                    .unwrap()
                    .to_vec1::<f32>()
                    .unwrap();
                let gap = relative_gap(g, &e);
                assert!(
                    gap <= 1e-4,
                    "{case}, step {step}: gradient of {name} off by {gap}"
                );
            }
            clip_grad_norm(&mut reference_grads, &all_vars, clip).unwrap();
            opt_lift.step(&reference_grads).unwrap();
            opt_k.step(&reference_grads).unwrap();
            assert_eq!(trainer.step(&windows, idx).unwrap(), got);
            trainer.write_to(&map).unwrap();
            let names: Vec<String> = reference.data().lock().unwrap().keys().cloned().collect();
            for name in &names {
                let gap = relative_gap(&var_values(&map, name), &var_values(&reference, name));
                assert!(
                    gap <= 1e-5,
                    "{case}, after step {step}: {name} off by {gap}"
                );
            }
        }
        // A batch larger than the trainer was sized for, or a window that is
        // not there, is an error that says so; nothing is updated.
        let before = var_values(&map, KOOPMAN_NAME);
        let e = trainer
            .step(&windows, &[0, 1, 2, 3, 4])
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("batch of 5 windows") && e.contains("1 to 4"),
            "{e}"
        );
        let e = trainer.step(&windows, &[0, 7]).unwrap_err().to_string();
        assert!(e.contains("window 7 of 7"), "{e}");
        trainer.write_to(&map).unwrap();
        assert_eq!(var_values(&map, KOOPMAN_NAME), before);
    }
}

#[test]
fn a_batch_size_above_the_window_count_trains_on_one_batch() {
    use kubm::model::train::{Windows, fit_kubm};
    let (count, len, d_xi) = (7, 5, 4);
    let values = toy_windows(count, len, d_xi);
    let cfg = KubmConfig {
        hidden: vec![6],
        lift_dim: 3,
        horizon: len - 1,
        // Buffers this size would not fit in memory; there are 7 windows.
        batch_size: 1 << 40,
        epochs: 3,
        lr_lift: 1e-2,
        lr_koopman: 3e-3,
        ..KubmConfig::default()
    };
    let windows = Windows {
        values: &values,
        count,
        d_xi,
        d_q: 2,
    };
    let fit = fit_kubm(windows, &[], &cfg, 0, |_| {}).unwrap();
    assert_eq!(fit.log.len(), 3);
    assert!(fit.log.iter().all(|e| e.train_loss.is_finite()));
    assert!(
        fit.log[2].train_loss < fit.log[0].train_loss,
        "{:?}",
        fit.log
    );
}

#[test]
fn koopman_starts_at_identity_unless_told_otherwise() {
    let cfg = KubmConfig::default();
    let map = Kubm::init(10, &cfg, 0).unwrap();
    let k = map.data().lock().unwrap()[KOOPMAN_NAME]
        .as_tensor()
        .to_vec2::<f32>()
        .unwrap();
    assert_eq!(k.len(), 266);
    assert!(k.iter().enumerate().all(|(i, r)| {
        r.iter()
            .enumerate()
            .all(|(j, &v)| v == if i == j { 1.0 } else { 0.0 })
    }));
    let map = Kubm::init(
        10,
        &KubmConfig {
            identity_init: false,
            ..cfg
        },
        0,
    )
    .unwrap();
    let k = map.data().lock().unwrap()[KOOPMAN_NAME]
        .as_tensor()
        .to_vec2::<f32>()
        .unwrap();
    assert!(k[0][0] != 1.0 && k[0][1] != 0.0);
}

#[test]
fn gradient_clipping_bounds_the_global_norm() {
    let v1 = candle_core::Var::new(&[3.0f32, 0.0], &Device::Cpu).unwrap();
    let v2 = candle_core::Var::new(&[0.0f32, 4.0], &Device::Cpu).unwrap();
    let loss = (v1.as_tensor().sqr().unwrap().sum_all().unwrap()
        + v2.as_tensor().sqr().unwrap().sum_all().unwrap())
    .unwrap()
    .affine(0.5, 0.0)
    .unwrap();
    let mut grads = loss.backward().unwrap();
    let vars = [v1.clone(), v2.clone()];
    let norm = clip_grad_norm(&mut grads, &vars, 1.0).unwrap();
    assert!((norm - 5.0).abs() < 1e-6);
    let g1 = grads.get(&v1).unwrap().to_vec1::<f32>().unwrap();
    let g2 = grads.get(&v2).unwrap().to_vec1::<f32>().unwrap();
    let clipped = (g1[0].powi(2) + g2[1].powi(2)).sqrt();
    assert!((clipped - 1.0).abs() < 1e-5, "{clipped}");
    // Below the limit nothing changes.
    let mut grads = loss.backward().unwrap();
    clip_grad_norm(&mut grads, &vars, 10.0).unwrap();
    assert_eq!(
        grads.get(&v1).unwrap().to_vec1::<f32>().unwrap(),
        vec![3.0, 0.0]
    );
}

#[test]
fn training_lowers_the_loss_and_is_reproducible() {
    let eps = external_episodes(6, 30);
    let train_eps: Vec<&Episode> = eps[..5].iter().collect();
    let val_eps: Vec<&Episode> = eps[5..].iter().collect();
    let mut cfg = small_cfg();
    cfg.kubm.epochs = 30;
    let mut seen = 0;
    let out = kubm::model::train(&train_eps, &val_eps, &cfg, |_| seen += 1).unwrap();
    assert_eq!(seen, cfg.kubm.epochs);
    assert!(out.diverged.is_none());
    assert_eq!(out.log.len(), cfg.kubm.epochs);
    let first = out.log[0].train_loss;
    let last = out.log.last().unwrap().train_loss;
    assert!(last < 0.7 * first, "loss {first} -> {last}");
    assert!(
        out.log
            .iter()
            .all(|e| e.val_loss.is_some_and(f64::is_finite))
    );
    assert!(
        out.log
            .iter()
            .all(|e| e.spectral_radius > 0.5 && e.spectral_radius < 1.5)
    );
    let again = kubm::model::train(&train_eps, &val_eps, &cfg, |_| {}).unwrap();
    assert_eq!(
        again.log.iter().map(|e| e.train_loss).collect::<Vec<_>>(),
        out.log.iter().map(|e| e.train_loss).collect::<Vec<_>>()
    );
}

#[test]
fn divergence_stops_training_and_keeps_the_last_good_weights() {
    let eps = external_episodes(3, 20);
    let refs: Vec<&Episode> = eps.iter().collect();
    let mut cfg = small_cfg();
    cfg.kubm.lr_lift = 50.0;
    cfg.kubm.lr_koopman = 50.0;
    cfg.kubm.clip_grad_norm = 0.0;
    cfg.kubm.identity_init = false;
    cfg.kubm.epochs = 40;
    let out = kubm::model::train(&refs, &[], &cfg, |_| {}).unwrap();
    let (epoch, loss) = out
        .diverged
        .expect("a learning rate of 50 without clipping diverges");
    assert!(
        epoch < 40
            && !(loss.is_finite() && loss < 1e6 * out.log.first().map_or(1.0, |e| e.train_loss))
    );
    assert_eq!(out.log.len(), epoch);
    for (name, v) in out.kubm.data().lock().unwrap().iter() {
        let vals = v
            .as_tensor()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        assert!(
            vals.iter().all(|x| x.is_finite()),
            "{name} holds non-finite weights"
        );
    }
}

fn meta_for(out: &TrainOutcome, cfg: &TrainConfig) -> ModelMeta {
    let d_xi = out.d_q + out.d_feat + out.d_goal;
    ModelMeta {
        format: kubm::model::checkpoint::MODEL_FORMAT,
        kubm_version: "test".into(),
        seed: cfg.seed,
        features: cfg.features,
        kubm: cfg.kubm.clone(),
        flow_ae: None,
        d_q: out.d_q,
        d_feat: out.d_feat,
        d_goal: out.d_goal,
        d_xi,
        d_z: cfg.kubm.d_z(d_xi),
        scale: out.scale,
        image_width_px: Some(64),
        image_height_px: Some(64),
        joint_names: (0..out.d_q).map(|i| format!("j{i}")).collect(),
        task: "relocate".into(),
        dt_secs: 0.05,
        trained_on: vec![],
        command: String::new(),
        epochs_done: out.log.len(),
        final_train_loss: None,
        final_val_loss: None,
        selected_epoch: None,
        flow_ae_final_mse: None,
        flow_ae_baseline_mse: None,
        koopman_refit: None,
        koopman_selection: None,
    }
}

#[test]
fn checkpoints_round_trip_and_bad_ones_are_named() {
    let eps = external_episodes(2, 12);
    let refs: Vec<&Episode> = eps.iter().collect();
    let mut cfg = small_cfg();
    cfg.kubm.epochs = 1;
    let out = kubm::model::train(&refs, &[], &cfg, |_| {}).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let meta = meta_for(&out, &cfg);
    save_model(dir.path(), &out, &meta).unwrap();
    let names = common::files_in(dir.path());
    assert_eq!(
        names,
        [
            "kubm.safetensors",
            "manifest.json",
            "model.json",
            "train_log.csv"
        ],
        "no temporary files left"
    );
    let loaded = load_model(dir.path()).unwrap();
    assert_eq!(loaded.meta, meta);
    let k = loaded.values(KOOPMAN_NAME).unwrap();
    let want = out.kubm.data().lock().unwrap()[KOOPMAN_NAME]
        .as_tensor()
        .flatten_all()
        .unwrap()
        .to_vec1::<f32>()
        .unwrap();
    assert_eq!(k, want);

    // A missing tensor and a wrong shape are named.
    let path = dir.path().join("kubm.safetensors");
    let mut tensors = candle_core::safetensors::load(&path, &Device::Cpu).unwrap();
    let lift = tensors.remove("lift.4.weight").unwrap();
    candle_core::safetensors::save(&tensors, &path).unwrap();
    // Weights changed behind the manifest's back are not this save's.
    let e = load_model(dir.path()).unwrap_err().to_string();
    assert!(
        e.contains("kubm.safetensors") && e.contains("different saves"),
        "{e}"
    );
    // A folder edited by hand (no manifest): every tensor is still checked.
    std::fs::remove_file(dir.path().join("manifest.json")).unwrap();
    let e = load_model(dir.path()).unwrap_err().to_string();
    assert!(
        e.contains("kubm.safetensors") && e.contains("missing tensor `lift.4.weight`"),
        "{e}"
    );
    tensors.insert(
        "lift.4.weight".into(),
        lift.t().unwrap().contiguous().unwrap(),
    );
    candle_core::safetensors::save(&tensors, &path).unwrap();
    let e = load_model(dir.path()).unwrap_err().to_string();
    assert!(
        e.contains("`lift.4.weight` has shape [16, 8], expected [8, 16]"),
        "{e}"
    );
    std::fs::write(&path, b"garbage").unwrap();
    let e = load_model(dir.path()).unwrap_err().to_string();
    assert!(e.contains("not a readable safetensors file"), "{e}");
}

#[test]
fn train_config_rejects_unknown_keys() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("train.toml");
    std::fs::write(&p, "seed = 3\n[kubm]\nhorizon = 20\nlr_lfit = 0.1\n").unwrap();
    let e = TrainConfig::load(&p).unwrap_err().to_string();
    assert!(e.contains("train.toml") && e.contains("lr_lfit"), "{e}");
    std::fs::write(
        &p,
        "seed = 3\n[kubm]\nhorizon = 20\nidentity_init = false\n[flow_ae]\nepochs = 7\n",
    )
    .unwrap();
    let cfg = TrainConfig::load(&p).unwrap();
    assert_eq!(
        (
            cfg.seed,
            cfg.kubm.horizon,
            cfg.kubm.identity_init,
            cfg.flow_ae.epochs
        ),
        (3, 20, false, 7)
    );
    assert_eq!(
        cfg.kubm.lr_koopman, 5e-5,
        "unset keys keep the paper's defaults"
    );
}

/// The fuzz seeds (`fuzz/make_seeds.py`) are models and configs that load, so
/// the fuzzers start from the formats as they are.
#[test]
fn fuzz_seeds_load() {
    const SEPARATOR: &[u8] = b"\n--kubm-part--\n";
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("fuzz/corpus");
    let parts = |data: &[u8]| -> Vec<Vec<u8>> {
        let mut out = Vec::new();
        let mut rest = data;
        while let Some(i) = rest.windows(SEPARATOR.len()).position(|w| w == SEPARATOR) {
            out.push(rest[..i].to_vec());
            rest = &rest[i + SEPARATOR.len()..];
        }
        out.push(rest.to_vec());
        out
    };
    let names: [&[&str]; 3] = [
        &[
            "model.json",
            "kubm.safetensors",
            "flow_ae.safetensors",
            "manifest.json",
        ],
        &["kodex.json", "kodex.safetensors", "manifest.json"],
        &["reactive.json", "reactive.safetensors", "manifest.json"],
    ];
    let mut kinds = [0; 3];
    for entry in std::fs::read_dir(root.join("load_model")).unwrap() {
        let path = entry.unwrap().path();
        let data = std::fs::read(&path).unwrap();
        let kind = usize::from(data[0]) % 3;
        let dir = tempfile::tempdir().unwrap();
        for (name, bytes) in names[kind].iter().zip(parts(&data[1..])) {
            std::fs::write(dir.path().join(name), bytes).unwrap();
        }
        let loaded = match kind {
            0 => kubm::model::load_model(dir.path())
                .and_then(|m| kubm::plan::Planner::from_model(&m))
                .map(|_| ()),
            1 => kubm::eval::open_loop::KodexModel::load(dir.path()).map(|_| ()),
            _ => kubm::plan::reactive::ReactivePolicy::load(dir.path()).map(|_| ()),
        };
        assert!(loaded.is_ok(), "{}: {:?}", path.display(), loaded.err());
        kinds[kind] += 1;
    }
    assert!(
        kinds.iter().all(|&n| n >= 1),
        "a seed of every kind: {kinds:?}"
    );

    let text = |name: &str| {
        let data = std::fs::read(root.join("configs").join(name)).unwrap();
        String::from_utf8(data[1..].to_vec()).unwrap()
    };
    kubm::model::TrainConfig::from_toml(&text("train")).unwrap();
    let refit = kubm::model::TrainConfig::from_toml(&text("train_refit")).unwrap();
    assert_eq!(refit.kubm.koopman_refit_ridges, vec![1e-6, 0.01]);
    kubm::monitor::MonitorConfig::from_toml(&text("monitor"), 9).unwrap();
    kubm::recording::ReadConfig::from_toml(&text("topics"), std::path::Path::new("topics.toml"))
        .unwrap();
}

/// Eigenvalues of `m`, sorted by modulus then angle.
fn sorted_eigenvalues(m: &nalgebra::DMatrix<f64>) -> Vec<(f64, f64)> {
    let mut e: Vec<(f64, f64)> = m
        .complex_eigenvalues()
        .iter()
        .map(|c| (c.norm(), c.im.atan2(c.re)))
        .collect();
    e.sort_by(|a, b| a.partial_cmp(b).unwrap());
    e
}

#[test]
fn projecting_k_moves_only_the_eigenvalues_outside_the_circle() {
    use kubm::model::stable::project_radius;
    use nalgebra::DMatrix;
    let mut rng = kubm::rng::Rng::new(3);
    for (n, spread) in [(6, 0.6), (30, 0.25), (60, 0.02)] {
        // Near the identity (as K trains from it) plus noise: complex pairs,
        // real eigenvalues on both sides of 1, badly conditioned eigenvectors.
        let k = DMatrix::from_fn(n, n, |i, j| {
            1.02 * f64::from(u8::from(i == j)) + spread * (rng.unit() - 0.5)
        });
        let before = sorted_eigenvalues(&k);
        let outside = before.iter().filter(|e| e.0 > 1.0).count();
        assert!(outside > 0, "n {n}: the test matrix has unstable modes");
        let (p, moved) = project_radius(&k, 1.0).expect("converges");
        assert_eq!(moved, outside, "n {n}");
        // The eigendecomposition route (taken when the Schur iteration does
        // not converge) moves the same eigenvalues to the same places.
        let (pe, moved_e) = kubm::model::stable::project_by_eigenvectors(&k, 1.0).unwrap();
        assert_eq!(moved_e, outside, "n {n}");
        let (a, b) = (sorted_eigenvalues(&p), sorted_eigenvalues(&pe));
        for (x, y) in a.iter().zip(&b) {
            assert!((x.0 - y.0).abs() < 1e-4, "n {n}: {x:?} {y:?}");
        }
        let after = sorted_eigenvalues(&p);
        // Moved eigenvalues land on the circle together, so they form
        // clusters whose computed eigenvalues scatter by about sqrt(eps).
        assert!(after.iter().all(|e| e.0 <= 1.0 + 1e-4), "n {n}: {after:?}");
        // The eigenvalues well inside are the same ones.
        let inside = |v: &[(f64, f64)]| -> Vec<(f64, f64)> {
            v.iter().copied().filter(|e| e.0 < 0.999).collect()
        };
        let (a, b) = (inside(&before), inside(&after));
        assert_eq!(a.len(), b.len(), "n {n}");
        for (x, y) in a.iter().zip(&b) {
            assert!(
                (x.0 - y.0).abs() < 1e-7 && (x.1 - y.1).abs() < 1e-6,
                "n {n}: {x:?} {y:?}"
            );
        }
        // A stable K is left as it is.
        let stable = &p * 0.99;
        let (same, moved) = project_radius(&stable, 1.0).unwrap();
        assert_eq!(moved, 0);
        assert!((&same - &stable).amax() < 1e-9, "n {n}");
    }
}

#[test]
fn stable_koopman_and_best_validation_epoch_are_switches() {
    let eps = external_episodes(6, 30);
    let train_eps: Vec<&Episode> = eps[..5].iter().collect();
    let val_eps: Vec<&Episode> = eps[5..].iter().collect();
    let mut cfg = small_cfg();
    cfg.kubm.epochs = 25;
    cfg.kubm.identity_init = false;
    cfg.kubm.lr_koopman = 5e-3;
    let free = kubm::model::train(&train_eps, &val_eps, &cfg, |_| {}).unwrap();
    assert!(
        free.log.iter().any(|e| e.spectral_radius > 1.0),
        "the unconstrained fit leaves the unit circle: {:?}",
        free.log
            .iter()
            .map(|e| e.spectral_radius)
            .collect::<Vec<_>>()
    );
    cfg.kubm.koopman_max_radius = 1.0;
    cfg.kubm.keep_best_val = true;
    let out = kubm::model::train(&train_eps, &val_eps, &cfg, |_| {}).unwrap();
    // Every epoch ends inside the circle (f32 rounding aside).
    for e in &out.log {
        assert!(
            e.spectral_radius <= 1.0 + 1e-4,
            "epoch {}: {}",
            e.epoch,
            e.spectral_radius
        );
    }
    let k = out.kubm.data().lock().unwrap()[KOOPMAN_NAME]
        .as_tensor()
        .clone();
    assert!(kubm::model::train::spectral_radius(&k).unwrap() <= 1.0 + 1e-4);
    // The kept epoch is the one with the lowest validation loss.
    let kept = out.kept_epoch().unwrap();
    let lowest = out
        .log
        .iter()
        .map(|e| e.val_loss.unwrap())
        .fold(f64::INFINITY, f64::min);
    assert_eq!(kept.val_loss, Some(lowest));
    if let Some(i) = out.selected {
        assert!(i + 1 < out.log.len());
    }
    let meta = ModelMeta::new(
        &out,
        &cfg,
        &train_eps[0].meta,
        kubm::model::Provenance::default(),
    );
    assert_eq!(meta.final_val_loss, Some(lowest));
    assert_eq!(meta.selected_epoch, out.selected.map(|i| out.log[i].epoch));
    // A NaN or negative radius is refused by name.
    cfg.kubm.koopman_max_radius = -1.0;
    let err = cfg.validate().unwrap_err();
    assert!(err.contains("kubm.koopman_max_radius"), "{err}");
}

#[test]
fn standardized_action_weights_balance_joints_by_their_variance() {
    // States of 3 values, 2 of them actions: action 0 varies with variance 1,
    // action 1 with variance 1/100 (a base in metres beside a finger in radians).
    let mut windows = Vec::new();
    for i in 0..400 {
        let s = if i % 2 == 0 { 1.0f32 } else { -1.0 };
        windows.extend_from_slice(&[s, 0.1 * s, 7.0]);
    }
    let plain = KubmConfig::default();
    assert_eq!(
        kubm::model::train::action_weights(&windows, 3, 2, &plain),
        vec![1.0, 1.0],
        "the paper's loss counts every coordinate once"
    );
    let cfg = KubmConfig {
        standardize_actions: true,
        action_weight: 2.0,
        ..KubmConfig::default()
    };
    let w = kubm::model::train::action_weights(&windows, 3, 2, &cfg);
    // Mean variance 0.505: weights 2 * 0.505 / 1 and 2 * 0.505 / 0.01.
    assert!((w[0] - 1.01).abs() < 1e-4, "{w:?}");
    assert!((w[1] - 101.0).abs() < 1e-2, "{w:?}");
    // Each weighted error then counts the same for an error of one standard deviation.
    assert!((w[0] * 1.0 - w[1] * 0.01).abs() < 1e-3);
}

/// Latent trajectories of `z_{t+1} = k z_t` from seeded starts (`steps x d`).
fn rolled_out(
    k: &nalgebra::DMatrix<f64>,
    demos: usize,
    steps: usize,
    seed: u64,
) -> Vec<nalgebra::DMatrix<f64>> {
    let mut rng = kubm::rng::Rng::new(seed);
    let d = k.nrows();
    (0..demos)
        .map(|_| {
            let mut z = nalgebra::DVector::from_fn(d, |_, _| rng.uniform(-1.0, 1.0));
            let mut m = nalgebra::DMatrix::zeros(steps, d);
            for t in 0..steps {
                m.set_row(t, &z.transpose());
                z = k * z;
            }
            m
        })
        .collect()
}

#[test]
fn k_is_chosen_by_open_loop_error_on_demos_it_was_not_fitted_on() {
    use kubm::model::refit::{open_loop_mse, select_koopman};
    // A stable, rotating K on d_z = 6 whose first 3 coordinates are the
    // behavioural state.
    let (d_z, d_xi) = (6, 3);
    let q = nalgebra::DMatrix::<f64>::from_fn(d_z, d_z, |i, j| ((i * 7 + j * 3) % 5) as f64 - 2.0)
        + nalgebra::DMatrix::identity(d_z, d_z) * 6.0;
    let q = q.qr().q();
    let mut t = nalgebra::DMatrix::<f64>::zeros(d_z, d_z);
    for b in 0..3 {
        let (c, s) = ((0.1 * (b + 1) as f64).cos(), (0.1 * (b + 1) as f64).sin());
        let r = 0.97 + 0.01 * b as f64;
        t[(2 * b, 2 * b)] = r * c;
        t[(2 * b, 2 * b + 1)] = -r * s;
        t[(2 * b + 1, 2 * b)] = r * s;
        t[(2 * b + 1, 2 * b + 1)] = r * c;
    }
    let k_true = &q * t * q.transpose();
    let train = rolled_out(&k_true, 10, 40, 1);
    let val = rolled_out(&k_true, 3, 40, 2);
    assert_eq!(open_loop_mse(&k_true, &val[0], d_xi), 0.0);

    // A trained K that drifts loses to the least squares, which is refitted
    // on every train demo (39 pairs each) at the ridge that scored best.
    let drifting = &k_true * 1.05;
    let (sel, refit) = select_koopman(&train, &val, d_xi, Some(&drifting), &[1e-9, 10.0]).unwrap();
    assert!(sel.on_validation && sel.holdout_demos == 3, "{sel:?}");
    assert_eq!(sel.kept_ridge, Some(1e-9), "{sel}");
    assert_eq!(sel.candidates.len(), 3);
    assert!(
        sel.candidates[0].ridge.is_none()
            && sel.candidates[0].holdout_mse > sel.candidates[1].holdout_mse
    );
    let (k, pairs) = refit.unwrap();
    assert_eq!(pairs, 10 * 39);
    let worst = (k.map(f64::from) - &k_true).abs().max();
    assert!(worst < 1e-4, "{worst}");
    assert!(sel.to_string().contains("3 validation demos"), "{sel}");

    // The true K, trained, beats every ridge that biases the fit: kept.
    let (sel, refit) = select_koopman(&train, &val, d_xi, Some(&k_true), &[1.0, 100.0]).unwrap();
    assert_eq!(sel.kept_ridge, None, "{sel}");
    assert!(refit.is_none());
    assert!(sel.to_string().starts_with("K: the trained K"), "{sel}");

    // Without validation demos every fifth train demo is held out of the fits.
    let (sel, refit) = select_koopman(&train, &[], d_xi, Some(&drifting), &[1e-9]).unwrap();
    assert!(!sel.on_validation && sel.holdout_demos == 2, "{sel:?}");
    assert_eq!(refit.unwrap().1, 10 * 39);
    // One candidate: nothing to choose, fitted on every demo.
    let (sel, refit) = select_koopman(&train, &[], d_xi, None, &[1e-9]).unwrap();
    assert!(sel.candidates.is_empty() && refit.unwrap().1 == 390);
    // A K that leaves f64 scores infinite and is never kept.
    let exploding = &k_true * 1e10;
    let (sel, _) = select_koopman(&train, &val, d_xi, Some(&exploding), &[1e-9]).unwrap();
    assert!(sel.candidates[0].holdout_mse.is_infinite() && sel.kept_ridge == Some(1e-9));

    // Bad input: no ridge, a ridge that is not a number, latents of other sizes, one demo.
    let err = select_koopman(&train, &val, d_xi, None, &[])
        .unwrap_err()
        .to_string();
    assert!(err.contains("kubm.koopman_refit_ridges"), "{err}");
    let err = select_koopman(&train, &val, d_xi, None, &[f64::NAN])
        .unwrap_err()
        .to_string();
    assert!(err.contains("ridge NaN"), "{err}");
    let short = rolled_out(&nalgebra::DMatrix::identity(4, 4), 1, 5, 3);
    let err = select_koopman(&train, &short, d_xi, None, &[1e-9, 1.0])
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("validation latent states of 4 coordinates"),
        "{err}"
    );
    let err = select_koopman(&train[..1], &[], d_xi, Some(&k_true), &[1e-9])
        .unwrap_err()
        .to_string();
    assert!(err.contains("at least 2 train demos"), "{err}");
}

#[test]
fn the_k_choice_reads_from_train_toml_and_earlier_booleans() {
    use kubm::model::RefitMode;
    let parse = |s: &str| toml::from_str::<TrainConfig>(s);
    assert_eq!(
        TrainConfig::default().kubm.koopman_refit,
        RefitMode::Validated
    );
    assert_eq!(
        parse("[kubm]\nkoopman_refit = true\n")
            .unwrap()
            .kubm
            .koopman_refit,
        RefitMode::On
    );
    assert_eq!(
        parse("[kubm]\nkoopman_refit = false\n")
            .unwrap()
            .kubm
            .koopman_refit,
        RefitMode::Off
    );
    assert_eq!(
        parse("[kubm]\nkoopman_refit = \"off\"\n")
            .unwrap()
            .kubm
            .koopman_refit,
        RefitMode::Off
    );
    let err = parse("[kubm]\nkoopman_refit = \"sometimes\"\n")
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("koopman_refit") && err.contains("validated"),
        "{err}"
    );
    let cfg = parse("[kubm]\nkoopman_refit_ridges = [1e-6, nan]\n").unwrap();
    let err = cfg.validate().unwrap_err();
    assert!(
        err.contains("kubm.koopman_refit_ridges") && err.contains("NaN"),
        "{err}"
    );
    let cfg = parse("[kubm]\nkoopman_refit_ridges = []\n").unwrap();
    assert!(cfg.validate().unwrap_err().contains("expected 1 to 64"));
    // Off needs no ridges.
    let cfg = parse("[kubm]\nkoopman_refit = \"off\"\nkoopman_refit_ridges = []\n").unwrap();
    assert!(cfg.validate().is_ok());
    // A model.json written before the choice existed still reads.
    let meta: kubm::model::KubmConfig = serde_json::from_str("{\"koopman_refit\": false}").unwrap();
    assert_eq!(meta.koopman_refit, RefitMode::Off);
}
