//! The viewer's panels. Each reads the app's state and session and pushes a
//! [`Command`] for anything that changes what is shown or what runs (episode,
//! frame, threshold, layers, loading, a simulation); form fields that only
//! hold a setting (the simulate panel's task and seed, the playback speed,
//! the file dialog's own input) are edited in place by their widgets.
//!
//! Colours in the frame view: tracked visible points green, tracked hidden
//! points as grey rings, the first plan's predicted points orange, after a
//! replan the followed plan's points magenta, residuals (from the plan the
//! monitor compares with to the tracked points) red lines.

use egui::{Color32, Pos2, Stroke, Vec2};
use egui_plot::{HLine, Line, Plot, PlotPoints, Points, VLine};

use super::{Command, Layer, ViewerApp};
use crate::monitor::triggers;

const fn color(c: crate::palette::Rgb) -> Color32 {
    Color32::from_rgb(c[0], c[1], c[2])
}
pub const TRACKED: Color32 = color(crate::palette::TRACKED);
pub const HIDDEN: Color32 = color(crate::palette::HIDDEN);
pub const PREDICTED: Color32 = color(crate::palette::PREDICTED);
pub const RESIDUAL: Color32 = color(crate::palette::RESIDUAL);
pub const REPLANNED: Color32 = color(crate::palette::REPLANNED);
pub const EVENT: Color32 = color(crate::palette::EVENT);
/// The comparison threshold and its triggers.
pub const COMPARE: Color32 = color(crate::palette::COMPARE);

pub fn show(app: &mut ViewerApp, ui: &mut egui::Ui) {
    egui::Panel::top("status").show(ui, |ui| status_bar(app, ui));
    file_dialog(app, ui);
    egui::Panel::left("episodes")
        .default_size(230.0)
        .show(ui, |ui| episode_browser(app, ui));
    egui::Panel::bottom("timeline").show(ui, |ui| {
        timeline(app, ui);
        plots(app, ui);
    });
    if app.state.show_health {
        let current = app.state.episode;
        let mut pick = None;
        egui::Panel::right("health")
            .min_size(320.0)
            .default_size(380.0)
            .show(ui, |ui| {
                egui::ScrollArea::vertical().show(ui, |ui| {
                    pick = app.health.ui(app.session.as_ref(), current, ui);
                });
            });
        if let Some(c) = pick {
            app.push(c);
        }
    }
    egui::CentralPanel::default().show(ui, |ui| frame_view(app, ui));
}

