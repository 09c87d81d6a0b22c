//! `kubm rollout`: one closed-loop episode of K-UBM with the monitor and
//! replanning in the simulator, sent to Rerun (a viewer, or an `.rrd` file):
//! the camera frame, tracked, predicted and replanned points, the monitor
//! error with its threshold, replan and perturbation events, and per joint
//! the plan against the executed command and the measured joint, on `step`
//! and `time` timelines, with a blueprint that lays it out.

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::Args;

use kubm::eval::closed_loop::{MonitoredRunner, Policy, Scenario};
use kubm::monitor::{MonitorConfig, MonitorTrace};
use kubm::plan::Planner;
use kubm::sim::Env;
use kubm::sim::tasks::TaskKind;
use kubm::sim::world::JOINT_NAMES;

#[derive(Args)]
pub struct RolloutArgs {
    /// K-UBM model folder.
    #[arg(long)]
    model: PathBuf,
    /// Built-in task (default: the model's task).
    #[arg(long)]
    task: Option<String>,
    /// Scene seed (episode 0 of this seed).
    #[arg(long, default_value_t = 1000)]
    seed: u64,
    /// nominal, perturb, perturb-goal or blackout.
    #[arg(long, default_value = "perturb")]
    scenario: String,
    /// Step of the perturbation or blackout.
    #[arg(long, default_value_t = 15)]
    at: usize,
    #[arg(long, default_value_t = 100)]
    steps: usize,
    /// Replan threshold (px).
    #[arg(long)]
    threshold: Option<f64>,
    /// Write an .rrd file instead of streaming.
    #[arg(long, conflicts_with = "rerun")]
    save_rrd: Option<PathBuf>,
    /// Stream to a Rerun viewer (spawned if none is running).
    #[arg(long)]
    rerun: bool,
}

/// What one step looked like.
struct Step {
    frame_png: Vec<u8>,
    points_px: Vec<[f32; 2]>,
    visible: Vec<bool>,
    q: Vec<f64>,
    events: Vec<String>,
}

const GREEN: [u8; 4] = [60, 200, 90, 255];
const GREY: [u8; 4] = [150, 150, 150, 255];
const ORANGE: [u8; 4] = [255, 150, 30, 255];
const MAGENTA: [u8; 4] = [220, 70, 220, 255];

pub fn rollout(a: RolloutArgs, quiet: bool) -> Result<()> {
    let loaded = kubm::model::load_model(&a.model)?;
    let planner = Planner::from_model(&loaded)?;
    let task_name = a.task.clone().unwrap_or_else(|| loaded.meta.task.clone());
    let task = TaskKind::from_name(&task_name)
        .with_context(|| format!("--task: `{task_name}`; expected relocate, reorient or open"))?;
    let scenario = Scenario::parse(&a.scenario, a.at).with_context(|| {
        format!(
            "--scenario: `{}`; expected nominal, perturb, perturb-goal or blackout",
            a.scenario
        )
    })?;
    let mut monitor = MonitorConfig {
        horizon: a.steps,
        ..MonitorConfig::default()
    };
    if let Some(t) = a.threshold {
        monitor.rule.threshold = t;
    }
    let mut cfg = scenario.sim_config(task, 1, a.seed, a.steps);
    cfg.render = true;
    cfg.validate()?;
    let mut env = Env::new(&cfg, 0);
    let mut policy = MonitoredRunner::new("kubm + replan", &planner, monitor);
    let mut steps = Vec::with_capacity(a.steps);
    while !env.done() {
        let obs = env.observe();
        let rgb = env.render(obs.blackout);
        let cam = env.camera();
        let png = kubm::sim::camera::encode_png(&rgb, cam.width_px, cam.height_px)?;
        let cmd = policy.act(&env, &obs)?;
        steps.push(Step {
            frame_png: png,
            points_px: obs.points_px.clone(),
            visible: obs.visible.clone(),
            q: obs.q.to_vec(),
            events: obs
                .events
                .iter()
                .map(|e| e.kind.name().to_string())
                .collect(),
        });
        env.act(&cmd);
    }
    let trace = policy
        .take_trace()
        .context("the monitored policy kept no trace")?;
    let rec = match (&a.save_rrd, a.rerun) {
        (Some(path), _) => rerun::RecordingStreamBuilder::new("kubm_rollout")
            .save(path)
            .with_context(|| format!("{}: cannot create the .rrd file", path.display()))?,
        (None, true) => rerun::RecordingStreamBuilder::new("kubm_rollout")
            .spawn()
            .context("cannot start or reach a Rerun viewer (pip install rerun-sdk==0.36.3)")?,
        (None, false) => anyhow::bail!("give --save-rrd FILE or --rerun"),
    };
    log_rollout(&rec, &planner, &trace, &steps, env.success(), cfg.steps)?;
    rec.flush_blocking()
        .map_err(|e| anyhow::anyhow!("flushing the Rerun stream: {e}"))?;
    if !quiet {
        println!(
            "{} / {} seed {}: {} ({} replans); {}",
            task.name(),
            scenario.name(),
            a.seed,
            if env.success() { "success" } else { "failure" },
            trace.replans.len(),
            match &a.save_rrd {
                Some(p) => format!("wrote {}", p.display()),
                None => "sent to the Rerun viewer".into(),
            }
        );
    }
    Ok(())
}

