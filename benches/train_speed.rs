//! Training speed side by side with PyTorch: the same windows (50 simulated
//! relocate demos, flow features, d_xi 139, H 15), the same model (hidden 128,
//! 256; lift 256), batch size, epochs and threads. An epoch's time is the
//! median over the epochs after the first (the first warms up allocators and
//! compiles `torch.compile`'s kernels). PyTorch runs the loss in four forms
//! (as written; batched over the horizon with fused Adam; from the powers of
//! K in one batched product; the batched form under `torch.compile`), each
//! with MKL as installed and, on a CPU that is not Intel's, once more with
//! MKL's Intel code path forced (MKL picks a slower generic path on other
//! CPUs; a one-function shim, built with `cc` and preloaded, answers its
//! vendor check). Every PyTorch run is paired with a Rust run just before it
//! and the ratio is taken within the pair, as this machine's speed drifts;
//! the figure quoted is the median over rounds against the fastest form.
//! Needs `torch` and `safetensors` in `python3` (or `$KUBM_PYTHON`).
//!
//!     cargo bench --bench train_speed [-- EPOCHS [ROUNDS]]

use std::collections::HashMap;
use std::process::Command;

use candle_core::{DType, Device, Tensor};
use candle_nn::VarBuilder;
use kubm::features::{FlowAeConfig, FlowAutoencoder};
use kubm::model::dataset::DemoSet;
use kubm::model::train::fit_kubm;
use kubm::model::{FeatureSource, KubmConfig};
use kubm::recording::{Episode, Split};
use kubm::sim::{self, SimConfig, tasks::TaskKind};

fn main() {
    let numbers: Vec<usize> = std::env::args()
        .skip(1)
        .filter_map(|a| a.parse().ok())
        .collect();
    let epochs = numbers.first().copied().unwrap_or(4).max(2);
    let rounds = numbers.get(1).copied().unwrap_or(2).max(1);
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
        "{count} windows of {} x {d_xi}, batch {}, {epochs} epochs, {threads} threads, {rounds} rounds",
        kcfg.horizon + 1,
        kcfg.batch_size
    );
    let w = kubm::model::train::Windows {
        values: &windows,
        count,
        d_xi,
        d_q: 0,
    };
    let script = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/benches/reference/kubm_torch.py"
    );
    let python = std::env::var("KUBM_PYTHON").unwrap_or_else(|_| "python3".into());
    let mut mkl_paths = vec![("mkl", None)];
    if let Some(shim) = intel_path_shim(dir.path()) {
        mkl_paths.push(("mkl-intel-path", Some(shim)));
    }
    // Every PyTorch run is paired with a Rust run just before it, and the
    // ratio is taken within the pair: this machine's speed drifts by a third
    // over a minute, more than the gaps measured.
    let rust_epoch = || {
        let fit = fit_kubm(w, &[], &kcfg, 0, |_| {}).unwrap();
        let secs: Vec<f64> = fit.log.iter().map(|e| e.secs).collect();
        (
            steady(&secs),
            fit.log.last().map_or(f64::NAN, |e| e.train_loss),
        )
    };
    let mut ratios: Vec<(String, Vec<f64>)> = Vec::new();
    for round in 1..=rounds {
        for (mkl, shim) in &mkl_paths {
            for form in ["loop", "stacked", "powers", "compiled"] {
                let (rust, rust_loss) = rust_epoch();
                let mut cmd = Command::new(&python);
                cmd.args([script, "bench", "--windows", path_str(&path)])
                    .args([
                        "--epochs",
                        &epochs.to_string(),
                        "--batch-size",
                        &kcfg.batch_size.to_string(),
                    ])
                    .args(["--threads", &threads.to_string(), "--loss", form]);
                if let Some(shim) = shim {
                    cmd.env("LD_PRELOAD", shim);
                }
                let name = format!("{form}, {mkl}");
                let o = match cmd.output() {
                    Ok(o) if o.status.success() => o,
                    Ok(o) => {
                        println!(
                            "round {round}: pytorch ({name}) failed: {}",
                            String::from_utf8_lossy(&o.stderr)
                        );
                        continue;
                    }
                    Err(e) => {
                        println!("pytorch reference not run ({python}): {e}");
                        return;
                    }
                };
                let text = String::from_utf8_lossy(&o.stdout);
                let Some(v) = text
                    .lines()
                    .last()
                    .and_then(|l| serde_json::from_str::<serde_json::Value>(l).ok())
                else {
                    println!("round {round}: pytorch ({name}): no result in {text}");
                    continue;
                };
                let secs: Vec<f64> = v["epoch_secs"]
                    .as_array()
                    .map(|a| a.iter().filter_map(|x| x.as_f64()).collect())
                    .unwrap_or_default();
                let torch = steady(&secs);
                println!(
                    "round {round}: rust {rust:.3} s / epoch (loss {rust_loss:.4}) | pytorch {} ({name}) {torch:.3} s / epoch (first {:.2} s, loss {:.4}) | ratio {:.3}",
                    v["torch"].as_str().unwrap_or("?"),
                    secs.first().copied().unwrap_or(f64::NAN),
                    v["final_loss"].as_f64().unwrap_or(f64::NAN),
                    rust / torch
                );
                match ratios.iter_mut().find(|(n, _)| *n == name) {
                    Some((_, r)) => r.push(rust / torch),
                    None => ratios.push((name, vec![rust / torch])),
                }
            }
        }
    }
    // Against each form, the median ratio over the rounds; the fastest form
    // is the one Rust compares worst against.
    let mut summary: Vec<(String, f64)> =
        ratios.iter().map(|(n, r)| (n.clone(), median(r))).collect();
    summary.sort_by(|a, b| b.1.total_cmp(&a.1));
    for (name, r) in &summary {
        println!("rust / pytorch ({name}), median over {rounds} rounds: {r:.3}");
    }
    if let Some((name, r)) = summary.first() {
        println!("ratio rust / fastest pytorch ({name}): {r:.3}");
    }
}

fn path_str(p: &std::path::Path) -> &str {
    p.to_str().expect("temporary path is UTF-8")
}

/// The median of the epochs after the first (the first alone if that is all).
fn steady(epoch_secs: &[f64]) -> f64 {
    match epoch_secs {
        [] => f64::NAN,
        [only] => *only,
        [_, rest @ ..] => median(rest),
    }
}

fn median(values: &[f64]) -> f64 {
    let mut v = values.to_vec();
    v.sort_by(f64::total_cmp);
    let n = v.len();
    match n {
        0 => f64::NAN,
        _ if n % 2 == 1 => v[n / 2],
        _ => (v[n / 2 - 1] + v[n / 2]) / 2.0,
    }
}

/// On a CPU that is not Intel's: a shared object whose
/// `mkl_serv_intel_cpu_true` says it is, so a preloaded MKL takes the code
/// path it takes on Intel's CPUs (AVX-512 where there is AVX-512). `None` on
/// Intel's CPUs or without a C compiler.
fn intel_path_shim(dir: &std::path::Path) -> Option<String> {
    let cpuinfo = std::fs::read_to_string("/proc/cpuinfo").ok()?;
    if cpuinfo.contains("GenuineIntel") {
        return None;
    }
    let src = dir.join("intel_path.c");
    let lib = dir.join("libintel_path.so");
    std::fs::write(&src, "int mkl_serv_intel_cpu_true(void) { return 1; }\n").ok()?;
    let ok = Command::new("cc")
        .args(["-shared", "-fPIC", "-o"])
        .arg(&lib)
        .arg(&src)
        .status()
        .ok()?
        .success();
    ok.then(|| lib.to_string_lossy().into_owned())
}