fn status_bar(app: &mut ViewerApp, ui: &mut egui::Ui) {
    ui.horizontal(|ui| {
        if app.is_loading() {
            ui.spinner();
            ui.label("loading recordings and model...");
        }
        if let Some(e) = app.load_error() {
            ui.colored_label(RESIDUAL, format!("error: {e}"));
        }
        let mut threshold = app.state.rule.threshold;
        let slider = egui::Slider::new(&mut threshold, 0.0..=60.0)
            .text("threshold (px)")
            .clamping(egui::SliderClamping::Never);
        if ui.add(slider).changed() {
            app.push(Command::SetThreshold(threshold));
        }
        let mut debounce = app.state.rule.debounce;
        if ui
            .add(egui::Slider::new(&mut debounce, 1..=10).text("debounce"))
            .changed()
        {
            app.push(Command::SetDebounce(debounce));
        }
        let n = app.current_triggers().len();
        ui.label(format!("triggers in episode: {n}"));
        match app.summary() {
            Some(s) => {
                ui.label(format!(
                    "all episodes: trigger ratio {:.0} % ({} perturbed), false triggers {:.2} / nominal episode ({}), delay {}",
                    100.0 * s.point.trigger_ratio,
                    s.perturbed,
                    s.point.false_triggers_per_episode,
                    s.nominal,
                    s.point
                        .mean_delay_steps
                        .map_or_else(|| "-".into(), |d| format!("{d:.1} steps"))
                ));
            }
            None => {
                ui.label("no model predictions loaded");
            }
        }
    });
    ui.horizontal(|ui| {
        if ui
            .button("open...")
            .on_hover_text("recordings (.mcap) and model folders; or drop them on the window")
            .clicked()
        {
            app.push(Command::ToggleFileDialog);
        }
        let mut compare = app.state.compare_threshold.is_some();
        if ui
            .checkbox(&mut compare, egui::RichText::new("compare threshold").color(COMPARE))
            .changed()
        {
            let t = compare.then_some(app.state.rule.threshold * 1.5);
            app.push(Command::SetCompareThreshold(t));
        }
        if let Some(mut b) = app.state.compare_threshold {
            let slider = egui::Slider::new(&mut b, 0.0..=60.0)
                .text("B (px)")
                .clamping(egui::SliderClamping::Never);
            if ui.add(slider).changed() {
                app.push(Command::SetCompareThreshold(Some(b)));
            }
        }
        if app.compare_rule().is_some() {
            let n = app.compare_triggers().map_or(0, |t| t.len());
            let summary = app.compare_summary().map_or_else(
                || "-".into(),
                |s| {
                    format!(
                        "ratio {:.0} %, false {:.2} / ep, delay {}",
                        100.0 * s.point.trigger_ratio,
                        s.point.false_triggers_per_episode,
                        s.point
                            .mean_delay_steps
                            .map_or_else(|| "-".into(), |d| format!("{d:.1}"))
                    )
                },
            );
            let side = if app.has_compare_model() {
                "B (comparison model)"
            } else {
                "B"
            };
            ui.colored_label(
                COMPARE,
                format!("{side}: {n} triggers; all episodes: {summary}"),
            );
        }
        ui.separator();
        let mut health = app.state.show_health;
        if ui
            .checkbox(&mut health, "model health")
            .on_hover_text("loss curves, Koopman modes along the plan, open-loop error per episode")
            .changed()
        {
            app.push(Command::ToggleHealth);
        }
        if ui
            .add_enabled(!app.is_exporting(), egui::Button::new("export MCAP"))
            .on_hover_text("the current episode with predicted points, residuals and the monitor, next to its recording")
            .clicked()
        {
            app.push(Command::ExportMcap);
        }
        if app.is_exporting() {
            ui.spinner();
        }
        if let Some(s) = app.export_status() {
            ui.label(s);
        }
    });
    if let Some(s) = app.session()
        && !s.warnings.is_empty()
    {
        ui.colored_label(HIDDEN, s.warnings.join("; "));
    }
}

fn file_dialog(app: &mut ViewerApp, ui: &mut egui::Ui) {
    let mut open = app.dialog.is_some();
    let mut picked = None;
    if let Some(d) = &mut app.dialog {
        egui::Window::new("Open a recording or model folder")
            .open(&mut open)
            .default_width(480.0)
            .show(ui.ctx(), |ui| {
                ui.label(format!("in {}", d.dir().display()));
                picked = d.ui(ui);
            });
    }
    if let Some(p) = picked {
        app.push(Command::Open(vec![p]));
        app.push(Command::ToggleFileDialog);
    } else if !open && app.dialog.is_some() {
        app.push(Command::ToggleFileDialog);
    }
}

fn simulate_panel(app: &mut ViewerApp, ui: &mut egui::Ui) {
    ui.label("Simulate (model + monitor + replanning)");
    let sim = &mut app.state.sim;
    egui::ComboBox::from_label("task")
        .selected_text(sim.task.clone())
        .show_ui(ui, |ui| {
            for t in ["relocate", "reorient", "open"] {
                ui.selectable_value(&mut sim.task, t.to_string(), t);
            }
        });
    egui::ComboBox::from_label("scenario")
        .selected_text(sim.scenario.clone())
        .show_ui(ui, |ui| {
            for t in ["nominal", "perturb", "perturb-goal", "blackout"] {
                ui.selectable_value(&mut sim.scenario, t.to_string(), t);
            }
        });
    ui.horizontal(|ui| {
        let l = ui.label("seed");
        ui.add(egui::DragValue::new(&mut sim.seed))
            .labelled_by(l.id);
        let l = ui.label("event at step");
        ui.add(egui::DragValue::new(&mut sim.at).range(0..=1000))
            .labelled_by(l.id);
    });
    ui.checkbox(&mut sim.realtime, "real time (20 Hz)");
    ui.horizontal(|ui| {
        if app.is_simulating() {
            ui.spinner();
            if ui.button("stop").clicked() {
                app.push(Command::StopSimulation);
            }
        } else if ui
            .button("run")
            .on_hover_text("a closed-loop episode of the loaded model at the current threshold")
            .clicked()
        {
            app.push(Command::RunSimulation);
        }
    });
    if let Some(s) = app.simulation_status() {
        ui.label(s);
    }
}