fn points(pts: &[[f32; 2]], colors: impl IntoIterator<Item = [u8; 4]>) -> rerun::Points2D {
    rerun::Points2D::new(pts.iter().map(|p| (p[0], p[1])))
        .with_colors(
            colors
                .into_iter()
                .map(|c| rerun::Color::from_unmultiplied_rgba(c[0], c[1], c[2], c[3])),
        )
        .with_radii([1.2f32])
}

fn log_rollout(
    rec: &rerun::RecordingStream,
    planner: &Planner,
    trace: &MonitorTrace,
    steps: &[Step],
    success: bool,
    n_steps: usize,
) -> Result<()> {
    use rerun::blueprint::{
        Blueprint, BlueprintActivation, Horizontal, Spatial2DView, TimeSeriesView, Vertical,
    };
    let blueprint = Blueprint::new(Horizontal::new([
        Spatial2DView::new("camera").with_origin("camera").into(),
        Vertical::new([
            TimeSeriesView::new("monitor").with_origin("monitor").into(),
            TimeSeriesView::new("joints").with_origin("joints").into(),
        ])
        .into(),
    ]));
    blueprint.send(
        rec,
        BlueprintActivation {
            make_active: true,
            make_default: true,
        },
    )?;
    rec.log_static(
        "monitor/threshold",
        &rerun::SeriesLines::new().with_colors([rerun::Color::from_rgb(255, 150, 30)]),
    )?;
    rec.log_static(
        "monitor/error",
        &rerun::SeriesLines::new().with_colors([rerun::Color::from_rgb(90, 140, 255)]),
    )?;
    let dt = kubm::sim::DT_SECS;
    for (t, s) in steps.iter().enumerate().take(n_steps) {
        rec.set_time_sequence("step", t as i64);
        rec.set_duration_secs("time", t as f64 * dt);
        rec.log(
            "camera/image",
            &rerun::EncodedImage::new(s.frame_png.clone()).with_media_type(rerun::MediaType::PNG),
        )?;
        let colors = s.visible.iter().map(|&v| if v { GREEN } else { GREY });
        rec.log("camera/tracked", &points(&s.points_px, colors))?;
        if let Some(ts) = trace.steps.get(t)
            && let Some(p) = trace.plans.iter().find(|p| p.id == ts.plan_id)
            && p.plan.horizon > 0
            && let Some(pred) =
                planner.decode_points(p.plan.feature(ts.plan_index.min(p.plan.horizon - 1)))
        {
            let entity = if ts.plan_id == 0 {
                "camera/predicted"
            } else {
                "camera/replanned"
            };
            let color = if ts.plan_id == 0 { ORANGE } else { MAGENTA };
            rec.log(
                entity,
                &points(&pred, std::iter::repeat_n(color, pred.len())),
            )?;
            if ts.plan_id > 0 {
                rec.log("camera/predicted", &rerun::Clear::flat())?;
            }
            for (j, name) in JOINT_NAMES.iter().enumerate() {
                let plan_value = p.plan.action(ts.plan_index.min(p.plan.horizon - 1))[j];
                rec.log(
                    format!("joints/{name}/plan"),
                    &rerun::Scalars::single(f64::from(plan_value)),
                )?;
            }
        }
        if let Some(ts) = trace.steps.get(t) {
            if let Some(e) = ts.error {
                rec.log("monitor/error", &rerun::Scalars::single(e))?;
            }
            rec.log(
                "monitor/threshold",
                &rerun::Scalars::single(trace.config.rule.threshold),
            )?;
            rec.log(
                "monitor/visible_points",
                &rerun::Scalars::single(ts.visible as f64),
            )?;
        }
        for (j, name) in JOINT_NAMES.iter().enumerate() {
            rec.log(
                format!("joints/{name}/executed"),
                &rerun::Scalars::single(trace.command(t)[j]),
            )?;
            rec.log(
                format!("joints/{name}/measured"),
                &rerun::Scalars::single(s.q[j]),
            )?;
        }
        for e in &s.events {
            rec.log(
                "events",
                &rerun::TextLog::new(format!("step {t}: {e}"))
                    .with_level(rerun::TextLogLevel::WARN),
            )?;
        }
        for r in trace.replans.iter().filter(|r| r.step == t) {
            rec.log(
                "events",
                &rerun::TextLog::new(format!(
                    "step {t}: replan ({:?}, error {}, threshold {:.2}) plan {} -> {}, splice index {}",
                    r.reason,
                    r.error.map_or_else(|| "-".into(), |e| format!("{e:.2}")),
                    r.threshold,
                    r.old_plan,
                    r.new_plan,
                    r.splice_index
                ))
                .with_level(rerun::TextLogLevel::INFO),
            )?;
        }
    }
    rec.log(
        "events",
        &rerun::TextLog::new(if success {
            "episode succeeded"
        } else {
            "episode failed"
        }),
    )?;
    Ok(())
}
