//! Threshold tuning in the viewer, kept honest: what the current trigger rule
//! does on each loaded episode (triggers, the first one, the delay after the
//! perturbation), the sweep curve over thresholds with the current point
//! marked, and the rule read from and written to a `monitor.toml`.
//!
//! The figures are scored as `kubm tune` scores them ([`crate::eval::tune::sweep`]):
//! a recording replayed under the monitor keeps its first plan, so after the
//! first trigger it re-fires every cooldown where a live run would have
//! replanned; only triggers up to the end of the detection window count. The
//! panel says so, and closed-loop runs (whose traces hold their replans) are
//! marked apart. Everything is cached per rule and session generation, so a
//! threshold drag over hundreds of episodes is one pass over their traces.
//!
//! Replay figures say nothing certain about a live run, so the window also
//! runs the current rule closed loop in the simulator (on a worker thread):
//! the same scenes, policy and scoring as `kubm eval` (and `kubm tune`'s
//! closed-loop check), shown beside the replay figures of the same rule.

use std::path::{Path, PathBuf};

use egui_plot::{Legend, Line, Plot, PlotPoints, VLine};

use super::Command;
use super::data::{EpisodePrediction, Session, ViewEpisode};
use crate::eval::closed_loop::DETECTION_WINDOW;
use crate::eval::tune::{
    ErrorTrace, SweepPoint, VerifiedPoint, detection, scored_until, sweep_shaped,
    threshold_grid_shaped,
};
use crate::monitor::{MonitorConfig, TriggerRule, triggers_shaped};

/// What the rule does on one episode's trace.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct EpisodeStats {
    /// Every trigger over the whole trace.
    pub triggers: usize,
    pub first_trigger: Option<usize>,
    pub event_step: Option<usize>,
    /// Steps from the perturbation to its detection (a trigger within the
    /// detection window after it).
    pub delay_steps: Option<usize>,
    /// Triggers that count as false: before the perturbation, or on a
    /// nominal episode before the end of the scored window.
    pub false_triggers: usize,
    /// Replans the run made (closed-loop runs; 0 for replays).
    pub replans: usize,
    /// A closed-loop run (its trace holds its replans), not a replay.
    pub closed_loop: bool,
}

/// Which prediction of an episode figures are made of (side A's, or side B's).
pub type Pick = for<'a> fn(&'a ViewEpisode, bool) -> Option<&'a EpisodePrediction>;

/// Side A: the model's prediction.
pub fn side_a(e: &ViewEpisode, _compare_model: bool) -> Option<&EpisodePrediction> {
    e.prediction.as_ref()
}

/// The rule's figures on one prediction; nominal traces are scored up to `until`.
pub fn episode_stats(
    p: &EpisodePrediction,
    rule: &TriggerRule,
    shape: &[f64],
    until: usize,
) -> EpisodeStats {
    let trig = triggers_shaped(&p.trace.errors, rule, shape);
    let event = p.trace.event_step;
    let detected = event.and_then(|e| detection(&trig, e));
    let false_triggers = match event {
        Some(e) => trig.iter().filter(|&&s| s < e).count(),
        None => trig.iter().filter(|&&s| s < until).count(),
    };
    EpisodeStats {
        triggers: trig.len(),
        first_trigger: trig.first().copied(),
        event_step: event,
        delay_steps: detected.zip(event).map(|(s, e)| s - e),
        false_triggers,
        replans: if p.closed_loop {
            p.monitor.replans.len()
        } else {
            0
        },
        closed_loop: p.closed_loop,
    }
}

/// Every episode's figures at `rule` on the predictions `pick` chooses
/// (`None`: no prediction), scored as [`sweep`] scores them.
pub fn session_stats(
    session: &Session,
    rule: &TriggerRule,
    shape: &[f64],
    pick: Pick,
) -> Vec<Option<EpisodeStats>> {
    let b = session.compare_model.is_some();
    let until = scored_until(
        session
            .episodes
            .iter()
            .filter_map(|e| pick(e, b)?.trace.event_step),
    );
    session
        .episodes
        .iter()
        .map(|e| pick(e, b).map(|p| episode_stats(p, rule, shape, until)))
        .collect()
}