fn episode_browser(app: &mut ViewerApp, ui: &mut egui::Ui) {
    ui.heading("Episodes");
    let rule = app.state.rule;
    let compare = app.compare_rule();
    let selected = app.state.episode;
    let mut clicked = None;
    if let Some(session) = app.session() {
        egui::ScrollArea::vertical()
            .max_height(300.0)
            .show(ui, |ui| {
                for (i, e) in session.episodes.iter().enumerate() {
                    let trig = e.prediction.as_ref().map_or_else(
                        || "-".into(),
                        |p| {
                            let a = triggers(&p.trace.errors, &rule).len();
                            match &compare {
                                Some(b) => {
                                    format!("{a} / B {}", triggers(&p.trace.errors, b).len())
                                }
                                None => a.to_string(),
                            }
                        },
                    );
                    let run = e
                        .prediction
                        .as_ref()
                        .filter(|p| p.closed_loop)
                        .map_or_else(String::new, |p| {
                            format!("  run, {} replans", p.monitor.replans.len())
                        });
                    let text = format!(
                        "{}  {}  {} steps  triggers {}{run}",
                        e.label(),
                        if e.episode.meta.success { "ok" } else { "fail" },
                        e.episode.len(),
                        trig
                    );
                    if ui.selectable_label(i == selected, text).clicked() {
                        clicked = Some(i);
                    }
                }
            });
    }
    if let Some(i) = clicked {
        app.push(Command::SelectEpisode(i));
    }
    ui.separator();
    ui.label("Layers");
    let layers = app.state.layers;
    for (layer, on, name, color) in [
        (Layer::Tracked, layers.tracked, "tracked points", TRACKED),
        (Layer::Hidden, layers.hidden, "hidden points", HIDDEN),
        (
            Layer::Predicted,
            layers.predicted,
            "predicted points",
            PREDICTED,
        ),
        (
            Layer::Replanned,
            layers.replanned,
            "replanned points",
            REPLANNED,
        ),
        (Layer::Residuals, layers.residuals, "residuals", RESIDUAL),
        (
            Layer::Compare,
            layers.compare,
            "comparison model points",
            COMPARE,
        ),
    ] {
        let mut v = on;
        if ui
            .checkbox(&mut v, egui::RichText::new(name).color(color))
            .changed()
        {
            app.push(Command::ToggleLayer(layer));
        }
    }
    ui.separator();
    simulate_panel(app, ui);
}

fn timeline(app: &mut ViewerApp, ui: &mut egui::Ui) {
    let n = app.current_frames();
    ui.horizontal(|ui| {
        if ui
            .button(if app.state.playing { "pause" } else { "play" })
            .clicked()
        {
            app.push(Command::TogglePlay);
        }
        if ui.button("<").clicked() {
            app.push(Command::StepFrame(-1));
        }
        if ui.button(">").clicked() {
            app.push(Command::StepFrame(1));
        }
        let mut frame = app.state.frame;
        let last = n.saturating_sub(1);
        if ui
            .add(egui::Slider::new(&mut frame, 0..=last).text("frame"))
            .changed()
        {
            app.push(Command::SetFrame(frame));
        }
        ui.add(egui::Slider::new(&mut app.state.speed, 0.1..=4.0).text("speed"));
        let trig = app.current_triggers();
        if !trig.is_empty() {
            ui.label(format!("triggers at {trig:?}"));
        }
        let replans = app.current_replans();
        if !replans.is_empty() {
            ui.colored_label(REPLANNED, format!("replanned at {replans:?}"));
        }
    });
    event_bar(app, ui, n);
}

