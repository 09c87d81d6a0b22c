//! One episode and the monitor's trace over it, logged with the Rerun SDK:
//! the camera frame, tracked, predicted and replanned points, the monitor
//! error with its threshold, perturbation and replan events, and per joint the
//! plan against the executed command and the measured joint, on `step` and
//! `time` timelines, with a blueprint that lays it out. `kubm rollout` (a run
//! in the simulator or a replayed recording), `kubm export --format rrd` and
//! `kubm demo` share it; `kubm bridge stream` logs step by step as it runs.

use std::path::{Path, PathBuf};

use rerun::external::re_sdk_types::blueprint::components::{ContainerKind, Corner2D};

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

/// A view or container of the layout (see [`log_layout`]).
enum Node {
    /// A view: its class (`TimeSeries`, `2D`, `TextLog`), name, origin and
    /// contents; for a time series, where its legend goes (`None`: hidden).
    View {
        class: &'static str,
        name: String,
        origin: &'static str,
        contents: Vec<String>,
        legend: Option<Corner2D>,
    },
    Container(ContainerKind, Vec<Node>),
}

/// A time series view of `contents` under `origin`.
fn series(
    name: &str,
    origin: &'static str,
    contents: Vec<String>,
    legend: Option<Corner2D>,
) -> Node {
    Node::View {
        class: "TimeSeries",
        name: name.to_string(),
        origin,
        contents,
        legend,
    }
}

/// The blueprint id of the `n`th node: a UUID string (the viewer reads the
/// last part of `view/<id>` and `container/<id>` as one) and its bytes.
fn node_id(n: u16) -> ([u8; 16], String) {
    let mut b = *b"kubm-layout-\0\0\0\0";
    b[14..].copy_from_slice(&n.to_be_bytes());
    let h: String = b.iter().map(|x| format!("{x:02x}")).collect();
    let id = format!(
        "{}-{}-{}-{}-{}",
        &h[0..8],
        &h[8..12],
        &h[12..16],
        &h[16..20],
        &h[20..32]
    );
    (b, id)
}

/// Logs `node` (children first) to the blueprint stream `bp`; returns its
/// path and id bytes.
fn log_node(
    bp: &rerun::RecordingStream,
    node: &Node,
    next: &mut u16,
) -> Result<(String, [u8; 16])> {
    use rerun::external::re_sdk_types::blueprint::archetypes::{
        ContainerBlueprint, PlotLegend, ViewBlueprint, ViewContents,
    };
    use rerun::external::re_sdk_types::blueprint::components::{IncludedContent, QueryExpression};
    let (bytes, id) = node_id(*next);
    *next += 1;
    match node {
        Node::View {
            class,
            name,
            origin,
            contents,
            legend,
        } => {
            let path = format!("view/{id}");
            bp.log(
                format!("{path}/ViewContents"),
                &ViewContents::new(contents.iter().map(|q| QueryExpression(q.as_str().into()))),
            )?;
            bp.log(
                path.as_str(),
                &ViewBlueprint::new(*class)
                    .with_display_name(name.as_str())
                    .with_space_origin(*origin),
            )?;
            if *class == "TimeSeries" {
                let l = match legend {
                    Some(corner) => PlotLegend::new().with_visible(true).with_corner(*corner),
                    None => PlotLegend::new().with_visible(false),
                };
                bp.log(format!("{path}/PlotLegend"), &l)?;
            }
            Ok((path, bytes))
        }
        Node::Container(kind, children) => {
            let mut paths = Vec::with_capacity(children.len());
            for c in children {
                paths.push(log_node(bp, c, next)?.0);
            }
            let path = format!("container/{id}");
            bp.log(
                path.as_str(),
                &ContainerBlueprint::new(*kind)
                    .with_contents(paths.iter().map(|p| IncludedContent(p.as_str().into()))),
            )?;
            Ok((path, bytes))
        }
    }
}

/// Sends `root` as the recording's blueprint (active and default). Written
/// with the blueprint archetypes rather than the SDK's `Blueprint` builder,
/// which in 0.36 cannot set a view's properties (here: the legends).
fn send_blueprint(rec: &rerun::RecordingStream, root: &Node) -> Result<()> {
    use rerun::external::re_log_types::BlueprintActivationCommand;
    use rerun::external::re_sdk_types::blueprint::archetypes::{
        PanelBlueprint, TimePanelBlueprint, ViewportBlueprint,
    };
    use rerun::external::re_sdk_types::blueprint::components::{PanelState, RootContainer};
    use rerun::external::re_sdk_types::datatypes::Uuid;
    let app_id = rec
        .store_info()
        .map_or_else(|| "kubm".into(), |info| info.application_id().clone());
    let (bp, storage) = rerun::RecordingStreamBuilder::new(app_id)
        .blueprint()
        .memory()?;
    bp.set_time_sequence("blueprint", 0);
    let mut next = 0;
    let (_, root_id) = log_node(&bp, root, &mut next)?;
    // The side panels folded away and the time panel down to its play bar:
    // the views get the window (the buttons top right open them again).
    for panel in ["blueprint_panel", "selection_panel"] {
        bp.log(
            panel,
            &PanelBlueprint::new().with_state(PanelState::Collapsed),
        )?;
    }
    bp.log(
        "time_panel",
        &TimePanelBlueprint::new().with_state(PanelState::Collapsed),
    )?;
    bp.log(
        "viewport",
        &ViewportBlueprint::new()
            .with_root_container(RootContainer(Uuid { bytes: root_id }))
            .with_auto_views(false)
            .with_auto_layout(false),
    )?;
    let msgs = storage.take();
    let blueprint_id = msgs
        .iter()
        .find_map(|m| match m {
            rerun::log::LogMsg::SetStoreInfo(info) => Some(info.info.store_id.clone()),
            _ => None,
        })
        .ok_or_else(|| RerunError::Flush("the blueprint stream wrote no store info".into()))?;
    rec.send_blueprint(
        msgs,
        BlueprintActivationCommand {
            blueprint_id,
            make_active: true,
            make_default: true,
        },
    );
    Ok(())
}

