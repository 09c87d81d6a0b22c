//! The training commands: `kubm train` (flow autoencoder and K-UBM),
//! `kubm train-kodex` (the KODex baseline by least squares) and
//! `kubm train-reactive` (the reactive action-chunking baseline).

use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use clap::Args;

use kubm::model::kodex::{Kodex, KodexMeta, LiftVariant, save_kodex};
use kubm::model::reactive::{
    ReactiveConfig, ReactiveDemo, ReactiveMeta, fit_reactive, save_reactive,
};
use kubm::model::{
    self, DemoSet, FeatureSource, ModelMeta, Provenance, TrainConfig, TrainEvent, load_model,
};
use kubm::plan::Planner;
use kubm::recording::{self, Episode, EpisodeMeta, Series, Split};

use super::common::{
    FeaturesArg, LiftArg, command_line, ensure_writable, progress, read_all, read_config,
};

#[derive(Args)]
pub struct TrainArgs {
    /// Training config (TOML); paper defaults without one.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Recordings to learn from: train-split episodes train, test-split episodes validate.
    #[arg(long, required = true, num_args = 1..)]
    data: Vec<PathBuf>,
    /// Recordings whose episodes (of any split) validate instead of the test
    /// split of --data: the validation loss and the choice of K then leave
    /// the test demos untouched. Read with the same --topic-map as --data.
    #[arg(long, num_args = 1..)]
    val_data: Vec<PathBuf>,
    /// Model folder to write.
    #[arg(long)]
    out: PathBuf,
    /// Topic map (TOML) for bags recorded with other topic names.
    #[arg(long)]
    topic_map: Option<PathBuf>,
    /// K-UBM epochs (overrides the config).
    #[arg(long)]
    epochs: Option<usize>,
    /// Flow autoencoder epochs (overrides the config).
    #[arg(long)]
    ae_epochs: Option<usize>,
    #[arg(long)]
    seed: Option<u64>,
    /// Prediction horizon H of the multi-step loss.
    #[arg(long)]
    horizon: Option<usize>,
    #[arg(long)]
    batch_size: Option<usize>,
    /// Visual features: flow (from tracked points) or external (stored in the recording).
    #[arg(long, value_enum)]
    features: Option<FeaturesArg>,
}

#[derive(Args)]
pub struct KodexArgs {
    /// Recordings to fit on (train-split episodes).
    #[arg(long, required = true, num_args = 1..)]
    data: Vec<PathBuf>,
    /// Model folder to write.
    #[arg(long)]
    out: PathBuf,
    /// Lift (the paper's appendix).
    #[arg(long, value_enum, default_value = "v2")]
    lift: LiftArg,
    /// Ridge (Tikhonov) weight of the least squares.
    #[arg(long, default_value_t = 1e-6)]
    ridge: f64,
    /// K-UBM model folder whose flow autoencoder encodes the tracked points;
    /// without it the recordings' external features are used.
    #[arg(long)]
    flow_model: Option<PathBuf>,
    /// Topic map (TOML) for bags recorded with other topic names.
    #[arg(long)]
    topic_map: Option<PathBuf>,
}

#[derive(Args)]
pub struct RefitArgs {
    /// K-UBM model folder whose lift (and flow autoencoder) is kept.
    #[arg(long)]
    model: PathBuf,
    /// Recordings to fit on (train-split episodes).
    #[arg(long, required = true, num_args = 1..)]
    data: Vec<PathBuf>,
    /// Recordings whose episodes (of any split) score the candidate Ks
    /// (several --ridge values, --keep-trained-if-better); without them every
    /// fifth train demo is held out of the fit to score them. Read with the
    /// same --topic-map as --data.
    #[arg(long, num_args = 1..)]
    val_data: Vec<PathBuf>,
    /// Model folder to write (a copy of --model with the refitted K).
    #[arg(long)]
    out: PathBuf,
    /// Ridge (Tikhonov) weight of the least squares; with several, the one
    /// whose K predicts every fifth train demo (held out of the fit) best.
    #[arg(long, num_args = 1.., default_values_t = [1e-6])]
    ridge: Vec<f64>,
    /// Keep the model's trained K when it predicts the held-out demos better
    /// than every least-squares K (what `kubm.koopman_refit = "validated"` does
    /// in training).
    #[arg(long)]
    keep_trained_if_better: bool,
    /// Then move eigenvalues of modulus above this onto the circle of this
    /// radius (as `koopman_max_radius` does in training).
    #[arg(long)]
    max_radius: Option<f64>,
    /// Topic map (TOML) for bags recorded with other topic names.
    #[arg(long)]
    topic_map: Option<PathBuf>,
}

