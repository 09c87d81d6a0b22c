//! Training speed side by side with PyTorch: the same windows (50 simulated
//! relocate demos, flow features, d_xi 139, H 15), the same model (hidden 128,
//! 256; lift 256), batch size, epochs and threads. PyTorch runs the loss in
//! three forms (as written; batched over the horizon with fused Adam; from the
//! powers of K in one batched product) and the ratio is Rust time over the
//! fastest. Needs `torch` and `safetensors` in `python3` (or `$KUBM_PYTHON`).
//!
//!     cargo bench --bench train_speed [-- EPOCHS]

use std::collections::HashMap;
use std::process::Command;
use std::time::Instant;

use candle_core::{DType, Device, Tensor};
use candle_nn::VarBuilder;
use kubm::features::{FlowAeConfig, FlowAutoencoder};
use kubm::model::dataset::DemoSet;
use kubm::model::train::fit_kubm;
use kubm::model::{FeatureSource, KubmConfig};
use kubm::recording::{Episode, Split};
use kubm::sim::{self, SimConfig, tasks::TaskKind};

fn main() {
    let epochs: usize = std::env::args()
        .skip(1)
        .find_map(|a| a.parse().ok())
        .unwrap_or(3);
    let threads = std::thread::available_parallelism().map_or(1, |n| n.get());
    let mut cfg = SimConfig::new(TaskKind::Relocate);
    cfg.episodes = 50;
    cfg.render = false;
    cfg.test_fraction = 0.2;
    let eps = sim::generate(&cfg, |_| {}).expect("sim");
    let train: Vec<&Episode> = eps
        .iter()
        .filter(|e| e.meta.split == Split::Train)
        .collect();
    let ae_cfg = FlowAeConfig::default();
    let map = FlowAutoencoder::init(&ae_cfg, 0).unwrap();
    let ae = FlowAutoencoder::new(
        &ae_cfg,
        VarBuilder::from_varmap(&map, DType::F32, &Device::Cpu),
    )
    .unwrap();
    let set = DemoSet::from_episodes(&train, FeatureSource::Flow, Some(&ae)).unwrap();
    let kcfg = KubmConfig {
        epochs,
        ..KubmConfig::default()
    };
    let (count, windows) = set.windows(set.scale(), kcfg.horizon);
    let d_xi = set.d_xi();

    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("windows.safetensors");
    let t = Tensor::from_slice(&windows, (count, kcfg.horizon + 1, d_xi), &Device::Cpu).unwrap();
    candle_core::safetensors::save(&HashMap::from([("windows".to_string(), t)]), &path).unwrap();
    std::fs::write(
        dir.path().join("windows.safetensors.json"),
        format!(
            "{{\"hidden\": {:?}, \"lift_dim\": {}}}",
            kcfg.hidden, kcfg.lift_dim
        ),
    )
    .unwrap();

    println!(
        "{count} windows of {} x {d_xi}, batch {}, {epochs} epochs, {threads} threads",
        kcfg.horizon + 1,
        kcfg.batch_size
    );
    let start = Instant::now();
    let w = kubm::model::train::Windows {
        values: &windows,
        count,
        d_xi,
        d_q: 0,
    };
    let fit = fit_kubm(w, &[], &kcfg, 0, |_| {}).unwrap();
    let rust_secs = start.elapsed().as_secs_f64();
    let rust_loss = fit.log.last().map_or(f64::NAN, |e| e.train_loss);
    println!("rust (candle): {rust_secs:.2} s, final loss {rust_loss:.4}");

    let script = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/benches/reference/kubm_torch.py"
    );
    // Every form of the PyTorch loop, so the ratio is against the fastest.
    let python = std::env::var("KUBM_PYTHON").unwrap_or_else(|_| "python3".into());
    let mut fastest: Option<(f64, String)> = None;
    for form in ["loop", "stacked", "powers"] {
        let out = Command::new(&python)
            .args([script, "bench", "--windows", path.to_str().unwrap()])
            .args([
                "--epochs",
                &epochs.to_string(),
                "--batch-size",
                &kcfg.batch_size.to_string(),
            ])
            .args(["--threads", &threads.to_string(), "--loss", form])
            .output();
        match out {
            Ok(o) if o.status.success() => {
                let text = String::from_utf8_lossy(&o.stdout);
                let v: serde_json::Value = serde_json::from_str(text.trim()).unwrap();
                let torch_secs = v["secs"].as_f64().unwrap();
                println!(
                    "pytorch {} ({form}): {torch_secs:.2} s, final loss {:.4}; rust / pytorch {:.3}",
                    v["torch"],
                    v["final_loss"].as_f64().unwrap_or(f64::NAN),
                    rust_secs / torch_secs
                );
                if fastest.as_ref().is_none_or(|(s, _)| torch_secs < *s) {
                    fastest = Some((torch_secs, form.to_string()));
                }
            }
            Ok(o) => println!(
                "pytorch reference ({form}) failed: {}",
                String::from_utf8_lossy(&o.stderr)
            ),
            Err(e) => println!("pytorch reference not run ({python}): {e}"),
        }
    }
    if let Some((secs, form)) = fastest {
        println!(
            "ratio rust / fastest pytorch ({form}): {:.3}",
            rust_secs / secs
        );
    }
}