/// A bar under the timeline with the current frame, the perturbation, the
/// trigger steps at the current rule and the run's replans; click or drag
/// on it to scrub.
fn event_bar(app: &mut ViewerApp, ui: &mut egui::Ui, n: usize) {
    let (rect, resp) = ui.allocate_exact_size(
        Vec2::new(ui.available_width(), 16.0),
        egui::Sense::click_and_drag(),
    );
    let painter = ui.painter_at(rect);
    painter.rect_filled(rect, 2.0, Color32::from_gray(40));
    let last = n.saturating_sub(1).max(1) as f32;
    let x = |t: usize| rect.left() + t as f32 / last * rect.width();
    let tick = |t: usize, color: Color32, h: f32| {
        let top = rect.bottom() - rect.height() * h;
        painter.line_segment(
            [Pos2::new(x(t), top), Pos2::new(x(t), rect.bottom())],
            Stroke::new(2.0, color),
        );
    };
    if let Some(ev) = app
        .current()
        .and_then(|e| e.prediction.as_ref())
        .and_then(|p| p.trace.event_step)
    {
        tick(ev, EVENT, 1.0);
    }
    for t in app.current_triggers() {
        tick(t, RESIDUAL, 0.6);
    }
    for t in app.current_replans() {
        tick(t, REPLANNED, 1.0);
    }
    tick(app.state.frame, Color32::WHITE, 1.0);
    if (resp.clicked() || resp.dragged())
        && let Some(p) = resp.interact_pointer_pos()
    {
        let t = ((p.x - rect.left()) / rect.width() * last).round().max(0.0) as usize;
        app.push(Command::SetFrame(t));
    }
    resp.on_hover_text(
        "white: frame; purple: perturbation; red: triggers at this threshold; magenta: replans of the run",
    );
}

fn plots(app: &mut ViewerApp, ui: &mut egui::Ui) {
    let mut new_threshold = None;
    let mut joint_pick = None;
    let Some(ep) = app.current() else {
        return;
    };
    let width = ui.available_width() / 3.0 - 8.0;
    ui.horizontal(|ui| {
        ui.vertical(|ui| new_threshold = error_plot(app, ep, ui, width));
        ui.vertical(|ui| joint_pick = joint_plot(app, ep, ui, width));
        ui.vertical(|ui| spectrum_plot(app, ep, ui, width));
    });
    if let Some(t) = new_threshold {
        app.push(Command::SetThreshold(t));
    }
    if let Some(j) = joint_pick {
        app.push(Command::SetJoint(j));
    }
}