#[derive(Args)]
pub struct ReactiveArgs {
    /// Recordings to learn from (train-split episodes).
    #[arg(long, required = true, num_args = 1..)]
    data: Vec<PathBuf>,
    /// K-UBM model folder whose flow autoencoder encodes the tracked points.
    #[arg(long)]
    flow_model: PathBuf,
    /// Model folder to write.
    #[arg(long)]
    out: PathBuf,
    /// Commands predicted per query (chunk size C).
    #[arg(long, default_value_t = 10)]
    chunk: usize,
    #[arg(long, default_value_t = 300)]
    epochs: usize,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Topic map (TOML) for bags recorded with other topic names.
    #[arg(long)]
    topic_map: Option<PathBuf>,
}

pub fn train(a: TrainArgs, quiet: bool) -> Result<()> {
    let mut cfg = match &a.config {
        Some(p) => TrainConfig::load(p)?,
        None => TrainConfig::default(),
    };
    if let Some(e) = a.epochs {
        cfg.kubm.epochs = e;
    }
    if let Some(e) = a.ae_epochs {
        cfg.flow_ae.epochs = e;
    }
    if let Some(s) = a.seed {
        cfg.seed = s;
    }
    if let Some(h) = a.horizon {
        cfg.kubm.horizon = h;
    }
    if let Some(b) = a.batch_size {
        cfg.kubm.batch_size = b;
    }
    if let Some(f) = a.features {
        cfg.features = f.into();
    }
    let read_cfg = read_config(a.topic_map.as_deref())?;
    let episodes = read_all(&a.data, &read_cfg)?;
    let validation = if a.val_data.is_empty() {
        None
    } else {
        let reference = episodes.iter().find(|e| e.meta.split == Split::Train);
        let mut v = Vec::new();
        for f in &a.val_data {
            let rec = recording::read_recording(f, &read_cfg)?;
            if let Some(r) = reference {
                for (i, ep) in rec.episodes.iter().enumerate() {
                    check_like(r, ep)
                        .with_context(|| format!("--val-data {}, episode {i}", f.display()))?;
                }
            }
            v.extend(rec.episodes);
        }
        if v.is_empty() {
            bail!("no episodes in the --val-data recordings");
        }
        Some(v)
    };
    let summary = train_and_save(
        &episodes,
        validation.as_deref(),
        &a.data,
        &cfg,
        &a.out,
        quiet,
    )?;
    if !quiet {
        outln!("{summary}")?;
    }
    Ok(())
}

/// A validation episode must have the training demos' joints, goal size and
/// kind of visual input.
fn check_like(train: &Episode, ep: &Episode) -> Result<()> {
    let names = |e: &Episode| {
        e.meta
            .joints
            .iter()
            .map(|j| j.name.clone())
            .collect::<Vec<_>>()
    };
    if names(ep) != names(train) {
        bail!(
            "joints {:?}; the training demos have {:?}",
            names(ep),
            names(train)
        );
    }
    let goal = |e: &Episode| e.meta.goal.as_ref().map_or(0, Vec::len);
    if goal(ep) != goal(train) {
        bail!(
            "a goal of {} values; the training demos have {} (a bag's goal comes from its topic map: \
             [episode] goal = [...], or goal in an [[episodes]] entry)",
            goal(ep),
            goal(train)
        );
    }
    if ep.tracks.is_some() != train.tracks.is_some()
        || ep.features.is_some() != train.features.is_some()
    {
        bail!(
            "tracked points or features where the training demos have none, or the reverse \
             (attach points with `kubm import-tracks`; features come from the topic map's `features` topic)"
        );
    }
    Ok(())
}

