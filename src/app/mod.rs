//! The interactive visual debugger (`kubm view`): episodes of recordings with
//! the model's predicted points over the camera frames, the monitor error with
//! its threshold and triggers, joint plans against the demonstration, the
//! Koopman spectrum, and threshold tuning that re-evaluates every loaded
//! episode at once.
//!
//! Shape: [`UiState`] is what the user chose (serde-persisted); [`ViewerApp`]
//! holds it plus runtime handles (the loaded session, the loader thread, the
//! texture cache). Panels push [`Command`]s for what changes the view (form
//! fields that only hold a setting are edited in place); the commands are
//! applied once per frame. Loading runs on a named
//! background thread that wakes the UI when done.

pub mod browse;
pub mod data;
pub mod health;
pub mod live;
mod panels;
pub mod state;
pub mod tuning;
pub mod web;

use std::collections::{HashMap, VecDeque};
use std::path::PathBuf;
use std::sync::mpsc::{Receiver, channel};

use crate::eval::tune::{SweepPoint, sweep_shaped};
use crate::monitor::{MonitorConfig, triggers_shaped};
pub use data::{Session, ViewEpisode};
pub use state::{EpisodeList, EpisodeSort, Layer, Layers, ResidualMode, SimSettings, UiState};

/// Something the user asked for; applied once per frame.
#[derive(Debug, Clone, PartialEq)]
pub enum Command {
    SelectEpisode(usize),
    SetFrame(usize),
    StepFrame(i64),
    TogglePlay,
    SetThreshold(f64),
    SetDebounce(usize),
    ToggleLayer(Layer),
    SetJoint(usize),
    /// Show or hide a further joint in the joint plot.
    ToggleJoint(usize),
    /// Set the whole trigger rule (e.g. read from a `monitor.toml`).
    SetRule(crate::monitor::TriggerRule),
    /// Set how the threshold grows along the episode (a `monitor.toml`'s
    /// `threshold_shape`; empty: one threshold throughout). Ignored unless
    /// every value is finite and > 0.
    SetThresholdShape(Vec<f64>),
    /// Select the episode `n` rows down (negative: up) in the episode list's order.
    StepEpisode(i64),
    /// Open the export dialog for the current episode (folder and file name
    /// proposed next to its recording, never an existing file).
    ExportMcap,
    /// Write the current episode with the model's overlays as MCAP to `path`;
    /// an existing file is only replaced with `overwrite`.
    ExportTo {
        path: PathBuf,
        overwrite: bool,
    },
    /// Show or hide the tuning window (per-episode table, sweep, monitor.toml).
    ToggleTuning,
    /// Show or hide the keyboard shortcuts.
    ToggleHelp,
    /// Hide the keyboard shortcuts.
    CloseHelp,
    /// Magnify the frame view by `factor`, keeping image point `about_px` in place.
    Zoom {
        factor: f32,
        about_px: [f32; 2],
    },
    /// Move the frame view by a screen offset, in image pixels.
    Pan([f32; 2]),
    /// Fit the frame to the panel again.
    ResetView,
    /// Open recordings (`.mcap`) and a model folder, added to what is loaded.
    Open(Vec<PathBuf>),
    /// Show or hide the file dialog.
    ToggleFileDialog,
    /// Run the model in the simulator with the Simulate panel's settings.
    RunSimulation,
    /// Stop the running simulation after its current step.
    StopSimulation,
    /// Compare with a second threshold (`None`: no comparison).
    SetCompareThreshold(Option<f64>),
    /// Show or hide the model-health panel.
    ToggleHealth,
    /// Run the current rule closed loop in the simulator on these scenes
    /// (the tuning window's check, scored as `kubm eval` scores it).
    CheckClosedLoop(tuning::CheckSettings),
}

/// Frame view magnification limits.
pub const ZOOM_RANGE: (f32, f32) = (1.0, 16.0);

/// What the loader thread sends.
/// What a loader sends the app: events as they come, then the end (an
/// error when a file or the model could not be read). The desktop loader is
/// a thread; the browser's is an async task fetching from `kubm serve`.
pub enum LoaderMsg {
    Event(data::LoadEvent),
    Done(Result<(), String>),
}

/// Trigger figures over every loaded episode at the current rule.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Summary {
    pub nominal: usize,
    pub perturbed: usize,
    pub point: SweepPoint,
}

/// Decoded camera frames, a bounded number at a time.
struct TextureCache {
    capacity: usize,
    map: HashMap<(usize, usize), egui::TextureHandle>,
    order: VecDeque<(usize, usize)>,
}

impl TextureCache {
    fn new(capacity: usize) -> Self {
        Self {
            capacity,
            map: HashMap::new(),
            order: VecDeque::new(),
        }
    }

    fn get(
        &mut self,
        ctx: &egui::Context,
        ep: &ViewEpisode,
        key: (usize, usize),
    ) -> Option<egui::TextureHandle> {
        if let Some(t) = self.map.get(&key) {
            return Some(t.clone());
        }
        let frame = ep.episode.frames.get(key.1)?;
        let img = image::load_from_memory(&frame.data).ok()?.to_rgba8();
        let size = [img.width() as usize, img.height() as usize];
        let color = egui::ColorImage::from_rgba_unmultiplied(size, img.as_raw());
        let tex = ctx.load_texture(
            format!("frame-{}-{}", key.0, key.1),
            color,
            egui::TextureOptions::NEAREST,
        );
        if self.order.len() >= self.capacity
            && let Some(old) = self.order.pop_front()
        {
            self.map.remove(&old);
        }
        self.order.push_back(key);
        self.map.insert(key, tex.clone());
        Some(tex)
    }

    fn len(&self) -> usize {
        self.map.len()
    }

    fn clear(&mut self) {
        self.map.clear();
        self.order.clear();
    }
}

/// The viewer.
pub struct ViewerApp {
    pub state: UiState,
    session: Option<Session>,
    loading: Option<Receiver<LoaderMsg>>,
    load_error: Option<String>,
    commands: Vec<Command>,
    textures: TextureCache,
    play_clock: Option<f64>,
    summary: Option<(crate::monitor::TriggerRule, Option<Summary>)>,
    export: Option<Receiver<Result<PathBuf, String>>>,
    export_status: Option<String>,
    /// What the session was loaded from.
    opened: Vec<PathBuf>,
    model_dir: Option<PathBuf>,
    compare_model_dir: Option<PathBuf>,
    dialog: Option<browse::FileDialog>,
    live: Option<live::LiveRun>,
    live_status: Option<String>,
    /// The tuning window's closed-loop check in progress.
    check: Option<Receiver<Result<tuning::CheckedRule, String>>>,
    summary_compare: Option<(crate::monitor::TriggerRule, Option<Summary>)>,
    /// The model-health panel's figures.
    health: health::HealthPanel,
    /// Bumped whenever the loaded episodes change; keys the caches below.
    generation: u64,
    /// Per-episode figures at the current rule (side A) and at rule B.
    stats: StatsCache,
    stats_compare: StatsCache,
    /// The sweep curve at the current debounce and cooldown.
    curve: Option<((usize, usize, u64), Vec<SweepPoint>)>,
    pub(crate) tuning: tuning::TuningPanel,
    pub(crate) export_dialog: Option<ExportDialog>,
    pub(crate) show_help: bool,
    /// What hovering a point in the frame view reads out (last frame).
    hovered_point: Option<String>,
    /// How the frame view mapped image pixels to the screen (last frame).
    frame_transform: Option<panels::FrameTransform>,
    /// The episode the list last scrolled to.
    list_scrolled_to: Option<usize>,
    /// `kubm view --screenshot`: the picture to take, then close.
    screenshot: Option<ScreenshotJob>,
    /// How recordings are read (a topic map for bags recorded elsewhere).
    read_cfg: crate::recording::ReadConfig,
    /// In the browser: no file system, threads or simulator, so the
    /// controls that need them are not shown.
    web: bool,
    /// Where the threshold slider was drawn (last frame).
    threshold_rect: Option<egui::Rect>,
    /// Where the camera frame was drawn, clipped to its panel (last frame).
    frame_rect: Option<egui::Rect>,
    /// The bottom panel (timeline and plots; last frame).
    bottom_rect: Option<egui::Rect>,
}