/// Share of the plot's width and height a two-entry legend takes (about
/// 80 x 45 points of a time series view 370 x 130 points large in the
/// 1280 x 800 layout).
const LEGEND_SHARE: (f64, f64) = (0.25, 0.4);

/// The corner of the error plot where the legend covers the fewest samples
/// of the error and of the threshold line, on the axes Rerun fits to them
/// (ties: top left, top right, bottom left, bottom right). With no error
/// known yet (a live stream), top left: errors start low.
pub fn legend_corner(errors: &[Option<f64>], threshold: f64) -> Corner2D {
    let samples: Vec<(f64, f64)> = errors
        .iter()
        .enumerate()
        .flat_map(|(t, e)| {
            let t = t as f64;
            e.filter(|v| v.is_finite())
                .map(|v| (t, v))
                .into_iter()
                .chain(threshold.is_finite().then_some((t, threshold)))
        })
        .collect();
    if errors.is_empty() || samples.is_empty() {
        return Corner2D::LeftTop;
    }
    let (lo, hi) = samples
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), &(_, v)| {
            (lo.min(v), hi.max(v))
        });
    let span_y = (hi - lo).max(1e-9);
    let span_t = (errors.len().saturating_sub(1) as f64).max(1.0);
    let covered = |left: bool, top: bool| {
        samples
            .iter()
            .filter(|&&(t, v)| {
                let x = t / span_t;
                let y = (v - lo) / span_y;
                let in_x = if left {
                    x <= LEGEND_SHARE.0
                } else {
                    x >= 1.0 - LEGEND_SHARE.0
                };
                let in_y = if top {
                    y >= 1.0 - LEGEND_SHARE.1
                } else {
                    y <= LEGEND_SHARE.1
                };
                in_x && in_y
            })
            .count()
    };
    [
        (Corner2D::LeftTop, true, true),
        (Corner2D::RightTop, false, true),
        (Corner2D::LeftBottom, true, false),
        (Corner2D::RightBottom, false, false),
    ]
    .into_iter()
    .min_by_key(|&(_, left, top)| covered(left, top))
    .map_or(Corner2D::LeftTop, |(c, _, _)| c)
}

/// The layout and the series styles: the camera over the event log; the
/// monitor error with its threshold, the visible-point count, and the joints
/// (arm and base apart from the hand), each in its own time series view so
/// no scale flattens another. Legends do not cover the series: the error
/// view's two entries sit in the corner its samples leave freest
/// ([`legend_corner`] of `errors`, the episode's monitor error when known,
/// and `threshold`), and the views of many series (joints: plan, executed
/// and measured each) or of one (visible points, named by the view) have
/// none; hovering a line names it.
pub fn log_layout(
    rec: &rerun::RecordingStream,
    joint_names: &[String],
    errors: &[Option<f64>],
    threshold: f64,
) -> Result<()> {
    let (arm, hand): (Vec<&str>, Vec<&str>) = joint_names
        .iter()
        .map(String::as_str)
        .partition(|n| is_arm_or_base(n));
    let mut views = vec![
        series(
            "monitor error (px) and threshold",
            "monitor",
            vec!["+ /monitor/error".into(), "+ /monitor/threshold".into()],
            Some(legend_corner(errors, threshold)),
        ),
        series(
            "visible tracked points",
            "monitor",
            vec!["+ /monitor/visible_points".into()],
            None,
        ),
    ];
    for (name, set) in [
        ("arm and base joints (m, rad)", arm),
        ("hand joints (rad)", hand),
    ] {
        if !set.is_empty() {
            views.push(series(name, "joints", joint_queries(set), None));
        }
    }
    let camera = Node::View {
        class: "2D",
        name: "camera".into(),
        origin: "camera",
        contents: vec!["$origin/**".into()],
        legend: None,
    };
    let events = Node::View {
        class: "TextLog",
        name: "events".into(),
        origin: "events",
        contents: vec!["$origin/**".into()],
        legend: None,
    };
    let root = Node::Container(
        ContainerKind::Horizontal,
        vec![
            Node::Container(ContainerKind::Vertical, vec![camera, events]),
            Node::Container(ContainerKind::Vertical, views),
        ],
    );
    send_blueprint(rec, &root)?;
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
        // The threshold in force at the step (it grows with a threshold shape;
        // traces stored before steps held it have 0 there).
        let threshold = if ts.threshold > 0.0 {
            ts.threshold
        } else {
            trace.config.rule.threshold
        };
        rec.log("monitor/threshold", &rerun::Scalars::single(threshold))?;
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
    log_layout(rec, &names, &trace.errors(), trace.config.rule.threshold)?;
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