/// Monitor error with the threshold (drag in the plot to move it); the
/// threshold dragged to, if any.
fn error_plot(
    app: &ViewerApp,
    ep: &super::ViewEpisode,
    ui: &mut egui::Ui,
    width: f32,
) -> Option<f64> {
    let frame = app.state.frame as f64;
    let threshold = app.state.rule.threshold;
    let trig = app.current_triggers();
    let compare = app.compare_rule().map(|r| r.threshold);
    let trig_b = app.compare_triggers().unwrap_or_default();
    ui.label("monitor error (centroid, px); drag to set the threshold");
    let resp = Plot::new("error_plot")
        .width(width)
        .height(180.0)
        .allow_drag(false)
        .allow_zoom(false)
        .allow_scroll(false)
        .show(ui, |p| {
            if let Some(pred) = &ep.prediction {
                p.line(Line::new("error", error_points(&pred.trace.errors)));
                p.points(
                    Points::new("triggers", trigger_marks(&pred.trace.errors, &trig))
                        .radius(4.0)
                        .color(RESIDUAL),
                );
                if let Some(ev) = pred.trace.event_step {
                    p.vline(VLine::new("perturbation", ev as f64).color(EVENT));
                }
                for r in &pred.monitor.replans {
                    p.vline(VLine::new("replans", r.step as f64).color(REPLANNED));
                }
            }
            p.hline(HLine::new("threshold", threshold).color(PREDICTED));
            if let Some(b) = &ep.compare {
                p.line(Line::new("error B", error_points(&b.trace.errors)).color(COMPARE));
            }
            let b_pred = if ep.compare.is_some() {
                ep.compare.as_ref()
            } else {
                ep.prediction.as_ref()
            };
            if let (Some(b), Some(pred)) = (compare, b_pred) {
                p.hline(HLine::new("threshold B", b).color(COMPARE));
                p.points(
                    Points::new("triggers B", trigger_marks(&pred.trace.errors, &trig_b))
                        .radius(3.0)
                        .color(COMPARE),
                );
            }
            p.vline(VLine::new("frame", frame).color(HIDDEN));
            if p.response().dragged() {
                p.pointer_coordinate().map(|c| c.y)
            } else {
                None
            }
        });
    resp.inner
}

/// A joint's plan, replans and comparison plan against the demonstration
/// (or what was executed); the joint picked, if it changed.
fn joint_plot(
    app: &ViewerApp,
    ep: &super::ViewEpisode,
    ui: &mut egui::Ui,
    width: f32,
) -> Option<usize> {
    let frame = app.state.frame as f64;
    let names: Vec<String> = ep
        .episode
        .meta
        .joints
        .iter()
        .map(|j| j.name.clone())
        .collect();
    let j = app.state.joint.min(names.len().saturating_sub(1));
    let mut joint_pick = None;
    ui.horizontal(|ui| {
        let mut pick = j;
        let executed = ep.prediction.as_ref().is_some_and(|p| p.closed_loop);
        egui::ComboBox::from_label(if executed {
            "plan (orange), replans (magenta) vs executed (green)"
        } else {
            "plan (orange), replans (magenta) vs demonstration (green)"
        })
        .selected_text(names.get(j).map_or("", String::as_str))
        .show_ui(ui, |ui| {
            for (k, n) in names.iter().enumerate() {
                ui.selectable_value(&mut pick, k, n);
            }
        });
        if pick != j {
            joint_pick = Some(pick);
        }
    });
    Plot::new("joint_plot")
        .width(width)
        .height(180.0)
        .show(ui, |p| {
            let demo: Vec<[f64; 2]> = (0..ep.episode.len())
                .map(|t| [t as f64, ep.episode.a.row(t)[j]])
                .collect();
            let executed = ep.prediction.as_ref().is_some_and(|p| p.closed_loop);
            let name = if executed {
                "executed"
            } else {
                "demonstration"
            };
            p.line(Line::new(name, PlotPoints::from(demo)).color(TRACKED));
            if let Some(pred) = &ep.prediction {
                let plan: Vec<[f64; 2]> = (0..pred.plan.horizon)
                    .filter_map(|t| Some([t as f64, f64::from(*pred.plan.action(t).get(j)?)]))
                    .collect();
                p.line(Line::new("plan", PlotPoints::from(plan)).color(PREDICTED));
                if let Some(b) = &ep.compare {
                    let plan: Vec<[f64; 2]> = (0..b.plan.horizon)
                        .filter_map(|t| Some([t as f64, f64::from(*b.plan.action(t).get(j)?)]))
                        .collect();
                    p.line(Line::new("plan B", PlotPoints::from(plan)).color(COMPARE));
                }
                // Each later plan from the step it was made at, entered at its splice index.
                for r in pred.monitor.plans.iter().skip(1) {
                    let pts: Vec<[f64; 2]> = (r.splice_index..r.plan.horizon)
                        .filter_map(|i| {
                            let t = r.step + i - r.splice_index;
                            Some([t as f64, f64::from(*r.plan.action(i).get(j)?)])
                        })
                        .take_while(|pt| pt[0] < ep.episode.len() as f64)
                        .collect();
                    p.line(Line::new("replans", PlotPoints::from(pts)).color(REPLANNED));
                }
            }
            p.vline(VLine::new("frame", frame).color(HIDDEN));
        });
    joint_pick
}