/// The traces `pick` chooses split into nominal and perturbed (references, no copies).
pub fn split_traces(session: &Session, pick: Pick) -> (Vec<&ErrorTrace>, Vec<&ErrorTrace>) {
    let b = session.compare_model.is_some();
    let (mut nominal, mut perturbed) = (Vec::new(), Vec::new());
    for p in session.episodes.iter().filter_map(|e| pick(e, b)) {
        if p.trace.event_step.is_some() {
            perturbed.push(&p.trace);
        } else {
            nominal.push(&p.trace);
        }
    }
    (nominal, perturbed)
}

/// Thresholds in the sweep curve.
pub const CURVE_POINTS: usize = 60;

/// The sweep curve at the rule's debounce and cooldown: trigger ratio and
/// false triggers over thresholds spread over the loaded errors.
pub fn sweep_curve(session: &Session, rule: &TriggerRule, shape: &[f64]) -> Vec<SweepPoint> {
    let (nominal, perturbed) = split_traces(session, side_a);
    let all: Vec<&ErrorTrace> = nominal.iter().chain(&perturbed).copied().collect();
    let grid = threshold_grid_shaped(&all, CURVE_POINTS, shape);
    sweep_shaped(
        &nominal,
        &perturbed,
        &grid,
        &[rule.debounce],
        rule.cooldown_steps,
        shape,
    )
}

/// Reads the rule of a `monitor.toml`, checked for a robot of `d_q` joints
/// (`None`: the joint count is unknown, only the rule is checked).
pub fn read_monitor_toml(path: &Path, d_q: Option<usize>) -> Result<MonitorConfig, String> {
    let text = std::fs::read_to_string(path)
        .map_err(|e| format!("cannot read {}: {e}", path.display()))?;
    let cfg: MonitorConfig = toml::from_str(&text)
        .map_err(|e| format!("{}: not a monitor config: {e}", path.display()))?;
    // Without a model the per-joint lists are checked against their own length.
    let d_q = d_q.unwrap_or(cfg.splice.max_step_delta.len().max(1));
    cfg.validate(d_q)
        .map_err(|e| format!("{}: {e}", path.display()))?;
    Ok(cfg)
}

/// Writes `rule` and its threshold `shape` into the `monitor.toml` at
/// `path`, keeping its other settings when the file exists (the defaults
/// otherwise); atomic.
pub fn write_monitor_toml(
    path: &Path,
    rule: &TriggerRule,
    shape: &[f64],
    d_q: Option<usize>,
) -> Result<(), String> {
    let mut cfg = if path.exists() {
        read_monitor_toml(path, d_q)?
    } else {
        MonitorConfig::default()
    };
    cfg.rule = *rule;
    cfg.threshold_shape = shape.to_vec();
    let text = toml::to_string(&cfg).map_err(|e| format!("monitor config to TOML: {e}"))?;
    crate::files::write_atomic(path, text.as_bytes())
        .map_err(|e| format!("cannot write {}: {e}", path.display()))
}

/// `rule` as the `[rule]` table of a `monitor.toml`.
pub fn rule_toml(rule: &TriggerRule) -> String {
    #[derive(serde::Serialize)]
    struct OnlyRule<'a> {
        rule: &'a TriggerRule,
    }
    toml::to_string(&OnlyRule { rule }).unwrap_or_else(|e| format!("# cannot write the rule: {e}"))
}

/// The scenes of a closed-loop check, as `kubm eval --episodes --seed --at
/// --steps` takes them: `episodes` nominal and as many perturbed (the object
/// moved at step `at`) scenes from `seed`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct CheckSettings {
    pub episodes: usize,
    pub seed: u64,
    pub at: usize,
    pub steps: usize,
}

impl Default for CheckSettings {
    /// `kubm eval`'s defaults.
    fn default() -> Self {
        Self {
            episodes: 20,
            seed: 1000,
            at: 15,
            steps: 100,
        }
    }
}

/// Most scenes a check may ask for (per scenario).
pub const MAX_CHECK_EPISODES: usize = 1000;