/// Trains the flow autoencoder and K-UBM on the train-split `episodes` (the
/// test split validates, or every episode of `validation` when given), with a
/// progress bar, and writes the model folder. Returns a one-line summary.
pub fn train_and_save(
    episodes: &[Episode],
    validation: Option<&[Episode]>,
    data: &[PathBuf],
    cfg: &TrainConfig,
    out: &Path,
    quiet: bool,
) -> Result<String> {
    let train: Vec<&Episode> = episodes
        .iter()
        .filter(|e| e.meta.split == Split::Train)
        .collect();
    let val: Vec<&Episode> = match validation {
        Some(v) => v.iter().collect(),
        None => episodes
            .iter()
            .filter(|e| e.meta.split == Split::Test)
            .collect(),
    };
    if train.is_empty() {
        bail!(
            "no train-split episodes in {}",
            data.iter()
                .map(|p| p.display().to_string())
                .collect::<Vec<_>>()
                .join(", ")
        );
    }
    let first = train[0];
    ensure_writable(out)?;
    let ae_epochs = if cfg.features == FeatureSource::Flow {
        cfg.flow_ae.epochs
    } else {
        0
    };
    let pb = progress(
        (ae_epochs + cfg.kubm.epochs) as u64,
        quiet,
        "training epochs",
    );
    let started = std::time::Instant::now();
    let outcome = model::train(&train, &val, cfg, |ev| match ev {
        TrainEvent::FlowAe(e) => {
            pb.set_message(format!("flow autoencoder: mse {:.3e}", e.loss));
            pb.inc(1);
        }
        TrainEvent::Kubm(e) => {
            let val = e
                .val_loss
                .map(|v| format!(" val {v:.4}"))
                .unwrap_or_default();
            pb.set_message(format!(
                "K-UBM: loss {:.4}{val} rho(K) {:.4}",
                e.train_loss, e.spectral_radius
            ));
            pb.inc(1);
        }
    })?;
    pb.finish_and_clear();
    let last = outcome.kept_epoch();
    let meta = ModelMeta::new(
        &outcome,
        cfg,
        &first.meta,
        Provenance {
            trained_on: data.iter().map(|p| p.display().to_string()).collect(),
            command: command_line(),
        },
    );
    model::save_model(out, &outcome, &meta)?;
    if let Some((epoch, loss)) = outcome.diverged {
        bail!(
            "training diverged at epoch {epoch} (loss {loss}); kept the weights of the last good epoch ({}) in {}",
            outcome.log.len(),
            out.display()
        );
    }
    {
        let ae = outcome
            .flow_log
            .last()
            .map(|e| {
                let vs = outcome
                    .flow_baseline_mse
                    .map(|b| {
                        if e.loss < b {
                            format!(" ({:.1}x below the mean frame's {b:.3e})", b / e.loss)
                        } else {
                            format!(" (NOT below the mean frame's {b:.3e}: it did not learn)")
                        }
                    })
                    .unwrap_or_default();
                // The grid holds x / W and y / H: back to pixels, per coordinate.
                let px = match (meta.image_width_px, meta.image_height_px) {
                    (Some(w), Some(h)) => format!(
                        " = {:.2} px RMS",
                        (e.loss * (f64::from(w).powi(2) + f64::from(h).powi(2)) / 2.0).sqrt()
                    ),
                    _ => String::new(),
                };
                format!("flow autoencoder mse {:.3e}{px}{vs}, ", e.loss)
            })
            .unwrap_or_default();
        Ok(format!(
            "trained on {} demos ({} validation) in {:.1} s: {ae}K-UBM loss {:.4}{}, spectral radius {:.4}{}{}; wrote {}",
            train.len(),
            val.len(),
            started.elapsed().as_secs_f64(),
            meta.final_train_loss.unwrap_or(f64::NAN),
            meta.final_val_loss
                .map(|v| format!(" (val {v:.4})"))
                .unwrap_or_default(),
            last.map_or(f64::NAN, |e| e.spectral_radius),
            meta.selected_epoch
                .map(|e| format!(
                    ", kept epoch {} of {} (lowest validation loss)",
                    e + 1,
                    meta.epochs_done
                ))
                .unwrap_or_default(),
            meta.koopman_selection
                .as_ref()
                .map(|s| format!("; {s}"))
                .unwrap_or_default(),
            out.display()
        ))
    }
}