/// Per-episode figures cached for one rule and session generation.
#[derive(Default)]
struct StatsCache {
    key: Option<(crate::monitor::TriggerRule, u64)>,
    stats: Vec<Option<tuning::EpisodeStats>>,
}

/// The export dialog's fields.
#[derive(Debug, Clone, PartialEq)]
pub struct ExportDialog {
    pub folder: String,
    pub file: String,
    pub overwrite: bool,
}

/// A file name in `folder` that does not exist yet: `stem.ext`, else
/// `stem.2.ext`, `stem.3.ext`, ...
pub fn unused_file_name(folder: &std::path::Path, stem: &str, ext: &str) -> String {
    let name = |i: usize| {
        if i <= 1 {
            format!("{stem}.{ext}")
        } else {
            format!("{stem}.{i}.{ext}")
        }
    };
    (1..)
        .map(name)
        .find(|n| !folder.join(n).exists())
        .unwrap_or_else(|| name(1))
}

impl ViewerApp {
    /// Starts loading `files` (and `model`) on a background thread.
    pub fn new(
        ctx: &egui::Context,
        state: UiState,
        files: Vec<PathBuf>,
        model: Option<PathBuf>,
    ) -> Self {
        Self::new_compare(ctx, state, files, model, None)
    }

    /// As [`Self::new`], with a second model to compare with.
    pub fn new_compare(
        ctx: &egui::Context,
        state: UiState,
        files: Vec<PathBuf>,
        model: Option<PathBuf>,
        compare_model: Option<PathBuf>,
    ) -> Self {
        let mut app = Self::with_session(state, None);
        app.opened = files;
        app.model_dir = model;
        app.compare_model_dir = compare_model;
        app.start_loading(Some(ctx));
        app
    }

    /// (Re)loads every opened recording with the model on a background thread.
    fn start_loading(&mut self, ctx: Option<&egui::Context>) {
        let (tx, rx) = channel();
        let ctx = ctx.cloned();
        let monitor = MonitorConfig::default();
        let files = self.opened.clone();
        let model = self.model_dir.clone();
        let compare = self.compare_model_dir.clone();
        let read = self.read_cfg.clone();
        let spawned = std::thread::Builder::new()
            .name("kubm-load".into())
            .spawn(move || {
                let wake = || {
                    if let Some(ctx) = &ctx {
                        ctx.request_repaint();
                    }
                };
                let result = data::load_progressively(
                    &files,
                    model.as_deref(),
                    compare.as_deref(),
                    &monitor,
                    &read,
                    |ev| {
                        let sent = tx.send(LoaderMsg::Event(ev)).is_ok();
                        wake();
                        // Stop when the viewer is gone.
                        sent
                    },
                );
                let _ = tx.send(LoaderMsg::Done(result));
                wake();
            });
        match spawned {
            Ok(_) => {
                self.loading = Some(rx);
                self.load_error = None;
            }
            Err(e) => self.load_error = Some(format!("cannot start the loader thread: {e}")),
        }
    }

    /// Adds recordings and (at most one) model folder and reloads.
    fn open(&mut self, paths: Vec<PathBuf>, ctx: Option<&egui::Context>) {
        let mut rejected = Vec::new();
        for p in paths {
            match browse::classify(&p) {
                Some(browse::EntryKind::Model) => self.model_dir = Some(p),
                Some(browse::EntryKind::Recording) => {
                    if !self.opened.contains(&p) {
                        self.opened.push(p);
                    }
                }
                _ => rejected.push(p.display().to_string()),
            }
        }
        if !rejected.is_empty() {
            self.load_error = Some(format!(
                "not a .mcap recording or a model folder (with model.json): {}",
                rejected.join(", ")
            ));
            return;
        }
        self.start_loading(ctx);
    }

    /// The recordings and model folder the session comes from.
    pub fn opened(&self) -> (&[PathBuf], Option<&std::path::Path>) {
        (&self.opened, self.model_dir.as_deref())
    }

    pub fn file_dialog(&self) -> Option<&browse::FileDialog> {
        self.dialog.as_ref()
    }

    pub fn is_simulating(&self) -> bool {
        self.live.is_some()
    }

    /// What the last simulation run did, once it finished (or why it failed).
    pub fn simulation_status(&self) -> Option<&str> {
        self.live_status.as_deref()
    }

    /// The monitor settings of runs made in the app: the tuning window's
    /// `monitor.toml` when it exists (before the window names one, the
    /// model's, which the command line reads), else kubm's defaults, with the
    /// current rule; and where they came from.
    fn run_monitor(&self) -> Result<(MonitorConfig, String), String> {
        let path = if self.tuning.toml_path.is_empty() {
            // The browser has no files to look for.
            match self.model_dir.as_deref() {
                Some(d) if !self.web => {
                    crate::monitor::monitor_toml_of(d).map_err(|e| e.to_string())?
                }
                _ => None,
            }
        } else {
            Some(std::path::PathBuf::from(&self.tuning.toml_path))
        };
        let (cfg, from) = if let Some(path) = path.as_deref().filter(|p| p.is_file()) {
            let d_q = self
                .session
                .as_ref()
                .and_then(|s| s.model.as_ref())
                .map(|m| m.planner.d_q);
            (
                tuning::read_monitor_toml(path, d_q)?,
                std::path::absolute(path)
                    .unwrap_or_else(|_| path.to_path_buf())
                    .display()
                    .to_string(),
            )
        } else {
            (MonitorConfig::default(), "kubm's defaults".to_string())
        };
        Ok((
            MonitorConfig {
                rule: self.state.rule,
                threshold_shape: self.state.threshold_shape.clone(),
                ..cfg
            },
            from,
        ))
    }

    /// Why the current rule cannot be checked closed loop (`None`: it can).
    pub fn closed_loop_unavailable(&self) -> Option<String> {
        if self.web {
            return Some("not in the browser: run `kubm eval` (or the desktop viewer)".into());
        }
        let Some(model) = self.session.as_ref().and_then(|s| s.model.as_ref()) else {
            return Some("needs a model: open a model folder".into());
        };
        crate::sim::tasks::TaskKind::from_name(&model.meta.task)
            .is_none()
            .then(|| {
                format!(
                    "the model's task `{}` has no simulator here: check the rule on the robot \
                     or its simulator through a bridge (`kubm bridge eval`)",
                    model.meta.task
                )
            })
    }

