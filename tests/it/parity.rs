//! Parity with PyTorch: the fixture made by `benches/reference/kubm_torch.py`
//! (weights, a batch, the loss and every gradient) must be reproduced by the
//! candle model to 1e-4 relative, and a checkpoint trained in PyTorch must load
//! into the planner and give PyTorch's plan.

use std::path::Path;

use candle_core::{DType, Device};
use candle_nn::{VarBuilder, VarMap};
use kubm::model::step::Trainer;
use kubm::model::{Kubm, KubmConfig, load_model};
use kubm::plan::Planner;

fn fixtures() -> std::path::PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures")
}

fn close(a: f32, b: f32) -> bool {
    (a - b).abs() <= 1e-4 * b.abs().max(1e-3)
}

/// For rollouts: f32 rounding accumulates over the steps, so small values get an
/// absolute floor of 1e-5 (states are of order one).
fn close_rollout(a: f32, b: f32) -> bool {
    (a - b).abs() <= 1e-4 * b.abs().max(0.1)
}

/// `got` is the fixture's gradient of `name` to 1e-4 relative; `by` says
/// which computation gave it.
fn assert_pytorch_gradient(
    t: &std::collections::HashMap<String, candle_core::Tensor>,
    name: &str,
    got: &[f32],
    by: &str,
) {
    let want = t[&format!("grad.{name}")]
        .flatten_all()
        .unwrap()
        .to_vec1::<f32>()
        .unwrap();
    assert_eq!(got.len(), want.len(), "{name}");
    for (i, (a, b)) in got.iter().zip(&want).enumerate() {
        assert!(
            close(*a, *b),
            "{by}: grad of {name}[{i}]: {a} vs PyTorch {b}"
        );
    }
}

#[test]
fn loss_and_gradients_match_pytorch() {
    let t = candle_core::safetensors::load(
        fixtures().join("kubm_torch_grads.safetensors"),
        &Device::Cpu,
    )
    .unwrap();
    let cfg = KubmConfig {
        hidden: vec![8, 8],
        lift_dim: 5,
        identity_init: false,
        ..KubmConfig::default()
    };
    let map = VarMap::new();
    let names = [
        "lift.0.weight",
        "lift.0.bias",
        "lift.2.weight",
        "lift.2.bias",
        "lift.4.weight",
        "lift.4.bias",
        "koopman.weight",
    ];
    for n in names {
        kubm::features::init::insert(&map, n, t[n].clone()).unwrap();
    }
    let model = Kubm::new(
        6,
        &cfg,
        VarBuilder::from_varmap(&map, DType::F32, &Device::Cpu),
    )
    .unwrap();
    let loss = model.loss(&t["windows"], false).unwrap();
    let got = loss.to_scalar::<f32>().unwrap();
    let want = t["loss"].to_vec1::<f32>().unwrap()[0];
    assert!(close(got, want), "loss {got} vs PyTorch {want}");
    let grads = loss.backward().unwrap();
    let vars = map.data().lock().unwrap().clone();
    for n in names {
        let g = grads
            .get(&vars[n])
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        assert_pytorch_gradient(&t, n, &g, "autodiff");
    }
    // The training step's own buffers and products give the same loss and
    // gradients, on one thread and on two.
    let windows = t["windows"]
        .flatten_all()
        .unwrap()
        .to_vec1::<f32>()
        .unwrap();
    let (b, _, _) = t["windows"].dims3().unwrap();
    let indices: Vec<u32> = (0..b as u32).collect();
    let step_cfg = KubmConfig {
        horizon: t["windows"].dim(1).unwrap() - 1,
        batch_size: b,
        ..cfg
    };
    for threads in [1, 2] {
        let mut trainer = Trainer::new(&map, 6, &step_cfg, &[], threads).unwrap();
        let (loss, grads) = trainer.gradients(&windows, &indices).unwrap();
        assert!(
            close(loss as f32, want),
            "step loss {loss} vs PyTorch {want}"
        );
        for (n, g) in grads {
            assert_pytorch_gradient(&t, &n, &g, "the training step");
        }
    }
}

#[test]
fn a_pytorch_checkpoint_plans_the_same() {
    let dir = fixtures().join("torch_model");
    let m = load_model(&dir).unwrap();
    let planner = Planner::from_model(&m).unwrap();
    let expect =
        candle_core::safetensors::load(dir.join("plan.safetensors"), &Device::Cpu).unwrap();
    let xi0 = expect["xi0"].to_vec1::<f32>().unwrap();
    let actions = expect["actions"].to_vec2::<f32>().unwrap();
    let features = expect["features"].to_vec2::<f32>().unwrap();
    let plan = planner.plan(&xi0, actions.len());
    for t in 0..actions.len() {
        for (a, b) in plan.action(t).iter().zip(&actions[t]) {
            assert!(close_rollout(*a, *b), "step {t}: action {a} vs PyTorch {b}");
        }
        for (a, b) in plan.feature(t).iter().zip(&features[t]) {
            assert!(
                close_rollout(*a, *b),
                "step {t}: feature {a} vs PyTorch {b}"
            );
        }
    }
}