/// The train-split episodes of `data` as behavioural-state sequences in the
/// units of a model: its flow autoencoder's features (or the recordings'
/// external ones) times `scale`.
fn state_sequences(
    data: &[PathBuf],
    topic_map: Option<&std::path::Path>,
    flow: Option<&Planner>,
    scale: Option<f64>,
    every_split: bool,
) -> Result<(DemoSet, Vec<Episode>, f64)> {
    let read_cfg = read_config(topic_map)?;
    let mut episodes = Vec::new();
    for f in data {
        for (index, mut ep) in recording::read_recording(f, &read_cfg)?
            .episodes
            .into_iter()
            .enumerate()
        {
            if every_split || ep.meta.split == Split::Train {
                let mut feats = Series::new(0);
                for t in 0..ep.len() {
                    let feat = kubm::eval::open_loop::kodex_feature(flow, &ep, t)
                        .with_context(|| format!("{}, episode {index}, step {t}", f.display()))?;
                    if t == 0 {
                        feats = Series::new(feat.len());
                    }
                    feats.push(&feat.iter().map(|&x| f64::from(x)).collect::<Vec<_>>());
                }
                ep.features = Some(feats);
                episodes.push(ep);
            }
        }
    }
    if episodes.is_empty() {
        bail!(
            "no {}episodes in {}",
            if every_split { "" } else { "train-split " },
            data.iter()
                .map(|p| p.display().to_string())
                .collect::<Vec<_>>()
                .join(", ")
        );
    }
    let refs: Vec<&Episode> = episodes.iter().collect();
    let set = DemoSet::from_episodes(&refs, FeatureSource::External, None)?;
    let scale = scale.unwrap_or_else(|| set.scale());
    Ok((set, episodes, scale))
}

