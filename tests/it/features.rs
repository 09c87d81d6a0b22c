//! Flow features: the point grid, the autoencoder, and its plain-Rust twin used
//! at planning time.

use crate::common;

use candle_core::{DType, Device, Tensor};
use candle_nn::VarBuilder;
use kubm::features::flow::{
    GRID_LEN, grid_from_points, mean_grid_mse, points_from_grid, train_flow_ae,
};
use kubm::features::{FlowAeConfig, FlowAutoencoder};
use kubm::plan::flow_net::FlowNet;
use kubm::sim::tasks::TaskKind;

#[test]
fn grid_order_is_row_major_and_normalised() {
    let pts: Vec<[f32; 2]> = (0..256).map(|k| [k as f32, 2.0 * k as f32]).collect();
    let mut g = vec![0.0; GRID_LEN];
    grid_from_points(&pts, 160.0, 320.0, &mut g);
    // Point 17 is row 1, column 1: index 17 in channel 0 and 256 + 17 in channel 1.
    assert_eq!(g[17], 17.0 / 160.0);
    assert_eq!(g[256 + 17], 34.0 / 320.0);
    let back = points_from_grid(&g, 160.0, 320.0);
    for (a, b) in back.iter().zip(&pts) {
        assert!((a[0] - b[0]).abs() < 1e-4 && (a[1] - b[1]).abs() < 1e-4);
    }
}

#[test]
fn autoencoder_shapes_and_plain_rust_twin_agree() {
    // The default width, and widths that leave the fast forms' blocks of 4
    // channels a remainder.
    for hidden_channels in [8, 3, 13] {
        twin_agrees(FlowAeConfig {
            hidden_channels,
            ..FlowAeConfig::default()
        });
    }
}

fn twin_agrees(cfg: FlowAeConfig) {
    let map = FlowAutoencoder::init(&cfg, 7).unwrap();
    let ae = FlowAutoencoder::new(
        &cfg,
        VarBuilder::from_varmap(&map, DType::F32, &Device::Cpu),
    )
    .unwrap();
    let grids: Vec<f32> = (0..3 * GRID_LEN)
        .map(|i| ((i * 37) % 101) as f32 / 101.0)
        .collect();
    let x = Tensor::from_slice(&grids, (3, 2, 16, 16), &Device::Cpu).unwrap();
    let z = ae.encode(&x).unwrap();
    assert_eq!(z.dims(), [3, 128]);
    let y = ae.decode(&z).unwrap();
    assert_eq!(y.dims(), [3, 2, 16, 16]);

    let tensors: std::collections::HashMap<String, candle_core::Tensor> = map
        .data()
        .lock()
        .unwrap()
        .iter()
        .map(|(k, v)| (k.clone(), v.as_tensor().clone()))
        .collect();
    let net = FlowNet::from_values(
        |name| Ok(tensors[name].flatten_all()?.to_vec1::<f32>()?),
        cfg.hidden_channels,
    )
    .unwrap();
    let z_all = z.to_vec2::<f32>().unwrap();
    let y_all = y.flatten_from(1).unwrap().to_vec2::<f32>().unwrap();
    for b in 0..3 {
        let grid = &grids[b * GRID_LEN..(b + 1) * GRID_LEN];
        for zr in [net.encode(grid), net.encode_direct(grid)] {
            assert_eq!(zr.len(), z_all[b].len());
            for (p, q) in zr.iter().zip(&z_all[b]) {
                assert!(
                    (p - q).abs() < 1e-5,
                    "encode, {} channels: {p} vs {q}",
                    cfg.hidden_channels
                );
            }
        }
        for yr in [net.decode(&z_all[b]), net.decode_direct(&z_all[b])] {
            assert_eq!(yr.len(), y_all[b].len());
            for (p, q) in yr.iter().zip(&y_all[b]) {
                assert!(
                    (p - q).abs() < 1e-5,
                    "decode, {} channels: {p} vs {q}",
                    cfg.hidden_channels
                );
            }
        }
    }
}

#[test]
fn autoencoder_learns_simulated_tracks() {
    let eps = common::small_episodes(TaskKind::Relocate, 3, 30);
    // small_episodes tracks 16 points; build full 256-point frames from the sim instead.
    let mut cfg = kubm::sim::SimConfig::new(TaskKind::Relocate);
    cfg.episodes = 3;
    cfg.steps = 30;
    cfg.render = false;
    let full = kubm::sim::generate(&cfg, |_| {}).unwrap();
    assert_eq!(eps.len(), full.len());
    let mut grids = Vec::new();
    for (i, e) in full.iter().enumerate() {
        grids.extend(kubm::model::dataset::episode_grids(e, i).unwrap());
    }
    let ae_cfg = FlowAeConfig {
        epochs: 40,
        batch_size: 16,
        ..FlowAeConfig::default()
    };
    let (_, log) = train_flow_ae(&grids, None, &ae_cfg, 0, |_| {}).unwrap();
    let first = log.first().unwrap().loss;
    let last = log.last().unwrap().loss;
    assert!(last < first / 5.0, "loss {first} -> {last}");
    assert!(
        (log[1].lr - 3e-3 * 0.995).abs() < 1e-12,
        "exponential decay per epoch"
    );
    // Seeded: the same run gives the same losses.
    let (_, again) = train_flow_ae(&grids, None, &ae_cfg, 0, |_| {}).unwrap();
    assert_eq!(log, again);
}

