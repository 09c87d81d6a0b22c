//! The open-loop commands: `kubm plan` (one plan from an episode's first
//! state, printed or written as CSV) and `kubm eval-open-loop` (a plan from
//! each episode's start compared with the demonstration: action RMSE, jerk,
//! point error along the trajectory, the spectrum).

use std::path::PathBuf;

use anyhow::{Context, Result, bail};
use clap::Args;

use kubm::eval::open_loop::{KodexModel, KubmModel, OpenLoopModel, evaluate};
use kubm::eval::report::{open_loop_text, plan_csv, points_csv};
use kubm::model::{ModelKind, load_model};
use kubm::plan::Planner;
use kubm::recording::{self, Episode};

use super::common::{SplitArg, episode_ref, read_all, read_config, write_text};

#[derive(Args)]
pub struct PlanArgs {
    /// Model folder written by `kubm train` or `kubm train-kodex`.
    #[arg(long)]
    model: PathBuf,
    /// Episode to start from, as FILE:INDEX.
    #[arg(long)]
    episode: String,
    /// Plan steps (default: the episode's length).
    #[arg(long)]
    horizon: Option<usize>,
    /// Write the plan as CSV (step, planned and demonstrated actions).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Write the predicted object points as CSV (step, point, x_px, y_px); K-UBM flow models.
    #[arg(long)]
    points_out: Option<PathBuf>,
    /// Topic map (TOML) for bags recorded with other topic names.
    #[arg(long)]
    topic_map: Option<PathBuf>,
}

#[derive(Args)]
pub struct OpenLoopArgs {
    /// Model folder written by `kubm train` or `kubm train-kodex`.
    #[arg(long)]
    model: PathBuf,
    /// Recordings holding the episodes to evaluate.
    #[arg(long, required = true, num_args = 1..)]
    data: Vec<PathBuf>,
    /// Which episodes.
    #[arg(long, value_enum, default_value = "test")]
    split: SplitArg,
    /// Folder for episodes.csv, curves.csv, curves.png, eigenvalues.csv and report.json.
    #[arg(long)]
    out: Option<PathBuf>,
    /// Topic map (TOML) for bags recorded with other topic names.
    #[arg(long)]
    topic_map: Option<PathBuf>,
}

pub fn plan(a: PlanArgs, quiet: bool) -> Result<()> {
    let (file, idx) = episode_ref(&a.episode)?;
    let rec = recording::read_recording(&file, &read_config(a.topic_map.as_deref())?)?;
    let n = rec.episodes.len();
    let ep = rec
        .episodes
        .get(idx)
        .with_context(|| format!("--episode: {} has {n} episodes", file.display()))?;
    let horizon = a.horizon.unwrap_or(ep.len());
    let max = kubm::monitor::MAX_HORIZON;
    if !(1..=max).contains(&horizon) {
        bail!("--horizon {horizon}: expected 1 to {max} plan steps");
    }
    let started = std::time::Instant::now();
    let (plan, names, planner) = if ModelKind::detect(&a.model) == Some(ModelKind::Kodex) {
        let m = KodexModel::load(&a.model)?;
        let x0 = m.initial_state(ep)?;
        (
            kubm::plan::kodex::plan(&m.kodex, &x0, horizon),
            m.meta.joint_names,
            None,
        )
    } else {
        let model = load_model(&a.model)?;
        let planner = Planner::from_model(&model)?;
        let xi0 = kubm::plan::initial_state(&model.meta, &planner, ep)?;
        let plan = planner.plan(&xi0, horizon);
        (plan, model.meta.joint_names, Some(planner))
    };
    let secs = started.elapsed().as_secs_f64();
    // Nothing is written from a plan that is not finite.
    plan.check_finite()
        .with_context(|| format!("{}", a.model.display()))?;
    if let (Some(path), Some(planner)) = (&a.points_out, &planner) {
        let points = planner
            .plan_points(&plan)
            .context("--points-out: the model has no flow autoencoder")?;
        write_text(path, &points_csv(&points))?;
    }
    let (csv, rmse) = plan_csv(&plan, &names, ep, horizon);
    match &a.out {
        Some(out) => {
            write_text(out, &csv)?;
            if !quiet {
                outln!("wrote {horizon} plan steps to {}", out.display())?;
            }
        }
        None => out!("{csv}")?,
    }
    if let Some((rmse, steps)) = rmse.filter(|_| !quiet) {
        eprintln!(
            "action RMSE vs the demonstration over {steps} steps: {rmse:.4}; planning took {:.1} us",
            secs * 1e6
        );
    }
    Ok(())
}

pub fn eval_open_loop(a: OpenLoopArgs, quiet: bool) -> Result<()> {
    let (model, task): (Box<dyn OpenLoopModel>, String) =
        if ModelKind::detect(&a.model) == Some(ModelKind::Kodex) {
            let m = KodexModel::load(&a.model)?;
            let task = format!("{} (KODex {:?})", m.meta.task, m.meta.variant);
            (Box::new(m), task)
        } else {
            let m = KubmModel::new(&load_model(&a.model)?)?;
            let task = m.meta.task.clone();
            (Box::new(m), task)
        };
    let episodes = read_all(&a.data, &read_config(a.topic_map.as_deref())?)?;
    let split = a.split.split();
    let chosen: Vec<(usize, &Episode)> = episodes
        .iter()
        .enumerate()
        .filter(|(_, e)| split.is_none_or(|s| e.meta.split == s))
        .collect();
    if chosen.is_empty() {
        bail!(
            "no {} episodes in the data (try --split all)",
            a.split.name()
        );
    }
    let report = evaluate(model.as_ref(), &chosen)?;
    let text = open_loop_text(&report);
    if !quiet {
        out!("{}", text.table)?;
    }
    if let Some(dir) = &a.out {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        let json = serde_json::to_string_pretty(&report)?;
        for (name, body) in [
            ("episodes.csv", &text.episodes_csv),
            ("joints.csv", &text.joints_csv),
            ("curves.csv", &text.curves_csv),
            ("eigenvalues.csv", &text.eigenvalues_csv),
            ("report.json", &json),
        ] {
            write_text(&dir.join(name), body)?;
        }
        let title = format!("{task}: open-loop plans vs {} demos", report.episodes.len());
        kubm::eval::plot::error_curves_png(&report, &title, &dir.join("curves.png"))?;
        if !quiet {
            outln!(
                "wrote episodes.csv, curves.csv, curves.png, eigenvalues.csv and report.json to {}",
                dir.display()
            )?;
        }
    }
    Ok(())
}