    /// The rules the tuning window ran closed loop, newest last.
    pub fn closed_loop_checks(&self) -> &[tuning::CheckedRule] {
        &self.tuning.checks
    }

    /// A closed-loop check is running.
    pub fn is_checking(&self) -> bool {
        self.check.is_some()
    }

    /// Starts the tuning window's closed-loop check of the current rule on
    /// a worker thread (`kubm-check`).
    fn start_check(&mut self, settings: tuning::CheckSettings, ctx: Option<&egui::Context>) {
        if self.check.is_some() {
            return;
        }
        if let Some(why) = self.closed_loop_unavailable() {
            self.tuning.check_status = Some(why);
            return;
        }
        let Some((planner, task)) = self
            .session
            .as_ref()
            .and_then(|s| s.model.as_ref())
            .and_then(|m| {
                crate::sim::tasks::TaskKind::from_name(&m.meta.task).map(|t| (m.planner.clone(), t))
            })
        else {
            return;
        };
        if settings.episodes == 0 || settings.episodes > tuning::MAX_CHECK_EPISODES {
            self.tuning.check_status = Some(format!(
                "scenes: expected 1 to {}, found {}",
                tuning::MAX_CHECK_EPISODES,
                settings.episodes
            ));
            return;
        }
        if settings.steps == 0 || settings.at >= settings.steps {
            self.tuning.check_status = Some(format!(
                "the object must move within the episode: step {} of {} steps",
                settings.at, settings.steps
            ));
            return;
        }
        let (monitor, monitor_from) = match self.run_monitor() {
            Ok(m) => m,
            Err(e) => {
                self.tuning.check_status = Some(e);
                return;
            }
        };
        let rule = self.state.rule;
        let replay = self.summary().map(|s| s.point);
        let ctx = ctx.cloned();
        let (tx, rx) = std::sync::mpsc::channel();
        let spawned = std::thread::Builder::new()
            .name("kubm-check".into())
            .spawn(move || {
                let result = crate::eval::tune::verify_closed_loop(
                    &planner,
                    &monitor,
                    task,
                    &[(rule.threshold, rule.debounce)],
                    settings.episodes,
                    settings.seed,
                    settings.at,
                    settings.steps,
                    |_| {},
                )
                .map_err(|e| e.to_string())
                .and_then(|points| {
                    points
                        .first()
                        .copied()
                        .ok_or_else(|| "the check ran no rule".to_string())
                })
                .map(|point| tuning::CheckedRule {
                    task: task.name().to_string(),
                    rule,
                    settings,
                    monitor_from,
                    point,
                    replay,
                });
                let _ = tx.send(result);
                if let Some(ctx) = &ctx {
                    ctx.request_repaint();
                }
            });
        match spawned {
            Ok(_) => {
                self.check = Some(rx);
                self.tuning.check_status = Some(format!(
                    "running {} nominal and {} perturbed {} scenes from seed {} ...",
                    settings.episodes,
                    settings.episodes,
                    task.name(),
                    settings.seed
                ));
            }
            Err(e) => {
                self.tuning.check_status = Some(format!("cannot start the check thread: {e}"))
            }
        }
    }

    /// Takes the check's result when it is there.
    fn poll_check(&mut self) {
        let Some(rx) = &self.check else {
            return;
        };
        let result = match rx.try_recv() {
            Ok(r) => r,
            Err(std::sync::mpsc::TryRecvError::Empty) => return,
            Err(std::sync::mpsc::TryRecvError::Disconnected) => {
                Err("the check thread stopped".into())
            }
        };
        self.check = None;
        match result {
            Ok(c) => {
                self.tuning.check_status = Some(format!(
                    "closed loop at {:.2} px, debounce {}: trigger ratio {:.0} %, {:.2} false \
                     triggers per nominal episode, success {:.0} % nominal and {:.0} % perturbed",
                    c.rule.threshold,
                    c.rule.debounce,
                    100.0 * c.point.trigger_ratio,
                    c.point.false_triggers_per_episode,
                    100.0 * c.point.nominal_success,
                    100.0 * c.point.perturbed_success
                ));
                self.tuning.checks.retain(|o| {
                    (o.task.as_str(), o.rule, o.settings, o.monitor_from.as_str())
                        != (c.task.as_str(), c.rule, c.settings, c.monitor_from.as_str())
                });
                self.tuning.checks.push(c);
            }
            Err(e) => self.tuning.check_status = Some(format!("closed-loop check failed: {e}")),
        }
    }

    /// Waits (at most `timeout`) for a running closed-loop check and takes
    /// its result; false when it is still running.
    pub fn wait_check(&mut self, timeout: std::time::Duration) -> bool {
        let deadline = std::time::Instant::now() + timeout;
        while self.check.is_some() && std::time::Instant::now() < deadline {
            self.poll_check();
            std::thread::sleep(std::time::Duration::from_millis(5));
        }
        self.check.is_none()
    }

    fn start_simulation(&mut self, ctx: Option<&egui::Context>) {
        if self.live.is_some() {
            return;
        }
        let Some(model) = self.session.as_ref().and_then(|s| s.model.as_ref()) else {
            self.live_status = Some("a run needs a model: open a model folder".into());
            return;
        };
        let monitor = match self.run_monitor() {
            Ok((m, _)) => m,
            Err(e) => {
                self.live_status = Some(e);
                return;
            }
        };
        match live::start(
            model.planner.clone(),
            monitor,
            &self.state.sim,
            ctx.cloned(),
        ) {
            Ok(run) => {
                self.live = Some(run);
                self.live_status = None;
            }
            Err(e) => self.live_status = Some(e),
        }
    }

    /// Takes what the run thread sent: the newest state of the run replaces
    /// its episode, and the view follows it.
    fn poll_live(&mut self) {
        let Some(mut run) = self.live.take() else {
            return;
        };
        let mut latest = None;
        let mut done = None;
        loop {
            match run.rx.try_recv() {
                Ok(live::LiveUpdate::Step(v)) => latest = Some(v),
                Ok(live::LiveUpdate::Done(r)) => {
                    done = Some(r);
                    break;
                }
                Err(std::sync::mpsc::TryRecvError::Empty) => break,
                Err(std::sync::mpsc::TryRecvError::Disconnected) => {
                    done = Some(Err("the simulation thread stopped".into()));
                    break;
                }
            }
        }
        let finished = done.is_some();
        match done {
            Some(Ok(v)) => {
                self.live_status = Some(format!(
                    "run finished: {} after {} steps, {} replans",
                    if v.episode.meta.success {
                        "success"
                    } else {
                        "failure"
                    },
                    v.episode.len(),
                    v.prediction.as_ref().map_or(0, |p| p.monitor.replans.len())
                ));
                latest = Some(v);
            }
            Some(Err(e)) => self.live_status = Some(format!("run failed: {e}")),
            None => {}
        }
        if let Some(v) = latest {
            let session = self.session.get_or_insert_with(Session::default);
            let i = match run.index {
                Some(i) if i < session.episodes.len() => {
                    session.episodes[i] = v;
                    i
                }
                _ => {
                    session.episodes.push(v);
                    // A new run: show it.
                    self.state.episode = session.episodes.len() - 1;
                    session.episodes.len() - 1
                }
            };
            run.index = Some(i);
            if self.state.episode == i {
                self.state.frame = self.frame_count().saturating_sub(1);
            }
            self.invalidate();
        }
        if !finished {
            self.live = Some(run);
        }
    }

