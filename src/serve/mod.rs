//! `kubm serve`: the viewer as a web page. [`Site`] is what is served, fixed
//! when the server starts: the browser bundle (the viewer compiled to
//! wasm32), the recordings and model folders it was given, and the index the
//! page reads. Every URL maps to one of those by number or by a bundle
//! file's name, so nothing else on disk can be reached (no path from a URL is
//! ever joined to a folder). [`Site::respond`] answers a request without
//! sockets (tested as such); [`serve`] puts it on HTTP.

mod http;

pub use http::{ServeError, serve};

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

use crate::app::web::{WEB_INDEX_VERSION, WebIndex, WebModel, WebRecording};
use crate::recording::ReadConfig;

/// What `kubm serve` was asked to serve.
#[derive(Debug, Clone, Default)]
pub struct ServeConfig {
    /// Recordings (`.mcap`) and folders of them (searched recursively).
    pub inputs: Vec<PathBuf>,
    pub model: Option<PathBuf>,
    pub compare_model: Option<PathBuf>,
    /// The built browser bundle (`index.html`, `kubm_web.js`, `kubm_web_bg.wasm`).
    pub bundle: PathBuf,
    pub read: ReadConfig,
}

/// The bundle's files, each required.
pub const BUNDLE_FILES: [&str; 3] = ["index.html", "kubm_web.js", "kubm_web_bg.wasm"];

/// The largest file served (a recording or a model part).
pub const MAX_FILE_BYTES: u64 = 4 << 30;

/// Why a site cannot be set up.
#[derive(Debug, thiserror::Error)]
pub enum SiteError {
    #[error("{}: {cause}", path.display())]
    Io {
        path: PathBuf,
        cause: std::io::Error,
    },
    #[error("{}: {reason}", path.display())]
    Input { path: PathBuf, reason: String },
    #[error(
        "{}: no browser bundle (missing {missing}): build it with scripts/web-build.sh, or pass --bundle DIR",
        dir.display()
    )]
    NoBundle { dir: PathBuf, missing: String },
}

/// One recording on disk.
#[derive(Debug, Clone)]
struct SiteRecording {
    name: String,
    path: PathBuf,
}

/// One model folder on disk: its regular files, by name.
#[derive(Debug, Clone)]
struct SiteModel {
    dir: String,
    files: Vec<(String, PathBuf)>,
}

/// An HTTP answer.
#[derive(Debug, Clone, PartialEq)]
pub struct Reply {
    pub status: u16,
    pub content_type: &'static str,
    pub body: Arc<Vec<u8>>,
    /// `body` is gzip-compressed (`Content-Encoding: gzip`).
    pub gzip: bool,
}

impl Reply {
    fn text(status: u16, text: impl Into<String>) -> Self {
        Self {
            status,
            content_type: "text/plain; charset=utf-8",
            body: Arc::new(text.into().into_bytes()),
            gzip: false,
        }
    }
}

/// Everything served, fixed at start.
pub struct Site {
    recordings: Vec<SiteRecording>,
    models: Vec<SiteModel>,
    bundle: BTreeMap<&'static str, PathBuf>,
    index_json: Arc<Vec<u8>>,
    /// Gzipped answers already made (transcoded recordings, the bundle).
    gzipped: Mutex<BTreeMap<String, Arc<Vec<u8>>>>,
    /// Inputs left out, one line each (symlinks leading out of a folder).
    pub skipped: Vec<String>,
}

fn io(path: &Path) -> impl Fn(std::io::Error) -> SiteError + '_ {
    move |cause| SiteError::Io {
        path: path.to_path_buf(),
        cause,
    }
}