/// A tracker that reports hidden points at made-up positions: with
/// `mask_hidden` those positions are no targets, and the autoencoder learns
/// the visible points far better than when it must also reproduce the junk.
#[test]
fn hidden_points_can_be_left_out_of_the_autoencoder_loss() {
    let mut cfg = kubm::sim::SimConfig::new(TaskKind::Relocate);
    cfg.episodes = 3;
    cfg.steps = 30;
    cfg.render = false;
    let mut eps = kubm::sim::generate(&cfg, |_| {}).unwrap();
    let mut rng = kubm::rng::Rng::new(5);
    for e in &mut eps {
        let tr = e.tracks.as_mut().unwrap();
        for (p, v) in tr.points_px.iter_mut().zip(tr.visible.iter_mut()) {
            if rng.unit() < 0.4 {
                *v = false;
                *p = [
                    rng.uniform(0.0, 160.0) as f32,
                    rng.uniform(0.0, 160.0) as f32,
                ];
            }
        }
    }
    let (mut grids, mut weights) = (Vec::new(), Vec::new());
    for (i, e) in eps.iter().enumerate() {
        grids.extend(kubm::model::dataset::episode_grids(e, i).unwrap());
        weights.extend(kubm::model::dataset::episode_visibility(e, i).unwrap());
    }
    let visible = weights.iter().filter(|&&w| w > 0.0).count();
    assert!(visible > grids.len() / 2 && visible < grids.len() * 7 / 10);
    // The baseline over visible values only differs from the plain one.
    let (plain, masked) = (
        mean_grid_mse(&grids, None),
        mean_grid_mse(&grids, Some(&weights)),
    );
    assert!(masked < 0.5 * plain, "{masked} vs {plain}");
    // The paper's initialisation: started at the data's mean, the masked AE
    // here takes more than 60 epochs to leave the mean frame (3.3e-3
    // against 3.2e-3), so the comparison would say nothing about the mask.
    let ae_cfg = FlowAeConfig {
        epochs: 60,
        batch_size: 16,
        lr: 1e-2,
        output_bias_from_data: false,
        ..FlowAeConfig::default()
    };
    // Reconstruction error over the visible points only, for an AE trained
    // with or without the mask.
    let visible_mse = |w: Option<&[f32]>| {
        let (map, log) = train_flow_ae(&grids, w, &ae_cfg, 0, |_| {}).unwrap();
        let ae = FlowAutoencoder::new(
            &ae_cfg,
            VarBuilder::from_varmap(&map, DType::F32, &Device::Cpu),
        )
        .unwrap();
        let n = grids.len() / GRID_LEN;
        let x = Tensor::from_slice(&grids, (n, 2, 16, 16), &Device::Cpu).unwrap();
        let r = ae
            .reconstruct(&x)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        let (mut sq, mut count) = (0.0f64, 0.0f64);
        for ((a, b), &wv) in r.iter().zip(&grids).zip(&weights) {
            sq += f64::from(wv) * f64::from(a - b).powi(2);
            count += f64::from(wv);
        }
        (sq / count, log.last().unwrap().loss)
    };
    let (with_mask, loss_masked) = visible_mse(Some(&weights));
    let (without, _) = visible_mse(None);
    // The logged loss is the visible points' error.
    assert!(
        (loss_masked - with_mask).abs() < 0.5 * with_mask,
        "{loss_masked} vs {with_mask}"
    );
    // Made to reproduce the junk, the plain AE loses to the mean frame on the
    // visible points (7.1e-3 against 3.2e-3 here); the masked one beats it.
    assert!(without > masked, "unmasked {without}, mean frame {masked}");
    assert!(
        with_mask < masked,
        "masked {with_mask}, mean frame {masked}"
    );
    assert!(
        with_mask < 0.5 * without,
        "visible-point error: masked {with_mask}, unmasked {without}"
    );
}

/// `output_bias_from_data` starts the decoder's output bias at each channel's
/// mean (x / width, y / height over the frames), so no output starts dead.
#[test]
fn output_bias_can_start_at_the_data_mean() {
    let mut grids = vec![0.0f32; 4 * GRID_LEN];
    for (i, g) in grids.iter_mut().enumerate() {
        *g = if (i % GRID_LEN) < GRID_LEN / 2 {
            0.2
        } else {
            0.7
        };
    }
    let cfg = FlowAeConfig {
        epochs: 1,
        lr: 1e-9,
        output_bias_from_data: true,
        ..FlowAeConfig::default()
    };
    let (map, _) = train_flow_ae(&grids, None, &cfg, 0, |_| {}).unwrap();
    let bias = map.data().lock().unwrap()["decoder.2.bias"]
        .as_tensor()
        .to_vec1::<f32>()
        .unwrap();
    assert!(
        (bias[0] - 0.2).abs() < 1e-4 && (bias[1] - 0.7).abs() < 1e-4,
        "{bias:?}"
    );
    // Off: PyTorch's draw, within +-1/sqrt(32).
    let (map, _) = train_flow_ae(
        &grids,
        None,
        &FlowAeConfig {
            output_bias_from_data: false,
            ..cfg
        },
        0,
        |_| {},
    )
    .unwrap();
    let bias = map.data().lock().unwrap()["decoder.2.bias"]
        .as_tensor()
        .to_vec1::<f32>()
        .unwrap();
    assert!(
        bias.iter().all(|b| b.abs() <= 0.18) && (bias[1] - 0.7).abs() > 0.3,
        "{bias:?}"
    );
}
