//! The viewer's own file dialog: a folder listing in an egui window, with
//! recordings (`.mcap`) and model folders (holding `model.json`) marked, so
//! opening works the same on every platform and under Xvfb, with no native
//! dialog or desktop portal. The folder is read when it changes, not every
//! frame.

use std::path::{Path, PathBuf};

/// One row of the listing.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Entry {
    pub path: PathBuf,
    pub kind: EntryKind,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum EntryKind {
    /// A folder with a trained K-UBM (`model.json`).
    Model,
    Folder,
    Recording,
}

/// What a path is to the viewer.
pub fn classify(path: &Path) -> Option<EntryKind> {
    if path.is_dir() {
        Some(
            if crate::model::ModelKind::detect(path) == Some(crate::model::ModelKind::Kubm) {
                EntryKind::Model
            } else {
                EntryKind::Folder
            },
        )
    } else if path
        .extension()
        .is_some_and(|e| e.eq_ignore_ascii_case("mcap"))
    {
        Some(EntryKind::Recording)
    } else {
        None
    }
}

/// The dialog's state.
#[derive(Debug, Clone)]
pub struct FileDialog {
    dir: PathBuf,
    path_text: String,
    entries: Vec<Entry>,
    error: Option<String>,
}

impl FileDialog {
    pub fn new(dir: PathBuf) -> Self {
        let mut d = Self {
            path_text: dir.display().to_string(),
            dir,
            entries: Vec::new(),
            error: None,
        };
        d.refresh();
        d
    }

    pub fn dir(&self) -> &Path {
        &self.dir
    }

    pub fn entries(&self) -> &[Entry] {
        &self.entries
    }

    fn enter(&mut self, dir: PathBuf) {
        self.dir = dir;
        self.path_text = self.dir.display().to_string();
        self.refresh();
    }

    /// Reads the folder: models first, then folders, then recordings, each by name.
    fn refresh(&mut self) {
        self.entries.clear();
        match std::fs::read_dir(&self.dir) {
            Ok(rd) => {
                self.error = None;
                for e in rd.flatten() {
                    let path = e.path();
                    let hidden = path
                        .file_name()
                        .is_some_and(|n| n.to_string_lossy().starts_with('.'));
                    if let (false, Some(kind)) = (hidden, classify(&path)) {
                        self.entries.push(Entry { path, kind });
                    }
                }
                self.entries
                    .sort_by(|a, b| a.kind.cmp(&b.kind).then(a.path.cmp(&b.path)));
            }
            Err(e) => self.error = Some(format!("{}: {e}", self.dir.display())),
        }
    }

    /// Draws the listing; returns the recording or model folder picked.
    pub fn ui(&mut self, ui: &mut egui::Ui) -> Option<PathBuf> {
        let mut picked = None;
        let mut go = None;
        ui.horizontal(|ui| {
            if ui.button("up").clicked()
                && let Some(parent) = self.dir.parent()
            {
                go = Some(parent.to_path_buf());
            }
            let edit = ui.add(
                egui::TextEdit::singleline(&mut self.path_text)
                    .desired_width(360.0)
                    .hint_text("folder, .mcap file or model folder"),
            );
            let typed = edit.lost_focus() && ui.input(|i| i.key_pressed(egui::Key::Enter));
            if (ui.button("open path").clicked() || typed) && !self.path_text.trim().is_empty() {
                let p = PathBuf::from(self.path_text.trim());
                match classify(&p) {
                    Some(EntryKind::Folder) => go = Some(p),
                    Some(_) => picked = Some(p),
                    None => {
                        self.error = Some(format!(
                            "{}: not a folder, .mcap recording or model folder",
                            p.display()
                        ))
                    }
                }
            }
        });
        if let Some(e) = &self.error {
            ui.colored_label(egui::Color32::from_rgb(230, 60, 60), e);
        }
        egui::ScrollArea::vertical()
            .max_height(320.0)
            .show(ui, |ui| {
                for e in &self.entries {
                    let name = e.path.file_name().map_or_else(
                        || e.path.display().to_string(),
                        |n| n.to_string_lossy().into(),
                    );
                    let text = match e.kind {
                        EntryKind::Model => format!("[model] {name}"),
                        EntryKind::Folder => format!("{name}/"),
                        EntryKind::Recording => name,
                    };
                    if ui.selectable_label(false, text).clicked() {
                        match e.kind {
                            EntryKind::Folder => go = Some(e.path.clone()),
                            _ => picked = Some(e.path.clone()),
                        }
                    }
                }
            });
        if let Some(dir) = go {
            self.enter(dir);
        }
        picked
    }
}