    /// A viewer on an already loaded session (or none).
    pub fn with_session(state: UiState, session: Option<Session>) -> Self {
        Self {
            state,
            session,
            loading: None,
            load_error: None,
            commands: Vec::new(),
            textures: TextureCache::new(64),
            play_clock: None,
            summary: None,
            export: None,
            export_status: None,
            opened: Vec::new(),
            model_dir: None,
            compare_model_dir: None,
            dialog: None,
            live: None,
            live_status: None,
            check: None,
            summary_compare: None,
            health: health::HealthPanel::default(),
            generation: 0,
            stats: StatsCache::default(),
            stats_compare: StatsCache::default(),
            curve: None,
            tuning: tuning::TuningPanel::default(),
            export_dialog: None,
            show_help: false,
            hovered_point: None,
            frame_transform: None,
            list_scrolled_to: None,
            screenshot: None,
            read_cfg: crate::recording::ReadConfig::default(),
            web: false,
            threshold_rect: None,
            frame_rect: None,
            bottom_rect: None,
        }
    }

    /// The app in a browser, fed by a loader of its own (the page fetches
    /// recordings and the model from `kubm serve`): opening files,
    /// exporting, `monitor.toml` files and the simulator are not offered.
    pub fn web(state: UiState, loader: Receiver<LoaderMsg>) -> Self {
        let mut app = Self::with_session(state, None);
        app.web = true;
        app.loading = Some(loader);
        app
    }

    /// Where the status bar's threshold slider was drawn in the last frame
    /// (points), for drivers of the page that move it as a user would.
    pub fn threshold_slider_rect(&self) -> Option<egui::Rect> {
        self.threshold_rect
    }

    /// Where the camera frame was drawn in the last frame (points, clipped
    /// to the frame view).
    pub fn frame_image_rect(&self) -> Option<egui::Rect> {
        self.frame_rect
    }

    /// Where the bottom panel (timeline and plots) was drawn in the last
    /// frame; its top edge is dragged to resize it.
    pub fn bottom_panel_rect(&self) -> Option<egui::Rect> {
        self.bottom_rect
    }

    /// Running in a browser (see [`Self::web`]).
    pub fn is_web(&self) -> bool {
        self.web
    }

    /// The model-health panel's figures for episode `i` (computed on first use).
    pub fn health_errors(&mut self, i: usize) -> Option<crate::eval::open_loop::PlanErrors> {
        let session = self.session.as_ref()?;
        self.health.episode_errors(session, i).cloned()
    }

    /// `kubm view --screenshot`: once loading is done and the layout has
    /// settled, asks for the picture; once written, closes the window.
    fn take_screenshot(&mut self, ctx: &egui::Context) {
        let loading = self.loading.is_some();
        let Some(job) = &mut self.screenshot else {
            return;
        };
        ctx.request_repaint();
        if loading {
            return;
        }
        if let Some(err) = &self.load_error {
            if let Ok(mut r) = job.result.lock() {
                *r = Some(Err(format!("nothing to picture: {err}")));
            }
            ctx.send_viewport_cmd(egui::ViewportCommand::Close);
            return;
        }
        job.settled_frames += 1;
        if job.settled_frames >= SCREENSHOT_SETTLE_FRAMES && !job.requested {
            job.requested = true;
            let (path, result, wake) = (job.path.clone(), job.result.clone(), ctx.clone());
            ctx.request_screenshot(move |img| {
                let saved = save_screenshot(&path, &img);
                if let Ok(mut r) = result.lock() {
                    *r = Some(saved);
                }
                wake.request_repaint();
            });
        }
        if job.result.lock().is_ok_and(|r| r.is_some()) {
            ctx.send_viewport_cmd(egui::ViewportCommand::Close);
        }
    }

    /// Forgets every figure derived from the loaded episodes.
    fn invalidate(&mut self) {
        self.generation += 1;
        self.summary = None;
        self.summary_compare = None;
    }

    /// Brings the per-episode figures up to date with the rules (one pass
    /// over the traces when the rule or the episodes changed, else nothing).
    fn refresh_stats(&mut self) {
        let Some(session) = self.session.as_ref() else {
            self.stats = StatsCache::default();
            self.stats_compare = StatsCache::default();
            return;
        };
        let key = (self.state.rule, self.generation);
        if self.stats.key != Some(key) {
            self.stats.stats = tuning::session_stats(
                session,
                &self.state.rule,
                &self.state.threshold_shape,
                tuning::side_a,
            );
            self.stats.key = Some(key);
        }
        match self.compare_rule() {
            Some(rule) => {
                let key = (rule, self.generation);
                if self.stats_compare.key != Some(key) {
                    self.stats_compare.stats = tuning::session_stats(
                        session,
                        &rule,
                        &self.state.threshold_shape,
                        compare_prediction,
                    );
                    self.stats_compare.key = Some(key);
                }
            }
            None => self.stats_compare = StatsCache::default(),
        }
    }

    /// Each loaded episode's figures at the current rule (as of the last
    /// frame; `None`: no prediction).
    pub fn episode_stats(&mut self) -> &[Option<tuning::EpisodeStats>] {
        self.refresh_stats();
        &self.stats.stats
    }

    /// The sweep curve at the current debounce and cooldown (cached).
    pub fn sweep_curve(&mut self) -> &[SweepPoint] {
        let rule = self.state.rule;
        let key = (rule.debounce, rule.cooldown_steps, self.generation);
        if self.curve.as_ref().is_none_or(|(k, _)| *k != key) {
            let curve = self
                .session
                .as_ref()
                .map(|s| tuning::sweep_curve(s, &rule, &self.state.threshold_shape))
                .unwrap_or_default();
            self.curve = Some((key, curve));
        }
        self.curve.as_ref().map_or(&[], |(_, c)| c.as_slice())
    }

    /// Indices of the episodes the list shows, in its order.
    pub fn listed_episodes(&mut self) -> Vec<usize> {
        self.refresh_stats();
        let Some(session) = self.session.as_ref() else {
            return Vec::new();
        };
        list_order(session, &self.stats.stats, &self.state.episode_list)
    }

    pub fn session(&self) -> Option<&Session> {
        self.session.as_ref()
    }
    pub fn is_loading(&self) -> bool {
        self.loading.is_some()
    }
    pub fn load_error(&self) -> Option<&str> {
        self.load_error.as_deref()
    }
    /// What the last export did (path written or error), once it finished.
    pub fn export_status(&self) -> Option<&str> {
        self.export_status.as_deref()
    }
    /// Why the loaded model does not fit the current episode, if it does not.
    pub fn model_mismatch(&self) -> Option<String> {
        let model = self.session.as_ref()?.model.as_ref()?;
        data::model_mismatch(model, &self.current()?.episode)
    }

