//! The kubm viewer in the browser: the desktop app's code compiled to
//! wasm32, started on the page's canvas by eframe's `WebRunner`. The page
//! fetches the index `kubm serve` gives it, then the model folders' files
//! and the recordings, and feeds them to the app as the desktop loader
//! thread would; planning runs here, on the fetched model.
//!
//! For whoever drives the page (a browser test, a script), the app's state
//! is published as JSON in `#kubm_status` whenever it changes.

use std::collections::BTreeMap;
use std::sync::mpsc::{Sender, channel};

use kubm::app::data::LoadedModels;
use kubm::app::web::{WebIndex, WebModel, episode_events, model_from_files, served_episodes};
use kubm::app::{LoaderMsg, UiState, ViewerApp, data::LoadEvent};
use kubm::monitor::MonitorConfig;
use serde::Serialize;
use wasm_bindgen::JsCast;
use wasm_bindgen::prelude::*;
use wasm_bindgen_futures::JsFuture;

/// The canvas the page provides.
const CANVAS_ID: &str = "kubm_canvas";
/// Where the app's state is published.
const STATUS_ID: &str = "kubm_status";
/// Where a failure to start is shown (the app shows everything else itself).
const ERROR_ID: &str = "kubm_error";

#[wasm_bindgen(start)]
pub fn start() -> Result<(), JsValue> {
    mark(|m| &mut m.wasm_started_ms);
    let document = document()?;
    let canvas = document
        .get_element_by_id(CANVAS_ID)
        .ok_or_else(|| JsValue::from_str(&format!("the page has no #{CANVAS_ID}")))?
        .dyn_into::<web_sys::HtmlCanvasElement>()?;
    wasm_bindgen_futures::spawn_local(async move {
        let started = eframe::WebRunner::new()
            .start(
                canvas,
                eframe::WebOptions::default(),
                Box::new(|cc| {
                    let mut state: UiState = cc
                        .storage
                        .and_then(|s| eframe::get_value(s, eframe::APP_KEY))
                        .unwrap_or_default();
                    // A shared link says what to show.
                    let hash = web_sys::window()
                        .and_then(|w| w.location().hash().ok())
                        .unwrap_or_default();
                    apply_link(&hash, &mut state);
                    let (tx, rx) = channel();
                    wasm_bindgen_futures::spawn_local(load(tx, cc.egui_ctx.clone()));
                    Ok(Box::new(WebApp::new(ViewerApp::web(state, rx))))
                }),
            )
            .await;
        if let Err(e) = started {
            show_error(&format!("the viewer cannot start: {e:?}"));
        }
    });
    Ok(())
}

/// Applies a link's `#episode=N&frame=M&threshold=T` (any of them, in any
/// order) to `state`; other keys and unreadable values are ignored.
fn apply_link(hash: &str, state: &mut UiState) {
    for pair in hash.trim_start_matches('#').split('&') {
        let Some((k, v)) = pair.split_once('=') else {
            continue;
        };
        match k {
            "episode" => {
                if let Ok(e) = v.parse() {
                    state.episode = e;
                }
            }
            "frame" => {
                if let Ok(f) = v.parse() {
                    state.frame = f;
                }
            }
            "threshold" => {
                if let Ok(t) = v.parse::<f64>()
                    && t.is_finite()
                    && t >= 0.0
                {
                    state.rule.threshold = t;
                }
            }
            _ => {}
        }
    }
}

/// The link that shows what `state` shows.
fn link(state: &UiState) -> String {
    format!(
        "#episode={}&frame={}&threshold={}",
        state.episode, state.frame, state.rule.threshold
    )
}

fn document() -> Result<web_sys::Document, JsValue> {
    web_sys::window()
        .and_then(|w| w.document())
        .ok_or_else(|| JsValue::from_str("no document"))
}

fn show_error(text: &str) {
    if let Some(el) = document().ok().and_then(|d| d.get_element_by_id(ERROR_ID)) {
        el.set_text_content(Some(text));
    }
}

thread_local! {
    /// When loading reached each step (ms since navigation), for `#kubm_status`.
    static MILESTONES: std::cell::RefCell<Milestones> = Default::default();
}

/// When each step of loading finished, ms since navigation.
#[derive(Default, Clone, Copy, Serialize)]
struct Milestones {
    wasm_started_ms: Option<f64>,
    index_ms: Option<f64>,
    models_ms: Option<f64>,
    first_recording_fetched_ms: Option<f64>,
    first_episode_planned_ms: Option<f64>,
}