/// The spectrum of K against the unit circle.
fn spectrum_plot(app: &ViewerApp, ep: &super::ViewEpisode, ui: &mut egui::Ui, width: f32) {
    ui.label("eigenvalues of K and the unit circle");
    Plot::new("spectrum_plot")
        .width(width)
        .height(180.0)
        .data_aspect(1.0)
        .show(ui, |p| {
            let circle: Vec<[f64; 2]> = (0..=128)
                .map(|i| {
                    let a = i as f64 / 128.0 * std::f64::consts::TAU;
                    [a.cos(), a.sin()]
                })
                .collect();
            p.line(Line::new("unit circle", PlotPoints::from(circle)).color(HIDDEN));
            if let Some(m) = &app_model_eigs(ep, app) {
                p.points(
                    Points::new("eigenvalues", PlotPoints::from(m.clone()))
                        .radius(2.5)
                        .color(PREDICTED),
                );
            }
        });
}

/// The error trace as plot points (steps without a value left out).
fn error_points(errors: &[Option<f64>]) -> PlotPoints<'static> {
    let pts: Vec<[f64; 2]> = errors
        .iter()
        .enumerate()
        .filter_map(|(t, e)| e.map(|v| [t as f64, v]))
        .collect();
    PlotPoints::from(pts)
}

/// Markers at the trigger steps, on the error curve.
fn trigger_marks(errors: &[Option<f64>], steps: &[usize]) -> PlotPoints<'static> {
    let pts: Vec<[f64; 2]> = steps
        .iter()
        .filter_map(|&t| errors.get(t).copied().flatten().map(|v| [t as f64, v]))
        .collect();
    PlotPoints::from(pts)
}

fn app_model_eigs(_ep: &super::ViewEpisode, app: &ViewerApp) -> Option<Vec<[f64; 2]>> {
    let m = app.session()?.model.as_ref()?;
    Some(m.eigenvalues.iter().map(|&(re, im)| [re, im]).collect())
}

/// What the frame view draws at one step.
struct FramePoints {
    tracked: Option<(Vec<[f32; 2]>, Vec<bool>)>,
    predicted: Option<Vec<[f32; 2]>>,
    replanned: Option<Vec<[f32; 2]>>,
    /// The comparison model's points (of the plan it follows).
    compare: Option<Vec<[f32; 2]>>,
}

