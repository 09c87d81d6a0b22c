//! Any model folder (K-UBM, KODex or reactive) must load as a model or an
//! error, and a model that loads must plan without a panic or an abort: a
//! plan is finite or its check says where it is not.
//!
//! Input: one byte choosing the kind, then the folder's parts separated by
//! `SEPARATOR`, in the order of `PARTS` (missing parts are absent files).
#![no_main]

use std::path::PathBuf;
use std::sync::OnceLock;

use kubm::eval::open_loop::KodexModel;
use kubm::monitor::PlanSource;
use kubm::plan::Planner;
use kubm::plan::reactive::ReactivePolicy;
use libfuzzer_sys::fuzz_target;

const SEPARATOR: &[u8] = b"\n--kubm-part--\n";

const PARTS: [[&str; 4]; 3] = [
    ["model.json", "kubm.safetensors", "flow_ae.safetensors", "manifest.json"],
    ["kodex.json", "kodex.safetensors", "manifest.json", ""],
    ["reactive.json", "reactive.safetensors", "manifest.json", ""],
];

fn folder() -> &'static PathBuf {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    DIR.get_or_init(|| {
        let dir = std::env::temp_dir().join(format!("kubm-fuzz-model-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("a scratch folder");
        dir
    })
}

fn split(mut data: &[u8]) -> Vec<&[u8]> {
    let mut out = Vec::new();
    while let Some(i) = data
        .windows(SEPARATOR.len())
        .position(|w| w == SEPARATOR)
    {
        out.push(&data[..i]);
        data = &data[i + SEPARATOR.len()..];
    }
    out.push(data);
    out
}

fuzz_target!(|data: &[u8]| {
    let Some((&kind, rest)) = data.split_first() else {
        return;
    };
    let kind = usize::from(kind) % PARTS.len();
    let dir = folder();
    let parts = split(rest);
    for names in PARTS {
        for name in names.iter().filter(|n| !n.is_empty()) {
            let _ = std::fs::remove_file(dir.join(name));
        }
    }
    for (name, bytes) in PARTS[kind].iter().zip(&parts) {
        if !name.is_empty() {
            std::fs::write(dir.join(name), bytes).expect("write a part");
        }
    }
    match kind {
        0 => {
            let Ok(model) = kubm::model::load_model(dir) else {
                return;
            };
            let Ok(planner) = Planner::from_model(&model) else {
                return;
            };
            let xi0 = vec![0.5; planner.d_xi];
            let plan = planner.plan(&xi0, 64);
            assert_eq!(plan.actions.len(), 64 * planner.d_q);
            if plan.check_finite().is_ok() {
                let _ = planner.plan_points(&plan);
            }
            let points = vec![[10.0_f32, 20.0]; 256];
            if let Some(f) = planner.flow_feature(&points) {
                assert_eq!(f.len(), planner.d_feat);
            }
        }
        1 => {
            let Ok(model) = KodexModel::load(dir) else {
                return;
            };
            let m = &model.meta;
            let q = vec![0.1; m.n_h];
            let feature = vec![0.2_f32; m.d_feat];
            let goal = vec![0.3; m.d_goal];
            let plan = model.plan_from(&q, &feature, &goal, 32);
            let _ = plan.check_finite();
        }
        _ => {
            let Ok(policy) = ReactivePolicy::load(dir) else {
                return;
            };
            let m = &policy.meta;
            let q = vec![0.1; m.d_q];
            let f = vec![0.2_f32; m.d_feat];
            let goal = vec![0.3; m.d_goal];
            let out = policy.predict(&q, &f, &q, &f, &goal);
            assert_eq!(out.len(), policy.chunk() * m.d_q);
        }
    }
});
