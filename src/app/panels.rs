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

use crate::monitor::shape_at;

use super::{Command, Layer, ViewerApp};

const fn color(c: crate::palette::Rgb) -> Color32 {
    Color32::from_rgb(c[0], c[1], c[2])
}
pub const TRACKED: Color32 = color(crate::palette::TRACKED);
pub const HIDDEN: Color32 = color(crate::palette::HIDDEN);
pub const PREDICTED: Color32 = color(crate::palette::PREDICTED);
pub const RESIDUAL: Color32 = color(crate::palette::RESIDUAL);
pub const REPLANNED: Color32 = color(crate::palette::REPLANNED);
pub const EVENT: Color32 = color(crate::palette::EVENT);
pub const ERROR: Color32 = color(crate::palette::ERROR);
/// The comparison threshold and its triggers.
pub const COMPARE: Color32 = color(crate::palette::COMPARE);

pub fn show(app: &mut ViewerApp, ui: &mut egui::Ui) {
    egui::Panel::top("status").show(ui, |ui| status_bar(app, ui));
    file_dialog(app, ui);
    export_dialog(app, ui);
    help_window(app, ui);
    tuning_window(app, ui);
    egui::Panel::left("episodes")
        .resizable(true)
        .default_size(250.0)
        .min_size(180.0)
        .show(ui, |ui| episode_browser(app, ui));
    // Drag its top edge to give the plots more or less room.
    let bottom = egui::Panel::bottom("timeline")
        .resizable(true)
        .default_size(bottom_panel_height(app.state.plot_height))
        .min_size(bottom_panel_height(MIN_PLOT_HEIGHT))
        .show(ui, |ui| {
            timeline(app, ui);
            plots(app, ui);
        });
    app.bottom_rect = Some(bottom.response.rect);
    if app.state.show_health {
        let current = app.state.episode;
        let mut pick = None;
        egui::Panel::right("health")
            .resizable(true)
            .min_size(280.0)
            .default_size(360.0)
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

/// "n/a" when nothing was scored, else the value formatted.
fn or_na(n: usize, value: impl FnOnce() -> String) -> String {
    if n == 0 { "n/a".into() } else { value() }
}

/// The rule's figures over all episodes, in a line (n/a where an episode
/// kind is missing).
fn summary_text(s: &super::Summary) -> String {
    format!(
        "trigger ratio {} ({} perturbed), false triggers {} ({} nominal), delay {}",
        or_na(s.perturbed, || format!(
            "{:.0} %",
            100.0 * s.point.trigger_ratio
        )),
        s.perturbed,
        or_na(s.nominal, || format!(
            "{:.2} / episode",
            s.point.false_triggers_per_episode
        )),
        s.nominal,
        s.point
            .mean_delay_steps
            .map_or_else(|| "n/a".into(), |d| format!("{d:.1} steps"))
    )
}

fn status_bar(app: &mut ViewerApp, ui: &mut egui::Ui) {
    ui.horizontal_wrapped(|ui| {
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
        let r = ui.add(slider);
        app.threshold_rect = Some(r.rect);
        if r.changed() {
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
        let replay = app
            .current()
            .and_then(|e| e.prediction.as_ref())
            .is_some_and(|p| !p.closed_loop);
        ui.label(format!("triggers in episode: {n}")).on_hover_text(if replay {
            "a replay of the recording under its first plan: a live run would replan at the first trigger, so later ones are not what it does"
        } else {
            "the run's own monitor trace"
        });
        match app.summary() {
            Some(s) => {
                ui.label(format!("all episodes: {}", summary_text(&s)))
                    .on_hover_text("scored as `kubm tune` scores: up to the end of the detection window; see the tuning window (T)");
            }
            None => {
                ui.label("no model predictions loaded");
            }
        }
    });
    ui.horizontal_wrapped(|ui| {
        if !app.is_web()
            && ui
                .button("open...")
            .on_hover_text(
                "recordings (.mcap) and model folders; or drop them on the window (Ctrl+O)",
            )
            .clicked()
        {
            app.push(Command::ToggleFileDialog);
        }
        let mut compare = app.state.compare_threshold.is_some();
        if ui
            .checkbox(
                &mut compare,
                egui::RichText::new("compare threshold").color(COMPARE),
            )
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
            let summary = app
                .compare_summary()
                .map_or_else(|| "-".into(), |s| summary_text(&s));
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
        let mut tuning = app.state.show_tuning;
        if ui
            .checkbox(&mut tuning, "tuning")
            .on_hover_text("per-episode table, sweep curve, monitor.toml (T)")
            .changed()
        {
            app.push(Command::ToggleTuning);
        }
        let mut health = app.state.show_health;
        if ui
            .checkbox(&mut health, "model health")
            .on_hover_text(
                "loss curves, Koopman modes along the plan, open-loop error per episode (M)",
            )
            .changed()
        {
            app.push(Command::ToggleHealth);
        }
        if !app.is_web()
            && ui
                .add_enabled(!app.is_exporting(), egui::Button::new("export MCAP"))
                .on_hover_text(
                    "the current episode with predicted points, residuals and the monitor; asks where",
                )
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
        if ui
            .button("?")
            .on_hover_text("keyboard shortcuts (?)")
            .clicked()
        {
            app.push(Command::ToggleHelp);
        }
    });
    if let Some(s) = app.session()
        && !s.warnings.is_empty()
    {
        ui.colored_label(HIDDEN, s.warnings.join("; "));
    }
    if let Some(why) = app.model_mismatch() {
        ui.colored_label(
            RESIDUAL,
            format!("{why}: its predictions, plans and spectrum do not apply here"),
        );
    }
}

/// The export dialog: folder, file name (proposed so that nothing is
/// overwritten) and an explicit overwrite tick.
fn export_dialog(app: &mut ViewerApp, ui: &mut egui::Ui) {
    let Some(d) = &mut app.export_dialog else {
        return;
    };
    let mut open = true;
    let mut write = None;
    egui::Window::new("Export the episode as MCAP")
        .open(&mut open)
        .default_pos([300.0, 100.0])
        .default_width(460.0)
        .show(ui.ctx(), |ui| {
            egui::Grid::new("export_grid")
                .num_columns(2)
                .show(ui, |ui| {
                    let l = ui.label("folder");
                    ui.add(egui::TextEdit::singleline(&mut d.folder).desired_width(340.0))
                        .labelled_by(l.id);
                    ui.end_row();
                    let l = ui.label("file");
                    ui.add(egui::TextEdit::singleline(&mut d.file).desired_width(340.0))
                        .labelled_by(l.id);
                    ui.end_row();
                });
            let path = std::path::Path::new(&d.folder).join(&d.file);
            let exists = path.exists();
            if exists {
                ui.colored_label(RESIDUAL, format!("{} exists", path.display()));
                ui.checkbox(&mut d.overwrite, "overwrite it");
            }
            let ok = !d.file.trim().is_empty() && (!exists || d.overwrite);
            if ui.add_enabled(ok, egui::Button::new("write")).clicked() {
                write = Some((path, d.overwrite));
            }
        });
    if let Some((path, overwrite)) = write {
        app.push(Command::ExportTo { path, overwrite });
    }
    if !open {
        app.export_dialog = None;
    }
}

fn help_window(app: &mut ViewerApp, ui: &mut egui::Ui) {
    let mut open = app.show_help;
    egui::Window::new("Keyboard shortcuts")
        .open(&mut open)
        .default_pos([400.0, 120.0])
        .collapsible(false)
        .resizable(false)
        .show(ui.ctx(), |ui| {
            egui::Grid::new("shortcuts").num_columns(2).show(ui, |ui| {
                for (keys, what) in super::SHORTCUTS {
                    ui.strong(keys);
                    ui.label(what);
                    ui.end_row();
                }
            });
            ui.label(
                egui::RichText::new("Keys do nothing while a text field has the keyboard.").small(),
            );
        });
    if !open && app.show_help {
        app.push(Command::CloseHelp);
    }
}

fn tuning_window(app: &mut ViewerApp, ui: &mut egui::Ui) {
    if !app.state.show_tuning {
        return;
    }
    if app.tuning.toml_path.is_empty() {
        app.tuning.toml_path = super::tuning::TuningPanel::default_path(app.model_dir.as_deref())
            .display()
            .to_string();
    }
    let mut open = true;
    let current = app.summary().map(|s| s.point);
    app.refresh_stats();
    let curve = app.sweep_curve().to_vec();
    let mut out = Vec::new();
    if let Some(session) = app.session.as_ref() {
        let view = super::tuning::TuningView {
            session,
            rule: app.state.rule,
            shape: &app.state.threshold_shape,
            stats: &app.stats.stats,
            curve: &curve,
            current,
            d_q: session.model.as_ref().map(|m| m.planner.d_q),
            selected: app.state.episode,
            files: !app.is_web(),
            closed_loop_unavailable: app.closed_loop_unavailable(),
            checking: app.is_checking(),
        };
        let panel = &mut app.tuning;
        egui::Window::new("Threshold tuning")
            .open(&mut open)
            .default_width(620.0)
            .default_pos([300.0, 120.0])
            .show(ui.ctx(), |ui| {
                out = panel.ui(&view, ui);
            });
    }
    app.commands.extend(out);
    if !open {
        app.push(Command::ToggleTuning);
    }
}

fn file_dialog(app: &mut ViewerApp, ui: &mut egui::Ui) {
    let mut open = app.dialog.is_some();
    let mut picked = None;
    if let Some(d) = &mut app.dialog {
        egui::Window::new("Open a recording or model folder")
            .open(&mut open)
            .default_pos([300.0, 100.0])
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
    list_controls(app, ui);
    let order = app.listed_episodes();
    let compare = app.compare_rule().is_some();
    let selected = app.state.episode;
    let live = app.live.as_ref().and_then(|r| r.index);
    let mut clicked = None;
    let mut centred = false;
    if let Some(session) = app.session.as_ref() {
        let total = session.episodes.len();
        if order.len() < total {
            ui.label(format!("{} of {total} shown", order.len()));
        }
        let stats = &app.stats.stats;
        let stats_b = &app.stats_compare.stats;
        // Two lines of text in a button: the rows show_rows lays out.
        let row_h = 2.0 * ui.text_style_height(&egui::TextStyle::Body)
            + 2.0 * ui.spacing().button_padding.y;
        let mut area = egui::ScrollArea::vertical()
            .id_salt("episode_list")
            .max_height(300.0)
            .auto_shrink([false, true]);
        // A selection made elsewhere (keys, the tuning table, --episode) scrolls into view.
        // (Once the episode is loaded and listed: near it first, so that its
        // row is laid out, then centred on it.)
        let pending = app.list_scrolled_to != Some(selected);
        if pending && let Some(pos) = order.iter().position(|&i| i == selected) {
            let spacing = ui.spacing().item_spacing.y;
            let offset = (row_h + spacing) * pos as f32 - 150.0;
            area = area.vertical_scroll_offset(offset.max(0.0));
        }
        area.show_rows(ui, row_h, order.len(), |ui, range| {
            for &i in &order[range] {
                let e = &session.episodes[i];
                let s = stats.get(i).copied().flatten();
                let trig = match (s, compare) {
                    (None, _) => "-".into(),
                    (Some(a), false) => a.triggers.to_string(),
                    (Some(a), true) => format!(
                        "{} / B {}",
                        a.triggers,
                        stats_b
                            .get(i)
                            .copied()
                            .flatten()
                            .map_or_else(|| "-".into(), |b| b.triggers.to_string())
                    ),
                };
                let outcome = if Some(i) == live {
                    "running"
                } else if e.episode.meta.success {
                    "ok"
                } else {
                    "fail"
                };
                let run = s
                    .filter(|s| s.closed_loop)
                    .map_or_else(String::new, |s| format!(", run: {} replans", s.replans));
                let text = format!(
                    "{}  {}  {}\n{} steps, triggers {trig}{run}",
                    e.label(),
                    e.episode.meta.split,
                    outcome,
                    e.episode.len(),
                );
                let label = egui::Button::selectable(i == selected, text);
                let resp = ui.add_sized([ui.available_width(), row_h], label);
                if pending && i == selected {
                    resp.scroll_to_me(Some(egui::Align::Center));
                    centred = true;
                }
                if resp.clicked() {
                    clicked = Some(i);
                }
            }
        });
    }
    if centred {
        app.list_scrolled_to = Some(selected);
    }
    if let Some(i) = clicked {
        // Clicked in the list: it is in view already.
        app.list_scrolled_to = Some(i);
        app.push(Command::SelectEpisode(i));
    }
    ui.separator();
    ui.label("Layers");
    let layers = app.state.layers;
    // Layers with nothing to draw in this episode are greyed out.
    let ep = app.current();
    let tracks = ep.is_some_and(|e| e.episode.tracks.is_some());
    let points = ep
        .and_then(|e| e.prediction.as_ref())
        .is_some_and(|p| !p.points_px.is_empty());
    let replanned = ep
        .and_then(|e| e.prediction.as_ref())
        .is_some_and(|p| p.replanned_px.iter().any(Option::is_some));
    let compare = ep.is_some_and(|e| e.compare.is_some());
    let applies = |l: Layer| match l {
        Layer::Tracked | Layer::Hidden => tracks,
        Layer::Predicted => points,
        Layer::Residuals => points && tracks,
        Layer::Replanned => replanned,
        Layer::Compare => compare,
    };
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
        let ok = applies(layer);
        let resp = ui
            .add_enabled(
                ok,
                egui::Checkbox::new(&mut v, egui::RichText::new(name).color(color)),
            )
            .on_disabled_hover_text("nothing to draw in this episode");
        if resp.changed() {
            app.push(Command::ToggleLayer(layer));
        }
        if layer == Layer::Residuals && ok {
            let mode = &mut app.state.residual_mode;
            egui::ComboBox::from_label("residuals as")
                .selected_text(mode.name())
                .width(110.0)
                .show_ui(ui, |ui| {
                    for m in super::ResidualMode::ALL {
                        ui.selectable_value(mode, m, m.name());
                    }
                });
        }
    }
    if !app.is_web() {
        ui.separator();
        simulate_panel(app, ui);
    }
}

/// Sort and filter of the episode list (settings edited in place).
fn list_controls(app: &mut ViewerApp, ui: &mut egui::Ui) {
    let list = &mut app.state.episode_list;
    ui.horizontal_wrapped(|ui| {
        egui::ComboBox::from_label("order")
            .selected_text(list.sort.name())
            .show_ui(ui, |ui| {
                for s in super::EpisodeSort::ALL {
                    ui.selectable_value(&mut list.sort, s, s.name());
                }
            });
        let split = |s: Option<crate::recording::Split>| {
            s.map_or_else(|| "all splits".to_string(), |s| s.to_string())
        };
        egui::ComboBox::from_label("split")
            .selected_text(split(list.split))
            .show_ui(ui, |ui| {
                for s in [
                    None,
                    Some(crate::recording::Split::Train),
                    Some(crate::recording::Split::Test),
                ] {
                    ui.selectable_value(&mut list.split, s, split(s));
                }
            });
        let outcome = |s: Option<bool>| match s {
            None => "any outcome",
            Some(true) => "successes",
            Some(false) => "failures",
        };
        egui::ComboBox::from_label("outcome")
            .selected_text(outcome(list.success))
            .show_ui(ui, |ui| {
                for s in [None, Some(true), Some(false)] {
                    ui.selectable_value(&mut list.success, s, outcome(s));
                }
            });
        ui.checkbox(&mut list.triggered, "triggered");
        ui.checkbox(&mut list.replanned, "replanned");
    });
}

fn timeline(app: &mut ViewerApp, ui: &mut egui::Ui) {
    let n = app.current_frames();
    let dt_secs = app.current().map_or(0.05, |e| e.episode.meta.dt_secs);
    ui.horizontal_wrapped(|ui| {
        if ui
            .button(if app.state.playing { "pause" } else { "play" })
            .on_hover_text("Space")
            .clicked()
        {
            app.push(Command::TogglePlay);
        }
        if ui.button("<").on_hover_text("Left (Shift: 10)").clicked() {
            app.push(Command::StepFrame(-1));
        }
        if ui.button(">").on_hover_text("Right (Shift: 10)").clicked() {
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
        ui.label(format!("{:.2} s", app.state.frame as f64 * dt_secs));
        ui.add(egui::Slider::new(&mut app.state.speed, 0.1..=4.0).text("speed"));
        let trig = app.current_triggers();
        if !trig.is_empty() {
            ui.label(format!("triggers at {}", steps_text(&trig)));
        }
        let replans = app.current_replans();
        if !replans.is_empty() {
            ui.colored_label(REPLANNED, format!("replanned at {}", steps_text(&replans)));
        }
    });
    event_bar(app, ui, n);
}

/// The smallest plot height, points (a smaller panel grows to it).
pub const MIN_PLOT_HEIGHT: f32 = 100.0;

/// A plot fills what is left of its column, down to the panel's bottom edge
/// (dragged by the user).
fn plot_height(ui: &egui::Ui) -> f32 {
    // All of it: the panel keeps the size of what it holds.
    ui.available_height().max(MIN_PLOT_HEIGHT)
}

/// The bottom panel's height before the user drags it, points: the
/// timeline, the plot titles and plots of `plot_height` points.
fn bottom_panel_height(plot_height: f32) -> f32 {
    plot_height + 120.0
}

/// Steps as a short list ("1, 13, 25 and 6 more").
fn steps_text(steps: &[usize]) -> String {
    const SHOWN: usize = 8;
    let head: Vec<String> = steps.iter().take(SHOWN).map(usize::to_string).collect();
    if steps.len() > SHOWN {
        format!("{} and {} more", head.join(", "), steps.len() - SHOWN)
    } else {
        head.join(", ")
    }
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
    if let Some(ev) = app.current().and_then(event_step) {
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
    let mut joint_cmds = Vec::new();
    let Some(ep) = app.current() else {
        return;
    };
    ui.columns(3, |cols| {
        new_threshold = error_plot(app, ep, &mut cols[0]);
        joint_cmds = joint_plot(app, ep, &mut cols[1]);
        spectrum_plot(app, &mut cols[2]);
    });
    if let Some(t) = new_threshold {
        app.push(Command::SetThreshold(t));
    }
    app.commands.extend(joint_cmds);
}

/// A legend in small type (plots keep more of their area visible).
fn legend(corner: egui_plot::Corner) -> egui_plot::Legend {
    egui_plot::Legend::default()
        .position(corner)
        .text_style(egui::TextStyle::Small)
        .background_alpha(0.6)
}

/// A hover read-out: the series, the step with its time, and the value.
fn step_readout(
    dt_secs: f64,
    unit: &'static str,
) -> impl Fn(&egui_plot::HoverPosition<'_>) -> Option<String> {
    move |h| {
        let (name, p) = match h {
            egui_plot::HoverPosition::NearDataPoint {
                plot_name,
                position,
                ..
            } => (*plot_name, position),
            egui_plot::HoverPosition::Elsewhere { position } => ("", position),
        };
        let step = p.x.round().max(0.0);
        let head = if name.is_empty() {
            String::new()
        } else {
            format!("{name}\n")
        };
        Some(format!(
            "{head}step {step:.0} ({:.2} s)\n{:.3} {unit}",
            step * dt_secs,
            p.y
        ))
    }
}

/// The threshold over the episode: a horizontal line, or with a shape the
/// threshold in force at each step (`threshold * shape[min(step, len - 1)]`).
fn threshold_mark(
    p: &mut egui_plot::PlotUi<'_>,
    name: &str,
    threshold: f64,
    shape: &[f64],
    steps: usize,
    color: egui::Color32,
) {
    if shape.is_empty() {
        p.hline(HLine::new(name, threshold).color(color));
    } else {
        let pts: Vec<[f64; 2]> = (0..steps.max(1))
            .map(|k| [k as f64, threshold * shape_at(shape, k)])
            .collect();
        p.line(Line::new(name, PlotPoints::from(pts)).color(color));
    }
}

/// Monitor error with the threshold (drag in the plot to move it); the
/// threshold dragged to, if any.
fn error_plot(app: &ViewerApp, ep: &super::ViewEpisode, ui: &mut egui::Ui) -> Option<f64> {
    let frame = app.state.frame as f64;
    let threshold = app.state.rule.threshold;
    let shape = app.state.threshold_shape.as_slice();
    let steps = ep.episode.len();
    let trig = app.current_triggers();
    let compare = app.compare_rule().map(|r| r.threshold);
    let trig_b = app.compare_triggers().unwrap_or_default();
    ui.label(format!(
        "monitor error: {} (drag to set the threshold)",
        source_text(ep)
    ));
    let resp = Plot::new("error_plot")
        .width(ui.available_width())
        .height(plot_height(ui))
        .legend(legend(egui_plot::Corner::LeftTop))
        .x_axis_label("step")
        .y_axis_label("error (px)")
        .label_formatter(step_readout(ep.episode.meta.dt_secs, "px"))
        .include_y(0.0)
        .allow_drag(false)
        .allow_scroll(false)
        .show(ui, |p| {
            if let Some(pred) = &ep.prediction {
                p.line(Line::new("error", error_points(&pred.trace.errors)).color(ERROR));
                p.points(
                    Points::new("triggers", trigger_marks(&pred.trace.errors, &trig))
                        .radius(4.0)
                        .color(RESIDUAL),
                );

                for r in &pred.monitor.replans {
                    p.vline(VLine::new("replans", r.step as f64).color(REPLANNED));
                }
            }
            if let Some(ev) = event_step(ep) {
                p.vline(VLine::new("perturbation", ev as f64).color(EVENT));
            }
            threshold_mark(p, "threshold", threshold, shape, steps, PREDICTED);
            if let Some(b) = &ep.compare {
                p.line(Line::new("error B", error_points(&b.trace.errors)).color(COMPARE));
            }
            let b_pred = if ep.compare.is_some() {
                ep.compare.as_ref()
            } else {
                ep.prediction.as_ref()
            };
            if let (Some(b), Some(pred)) = (compare, b_pred) {
                threshold_mark(p, "threshold B", b, shape, steps, COMPARE);
                p.points(
                    Points::new("triggers B", trigger_marks(&pred.trace.errors, &trig_b))
                        .radius(3.0)
                        .color(COMPARE),
                );
            }
            p.vline(VLine::new("", frame).color(HIDDEN));
            if p.response().dragged() {
                // With a shape the line is dragged where it is: at that step.
                p.pointer_coordinate()
                    .map(|c| c.y / shape_at(shape, c.x.max(0.0) as usize))
            } else {
                None
            }
        });
    resp.inner
}

/// The perturbation's step: the prediction's, else the recording's own events.
fn event_step(ep: &super::ViewEpisode) -> Option<usize> {
    ep.prediction
        .as_ref()
        .and_then(|p| p.trace.event_step)
        .or_else(|| crate::eval::tune::perturbation_step(&ep.episode))
}

/// Where the shown prediction comes from, for labels.
pub fn source_text(ep: &super::ViewEpisode) -> String {
    match &ep.prediction {
        None => "no prediction (open a model folder, or a recording with a stored run)".into(),
        Some(p) => match (ep.stored, p.closed_loop) {
            (true, true) => format!("the run as recorded ({} replans)", p.monitor.replans.len()),
            (true, false) => "a replay as recorded (first plan kept)".into(),
            (false, true) => format!("the run ({} replans)", p.monitor.replans.len()),
            (false, false) => "fresh replay of the model under its first plan".into(),
        },
    }
}

/// Colours of further joints in the joint plot (the first joint keeps the
/// overlay colours).
const JOINT_COLORS: [Color32; 6] = [
    Color32::from_rgb(120, 170, 255),
    Color32::from_rgb(255, 210, 90),
    Color32::from_rgb(200, 140, 255),
    Color32::from_rgb(120, 230, 200),
    Color32::from_rgb(255, 150, 150),
    Color32::from_rgb(190, 190, 190),
];

/// Joints' plans, replans and comparison plans against the demonstration
/// (or what was executed, drawn on top); commands for the joints picked.
fn joint_plot(app: &ViewerApp, ep: &super::ViewEpisode, ui: &mut egui::Ui) -> Vec<Command> {
    let frame = app.state.frame as f64;
    let names: Vec<String> = ep
        .episode
        .meta
        .joints
        .iter()
        .map(|j| j.name.clone())
        .collect();
    let j = app.state.joint.min(names.len().saturating_sub(1));
    let mut joints = vec![j];
    joints.extend(
        app.state
            .extra_joints
            .iter()
            .copied()
            .filter(|&k| k < names.len() && k != j),
    );
    let mut cmds = Vec::new();
    let executed = ep.prediction.as_ref().is_some_and(|p| p.closed_loop);
    ui.horizontal(|ui| {
        let mut pick = j;
        egui::ComboBox::from_label("joint")
            .selected_text(names.get(j).map_or("", String::as_str))
            .show_ui(ui, |ui| {
                for (k, n) in names.iter().enumerate() {
                    ui.selectable_value(&mut pick, k, n);
                }
            });
        if pick != j {
            cmds.push(Command::SetJoint(pick));
        }
        ui.menu_button(format!("+ joints ({})", joints.len() - 1), |ui| {
            egui::ScrollArea::vertical()
                .max_height(300.0)
                .show(ui, |ui| {
                    for (k, n) in names.iter().enumerate() {
                        if k == j {
                            continue;
                        }
                        let mut on = joints.contains(&k);
                        if ui.checkbox(&mut on, n).changed() {
                            cmds.push(Command::ToggleJoint(k));
                        }
                    }
                });
        });
    });
    let reference = if executed {
        "executed"
    } else {
        "demonstration"
    };
    Plot::new("joint_plot")
        .width(ui.available_width())
        .height(plot_height(ui))
        .legend(legend(egui_plot::Corner::LeftTop))
        .x_axis_label("step")
        .y_axis_label("position (rad or m)")
        .label_formatter(step_readout(ep.episode.meta.dt_secs, "rad or m"))
        .show(ui, |p| {
            let several = joints.len() > 1;
            for (n, &j) in joints.iter().enumerate() {
                let name = names.get(j).map_or("", String::as_str);
                let (c_ref, c_plan, c_replan) = if n == 0 {
                    (TRACKED, PREDICTED, REPLANNED)
                } else {
                    let c = JOINT_COLORS[(n - 1) % JOINT_COLORS.len()];
                    (c, c, c)
                };
                let label = |what: &str| {
                    if several {
                        format!("{name} {what}")
                    } else {
                        what.to_string()
                    }
                };
                if let Some(pred) = &ep.prediction {
                    let plan: Vec<[f64; 2]> = (0..pred.plan.horizon)
                        .filter_map(|t| Some([t as f64, f64::from(*pred.plan.action(t).get(j)?)]))
                        .collect();
                    p.line(
                        Line::new(label("plan"), PlotPoints::from(plan))
                            .color(c_plan)
                            .style(if n == 0 {
                                egui_plot::LineStyle::Solid
                            } else {
                                egui_plot::LineStyle::dashed_dense()
                            }),
                    );
                    if let Some(b) = &ep.compare {
                        let plan: Vec<[f64; 2]> = (0..b.plan.horizon)
                            .filter_map(|t| Some([t as f64, f64::from(*b.plan.action(t).get(j)?)]))
                            .collect();
                        p.line(Line::new(label("plan B"), PlotPoints::from(plan)).color(COMPARE));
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
                        p.line(
                            Line::new(label("replans"), PlotPoints::from(pts))
                                .color(c_replan)
                                .style(egui_plot::LineStyle::dotted_dense()),
                        );
                    }
                }
                // The reference last, so no plan line hides it.
                let demo: Vec<[f64; 2]> = (0..ep.episode.len())
                    .map(|t| [t as f64, ep.episode.a.row(t)[j]])
                    .collect();
                p.line(
                    Line::new(label(reference), PlotPoints::from(demo))
                        .color(c_ref)
                        .width(2.0),
                );
            }
            p.vline(VLine::new("", frame).color(HIDDEN));
        });
    cmds
}

/// The spectrum of K against the unit circle.
fn spectrum_plot(app: &ViewerApp, ui: &mut egui::Ui) {
    let eigs = app_model_eigs(app);
    let radius = eigs
        .as_ref()
        .and_then(|e| e.iter().map(|[re, im]| re.hypot(*im)).reduce(f64::max));
    let task = app
        .session()
        .and_then(|s| s.model.as_ref())
        .map_or("", |m| m.meta.task.as_str());
    let text = match radius {
        Some(r) => format!("eigenvalues of K, model of `{task}` (spectral radius {r:.3})"),
        None => "eigenvalues of K (no model loaded)".into(),
    };
    if app.model_mismatch().is_some() {
        ui.colored_label(RESIDUAL, format!("{text}: another task or joint set"));
    } else {
        ui.label(text);
    }
    Plot::new("spectrum_plot")
        .width(ui.available_width())
        .height(plot_height(ui))
        .data_aspect(1.0)
        .legend(legend(egui_plot::Corner::LeftTop))
        .x_axis_label("Re")
        .y_axis_label("Im")
        .show(ui, |p| {
            let circle: Vec<[f64; 2]> = (0..=128)
                .map(|i| {
                    let a = i as f64 / 128.0 * std::f64::consts::TAU;
                    [a.cos(), a.sin()]
                })
                .collect();
            p.line(Line::new("unit circle", PlotPoints::from(circle)).color(HIDDEN));
            if let Some(m) = eigs {
                p.points(
                    Points::new("eigenvalues", PlotPoints::from(m))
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

fn app_model_eigs(app: &ViewerApp) -> Option<Vec<[f64; 2]>> {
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
    app.frame_transform = Some(FrameTransform {
        screen_center: rect.center(),
        image_center_px: center,
        scale,
    });
    let painter = ui.painter_at(rect);
    let img_rect = egui::Rect::from_two_pos(to_screen([0.0, 0.0]), to_screen([w_px, h_px]));
    app.frame_rect = Some(img_rect.intersect(rect));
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
    let mode = app.state.residual_mode;
    if let (Some((tracked, vis)), Some(pred)) = (&pts.tracked, monitored)
        && layers.residuals
    {
        match mode {
            super::ResidualMode::Centroid => {
                if let Some((a, b)) = centroids(pred, tracked, vis) {
                    let (a, b) = (to_screen(a), to_screen(b));
                    painter.line_segment([a, b], Stroke::new(2.5, RESIDUAL));
                    painter.circle_stroke(a, r + 3.0, Stroke::new(2.0, RESIDUAL));
                    painter.circle_filled(b, r + 1.5, RESIDUAL);
                }
            }
            super::ResidualMode::PerPoint => {
                for ((p, o), v) in pred.iter().zip(tracked).zip(vis) {
                    if *v {
                        painter.line_segment(
                            [to_screen(*p), to_screen(*o)],
                            Stroke::new(1.0, RESIDUAL),
                        );
                    }
                }
            }
            super::ResidualMode::ErrorColour => {}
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
    // Per-point error as colour, over the other layers.
    let scale_px = (2.0 * app.state.rule.threshold).max(1.0) as f32;
    if let (Some((tracked, vis)), Some(pred)) = (&pts.tracked, monitored)
        && layers.residuals
        && mode == super::ResidualMode::ErrorColour
    {
        for ((p, o), v) in pred.iter().zip(tracked).zip(vis) {
            if *v {
                let e = (p[0] - o[0]).hypot(p[1] - o[1]);
                painter.circle_filled(to_screen(*p), r + 1.0, error_colour(e / scale_px));
            }
        }
    }
    // Hovering a point: its id, tracked and predicted positions and error.
    app.hovered_point = None;
    if let Some(pointer) = resp.hover_pos() {
        let near = |p: &[f32; 2]| to_screen(*p).distance(pointer);
        let nearest = [pts.tracked.as_ref().map(|t| &t.0), monitored]
            .into_iter()
            .flatten()
            .flat_map(|set| set.iter().enumerate().map(|(k, p)| (k, near(p))))
            .filter(|(_, d)| *d <= 8.0)
            .min_by(|a, b| a.1.total_cmp(&b.1));
        if let Some((k, _)) = nearest {
            let tracked = pts
                .tracked
                .as_ref()
                .and_then(|(t, v)| Some((*t.get(k)?, *v.get(k)?)));
            let predicted = monitored.and_then(|m| m.get(k).copied());
            let text = point_text(k, tracked, predicted);
            app.hovered_point = Some(text.clone());
            let galley =
                painter.layout_no_wrap(text, egui::FontId::monospace(12.0), Color32::WHITE);
            let at = pointer + Vec2::new(14.0, 14.0);
            let bg = egui::Rect::from_min_size(at, galley.size()).expand(4.0);
            painter.rect_filled(bg, 3.0, Color32::from_black_alpha(210));
            painter.galley(at, galley, Color32::WHITE);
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

/// Image pixels to screen points as the frame view last drew them.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FrameTransform {
    pub screen_center: Pos2,
    pub image_center_px: [f32; 2],
    pub scale: f32,
}

impl FrameTransform {
    pub fn to_screen(self, p: [f32; 2]) -> Pos2 {
        self.screen_center
            + Vec2::new(
                p[0] - self.image_center_px[0],
                p[1] - self.image_center_px[1],
            ) * self.scale
    }
}

/// The centroids of the visible predicted and tracked points (pixels).
fn centroids(
    pred: &[[f32; 2]],
    tracked: &[[f32; 2]],
    vis: &[bool],
) -> Option<([f32; 2], [f32; 2])> {
    let (mut a, mut b, mut n) = ([0.0f32; 2], [0.0f32; 2], 0usize);
    for ((p, o), v) in pred.iter().zip(tracked).zip(vis) {
        if *v {
            a = [a[0] + p[0], a[1] + p[1]];
            b = [b[0] + o[0], b[1] + o[1]];
            n += 1;
        }
    }
    let n = n as f32;
    (n > 0.0).then(|| ([a[0] / n, a[1] / n], [b[0] / n, b[1] / n]))
}

/// Green (no error) through yellow to red (`x` >= 1).
fn error_colour(x: f32) -> Color32 {
    let x = x.clamp(0.0, 1.0);
    let (r, g) = if x < 0.5 {
        (2.0 * x, 1.0)
    } else {
        (1.0, 2.0 - 2.0 * x)
    };
    Color32::from_rgb((r * 240.0) as u8, (g * 210.0) as u8, 40)
}

/// What hovering point `k` reads out.
pub fn point_text(
    k: usize,
    tracked: Option<([f32; 2], bool)>,
    predicted: Option<[f32; 2]>,
) -> String {
    let mut lines = vec![format!("point {k}")];
    if let Some((t, v)) = tracked {
        lines.push(format!(
            "tracked   ({:.1}, {:.1}) px{}",
            t[0],
            t[1],
            if v { "" } else { ", hidden" }
        ));
    }
    if let Some(p) = predicted {
        lines.push(format!("predicted ({:.1}, {:.1}) px", p[0], p[1]));
    }
    if let (Some((t, _)), Some(p)) = (tracked, predicted) {
        lines.push(format!(
            "error     {:.2} px",
            (p[0] - t[0]).hypot(p[1] - t[1])
        ));
    }
    lines.join("\n")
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