pub fn refit_koopman(a: RefitArgs, quiet: bool) -> Result<()> {
    if let Some(r) = a.max_radius
        && !(r.is_finite() && r > 0.0)
    {
        bail!("--max-radius {r}: expected a number above 0");
    }
    for &r in &a.ridge {
        kubm::model::refit::check_ridge(r).with_context(|| format!("--ridge {r}"))?;
    }
    let model = load_model(&a.model)?;
    let planner = Planner::from_model(&model)?;
    // Latent trajectories of the recordings' episodes (train split, or all).
    let latents_of = |files: &[PathBuf], every_split: bool| -> Result<(Vec<_>, usize)> {
        let (set, episodes, scale) = state_sequences(
            files,
            a.topic_map.as_deref(),
            Some(&planner),
            Some(model.meta.scale),
            every_split,
        )?;
        if set.d_xi() != model.meta.d_xi {
            bail!(
                "{}: the data's behavioural state has {} values, the model {} (joints, features and goal must match)",
                files
                    .iter()
                    .map(|p| p.display().to_string())
                    .collect::<Vec<_>>()
                    .join(", "),
                set.d_xi(),
                model.meta.d_xi
            );
        }
        let sequences: Vec<Vec<f32>> = set
            .demos
            .iter()
            .map(|d| set.behavioral_states(d, scale))
            .collect();
        let latents = kubm::plan::refit::latent_trajectories(&planner, &sequences)?;
        Ok((latents, episodes.len()))
    };
    let started = std::time::Instant::now();
    let (latents, demos) = latents_of(&a.data, false)?;
    let validation = if a.val_data.is_empty() {
        Vec::new()
    } else {
        latents_of(&a.val_data, true)?.0
    };
    // Only once the data read: a folder is made for a refit that can run.
    ensure_writable(&a.out)?;
    let trained = planner.koopman().map(f64::from);
    let (selection, refit) = kubm::model::refit::select_koopman(
        &latents,
        &validation,
        planner.d_xi,
        a.keep_trained_if_better.then_some(&trained),
        &a.ridge,
    )?;
    let (mut k, pairs) = refit.unwrap_or_else(|| (planner.koopman().clone(), 0));
    if let Some(r) = a.max_radius {
        let k64 = k.map(f64::from);
        let (projected, _) = kubm::model::stable::project_radius(&k64, r)
            .or_else(|| kubm::model::stable::project_by_eigenvectors(&k64, r))
            .ok_or_else(|| {
                anyhow::anyhow!("the eigenvalues of the refitted K could not be computed")
            })?;
        k = projected.map(|v| v as f32);
    }
    let mut meta = model.meta.clone();
    meta.command = std::env::args().collect::<Vec<_>>().join(" ");
    meta.koopman_refit = selection.kept_ridge.map(|ridge| kubm::model::KoopmanRefit {
        ridge,
        max_radius: a.max_radius,
        pairs,
        data: a.data.iter().map(|p| p.display().to_string()).collect(),
        from: a.model.display().to_string(),
    });
    meta.koopman_selection = (!selection.candidates.is_empty()).then(|| selection.clone());
    kubm::model::save_with_koopman(&model, &k, &meta, &a.out)?;
    if !quiet {
        let rho = kubm::plan::spectral::eigenvalues(k.nrows(), |i, j| f64::from(k[(i, j)]))
            .iter()
            .map(|(re, im)| re.hypot(*im))
            .fold(0.0, f64::max);
        outln!(
            "{selection}; fitted on {demos} train demos in {:.2} s ({} x {}{}): spectral radius {rho:.4}; wrote {}",
            started.elapsed().as_secs_f64(),
            k.nrows(),
            k.ncols(),
            if selection.kept_ridge.is_some() {
                format!(", {pairs} pairs")
            } else {
                String::new()
            },
            a.out.display()
        )?;
    }
    Ok(())
}

pub fn train_kodex(a: KodexArgs, quiet: bool) -> Result<()> {
    ensure_writable(&a.out)?;
    let variant = LiftVariant::from(a.lift);
    let flow = match &a.flow_model {
        Some(dir) => Some(Planner::from_model(&load_model(dir)?)?),
        None => None,
    };
    let (set, episodes, scale) =
        state_sequences(&a.data, a.topic_map.as_deref(), flow.as_ref(), None, false)?;
    let sequences: Vec<Vec<f64>> = set
        .demos
        .iter()
        .map(|d| {
            set.behavioral_states(d, scale)
                .iter()
                .map(|&v| f64::from(v))
                .collect()
        })
        .collect();
    let started = std::time::Instant::now();
    let model = Kodex::fit(&sequences, set.d_q, set.d_v(), variant, a.ridge, scale)?;
    let pairs: usize = set.demos.iter().map(|d| d.steps - 1).sum();
    let first = &episodes[0];
    let meta = KodexMeta {
        variant,
        n_h: set.d_q,
        n_o: set.d_v(),
        d_feat: set.d_feat,
        d_goal: set.d_goal,
        scale,
        ridge: a.ridge,
        features: if flow.is_some() {
            FeatureSource::Flow
        } else {
            FeatureSource::External
        },
        flow_model: a.flow_model.as_ref().map(|p| p.display().to_string()),
        joint_names: first.meta.joints.iter().map(|j| j.name.clone()).collect(),
        dt_secs: first.meta.dt_secs,
        task: first.meta.task.clone(),
        trained_on: a.data.iter().map(|p| p.display().to_string()).collect(),
        pairs,
    };
    save_kodex(&a.out, &model, &meta)?;
    if !quiet {
        outln!(
            "fitted KODex {:?} (lift {}) on {} pairs from {} demos in {:.2} s; wrote {}",
            variant,
            model.dim(),
            pairs,
            episodes.len(),
            started.elapsed().as_secs_f64(),
            a.out.display()
        )?;
    }
    Ok(())
}