impl Site {
    /// Collects what `cfg` names; a missing or unreadable input, a folder
    /// without recordings, a model folder without `model.json` or a bundle
    /// that was not built is an error naming it.
    pub fn new(cfg: &ServeConfig) -> Result<Self, SiteError> {
        let mut bundle = BTreeMap::new();
        let missing: Vec<&str> = BUNDLE_FILES
            .iter()
            .copied()
            .filter(|f| !cfg.bundle.join(f).is_file())
            .collect();
        if !missing.is_empty() {
            return Err(SiteError::NoBundle {
                dir: cfg.bundle.clone(),
                missing: missing.join(", "),
            });
        }
        for f in BUNDLE_FILES {
            bundle.insert(f, cfg.bundle.join(f));
        }
        let mut recordings = Vec::new();
        let mut skipped = Vec::new();
        for input in &cfg.inputs {
            let meta = std::fs::metadata(input).map_err(io(input))?;
            if meta.is_dir() {
                let before = recordings.len();
                collect_dir(input, &mut recordings, &mut skipped)?;
                if recordings.len() == before {
                    return Err(SiteError::Input {
                        path: input.clone(),
                        reason: "holds no .mcap recording".into(),
                    });
                }
            } else {
                let name = input.file_name().map_or_else(
                    || input.display().to_string(),
                    |n| n.to_string_lossy().into(),
                );
                recordings.push(SiteRecording {
                    name,
                    path: input.clone(),
                });
            }
        }
        let mut models = Vec::new();
        for dir in [&cfg.model, &cfg.compare_model].into_iter().flatten() {
            models.push(model_dir(dir)?);
        }
        let index = WebIndex {
            version: WEB_INDEX_VERSION,
            recordings: recordings
                .iter()
                .enumerate()
                .map(|(i, r)| WebRecording {
                    name: r.name.clone(),
                    url: format!("api/recording/{i}"),
                    bytes: std::fs::metadata(&r.path).map_or(0, |m| m.len()),
                })
                .collect(),
            model: cfg.model.as_ref().map(|_| web_model(0, &models[0])),
            compare_model: cfg
                .compare_model
                .as_ref()
                .map(|_| web_model(models.len() - 1, &models[models.len() - 1])),
            read: cfg.read.clone(),
        };
        let index_json = serde_json::to_vec(&index).map_err(|e| SiteError::Input {
            path: cfg.bundle.clone(),
            reason: format!("the page index: {e}"),
        })?;
        Ok(Self {
            recordings,
            models,
            bundle,
            index_json: Arc::new(index_json),
            gzipped: Mutex::new(BTreeMap::new()),
            skipped,
        })
    }

    /// The recordings served, by name.
    pub fn recording_names(&self) -> Vec<&str> {
        self.recordings.iter().map(|r| r.name.as_str()).collect()
    }

    /// Answers `method url`; `gzip`: the client accepts gzip.
    pub fn respond(&self, method: &str, url: &str, gzip: bool) -> Reply {
        if method != "GET" && method != "HEAD" {
            return Reply::text(405, format!("{method}: only GET and HEAD are served"));
        }
        let path = url.split(['?', '#']).next().unwrap_or("");
        let Some(path) = path.strip_prefix('/') else {
            return Reply::text(400, format!("`{url}`: expected a path starting with /"));
        };
        let not_found = || Reply::text(404, format!("/{path}: not served"));
        let path = if path.is_empty() { "index.html" } else { path };
        if let Some((&name, file)) = self.bundle.get_key_value(path) {
            return self.file_reply(name, file, content_type(name), gzip);
        }
        let mut parts = path.split('/');
        match (parts.next(), parts.next(), parts.next(), parts.next()) {
            (Some("api"), Some("session"), None, None) => {
                self.maybe_gzip("api/session", content_type("x.json"), gzip, || {
                    Ok(self.index_json.clone())
                })
            }
            (Some("api"), Some("recording"), Some(i), None) => {
                let Some(r) = number(i).and_then(|i| self.recordings.get(i)) else {
                    return not_found();
                };
                self.maybe_gzip(
                    &versioned(path, &r.path),
                    "application/octet-stream",
                    gzip,
                    || {
                        let bytes = read_bounded(&r.path)?;
                        crate::recording::transcode::uncompressed_mcap(&bytes, Path::new(&r.name))
                            .map(Arc::new)
                            .map_err(|e| (422, e.to_string()))
                    },
                )
            }
            (Some("api"), Some("model"), Some(m), Some(f)) => {
                let Some((name, file)) = number(m)
                    .and_then(|m| self.models.get(m))
                    .and_then(|m| number(f).and_then(|f| m.files.get(f)))
                else {
                    return not_found();
                };
                self.maybe_gzip(&versioned(path, file), content_type(name), gzip, || {
                    read_bounded(file).map(Arc::new)
                })
            }
            _ => not_found(),
        }
    }