    /// The read-out of the point under the pointer in the frame view.
    pub fn hovered_point(&self) -> Option<&str> {
        self.hovered_point.as_deref()
    }

    /// Where image point `p_px` was drawn on the screen in the last frame.
    pub fn image_to_screen(&self, p_px: [f32; 2]) -> Option<egui::Pos2> {
        self.frame_transform.map(|t| t.to_screen(p_px))
    }

    /// The export dialog's fields while it is open.
    pub fn export_dialog(&self) -> Option<&ExportDialog> {
        self.export_dialog.as_ref()
    }
    pub fn export_dialog_mut(&mut self) -> Option<&mut ExportDialog> {
        self.export_dialog.as_mut()
    }
    pub fn is_exporting(&self) -> bool {
        self.export.is_some()
    }

    /// Starts writing the current episode with its overlays on a background thread.
    /// Proposes a folder (the recording's) and a file name that exists
    /// nowhere yet for the current episode's export.
    fn open_export_dialog(&mut self) {
        let Some(e) = self.current() else { return };
        if e.prediction.is_none() {
            self.export_status = Some("export needs a model (--model DIR)".into());
            return;
        }
        let stem = e
            .file
            .file_stem()
            .map_or_else(|| "recording".into(), |s| s.to_string_lossy().into_owned());
        let folder = e
            .file
            .parent()
            .filter(|p| !p.as_os_str().is_empty())
            .map_or_else(|| PathBuf::from("."), std::path::Path::to_path_buf);
        let file = unused_file_name(&folder, &format!("{stem}.ep{}.annotated", e.index), "mcap");
        self.export_dialog = Some(ExportDialog {
            folder: folder.display().to_string(),
            file,
            overwrite: false,
        });
    }

    /// Starts writing the current episode with its overlays to `path` on a
    /// background thread; an existing file is refused unless `overwrite`.
    fn start_export(&mut self, path: PathBuf, overwrite: bool, ctx: Option<&egui::Context>) {
        let Some(e) = self.current() else { return };
        let Some(pred) = &e.prediction else {
            self.export_status = Some("export needs a model (--model DIR)".into());
            return;
        };
        if path.exists() && !overwrite {
            self.export_status = Some(format!(
                "{} exists: pick another name or tick overwrite",
                path.display()
            ));
            return;
        }
        let overlay = data::overlay(&e.episode, pred, &self.state.rule);
        let path = std::path::absolute(&path).unwrap_or(path);
        let episode = e.episode.clone();
        let (tx, rx) = channel();
        let ctx = ctx.cloned();
        let spawned = std::thread::Builder::new()
            .name("kubm-export".into())
            .spawn(move || {
                let result = crate::recording::write_recording_annotated(
                    &path,
                    &[episode],
                    &[Some(overlay)],
                    &crate::recording::TopicMap::default(),
                    &std::collections::BTreeMap::new(),
                )
                .map(|()| path.clone())
                .map_err(|e| {
                    let folder = path.parent().unwrap_or(&path).display().to_string();
                    format!("cannot write in {folder} ({e}): choose another folder")
                });
                let _ = tx.send(result);
                if let Some(ctx) = ctx {
                    ctx.request_repaint();
                }
            });
        match spawned {
            Ok(_) => {
                self.export = Some(rx);
                self.export_status = None;
            }
            Err(e) => self.export_status = Some(format!("cannot start the export thread: {e}")),
        }
    }

    fn poll_export(&mut self) {
        let Some(rx) = &self.export else { return };
        match rx.try_recv() {
            Ok(Ok(path)) => {
                self.export_status = Some(format!("exported {}", path.display()));
                self.export = None;
                self.export_dialog = None;
            }
            Ok(Err(e)) => {
                self.export_status = Some(format!("export failed: {e}"));
                self.export = None;
            }
            Err(std::sync::mpsc::TryRecvError::Empty) => {}
            Err(std::sync::mpsc::TryRecvError::Disconnected) => {
                self.export_status = Some("export failed: the export thread stopped".into());
                self.export = None;
            }
        }
    }

    /// Decoded frames held right now.
    pub fn cached_frames(&self) -> usize {
        self.textures.len()
    }

    pub fn push(&mut self, c: Command) {
        self.commands.push(c);
    }

    fn current(&self) -> Option<&ViewEpisode> {
        self.session.as_ref()?.episodes.get(self.state.episode)
    }

    /// Trigger steps of the current episode at the current rule.
    pub fn current_triggers(&self) -> Vec<usize> {
        self.current()
            .and_then(|e| e.prediction.as_ref())
            .map(|p| {
                triggers_shaped(
                    &p.trace.errors,
                    &self.state.rule,
                    &self.state.threshold_shape,
                )
            })
            .unwrap_or_default()
    }

    /// Figures over every loaded episode at the current rule (recomputed when
    /// the rule changes).
    pub fn summary(&mut self) -> Option<Summary> {
        let rule = self.state.rule;
        if let Some((r, s)) = &self.summary
            && *r == rule
        {
            return *s;
        }
        let s = self
            .session
            .as_ref()
            .and_then(|session| compute_summary(session, &rule, &self.state.threshold_shape));
        self.summary = Some((rule, s));
        s
    }

    /// The comparison rule B: the current rule at the second threshold (or at
    /// the current threshold when only a second model is compared).
    pub fn compare_rule(&self) -> Option<crate::monitor::TriggerRule> {
        let has_model = self
            .session
            .as_ref()
            .is_some_and(|s| s.compare_model.is_some());
        if self.state.compare_threshold.is_none() && !has_model {
            return None;
        }
        Some(crate::monitor::TriggerRule {
            threshold: self
                .state
                .compare_threshold
                .unwrap_or(self.state.rule.threshold),
            ..self.state.rule
        })
    }

    /// Whether a second model is loaded.
    pub fn has_compare_model(&self) -> bool {
        self.session
            .as_ref()
            .is_some_and(|s| s.compare_model.is_some())
    }

    /// Trigger steps of the current episode at the comparison rule B, on the
    /// comparison model's trace when one is loaded.
    pub fn compare_triggers(&self) -> Option<Vec<usize>> {
        let rule = self.compare_rule()?;
        self.current()
            .and_then(|e| compare_prediction(e, self.has_compare_model()))
            .map(|p| triggers_shaped(&p.trace.errors, &rule, &self.state.threshold_shape))
    }

    /// [`Self::summary`] at the comparison rule.
    pub fn compare_summary(&mut self) -> Option<Summary> {
        let rule = self.compare_rule()?;
        if let Some((r, s)) = &self.summary_compare
            && *r == rule
        {
            return *s;
        }
        let s = self.session.as_ref().and_then(|session| {
            compute_summary_of(session, &rule, &self.state.threshold_shape, true)
        });
        self.summary_compare = Some((rule, s));
        s
    }