fn frame_view(app: &mut ViewerApp, ui: &mut egui::Ui) {
    let ctx = ui.ctx().clone();
    let t = app.state.frame;
    let layers = app.state.layers;
    let key = (app.state.episode, t);
    let (tex, pts) = {
        let Some(ep) = app
            .current_episode_index()
            .and_then(|i| app.session.as_ref()?.episodes.get(i))
        else {
            ui.centered_and_justified(|ui| {
                ui.label(
                    "open a recording: kubm view FILE.mcap [--model DIR], drop .mcap files or a model folder here, or use the open bar above",
                )
            });
            return;
        };
        let pts = FramePoints {
            tracked: ep
                .episode
                .tracks
                .as_ref()
                .filter(|tr| t < tr.steps())
                .map(|tr| (tr.points_at(t).to_vec(), tr.visible_at(t).to_vec())),
            predicted: ep
                .prediction
                .as_ref()
                .and_then(|p| p.points_px.get(t).cloned()),
            replanned: ep
                .prediction
                .as_ref()
                .and_then(|p| p.replanned_px.get(t).cloned().flatten()),
            compare: ep
                .compare
                .as_ref()
                .and_then(|p| p.monitored_px(t).map(<[_]>::to_vec)),
        };
        (app.textures.get(&ctx, ep, key), pts)
    };
    let [w_px, h_px] = app.image_size_px();
    let (rect, resp) = ui.allocate_exact_size(ui.available_size(), egui::Sense::click_and_drag());
    // Image pixels to screen: the view centre sits at the panel centre.
    let fit = (rect.width() / w_px).min(rect.height() / h_px).max(0.01);
    let scale = fit * app.state.zoom;
    let center = app.view_center();
    let to_screen =
        |p: [f32; 2]| rect.center() + Vec2::new(p[0] - center[0], p[1] - center[1]) * scale;
    let to_image = |s: Pos2| {
        let d = (s - rect.center()) / scale;
        [center[0] + d.x, center[1] + d.y]
    };
    if resp.hovered() {
        let (scroll, pointer) = ctx.input(|i| (i.smooth_scroll_delta.y, i.pointer.hover_pos()));
        if scroll != 0.0
            && let Some(p) = pointer
        {
            app.push(Command::Zoom {
                factor: (scroll / 200.0).exp(),
                about_px: to_image(p),
            });
        }
    }
    if resp.dragged() {
        let d = resp.drag_delta() / scale;
        app.push(Command::Pan([d.x, d.y]));
    }
    if resp.double_clicked() {
        app.push(Command::ResetView);
    }
    let painter = ui.painter_at(rect);
    let img_rect = egui::Rect::from_two_pos(to_screen([0.0, 0.0]), to_screen([w_px, h_px]));
    match &tex {
        Some(tex) => {
            painter.image(
                tex.id(),
                img_rect,
                egui::Rect::from_min_max(Pos2::ZERO, Pos2::new(1.0, 1.0)),
                Color32::WHITE,
            );
        }
        None => {
            painter.rect_filled(img_rect, 0.0, Color32::from_gray(30));
        }
    }
    // Dots grow a little with the zoom so they stay readable.
    let r = 2.0 * app.state.zoom.sqrt();
    let monitored = pts.replanned.as_ref().or(pts.predicted.as_ref());
    if let (Some((tracked, vis)), Some(pred)) = (&pts.tracked, monitored)
        && layers.residuals
    {
        for ((p, o), v) in pred.iter().zip(tracked).zip(vis) {
            if *v {
                painter.line_segment([to_screen(*p), to_screen(*o)], Stroke::new(1.0, RESIDUAL));
            }
        }
    }
    if let Some((tracked, vis)) = &pts.tracked {
        for (p, v) in tracked.iter().zip(vis) {
            if *v && layers.tracked {
                painter.circle_filled(to_screen(*p), r, TRACKED);
            } else if !*v && layers.hidden {
                painter.circle_stroke(to_screen(*p), r + 0.5, Stroke::new(1.0, HIDDEN));
            }
        }
    }
    for (points, on, color) in [
        (&pts.predicted, layers.predicted, PREDICTED),
        (&pts.replanned, layers.replanned, REPLANNED),
        (&pts.compare, layers.compare, COMPARE),
    ] {
        if let Some(points) = points
            && on
        {
            for p in points {
                painter.circle_filled(to_screen(*p), r, color);
            }
        }
    }
    if app.state.zoom > 1.0 {
        painter.text(
            rect.left_top() + Vec2::new(6.0, 6.0),
            egui::Align2::LEFT_TOP,
            format!("zoom {:.1}x (double-click to fit)", app.state.zoom),
            egui::FontId::proportional(12.0),
            Color32::WHITE,
        );
    }
}

impl ViewerApp {
    /// Steps at which the current episode's run replanned.
    pub fn current_replans(&self) -> Vec<usize> {
        self.current()
            .and_then(|e| e.prediction.as_ref())
            .map(|p| p.monitor.replans.iter().map(|r| r.step).collect())
            .unwrap_or_default()
    }
    fn current_frames(&self) -> usize {
        self.current().map_or(0, |e| e.episode.len())
    }
    fn current_episode_index(&self) -> Option<usize> {
        let s = self.session.as_ref()?;
        (self.state.episode < s.episodes.len()).then_some(self.state.episode)
    }
}
