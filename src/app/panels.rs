//! The viewer's panels. Each reads the app's state and session and pushes
//! [`Command`]s; none changes the state directly.
//!
//! Colours in the frame view: tracked visible points green, tracked hidden
//! points as grey rings, predicted points orange, residuals (predicted to
//! tracked) red lines.

use egui::{Color32, Pos2, Stroke, Vec2};
use egui_plot::{HLine, Line, Plot, PlotPoints, Points, VLine};

use super::{Command, Layer, ViewerApp};
use crate::monitor::triggers;

pub const TRACKED: Color32 = Color32::from_rgb(60, 200, 90);
pub const HIDDEN: Color32 = Color32::from_rgb(150, 150, 150);
pub const PREDICTED: Color32 = Color32::from_rgb(255, 150, 30);
pub const RESIDUAL: Color32 = Color32::from_rgb(230, 60, 60);

pub fn show(app: &mut ViewerApp, ui: &mut egui::Ui) {
    egui::Panel::top("status").show(ui, |ui| status_bar(app, ui));
    egui::Panel::left("episodes")
        .default_size(230.0)
        .show(ui, |ui| episode_browser(app, ui));
    egui::Panel::bottom("timeline").show(ui, |ui| {
        timeline(app, ui);
        plots(app, ui);
    });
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

fn episode_browser(app: &mut ViewerApp, ui: &mut egui::Ui) {
    ui.heading("Episodes");
    let rule = app.state.rule;
    let selected = app.state.episode;
    let mut clicked = None;
    if let Some(session) = app.session() {
        egui::ScrollArea::vertical().show(ui, |ui| {
            for (i, e) in session.episodes.iter().enumerate() {
                let trig = e.prediction.as_ref().map_or_else(
                    || "-".into(),
                    |p| triggers(&p.trace.errors, &rule).len().to_string(),
                );
                let text = format!(
                    "{}  {}  {} steps  triggers {}",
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
        (Layer::Residuals, layers.residuals, "residuals", RESIDUAL),
    ] {
        let mut v = on;
        if ui
            .checkbox(&mut v, egui::RichText::new(name).color(color))
            .changed()
        {
            app.push(Command::ToggleLayer(layer));
        }
    }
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
    });
}

fn plots(app: &mut ViewerApp, ui: &mut egui::Ui) {
    let frame = app.state.frame as f64;
    let threshold = app.state.rule.threshold;
    let trig = app.current_triggers();
    let mut new_threshold = None;
    let mut joint_pick = None;
    let Some(ep) = app.current() else {
        return;
    };
    let width = ui.available_width() / 3.0 - 8.0;
    ui.horizontal(|ui| {
        // Monitor error with the threshold (drag in the plot to move it).
        ui.vertical(|ui| {
            ui.label("monitor error (centroid, px); drag to set the threshold");
            let resp = Plot::new("error_plot")
                .width(width)
                .height(180.0)
                .allow_drag(false)
                .allow_zoom(false)
                .allow_scroll(false)
                .show(ui, |p| {
                    if let Some(pred) = &ep.prediction {
                        let pts: Vec<[f64; 2]> = pred
                            .trace
                            .errors
                            .iter()
                            .enumerate()
                            .filter_map(|(t, e)| e.map(|v| [t as f64, v]))
                            .collect();
                        p.line(Line::new("error", PlotPoints::from(pts)));
                        let marks: Vec<[f64; 2]> = trig
                            .iter()
                            .filter_map(|&t| pred.trace.errors[t].map(|v| [t as f64, v]))
                            .collect();
                        p.points(
                            Points::new("triggers", PlotPoints::from(marks))
                                .radius(4.0)
                                .color(RESIDUAL),
                        );
                        if let Some(ev) = pred.trace.event_step {
                            p.vline(
                                VLine::new("perturbation", ev as f64)
                                    .color(Color32::from_rgb(150, 80, 200)),
                            );
                        }
                    }
                    p.hline(HLine::new("threshold", threshold).color(PREDICTED));
                    p.vline(VLine::new("frame", frame).color(HIDDEN));
                    if p.response().dragged() {
                        p.pointer_coordinate().map(|c| c.y)
                    } else {
                        None
                    }
                });
            new_threshold = resp.inner;
        });
        // Joint plan vs demonstration.
        ui.vertical(|ui| {
            let names: Vec<String> = ep
                .episode
                .meta
                .joints
                .iter()
                .map(|j| j.name.clone())
                .collect();
            let j = app.state.joint.min(names.len().saturating_sub(1));
            ui.horizontal(|ui| {
                let mut pick = j;
                egui::ComboBox::from_label("plan (orange) vs demonstration (green)")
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
                    p.line(Line::new("demonstration", PlotPoints::from(demo)).color(TRACKED));
                    if let Some(pred) = &ep.prediction {
                        let plan: Vec<[f64; 2]> = (0..pred.plan.horizon)
                            .map(|t| [t as f64, f64::from(pred.plan.action(t)[j])])
                            .collect();
                        p.line(Line::new("plan", PlotPoints::from(plan)).color(PREDICTED));
                    }
                    p.vline(VLine::new("frame", frame).color(HIDDEN));
                });
        });
        // Spectrum of K against the unit circle.
        ui.vertical(|ui| {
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
        });
    });
    if let Some(t) = new_threshold {
        app.push(Command::SetThreshold(t));
    }
    if let Some(j) = joint_pick {
        app.push(Command::SetJoint(j));
    }
}

fn app_model_eigs(_ep: &super::ViewEpisode, app: &ViewerApp) -> Option<Vec<[f64; 2]>> {
    let m = app.session()?.model.as_ref()?;
    Some(m.eigenvalues.iter().map(|&(re, im)| [re, im]).collect())
}

fn frame_view(app: &mut ViewerApp, ui: &mut egui::Ui) {
    let ctx = ui.ctx().clone();
    let t = app.state.frame;
    let layers = app.state.layers;
    let key = (app.state.episode, t);
    let (tex, size_px, points) = {
        let Some(ep) = app
            .current_episode_index()
            .and_then(|i| app.session.as_ref()?.episodes.get(i))
        else {
            ui.centered_and_justified(|ui| {
                ui.label("open a recording: kubm view FILE.mcap [--model DIR]")
            });
            return;
        };
        let cam = ep
            .episode
            .meta
            .camera
            .as_ref()
            .map_or((640.0, 480.0), |c| (c.width_px as f32, c.height_px as f32));
        let tracked = ep
            .episode
            .tracks
            .as_ref()
            .map(|tr| (tr.points_at(t).to_vec(), tr.visible_at(t).to_vec()));
        let predicted = ep
            .prediction
            .as_ref()
            .and_then(|p| p.points_px.get(t).cloned());
        let tex = app.textures.get(&ctx, ep, key);
        (tex, cam, (tracked, predicted))
    };
    let avail = ui.available_size();
    let scale = (avail.x / size_px.0).min(avail.y / size_px.1).max(0.1);
    let (rect, _) = ui.allocate_exact_size(
        Vec2::new(size_px.0 * scale, size_px.1 * scale),
        egui::Sense::hover(),
    );
    let painter = ui.painter_at(rect);
    match &tex {
        Some(tex) => {
            painter.image(
                tex.id(),
                rect,
                egui::Rect::from_min_max(Pos2::ZERO, Pos2::new(1.0, 1.0)),
                Color32::WHITE,
            );
        }
        None => {
            painter.rect_filled(rect, 0.0, Color32::from_gray(30));
        }
    }
    let to_screen = |p: [f32; 2]| rect.min + Vec2::new(p[0] * scale, p[1] * scale);
    let (tracked, predicted) = points;
    if let (Some((pts, vis)), Some(pred)) = (&tracked, &predicted)
        && layers.residuals
    {
        for ((p, o), v) in pred.iter().zip(pts).zip(vis) {
            if *v {
                painter.line_segment([to_screen(*p), to_screen(*o)], Stroke::new(1.0, RESIDUAL));
            }
        }
    }
    if let Some((pts, vis)) = &tracked {
        for (p, v) in pts.iter().zip(vis) {
            if *v && layers.tracked {
                painter.circle_filled(to_screen(*p), 2.0, TRACKED);
            } else if !*v && layers.hidden {
                painter.circle_stroke(to_screen(*p), 2.5, Stroke::new(1.0, HIDDEN));
            }
        }
    }
    if let Some(pred) = &predicted
        && layers.predicted
    {
        for p in pred {
            painter.circle_filled(to_screen(*p), 2.0, PREDICTED);
        }
    }
}

impl ViewerApp {
    fn current_frames(&self) -> usize {
        self.current().map_or(0, |e| e.episode.len())
    }
    fn current_episode_index(&self) -> Option<usize> {
        let s = self.session.as_ref()?;
        (self.state.episode < s.episodes.len()).then_some(self.state.episode)
    }
}