/// A rule run closed loop with replanning, beside its replay figures.
#[derive(Debug, Clone, PartialEq)]
pub struct CheckedRule {
    pub task: String,
    pub rule: TriggerRule,
    pub settings: CheckSettings,
    /// Where the monitor's other settings came from (a `monitor.toml`'s
    /// path, or "kubm's defaults").
    pub monitor_from: String,
    pub point: VerifiedPoint,
    /// The replay figures of the loaded episodes at the same rule.
    pub replay: Option<SweepPoint>,
}

/// The tuning window's own state (the path field and what the last load or
/// save said, the closed-loop checks).
#[derive(Default)]
pub struct TuningPanel {
    pub toml_path: String,
    pub status: Option<String>,
    /// Sort the table by delay (else by episode order).
    pub worst_first: bool,
    /// The scenes the next closed-loop check runs.
    pub check: CheckSettings,
    /// Rules checked closed loop, newest last.
    pub checks: Vec<CheckedRule>,
    /// What the last check said (running, failed).
    pub check_status: Option<String>,
}

/// What the tuning window needs from the app.
pub struct TuningView<'a> {
    pub session: &'a Session,
    pub rule: TriggerRule,
    /// The rule's threshold shape (empty: one threshold throughout).
    pub shape: &'a [f64],
    pub stats: &'a [Option<EpisodeStats>],
    pub curve: &'a [SweepPoint],
    /// The current rule's point (the all-episode summary).
    pub current: Option<SweepPoint>,
    /// Joints of the loaded model (to check a `monitor.toml`).
    pub d_q: Option<usize>,
    pub selected: usize,
    /// `monitor.toml` can be read and written (not in the browser, which
    /// shows the rule's TOML to copy instead).
    pub files: bool,
    /// Why the rule cannot be run closed loop here (`None`: it can).
    pub closed_loop_unavailable: Option<String>,
    /// A closed-loop check is running.
    pub checking: bool,
}

/// Where the first plan is followed for good: the label of a trace's kind.
fn kind(s: &EpisodeStats) -> &'static str {
    if s.closed_loop { "run" } else { "replay" }
}

/// How a loaded shape reads in a status line.
fn shape_text(shape: &[f64]) -> String {
    if shape.is_empty() {
        String::new()
    } else {
        format!(
            " at the end, growing from {:.2}x of it over {} steps (threshold_shape)",
            shape[0],
            shape.len()
        )
    }
}

fn opt(v: Option<usize>) -> String {
    v.map_or_else(|| "-".into(), |v| v.to_string())
}

impl TuningPanel {
    /// The `monitor.toml` of a model folder: the one the command line runs
    /// it with ([`crate::monitor::monitor_toml_of`]), else the place beside
    /// the folder where it would look first.
    pub fn default_path(model_dir: Option<&Path>) -> PathBuf {
        if let Some(Ok(Some(found))) = model_dir.map(crate::monitor::monitor_toml_of) {
            return found;
        }
        model_dir
            .and_then(Path::parent)
            .map_or_else(|| PathBuf::from("monitor.toml"), |p| p.join("monitor.toml"))
    }

    /// Draws the window's content; returns what the user asked for.
    pub fn ui(&mut self, view: &TuningView<'_>, ui: &mut egui::Ui) -> Vec<Command> {
        let mut out = Vec::new();
        let replays = view
            .stats
            .iter()
            .flatten()
            .filter(|s| !s.closed_loop)
            .count();
        let runs = view
            .stats
            .iter()
            .flatten()
            .filter(|s| s.closed_loop)
            .count();
        ui.label(format!(
            "{replays} replayed recordings, {runs} closed-loop runs at threshold {:.2} px, debounce {}, cooldown {} steps",
            view.rule.threshold, view.rule.debounce, view.rule.cooldown_steps
        ));
        if replays > 0 {
            ui.label(
                egui::RichText::new(format!(
                    "Replays plan once at the first frame and keep that plan: after a trigger a live run would replan, \
                     so later triggers of a replay are not what a live run does. As in `kubm tune`, false triggers \
                     count up to the end of the detection window ({DETECTION_WINDOW} steps after the perturbation). \
                     The closed-loop check below runs a rule as `kubm eval` does."
                ))
                .small(),
            );
        }
        if let Some(t) = sweep_plot(view, &self.checks, ui) {
            out.push(Command::SetThreshold(t));
        }
        ui.separator();
        self.closed_loop_section(view, ui, &mut out);
        ui.separator();
        if !view.files {
            // No file system in the browser: the rule as the `[rule]` table
            // of a monitor.toml, to copy.
            let mut text = rule_toml(&view.rule);
            ui.label("monitor.toml (copy into the file beside the model):");
            ui.add(
                egui::TextEdit::multiline(&mut text)
                    .code_editor()
                    .desired_rows(4)
                    .interactive(true),
            );
        }
        if view.files {
            self.file_row(view, ui, &mut out);
        }
        ui.separator();
        ui.checkbox(
            &mut self.worst_first,
            "sort: false triggers, then delay (worst first)",
        );
        if let Some(pick) = self.table(view, ui) {
            out.push(Command::SelectEpisode(pick));
        }
        out
    }

