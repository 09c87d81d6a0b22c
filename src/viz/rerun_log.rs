//! One episode and the monitor's trace over it, logged with the Rerun SDK:
//! the camera frame, tracked, predicted and replanned points, the monitor
//! error with its threshold, perturbation and replan events, and per joint the
//! plan against the executed command and the measured joint, on `step` and
//! `time` timelines, with a blueprint that lays it out. `kubm rollout` (a run
//! in the simulator or a replayed recording), `kubm export --format rrd` and
//! `kubm demo` share it; `kubm bridge stream` logs step by step as it runs.

use std::path::{Path, PathBuf};

use crate::monitor::MonitorTrace;
use crate::palette::{self, Rgb};
use crate::plan::Planner;
use crate::recording::Episode;

/// Why logging to Rerun failed.
#[derive(Debug, thiserror::Error)]
pub enum RerunError {
    #[error("{}: cannot create the .rrd file: {cause}", path.display())]
    Create {
        path: PathBuf,
        cause: rerun::RecordingStreamError,
    },
    #[error("cannot start or reach a Rerun viewer (pip install rerun-sdk==0.36.3): {0}")]
    Spawn(rerun::RecordingStreamError),
    #[error("logging to Rerun: {0}")]
    Log(#[from] rerun::RecordingStreamError),
    #[error("flushing the Rerun stream: {0}")]
    Flush(String),
}

type Result<T> = std::result::Result<T, RerunError>;

fn rgba(c: Rgb) -> [u8; 4] {
    [c[0], c[1], c[2], 255]
}

/// Where the log goes.
pub enum Sink<'a> {
    File(&'a Path),
    Viewer,
}

/// Opens a recording stream of application `app_id` to a file or a
/// (spawned) viewer.
pub fn open(app_id: &'static str, sink: &Sink<'_>) -> Result<rerun::RecordingStream> {
    let builder = rerun::RecordingStreamBuilder::new(app_id);
    match sink {
        Sink::File(path) => builder.save(path).map_err(|cause| RerunError::Create {
            path: path.to_path_buf(),
            cause,
        }),
        Sink::Viewer => builder.spawn().map_err(RerunError::Spawn),
    }
}

/// Logs `ep` with `trace` to `sink` and flushes.
pub fn write(sink: &Sink<'_>, planner: &Planner, ep: &Episode, trace: &MonitorTrace) -> Result<()> {
    let rec = open("kubm_rollout", sink)?;
    log_episode(&rec, planner, ep, trace)?;
    rec.flush_blocking()
        .map_err(|e| RerunError::Flush(e.to_string()))
}

fn color(c: Rgb) -> rerun::Color {
    rerun::Color::from_rgb(c[0], c[1], c[2])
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

/// Tracked points, green where visible and grey where not.
pub fn log_tracked(
    rec: &rerun::RecordingStream,
    points_px: &[[f32; 2]],
    visible: &[bool],
) -> Result<()> {
    let colors = visible.iter().map(|&v| {
        if v {
            rgba(palette::TRACKED)
        } else {
            rgba(palette::HIDDEN)
        }
    });
    rec.log("camera/tracked", &points(points_px, colors))?;
    Ok(())
}

/// Whether a joint moves the arm or the floating base (else the hand's
/// fingers): the built-in simulator's `base_*`, Adroit's arm translations
/// and rotations (`ARTx`, `ARRz`, ...) and wrist, and any `arm`/`base` name.
pub fn is_arm_or_base(name: &str) -> bool {
    let n = name.to_ascii_lowercase();
    n.starts_with("base")
        || n.starts_with("arm")
        || n.starts_with("art")
        || n.starts_with("arr")
        || n.starts_with("a_ar")
        || n.starts_with("wrj")
        || n.contains("wrist")
}

/// The content query of the given joints' series.
fn joint_queries<'a>(names: impl IntoIterator<Item = &'a str>) -> Vec<String> {
    names
        .into_iter()
        .map(|n| format!("+ /joints/{n}/**"))
        .collect()
}

/// The layout and the series styles: the camera over the event log; the
/// monitor error with its threshold, the visible-point count, and the joints
/// (arm and base apart from the hand), each in its own time series view so
/// no scale flattens another.
pub fn log_layout(rec: &rerun::RecordingStream, joint_names: &[String]) -> Result<()> {
    use rerun::blueprint::{
        Blueprint, BlueprintActivation, Horizontal, Spatial2DView, TextLogView, TimeSeriesView,
        Vertical,
    };
    let (arm, hand): (Vec<&str>, Vec<&str>) = joint_names
        .iter()
        .map(String::as_str)
        .partition(|n| is_arm_or_base(n));
    let mut series = vec![
        TimeSeriesView::new("monitor error (px) and threshold")
            .with_origin("monitor")
            .with_contents(["+ /monitor/error", "+ /monitor/threshold"])
            .into(),
        TimeSeriesView::new("visible tracked points")
            .with_origin("monitor")
            .with_contents(["+ /monitor/visible_points"])
            .into(),
    ];
    for (name, set) in [
        ("arm and base joints (m, rad)", arm),
        ("hand joints (rad)", hand),
    ] {
        if !set.is_empty() {
            series.push(
                TimeSeriesView::new(name)
                    .with_origin("joints")
                    .with_contents(joint_queries(set))
                    .into(),
            );
        }
    }
    let blueprint = Blueprint::new(Horizontal::new([
        Vertical::new([
            Spatial2DView::new("camera").with_origin("camera").into(),
            TextLogView::new("events").with_origin("events").into(),
        ])
        .into(),
        Vertical::new(series).into(),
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
        &rerun::SeriesLines::new().with_colors([color(palette::THRESHOLD)]),
    )?;
    rec.log_static(
        "monitor/error",
        &rerun::SeriesLines::new().with_colors([color(palette::ERROR)]),
    )?;
    Ok(())
}

/// Logs a camera frame at the current time.
pub fn log_frame(rec: &rerun::RecordingStream, frame: &crate::recording::Frame) -> Result<()> {
    let media = match frame.format {
        crate::recording::ImageFormat::Png => rerun::MediaType::PNG,
        crate::recording::ImageFormat::Jpeg => rerun::MediaType::JPEG,
    };
    rec.log(
        "camera/image",
        &rerun::EncodedImage::new(frame.data.clone()).with_media_type(media),
    )?;
    Ok(())
}

/// Logs step `t` of `ep`: the camera frame, tracked points, and where the
/// monitor looked at it (`monitor`: its trace and step), what the plan
/// followed predicted and the monitor error; the joints, the events.
pub fn log_step(
    rec: &rerun::RecordingStream,
    planner: &Planner,
    ep: &Episode,
    t: usize,
    monitor: Option<(&MonitorTrace, &crate::monitor::TraceStep)>,
) -> Result<()> {
    let names: Vec<&str> = ep.meta.joints.iter().map(|j| j.name.as_str()).collect();
    let dt = ep.meta.dt_secs;
    rec.set_time_sequence("step", t as i64);
    rec.set_duration_secs("time", t as f64 * dt);
    if let Some(frame) = ep.frames.get(t) {
        log_frame(rec, frame)?;
    }
    if let Some(tracks) = &ep.tracks {
        log_tracked(rec, tracks.points_at(t), tracks.visible_at(t))?;
    }
    if let Some((trace, ts)) = monitor
        && let Some(p) = trace.plans.iter().find(|p| p.id == ts.plan_id)
        && p.plan.horizon > 0
    {
        let i = ts.plan_index.min(p.plan.horizon - 1);
        if let Some(pred) = planner.decode_points(p.plan.feature(i)) {
            let (entity, color) = if ts.plan_id == 0 {
                ("camera/predicted", rgba(palette::PREDICTED))
            } else {
                ("camera/replanned", rgba(palette::REPLANNED))
            };
            rec.log(
                entity,
                &points(&pred, std::iter::repeat_n(color, pred.len())),
            )?;
            if ts.plan_id > 0 {
                rec.log("camera/predicted", &rerun::Clear::flat())?;
            }
        }
        for (j, name) in names.iter().enumerate() {
            if let Some(&v) = p.plan.action(i).get(j) {
                rec.log(
                    format!("joints/{name}/plan"),
                    &rerun::Scalars::single(f64::from(v)),
                )?;
            }
        }
    }
    if let Some((trace, ts)) = monitor {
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
    for (j, name) in names.iter().enumerate() {
        rec.log(
            format!("joints/{name}/executed"),
            &rerun::Scalars::single(ep.a.row(t)[j]),
        )?;
        rec.log(
            format!("joints/{name}/measured"),
            &rerun::Scalars::single(ep.q.row(t)[j]),
        )?;
    }
    for e in ep.meta.events.iter().filter(|e| e.step == t) {
        rec.log(
            "events",
            &rerun::TextLog::new(format!("step {t}: {}", e.kind.name()))
                .with_level(rerun::TextLogLevel::WARN),
        )?;
    }
    Ok(())
}

/// Logs every step of `ep` with the monitor's view of it.
pub fn log_episode(
    rec: &rerun::RecordingStream,
    planner: &Planner,
    ep: &Episode,
    trace: &MonitorTrace,
) -> Result<()> {
    let names: Vec<String> = ep.meta.joints.iter().map(|j| j.name.clone()).collect();
    log_layout(rec, &names)?;
    for t in 0..ep.len() {
        log_step(
            rec,
            planner,
            ep,
            t,
            trace.steps.get(t).map(|ts| (trace, ts)),
        )?;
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
        &rerun::TextLog::new(if ep.meta.success {
            "episode succeeded"
        } else {
            "episode failed"
        }),
    )?;
    Ok(())
}