    fn file_reply(&self, name: &str, file: &Path, ctype: &'static str, gzip: bool) -> Reply {
        self.maybe_gzip(&versioned(name, file), ctype, gzip, || {
            read_bounded(file).map(Arc::new)
        })
    }

    /// The body `make` gives, gzipped (once, then cached) when the client
    /// accepts it; an error of `make` is its status and reason.
    fn maybe_gzip(
        &self,
        key: &str,
        content_type: &'static str,
        gzip: bool,
        make: impl FnOnce() -> Result<Arc<Vec<u8>>, (u16, String)>,
    ) -> Reply {
        if gzip && let Some(body) = self.gzipped.lock().ok().and_then(|c| c.get(key).cloned()) {
            return Reply {
                status: 200,
                content_type,
                body,
                gzip: true,
            };
        }
        let body = match make() {
            Ok(b) => b,
            Err((status, reason)) => return Reply::text(status, reason),
        };
        if !gzip {
            return Reply {
                status: 200,
                content_type,
                body,
                gzip: false,
            };
        }
        let packed = Arc::new(gzip_bytes(&body));
        if let Ok(mut c) = self.gzipped.lock() {
            // One copy per URL: an older version of the same file goes.
            let url = key.split('@').next().unwrap_or(key);
            c.retain(|k, _| k.split('@').next() != Some(url));
            c.insert(key.to_string(), packed.clone());
        }
        Reply {
            status: 200,
            content_type,
            body: packed,
            gzip: true,
        }
    }
}

/// A cache key for `key` served from `file` that changes when the file
/// does (size and modification time), so a rebuilt bundle or a re-recorded
/// file is not answered from an old copy.
fn versioned(key: &str, file: &Path) -> String {
    match std::fs::metadata(file) {
        Ok(m) => {
            let mtime_ns = m
                .modified()
                .ok()
                .and_then(|t| t.duration_since(std::time::UNIX_EPOCH).ok())
                .map_or(0, |d| d.as_nanos());
            format!("{key}@{}:{mtime_ns}", m.len())
        }
        Err(_) => key.to_string(),
    }
}

/// A plain decimal index (no sign, no leading zeros but `0`).
fn number(s: &str) -> Option<usize> {
    let ok =
        !s.is_empty() && s.bytes().all(|b| b.is_ascii_digit()) && (s == "0" || !s.starts_with('0'));
    ok.then(|| s.parse().ok()).flatten()
}

fn read_bounded(path: &Path) -> Result<Vec<u8>, (u16, String)> {
    let name = path.display();
    let len = std::fs::metadata(path)
        .map_err(|e| (500, format!("{name}: {e}")))?
        .len();
    if len > MAX_FILE_BYTES {
        return Err((
            413,
            format!("{name}: {len} bytes, more than the {MAX_FILE_BYTES} served"),
        ));
    }
    std::fs::read(path).map_err(|e| (500, format!("{name}: {e}")))
}

fn gzip_bytes(data: &[u8]) -> Vec<u8> {
    use std::io::Write as _;
    let mut enc = flate2::write::GzEncoder::new(
        Vec::with_capacity(data.len() / 3),
        flate2::Compression::fast(),
    );
    // Writing to a Vec cannot fail.
    let _ = enc.write_all(data);
    enc.finish().unwrap_or_default()
}