    /// The current rule run closed loop: the scenes, the run button, and the
    /// rules checked so far beside their replay figures.
    fn closed_loop_section(
        &mut self,
        view: &TuningView<'_>,
        ui: &mut egui::Ui,
        out: &mut Vec<Command>,
    ) {
        ui.label(egui::RichText::new("Closed loop: what `kubm eval` measures").strong());
        if let Some(why) = &view.closed_loop_unavailable {
            ui.label(egui::RichText::new(why).small());
            return;
        }
        ui.horizontal(|ui| {
            let c = &mut self.check;
            let l = ui.label("scenes per scenario");
            ui.add(egui::DragValue::new(&mut c.episodes).range(1..=MAX_CHECK_EPISODES))
                .labelled_by(l.id)
                .on_hover_text("nominal scenes, and as many perturbed (kubm eval --episodes)");
            let l = ui.label("scene seed");
            ui.add(egui::DragValue::new(&mut c.seed))
                .labelled_by(l.id)
                .on_hover_text("seed of the scenes (kubm eval --seed; 1000 by default)");
            let l = ui.label("object moved at step");
            ui.add(egui::DragValue::new(&mut c.at).range(0..=100_000))
                .labelled_by(l.id);
            let l = ui.label("steps per scene");
            ui.add(egui::DragValue::new(&mut c.steps).range(1..=100_000))
                .labelled_by(l.id);
            let run = ui
                .add_enabled(
                    !view.checking,
                    egui::Button::new("run this rule closed loop"),
                )
                .on_hover_text(
                    "the model with replanning in the simulator under the current rule and the \
                     monitor.toml's other settings, scored as kubm eval scores it",
                );
            if run.clicked() {
                out.push(Command::CheckClosedLoop(self.check));
            }
            if view.checking {
                ui.spinner();
            }
        });
        if let Some(s) = &self.check_status {
            ui.label(s);
        }
        if self.checks.is_empty() {
            return;
        }
        let pct = |v: f64| format!("{:.0} %", 100.0 * v);
        egui::Grid::new("closed_loop_checks")
            .striped(true)
            .show(ui, |ui| {
                for h in [
                    "threshold",
                    "debounce",
                    "scenes",
                    "trigger ratio: loop / replay",
                    "false per nominal: loop / replay",
                    "success nominal",
                    "success perturbed",
                ] {
                    ui.label(egui::RichText::new(h).small());
                }
                ui.end_row();
                for c in self.checks.iter().rev() {
                    let p = &c.point;
                    let replay = c.replay.as_ref();
                    ui.label(format!("{:.2} px", c.rule.threshold));
                    ui.label(c.rule.debounce.to_string());
                    ui.label(format!(
                        "{} x 2, seed {}, {}",
                        c.settings.episodes, c.settings.seed, c.task
                    ))
                    .on_hover_text(format!("monitor settings: {}", c.monitor_from));
                    ui.label(format!(
                        "{} / {}",
                        pct(p.trigger_ratio),
                        replay.map_or_else(|| "-".into(), |r| pct(r.trigger_ratio))
                    ));
                    ui.label(format!(
                        "{:.2} / {}",
                        p.false_triggers_per_episode,
                        replay.map_or_else(
                            || "-".into(),
                            |r| format!("{:.2}", r.false_triggers_per_episode)
                        )
                    ));
                    ui.label(pct(p.nominal_success));
                    ui.label(pct(p.perturbed_success));
                    ui.end_row();
                }
            });
    }