    fn poll_loader(&mut self) {
        let Some(rx) = self.loading.take() else {
            return;
        };
        let mut finished = false;
        loop {
            match rx.try_recv().map(|m| match m {
                LoaderMsg::Event(ev) => Ok(ev),
                LoaderMsg::Done(r) => Err(r),
            }) {
                Ok(Ok(data::LoadEvent::Models(m))) => {
                    let data::LoadedModels { model, compare } = *m;
                    self.begin_session(model);
                    if let Some(s) = &mut self.session {
                        s.compare_model = compare;
                    }
                }
                Ok(Ok(data::LoadEvent::Episode(e))) => {
                    self.session
                        .get_or_insert_with(Session::default)
                        .episodes
                        .push(*e);
                    self.invalidate();
                }
                Ok(Ok(data::LoadEvent::Warning(w))) => self
                    .session
                    .get_or_insert_with(Session::default)
                    .warnings
                    .push(w),
                Ok(Err(result)) => {
                    if let Err(e) = result {
                        self.load_error = Some(e);
                    }
                    finished = true;
                    break;
                }
                Err(std::sync::mpsc::TryRecvError::Empty) => break,
                Err(std::sync::mpsc::TryRecvError::Disconnected) => {
                    self.load_error = Some("the loader stopped without an answer".into());
                    finished = true;
                    break;
                }
            }
        }
        if finished {
            let n = self.session.as_ref().map_or(0, |s| s.episodes.len());
            self.state.episode = self.state.episode.min(n.saturating_sub(1));
            self.state.frame = self.state.frame.min(self.frame_count().saturating_sub(1));
        } else {
            self.loading = Some(rx);
        }
    }

    /// A new session for the loader to fill: the closed-loop runs made in
    /// the app stay (the running one is re-added by its next update).
    fn begin_session(&mut self, model: Option<data::ViewModel>) {
        let mut session = Session {
            model,
            ..Session::default()
        };
        if let Some(old) = self.session.take() {
            let live = self.live.as_ref().and_then(|r| r.index);
            for (i, e) in old.episodes.into_iter().enumerate() {
                let run = e.prediction.as_ref().is_some_and(|p| p.closed_loop);
                if run && Some(i) != live {
                    session.episodes.push(e);
                }
            }
            if let Some(run) = &mut self.live {
                run.index = None;
            }
        }
        self.textures.clear();
        self.health.clear();
        self.session = Some(session);
        self.invalidate();
    }

    fn frame_count(&self) -> usize {
        self.current().map_or(0, |e| e.episode.len())
    }

    /// Applies the queued commands.
    pub fn apply_commands(&mut self) {
        self.apply_commands_in(None);
    }

    fn apply_commands_in(&mut self, ctx: Option<&egui::Context>) {
        let mut commands = std::mem::take(&mut self.commands);
        if self.web {
            // The browser has no files to open or write and no simulator.
            commands.retain(|c| {
                !matches!(
                    c,
                    Command::Open(_)
                        | Command::ToggleFileDialog
                        | Command::ExportMcap
                        | Command::ExportTo { .. }
                        | Command::RunSimulation
                        | Command::CheckClosedLoop(_)
                )
            });
        }
        let n_eps = self.session.as_ref().map_or(0, |s| s.episodes.len());
        for c in commands {
            match c {
                Command::SelectEpisode(i) if i < n_eps => {
                    self.state.episode = i;
                    self.state.frame = 0;
                }
                Command::SelectEpisode(_) => {}
                Command::SetFrame(t) => {
                    self.state.frame = t.min(self.frame_count().saturating_sub(1))
                }
                Command::StepFrame(d) => {
                    let last = self.frame_count().saturating_sub(1) as i64;
                    self.state.frame = (self.state.frame as i64 + d).clamp(0, last.max(0)) as usize;
                }
                Command::TogglePlay => {
                    self.state.playing = !self.state.playing;
                    self.play_clock = None;
                }
                Command::SetThreshold(t) if t.is_finite() => self.state.rule.threshold = t.max(0.0),
                Command::SetThreshold(_) => {}
                Command::SetDebounce(d) => self.state.rule.debounce = d.max(1),
                Command::ToggleLayer(l) => {
                    let v = self.state.layers.get_mut(l);
                    *v = !*v;
                }
                Command::SetJoint(j) => {
                    self.state.joint = j;
                    self.state.extra_joints.retain(|&k| k != j);
                }
                Command::ToggleJoint(j) => {
                    if j != self.state.joint {
                        let extra = &mut self.state.extra_joints;
                        match extra.iter().position(|&k| k == j) {
                            Some(at) => {
                                extra.remove(at);
                            }
                            None => extra.push(j),
                        }
                    }
                }
                Command::SetThresholdShape(shape) => {
                    if shape.iter().all(|v| v.is_finite() && *v > 0.0)
                        && shape != self.state.threshold_shape
                    {
                        self.state.threshold_shape = shape;
                        self.invalidate();
                    }
                }
                Command::SetRule(rule) => {
                    if rule.threshold.is_finite() && rule.debounce >= 1 {
                        self.state.rule = crate::monitor::TriggerRule {
                            threshold: rule.threshold.max(0.0),
                            ..rule
                        };
                    }
                }
                Command::StepEpisode(d) => {
                    let order = self.listed_episodes();
                    if !order.is_empty() {
                        let at = order.iter().position(|&i| i == self.state.episode);
                        let next = match at {
                            Some(at) => (at as i64 + d).clamp(0, order.len() as i64 - 1) as usize,
                            None => 0,
                        };
                        if order[next] != self.state.episode {
                            self.state.episode = order[next];
                            self.state.frame = 0;
                        }
                    }
                }
                Command::ExportMcap => self.open_export_dialog(),
                Command::ExportTo { path, overwrite } => self.start_export(path, overwrite, ctx),
                Command::ToggleTuning => self.state.show_tuning = !self.state.show_tuning,
                Command::ToggleHelp => self.show_help = !self.show_help,
                Command::CloseHelp => self.show_help = false,
                Command::Zoom { factor, about_px } if factor.is_finite() && factor > 0.0 => {
                    let center = self.view_center();
                    let zoom = (self.state.zoom * factor).clamp(ZOOM_RANGE.0, ZOOM_RANGE.1);
                    let f = zoom / self.state.zoom;
                    self.state.zoom = zoom;
                    // The image point under the pointer stays where it is.
                    self.state.view_center_px = Some([
                        about_px[0] - (about_px[0] - center[0]) / f,
                        about_px[1] - (about_px[1] - center[1]) / f,
                    ]);
                    self.clamp_view();
                }
                Command::Zoom { .. } => {}
                Command::Pan(d) if d[0].is_finite() && d[1].is_finite() => {
                    let c = self.view_center();
                    self.state.view_center_px = Some([c[0] - d[0], c[1] - d[1]]);
                    self.clamp_view();
                }
                Command::Pan(_) => {}
                Command::ResetView => {
                    self.state.zoom = 1.0;
                    self.state.view_center_px = None;
                }
                Command::Open(paths) => self.open(paths, ctx),
                Command::ToggleFileDialog => {
                    self.dialog = match self.dialog.take() {
                        Some(_) => None,
                        None => Some(browse::FileDialog::new(
                            std::env::current_dir().unwrap_or_else(|_| PathBuf::from(".")),
                        )),
                    }
                }
                Command::RunSimulation => self.start_simulation(ctx),
                Command::CheckClosedLoop(settings) => self.start_check(settings, ctx),
                Command::StopSimulation => {
                    if let Some(run) = &self.live {
                        run.stop();
                    }
                }
                Command::SetCompareThreshold(t) => {
                    self.state.compare_threshold = t.filter(|v| v.is_finite()).map(|v| v.max(0.0))
                }
                Command::ToggleHealth => self.state.show_health = !self.state.show_health,
            }
        }
    }