fn mark(f: impl FnOnce(&mut Milestones) -> &mut Option<f64>) {
    let t = now_ms();
    MILESTONES.with(|m| {
        let mut m = m.borrow_mut();
        let slot = f(&mut m);
        if slot.is_none() {
            *slot = Some(t);
        }
    });
}

fn now_ms() -> f64 {
    web_sys::window()
        .and_then(|w| w.performance())
        .map_or(0.0, |p| p.now())
}

/// The viewer app with its state published to the page.
struct WebApp {
    app: ViewerApp,
    /// The last JSON published (the DOM is touched only on change).
    published: String,
    /// When a frame of an episode was first drawn (ms since navigation).
    first_episode_frame_ms: Option<f64>,
    frame_times_ms: FrameTimes,
}

/// Time the app's own frame code took, over the frames drawn.
#[derive(Default, Serialize)]
struct FrameTimes {
    frames: u64,
    total_ms: f64,
    max_ms: f64,
}

/// What `#kubm_status` holds.
#[derive(Serialize)]
struct Status<'a> {
    loading: bool,
    load_error: Option<&'a str>,
    warnings: usize,
    episodes: usize,
    episode: usize,
    frame: usize,
    threshold_px: f64,
    triggers_in_episode: usize,
    /// All loaded episodes at the current rule.
    nominal: Option<usize>,
    perturbed: Option<usize>,
    trigger_ratio: Option<f64>,
    false_triggers_per_nominal: Option<f64>,
    /// The threshold slider's rectangle in CSS pixels: [left, top, right, bottom].
    threshold_slider: Option<[f32; 4]>,
    /// Where the camera frame was drawn, CSS pixels: [left, top, right, bottom].
    frame_rect: Option<[f32; 4]>,
    first_episode_frame_ms: Option<f64>,
    frames: u64,
    mean_frame_ms: f64,
    max_frame_ms: f64,
    cached_frames: usize,
    show_health: bool,
    show_tuning: bool,
    milestones: Milestones,
}

impl WebApp {
    fn new(app: ViewerApp) -> Self {
        Self {
            app,
            published: String::new(),
            first_episode_frame_ms: None,
            frame_times_ms: FrameTimes::default(),
        }
    }

    fn publish(&mut self, ctx: &egui::Context) {
        let summary = self.app.summary();
        let zoom = ctx.zoom_factor();
        let css = |r: egui::Rect| {
            [
                r.min.x * zoom,
                r.min.y * zoom,
                r.max.x * zoom,
                r.max.y * zoom,
            ]
        };
        let session = self.app.session();
        let status = Status {
            loading: self.app.is_loading(),
            load_error: self.app.load_error(),
            warnings: session.map_or(0, |s| s.warnings.len()),
            episodes: session.map_or(0, |s| s.episodes.len()),
            episode: self.app.state.episode,
            frame: self.app.state.frame,
            threshold_px: self.app.state.rule.threshold,
            triggers_in_episode: self.app.current_triggers().len(),
            nominal: summary.map(|s| s.nominal),
            perturbed: summary.map(|s| s.perturbed),
            trigger_ratio: summary.map(|s| s.point.trigger_ratio),
            false_triggers_per_nominal: summary.map(|s| s.point.false_triggers_per_episode),
            threshold_slider: self.app.threshold_slider_rect().map(css),
            frame_rect: self.app.frame_image_rect().map(css),
            first_episode_frame_ms: self.first_episode_frame_ms,
            frames: self.frame_times_ms.frames,
            mean_frame_ms: self.frame_times_ms.total_ms / self.frame_times_ms.frames.max(1) as f64,
            max_frame_ms: self.frame_times_ms.max_ms,
            cached_frames: self.app.cached_frames(),
            show_health: self.app.state.show_health,
            show_tuning: self.app.state.show_tuning,
            milestones: MILESTONES.with(|m| *m.borrow()),
        };
        let Ok(json) = serde_json::to_string(&status) else {
            return;
        };
        if json == self.published {
            return;
        }
        if let Some(el) = document().ok().and_then(|d| d.get_element_by_id(STATUS_ID)) {
            el.set_text_content(Some(&json));
        }
        self.published = json;
        // The address bar always holds a link to what is shown (once the
        // episodes are there, so a link's own episode is not overwritten).
        if !self.app.is_loading()
            && let Some(history) = web_sys::window().and_then(|w| w.history().ok())
        {
            let _ =
                history.replace_state_with_url(&JsValue::NULL, "", Some(&link(&self.app.state)));
        }
    }
}