    /// The `monitor.toml` path field with its load and save buttons.
    fn file_row(&mut self, view: &TuningView<'_>, ui: &mut egui::Ui, out: &mut Vec<Command>) {
        ui.horizontal(|ui| {
            let l = ui.label("monitor.toml");
            ui.add(egui::TextEdit::singleline(&mut self.toml_path).desired_width(320.0))
                .labelled_by(l.id);
            if ui
                .button("load")
                .on_hover_text("set the rule from this file")
                .clicked()
            {
                match read_monitor_toml(Path::new(&self.toml_path), view.d_q) {
                    Ok(cfg) => {
                        self.status = Some(format!(
                            "loaded {}: threshold {:.2}{}, debounce {}, cooldown {}",
                            absolute(&self.toml_path).display(),
                            cfg.rule.threshold,
                            shape_text(&cfg.threshold_shape),
                            cfg.rule.debounce,
                            cfg.rule.cooldown_steps
                        ));
                        out.push(Command::SetRule(cfg.rule));
                        out.push(Command::SetThresholdShape(cfg.threshold_shape));
                    }
                    Err(e) => self.status = Some(e),
                }
            }
            if ui
                .button("save")
                .on_hover_text(
                    "write the current rule into this file (its other settings are kept)",
                )
                .clicked()
            {
                let path = PathBuf::from(&self.toml_path);
                self.status = Some(
                    match write_monitor_toml(&path, &view.rule, view.shape, view.d_q) {
                        Ok(()) => format!("wrote {}", absolute(&self.toml_path).display()),
                        Err(e) => e,
                    },
                );
            }
        });
        if let Some(s) = &self.status {
            ui.label(s);
        }
    }

    /// The per-episode table; the episode clicked, if any.
    fn table(&self, view: &TuningView<'_>, ui: &mut egui::Ui) -> Option<usize> {
        let mut rows: Vec<(usize, EpisodeStats)> = view
            .stats
            .iter()
            .enumerate()
            .filter_map(|(i, s)| s.map(|s| (i, s)))
            .collect();
        if self.worst_first {
            rows.sort_by_key(|(i, s)| {
                (
                    std::cmp::Reverse(s.false_triggers),
                    std::cmp::Reverse(
                        s.event_step
                            .map(|_| s.delay_steps.unwrap_or(usize::MAX))
                            .unwrap_or(0),
                    ),
                    *i,
                )
            });
        }
        const COLS: [(&str, f32); 8] = [
            ("episode", 150.0),
            ("split", 40.0),
            ("kind", 48.0),
            ("triggers", 56.0),
            ("first", 40.0),
            ("event", 40.0),
            ("delay", 40.0),
            ("false", 40.0),
        ];
        let cell = |ui: &mut egui::Ui, w: f32, text: String| {
            ui.add_sized([w, 16.0], egui::Label::new(text).truncate());
        };
        ui.horizontal(|ui| {
            for (name, w) in COLS {
                cell(ui, w, name.into());
            }
        })
        .response
        .on_hover_text(
            "triggers: all over the trace; first: first trigger step; event: perturbation step; \
             delay: steps from the event to its detection; false: triggers counted as false",
        );
        let mut pick = None;
        let row_h = ui.spacing().interact_size.y;
        egui::ScrollArea::vertical()
            .id_salt("tuning_table")
            .max_height(260.0)
            .show_rows(ui, row_h, rows.len(), |ui, range| {
                for &(i, s) in &rows[range] {
                    let e = &view.session.episodes[i];
                    let resp = ui
                        .horizontal(|ui| {
                            let label = egui::Button::selectable(i == view.selected, e.label());
                            let r = ui.add_sized([COLS[0].1, 16.0], label);
                            cell(ui, COLS[1].1, e.episode.meta.split.to_string());
                            cell(ui, COLS[2].1, kind(&s).into());
                            cell(ui, COLS[3].1, s.triggers.to_string());
                            cell(ui, COLS[4].1, opt(s.first_trigger));
                            cell(ui, COLS[5].1, opt(s.event_step));
                            let delay = match (s.event_step, s.delay_steps) {
                                (None, _) => "-".into(),
                                (Some(_), None) => "missed".into(),
                                (Some(_), Some(d)) => d.to_string(),
                            };
                            cell(ui, COLS[6].1, delay);
                            cell(ui, COLS[7].1, s.false_triggers.to_string());
                            r
                        })
                        .inner;
                    if resp.clicked() {
                        pick = Some(i);
                    }
                }
            });
        pick
    }
}