    /// Size of the current episode's camera image, pixels.
    pub fn image_size_px(&self) -> [f32; 2] {
        self.current()
            .and_then(|e| e.episode.meta.camera.as_ref())
            .map_or([640.0, 480.0], |c| [c.width_px as f32, c.height_px as f32])
    }

    /// The image point at the centre of the frame view.
    pub fn view_center(&self) -> [f32; 2] {
        let [w, h] = self.image_size_px();
        self.state.view_center_px.unwrap_or([w / 2.0, h / 2.0])
    }

    /// Keeps the view centre on the image.
    fn clamp_view(&mut self) {
        let [w, h] = self.image_size_px();
        if let Some(c) = &mut self.state.view_center_px {
            c[0] = c[0].clamp(0.0, w);
            c[1] = c[1].clamp(0.0, h);
        }
        if self.state.zoom <= 1.0 {
            self.state.view_center_px = None;
        }
    }

    fn advance_playback(&mut self, ctx: &egui::Context) {
        if !self.state.playing {
            return;
        }
        let now = ctx.input(|i| i.time);
        let dt = self
            .current()
            .map_or(0.05, |e| e.episode.meta.dt_secs.max(1e-3));
        let last = *self.play_clock.get_or_insert(now);
        let steps = ((now - last) * f64::from(self.state.speed) / dt).floor();
        if steps >= 1.0 {
            self.play_clock = Some(last + steps * dt / f64::from(self.state.speed));
            let end = self.frame_count().saturating_sub(1);
            self.state.frame = (self.state.frame + steps as usize).min(end);
            if self.state.frame == end {
                self.state.playing = false;
            }
        }
        ctx.request_repaint();
    }

    /// Draws the whole viewer into `ui` and applies what the user did.
    pub fn show(&mut self, ui: &mut egui::Ui) {
        self.poll_loader();
        let ctx = ui.ctx().clone();
        // Shortcuts, unless a text field has the keyboard.
        if !ctx.egui_wants_keyboard_input() {
            let keys = ctx.input(shortcut_commands);
            self.commands.extend(keys);
        }
        self.poll_export();
        self.poll_live();
        self.poll_check();
        let dropped: Vec<PathBuf> = ctx.input(|i| {
            i.raw
                .dropped_files
                .iter()
                .map(|f| f.path().to_path_buf())
                .filter(|p| !p.as_os_str().is_empty())
                .collect()
        });
        if !dropped.is_empty() {
            self.push(Command::Open(dropped));
        }
        panels::show(self, ui);
        self.apply_commands_in(Some(&ctx));
        self.advance_playback(&ctx);
        self.take_screenshot(&ctx);
    }
}

impl eframe::App for ViewerApp {
    fn ui(&mut self, ui: &mut egui::Ui, _frame: &mut eframe::Frame) {
        self.show(ui);
    }

    fn save(&mut self, storage: &mut dyn eframe::Storage) {
        // A screenshot run leaves the user's saved state alone.
        if self.screenshot.is_none() {
            eframe::set_value(storage, eframe::APP_KEY, &self.state);
        }
    }
}

/// The keyboard shortcuts and what they do, as the help window lists them.
pub const SHORTCUTS: [(&str, &str); 10] = [
    ("Left / Right", "previous / next frame"),
    ("Shift + Left / Right", "10 frames back / on"),
    ("Home / End", "first / last frame"),
    ("Space", "play / pause"),
    ("Up / Down", "previous / next episode in the list"),
    ("T", "tuning window: per-episode table, sweep, monitor.toml"),
    ("M", "model health"),
    ("Ctrl + O", "open recordings or a model folder"),
    ("?", "show or hide these shortcuts"),
    ("Esc", "close this help"),
];

/// The commands of the keys pressed this frame (only called when no text
/// field has the keyboard).
fn shortcut_commands(i: &egui::InputState) -> Vec<Command> {
    use egui::Key;
    let mut out = Vec::new();
    let step = if i.modifiers.shift { 10 } else { 1 };
    let pressed = |k| i.key_pressed(k);
    if pressed(Key::ArrowLeft) {
        out.push(Command::StepFrame(-step));
    }
    if pressed(Key::ArrowRight) {
        out.push(Command::StepFrame(step));
    }
    if pressed(Key::Home) {
        out.push(Command::SetFrame(0));
    }
    if pressed(Key::End) {
        out.push(Command::SetFrame(usize::MAX));
    }
    if pressed(Key::Space) {
        out.push(Command::TogglePlay);
    }
    if pressed(Key::ArrowUp) {
        out.push(Command::StepEpisode(-1));
    }
    if pressed(Key::ArrowDown) {
        out.push(Command::StepEpisode(1));
    }
    if i.modifiers.command && pressed(Key::O) {
        out.push(Command::ToggleFileDialog);
    } else if !i.modifiers.command && !i.modifiers.alt {
        if pressed(Key::T) {
            out.push(Command::ToggleTuning);
        }
        if pressed(Key::M) {
            out.push(Command::ToggleHealth);
        }
    }
    let question = i
        .events
        .iter()
        .any(|e| matches!(e, egui::Event::Text(t) if t == "?"));
    if pressed(Key::Questionmark) || question {
        out.push(Command::ToggleHelp);
    }
    if pressed(Key::Escape) {
        out.push(Command::CloseHelp);
    }
    out
}

/// The prediction side B shows: the comparison model's, or with none loaded
/// the model's own (a second threshold on the same trace).
fn compare_prediction(e: &ViewEpisode, compare_model: bool) -> Option<&data::EpisodePrediction> {
    if compare_model {
        e.compare.as_ref()
    } else {
        e.prediction.as_ref()
    }
}

/// The episode list: the episodes `list` lets through, in its order (ties
/// in load order).
fn list_order(
    session: &Session,
    stats: &[Option<tuning::EpisodeStats>],
    list: &EpisodeList,
) -> Vec<usize> {
    let stat = |i: usize| stats.get(i).copied().flatten();
    let mut out: Vec<usize> = session
        .episodes
        .iter()
        .enumerate()
        .filter(|(i, e)| {
            let meta = &e.episode.meta;
            list.split.is_none_or(|s| meta.split == s)
                && list.success.is_none_or(|s| meta.success == s)
                && (!list.triggered || stat(*i).is_some_and(|s| s.triggers > 0))
                && (!list.replanned || stat(*i).is_some_and(|s| s.replans > 0))
        })
        .map(|(i, _)| i)
        .collect();
    match list.sort {
        EpisodeSort::Loaded => {}
        EpisodeSort::Triggers => {
            out.sort_by_key(|&i| std::cmp::Reverse(stat(i).map_or(0, |s| s.triggers)))
        }
        EpisodeSort::Replans => {
            out.sort_by_key(|&i| std::cmp::Reverse(stat(i).map_or(0, |s| s.replans)))
        }
        EpisodeSort::Outcome => out.sort_by_key(|&i| session.episodes[i].episode.meta.success),
    }
    out
}