pub fn train_reactive(a: ReactiveArgs, quiet: bool) -> Result<()> {
    ensure_writable(&a.out)?;
    let flow = Planner::from_model(&load_model(&a.flow_model)?)?;
    let read_cfg = read_config(a.topic_map.as_deref())?;
    let mut demos = Vec::new();
    let mut first: Option<EpisodeMeta> = None;
    for f in &a.data {
        for ep in recording::read_recording(f, &read_cfg)?.episodes {
            if ep.meta.split != Split::Train {
                continue;
            }
            let tracks = ep
                .tracks
                .as_ref()
                .with_context(|| format!("{}: an episode has no tracked points", f.display()))?;
            let mut feature = Vec::new();
            for t in 0..ep.len() {
                feature.extend(
                    flow.flow_feature(tracks.points_at(t))
                        .context("the flow model has no flow autoencoder")?,
                );
            }
            demos.push(ReactiveDemo {
                steps: ep.len(),
                q: ep.q.data.iter().map(|&v| v as f32).collect(),
                feature,
                goal: ep.meta.goal.iter().flatten().map(|&g| g as f32).collect(),
                actions: ep.a.data.iter().map(|&v| v as f32).collect(),
            });
            first.get_or_insert(ep.meta.clone());
        }
    }
    let Some(first) = first else {
        bail!("no train-split episodes in the data");
    };
    let cfg = ReactiveConfig {
        chunk: a.chunk,
        epochs: a.epochs,
        ..ReactiveConfig::default()
    };
    let d_q = first.joints.len();
    let pb = progress(a.epochs as u64, quiet, "reactive");
    let started = std::time::Instant::now();
    let fit = fit_reactive(&demos, d_q, flow.d_feat, &cfg, a.seed, |epoch, loss| {
        pb.set_position(epoch as u64);
        pb.set_message(format!("reactive loss {loss:.4}"));
    })?;
    pb.finish_and_clear();
    let meta = ReactiveMeta {
        format: 1,
        kubm_version: env!("CARGO_PKG_VERSION").into(),
        seed: a.seed,
        config: cfg,
        d_q,
        d_feat: flow.d_feat,
        d_goal: first.goal.as_ref().map_or(0, Vec::len),
        input_mean: fit.input_mean.clone(),
        input_std: fit.input_std.clone(),
        output_std: fit.output_std.clone(),
        flow_model: Some(a.flow_model.display().to_string()),
        joint_names: first.joints.iter().map(|j| j.name.clone()).collect(),
        dt_secs: first.dt_secs,
        task: first.task.clone(),
        trained_on: a.data.iter().map(|p| p.display().to_string()).collect(),
        samples: fit.samples,
        final_loss: fit.losses.last().copied().unwrap_or(f64::NAN),
    };
    save_reactive(&a.out, &fit, &meta)?;
    if !quiet {
        outln!(
            "trained reactive C={} on {} samples from {} demos in {:.1} s (final loss {:.4}); wrote {}",
            a.chunk,
            fit.samples,
            demos.len(),
            started.elapsed().as_secs_f64(),
            meta.final_loss,
            a.out.display()
        )?;
    }
    Ok(())
}