/// The path as the user will find it (relative paths against the working folder).
fn absolute(path: &str) -> PathBuf {
    std::path::absolute(path).unwrap_or_else(|_| PathBuf::from(path))
}

/// A sweep plot: its id, the series' name, its axis name, whether it has
/// data, and the value it shows.
type Series = (
    &'static str,
    &'static str,
    &'static str,
    bool,
    fn(&SweepPoint) -> f64,
);

/// Trigger ratio and false triggers per nominal episode against the
/// threshold (two plots on one threshold axis), the current threshold
/// marked; a click sets the threshold.
fn sweep_plot(view: &TuningView<'_>, checks: &[CheckedRule], ui: &mut egui::Ui) -> Option<f64> {
    let (nominal, perturbed) = split_traces(view.session, side_a);
    ui.label(format!(
        "sweep over {} nominal and {} perturbed episodes at debounce {} (click a plot to set the threshold)",
        nominal.len(),
        perturbed.len(),
        view.rule.debounce
    ));
    let link = ui.make_persistent_id("sweep_threshold_axis");
    let mut picked = None;
    let series: [Series; 2] = [
        (
            "sweep_ratio",
            "trigger ratio (%)",
            "ratio (%)",
            !perturbed.is_empty(),
            |p| 100.0 * p.trigger_ratio,
        ),
        (
            "sweep_false",
            "false triggers / nominal episode",
            "false / episode",
            !nominal.is_empty(),
            |p| p.false_triggers_per_episode,
        ),
    ];
    let width = (ui.available_width() / 2.0 - 8.0).max(120.0);
    ui.horizontal(|ui| {
        for (id, name, axis, has, value) in series {
            let pts: Vec<[f64; 2]> = view.curve.iter().map(|p| [p.threshold, value(p)]).collect();
            let current = view.current.as_ref().map(value);
            let resp = Plot::new(id)
                .width(width)
                .height(150.0)
                .legend(
                    Legend::default()
                        .position(egui_plot::Corner::RightTop)
                        .text_style(egui::TextStyle::Small)
                        .background_alpha(0.6),
                )
                .x_axis_label("threshold (px)")
                .y_axis_label(axis)
                .link_axis(link, [true, false])
                .allow_scroll(false)
                .show(ui, |p| {
                    if has {
                        p.line(Line::new(name, PlotPoints::from(pts)));
                        if let Some(v) = current {
                            p.points(
                                egui_plot::Points::new(
                                    format!("current: {v:.2} at {:.2} px", view.rule.threshold),
                                    vec![[view.rule.threshold, v]],
                                )
                                .radius(4.0)
                                .color(super::panels::PREDICTED),
                            );
                        }
                    }
                    let checked: Vec<[f64; 2]> = checks
                        .iter()
                        .filter(|c| c.rule.debounce == view.rule.debounce)
                        .map(|c| [c.rule.threshold, value(&c.point.as_sweep())])
                        .collect();
                    if !checked.is_empty() {
                        p.points(
                            egui_plot::Points::new("closed loop (kubm eval)", checked)
                                .shape(egui_plot::MarkerShape::Diamond)
                                .radius(5.0)
                                .color(super::panels::REPLANNED),
                        );
                    }
                    p.vline(
                        VLine::new("threshold", view.rule.threshold)
                            .color(super::panels::PREDICTED),
                    );
                    if p.response().clicked() {
                        p.pointer_coordinate().map(|c| c.x)
                    } else {
                        None
                    }
                });
            if !has {
                resp.response.on_hover_text(if id == "sweep_ratio" {
                    "n/a: no perturbed episode loaded"
                } else {
                    "n/a: no nominal episode loaded"
                });
            } else if let Some(t) = resp.inner {
                picked = Some(t);
            }
        }
    });
    picked
}