impl eframe::App for WebApp {
    fn ui(&mut self, ui: &mut egui::Ui, frame: &mut eframe::Frame) {
        let t0 = now_ms();
        eframe::App::ui(&mut self.app, ui, frame);
        let dt = now_ms() - t0;
        let t = &mut self.frame_times_ms;
        t.frames += 1;
        t.total_ms += dt;
        t.max_ms = t.max_ms.max(dt);
        if self.first_episode_frame_ms.is_none() && self.app.cached_frames() > 0 {
            self.first_episode_frame_ms = Some(now_ms());
        }
        let ctx = ui.ctx().clone();
        self.publish(&ctx);
    }

    fn save(&mut self, storage: &mut dyn eframe::Storage) {
        eframe::App::save(&mut self.app, storage);
    }
}

/// Fetches everything the index lists and hands it to the app; the end
/// message carries every file that could not be read.
async fn load(tx: Sender<LoaderMsg>, ctx: egui::Context) {
    let send = |m: LoaderMsg| {
        let _ = tx.send(m);
        ctx.request_repaint();
    };
    let result = load_all(&send).await;
    send(LoaderMsg::Done(result));
}

async fn load_all(send: &impl Fn(LoaderMsg)) -> Result<(), String> {
    let bytes = fetch("api/session").await?;
    let index: WebIndex = serde_json::from_slice(&bytes)
        .map_err(|e| format!("api/session: not a kubm serve index: {e}"))?;
    mark(|m| &mut m.index_ms);
    let model = match &index.model {
        Some(m) => Some(fetch_model(m).await?),
        None => None,
    };
    let compare = match &index.compare_model {
        Some(m) => Some(fetch_model(m).await?),
        None => None,
    };
    mark(|m| &mut m.models_ms);
    send(LoaderMsg::Event(LoadEvent::Models(Box::new(
        LoadedModels {
            model: model.clone(),
            compare: compare.clone(),
        },
    ))));
    let monitor = MonitorConfig::default();
    let mut errors = Vec::new();
    for r in &index.recordings {
        let episodes = match fetch(&r.url).await {
            Ok(bytes) => {
                mark(|m| &mut m.first_recording_fetched_ms);
                served_episodes(&r.name, &bytes, &index.read)
            }
            Err(e) => Err(e),
        };
        let episodes = match episodes {
            Ok(e) => e,
            Err(e) => {
                errors.push(e);
                continue;
            }
        };
        for (i, e) in episodes.into_iter().enumerate() {
            for ev in episode_events(&r.name, i, e, model.as_ref(), compare.as_ref(), &monitor) {
                send(LoaderMsg::Event(ev));
            }
            mark(|m| &mut m.first_episode_planned_ms);
            // Let the page draw between episodes.
            next_tick().await;
        }
    }
    if errors.is_empty() {
        Ok(())
    } else {
        Err(errors.join("; "))
    }
}

async fn fetch_model(m: &WebModel) -> Result<kubm::app::data::ViewModel, String> {
    let mut files = BTreeMap::new();
    for (name, url) in &m.files {
        files.insert(name.clone(), fetch(url).await?);
    }
    model_from_files(&m.dir, files)
}

/// The body of `url`; a failed request is an error with the server's reason.
async fn fetch(url: &str) -> Result<Vec<u8>, String> {
    let window = web_sys::window().ok_or("no window")?;
    let js = |e: JsValue| {
        format!(
            "{url}: {}",
            e.as_string().unwrap_or_else(|| format!("{e:?}"))
        )
    };
    let resp: web_sys::Response = JsFuture::from(window.fetch_with_str(url))
        .await
        .map_err(js)?
        .dyn_into()
        .map_err(js)?;
    let body = JsFuture::from(resp.array_buffer().map_err(js)?)
        .await
        .map_err(js)?;
    let bytes = js_sys::Uint8Array::new(&body).to_vec();
    if !resp.ok() {
        return Err(String::from_utf8_lossy(&bytes).trim().to_string()).map_err(|reason| {
            if reason.is_empty() {
                format!("{url}: HTTP {}", resp.status())
            } else {
                reason
            }
        });
    }
    Ok(bytes)
}

/// Resolves on the browser's next task (the page paints in between).
async fn next_tick() {
    let promise = js_sys::Promise::new(&mut |resolve, _| {
        if let Some(w) = web_sys::window() {
            let _ = w.set_timeout_with_callback_and_timeout_and_arguments_0(&resolve, 0);
        }
    });
    let _ = JsFuture::from(promise).await;
}