/// Splits the loaded episodes into nominal and perturbed traces and scores the rule.
fn compute_summary(
    session: &Session,
    rule: &crate::monitor::TriggerRule,
    shape: &[f64],
) -> Option<Summary> {
    compute_summary_of(session, rule, shape, false)
}

/// As [`compute_summary`], on side B's traces when `b`.
fn compute_summary_of(
    session: &Session,
    rule: &crate::monitor::TriggerRule,
    shape: &[f64],
    b: bool,
) -> Option<Summary> {
    let pick: tuning::Pick = if b {
        compare_prediction
    } else {
        tuning::side_a
    };
    let (nominal, perturbed) = tuning::split_traces(session, pick);
    if nominal.is_empty() && perturbed.is_empty() {
        return None;
    }
    let point = sweep_shaped(
        &nominal,
        &perturbed,
        &[rule.threshold],
        &[rule.debounce],
        rule.cooldown_steps,
        shape,
    )
    .into_iter()
    .next()?;
    Some(Summary {
        nominal: nominal.len(),
        perturbed: perturbed.len(),
        point,
    })
}

#[cfg(not(target_arch = "wasm32"))]
fn check_display() -> Result<(), String> {
    if crate::viz::display_available() {
        Ok(())
    } else {
        Err(
            "no display (DISPLAY is not set): run under X11 or Xvfb (xvfb-run kubm view ...)"
                .into(),
        )
    }
}

/// Opens the window at `size` (with `persist`, the size and layout of the
/// last run win, and are saved for the next).
#[cfg(not(target_arch = "wasm32"))]
fn open_window(
    size: [f32; 2],
    persist: bool,
    make: impl FnOnce(&egui::Context, Option<UiState>) -> ViewerApp + 'static,
) -> Result<(), String> {
    check_display()?;
    // Without persistence, an empty storage of its own: nothing of the last
    // run (window size, layout, UI state) is read, nothing written over it.
    let scratch = if persist {
        None
    } else {
        Some(tempfile::tempdir().map_err(|e| format!("cannot make a scratch folder: {e}"))?)
    };
    let options = eframe::NativeOptions {
        viewport: egui::ViewportBuilder::default()
            .with_title("kubm view")
            .with_inner_size(size)
            .with_drag_and_drop(true),
        persist_window: persist,
        persistence_path: scratch.as_ref().map(|d| d.path().join("app.ron")),
        ..Default::default()
    };
    eframe::run_native(
        "kubm view",
        options,
        Box::new(move |cc| {
            let stored = cc
                .storage
                .and_then(|s| eframe::get_value::<UiState>(s, eframe::APP_KEY));
            Ok(Box::new(make(&cc.egui_ctx, stored)))
        }),
    )
    .map_err(|e| format!("cannot open the viewer window: {e}"))
}

/// What `kubm view` opens.
#[derive(Debug, Clone, Default)]
pub struct ViewOptions {
    pub files: Vec<PathBuf>,
    pub model: Option<PathBuf>,
    pub compare_model: Option<PathBuf>,
    pub episode: Option<usize>,
    pub frame: Option<usize>,
    pub show_health: bool,
    /// Render one frame of the app to this PNG once everything is loaded,
    /// then close (the saved UI state is neither read nor written).
    pub screenshot: Option<PathBuf>,
    /// Window size, points (default 1280 x 800).
    pub size: Option<[f32; 2]>,
    /// How to read the recordings (a topic map for bags recorded elsewhere).
    pub read: crate::recording::ReadConfig,
}

/// The default window size, points.
pub const WINDOW_SIZE: [f32; 2] = [1280.0, 800.0];

/// Opens the viewer window on recordings (loaded in the background). Fails
/// with a clear message when there is no display. With a screenshot path
/// it returns once the picture is written (or says why it was not).
#[cfg(not(target_arch = "wasm32"))]
pub fn run(o: ViewOptions) -> Result<(), String> {
    let result: std::sync::Arc<std::sync::Mutex<Option<Result<PathBuf, String>>>> =
        Default::default();
    let shot = o.screenshot.clone().map(|path| ScreenshotJob {
        path,
        settled_frames: 0,
        requested: false,
        result: result.clone(),
    });
    let screenshot = shot.is_some();
    open_window(
        o.size.unwrap_or(WINDOW_SIZE),
        !screenshot,
        move |ctx, stored| {
            let mut state = if screenshot {
                UiState::default()
            } else {
                stored.unwrap_or_default()
            };
            if let Some(e) = o.episode {
                state.episode = e;
            }
            if o.show_health {
                state.show_health = true;
            }
            state.frame = o.frame.unwrap_or(0);
            let mut app = ViewerApp::with_session(state, None);
            app.opened = o.files;
            app.model_dir = o.model;
            app.compare_model_dir = o.compare_model;
            app.read_cfg = o.read;
            app.screenshot = shot;
            app.start_loading(Some(ctx));
            app
        },
    )?;
    if !screenshot {
        return Ok(());
    }
    let taken = result
        .lock()
        .map_err(|_| "the screenshot thread failed".to_string())?
        .take();
    match taken {
        Some(r) => r.map(|_| ()),
        None => Err("the window closed before the screenshot was taken".into()),
    }
}

/// Opens the viewer window on a session built elsewhere (e.g. a closed-loop
/// run), starting from `state`.
#[cfg(not(target_arch = "wasm32"))]
pub fn run_session(session: Session, state: UiState) -> Result<(), String> {
    open_window(WINDOW_SIZE, true, move |_, _| {
        ViewerApp::with_session(state, Some(session))
    })
}

/// A one-frame render of the real app (`kubm view --screenshot`).
struct ScreenshotJob {
    path: PathBuf,
    /// Frames drawn since loading finished (the layout settles over a few).
    settled_frames: u32,
    requested: bool,
    result: std::sync::Arc<std::sync::Mutex<Option<Result<PathBuf, String>>>>,
}

/// Frames drawn after loading before the picture is taken.
const SCREENSHOT_SETTLE_FRAMES: u32 = 5;

/// Writes a screenshot as PNG.
fn save_screenshot(path: &std::path::Path, img: &egui::ColorImage) -> Result<PathBuf, String> {
    let [w, h] = img.size;
    let bytes: Vec<u8> = img.pixels.iter().flat_map(|c| c.to_array()).collect();
    let rgba = image::RgbaImage::from_raw(w as u32, h as u32, bytes)
        .ok_or_else(|| format!("a screenshot of {w} x {h} pixels with the wrong byte count"))?;
    let mut png = Vec::new();
    rgba.write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png)
        .map_err(|e| format!("encoding the screenshot: {e}"))?;
    crate::files::write_atomic(path, &png)
        .map_err(|e| format!("cannot write {}: {e}", path.display()))?;
    Ok(path.to_path_buf())
}