fn content_type(name: &str) -> &'static str {
    match name.rsplit('.').next() {
        Some("html") => "text/html; charset=utf-8",
        Some("js") => "text/javascript; charset=utf-8",
        Some("wasm") => "application/wasm",
        Some("json") => "application/json",
        Some("csv") => "text/csv; charset=utf-8",
        _ => "application/octet-stream",
    }
}

/// The `.mcap` files under `root` (sorted by path), named by their path
/// from `root`'s parent. Symlinks are followed only when they stay inside
/// `root`; others are listed in `skipped`.
fn collect_dir(
    root: &Path,
    out: &mut Vec<SiteRecording>,
    skipped: &mut Vec<String>,
) -> Result<(), SiteError> {
    let real_root = std::fs::canonicalize(root).map_err(io(root))?;
    let base = root.parent().unwrap_or(root);
    let mut found = Vec::new();
    let mut stack = vec![root.to_path_buf()];
    let mut seen_dirs = std::collections::BTreeSet::new();
    while let Some(dir) = stack.pop() {
        let real = std::fs::canonicalize(&dir).map_err(io(&dir))?;
        if !seen_dirs.insert(real) {
            continue;
        }
        for entry in std::fs::read_dir(&dir).map_err(io(&dir))? {
            let entry = entry.map_err(io(&dir))?;
            let path = entry.path();
            let kind = entry.file_type().map_err(io(&path))?;
            if kind.is_symlink() {
                match std::fs::canonicalize(&path) {
                    Ok(target) if target.starts_with(&real_root) => {}
                    Ok(target) => {
                        skipped.push(format!(
                            "{}: a symlink out of {} (to {}), not served",
                            path.display(),
                            root.display(),
                            target.display()
                        ));
                        continue;
                    }
                    Err(e) => {
                        skipped.push(format!(
                            "{}: a broken symlink ({e}), not served",
                            path.display()
                        ));
                        continue;
                    }
                }
            }
            let meta = std::fs::metadata(&path).map_err(io(&path))?;
            if meta.is_dir() {
                stack.push(path);
            } else if meta.is_file() && path.extension().is_some_and(|e| e == "mcap") {
                found.push(path);
            }
        }
    }
    found.sort();
    for path in found {
        let name = path
            .strip_prefix(base)
            .unwrap_or(&path)
            .to_string_lossy()
            .into_owned();
        out.push(SiteRecording { name, path });
    }
    Ok(())
}

/// A model folder's regular files (symlinks out of it are not served).
fn model_dir(dir: &Path) -> Result<SiteModel, SiteError> {
    if !dir.join(crate::model::checkpoint::MODEL_JSON).is_file() {
        return Err(SiteError::Input {
            path: dir.to_path_buf(),
            reason: "not a model folder (no model.json)".into(),
        });
    }
    let real_dir = std::fs::canonicalize(dir).map_err(io(dir))?;
    let mut files = Vec::new();
    for entry in std::fs::read_dir(dir).map_err(io(dir))? {
        let entry = entry.map_err(io(dir))?;
        let path = entry.path();
        let Ok(real) = std::fs::canonicalize(&path) else {
            continue;
        };
        if real.parent() != Some(real_dir.as_path()) || !real.is_file() {
            continue;
        }
        let name = entry.file_name().to_string_lossy().into_owned();
        // Temporary files of a save in progress are not parts.
        if !name.starts_with('.') {
            files.push((name, path));
        }
    }
    files.sort();
    Ok(SiteModel {
        dir: dir.display().to_string(),
        files,
    })
}

fn web_model(i: usize, m: &SiteModel) -> WebModel {
    WebModel {
        dir: m.dir.clone(),
        files: m
            .files
            .iter()
            .enumerate()
            .map(|(k, (name, _))| (name.clone(), format!("api/model/{i}/{k}")))
            .collect(),
    }
}
