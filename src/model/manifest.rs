//! A model folder's manifest: the size and CRC-32 of every part a save wrote
//! (`model.json` and the weights), written last. Loading checks the parts
//! against it, so a folder whose save was cut short (new weights beside the
//! old metadata and scale) is refused instead of planning with a mix. Folders
//! without a manifest (written before it existed, or by hand) load as they are.

use std::collections::BTreeMap;
use std::path::Path;

use serde::{Deserialize, Serialize};

use super::ModelError;
use super::checkpoint::io_err;

pub const MANIFEST_JSON: &str = "manifest.json";

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct Manifest {
    /// Every part, by file name.
    parts: BTreeMap<String, Part>,
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct Part {
    bytes: u64,
    crc32: u32,
}

fn part(path: &Path) -> Result<Part, ModelError> {
    let data = std::fs::read(path).map_err(io_err(path))?;
    Ok(Part {
        bytes: data.len() as u64,
        crc32: crc32fast::hash(&data),
    })
}

/// Before a save: removes temporary files a killed save left in `dir`
/// (`.NAME.XXXXXX.tmp`, see [`crate::files`]).
pub fn clean_stale_temporaries(dir: &Path) {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return;
    };
    for e in entries.flatten() {
        let name = e.file_name();
        let name = name.to_string_lossy();
        if name.starts_with('.') && name.ends_with(".tmp") && e.path().is_file() {
            let _ = std::fs::remove_file(e.path());
        }
    }
}

/// After a save wrote `parts` into `dir`: records them in the manifest.
pub fn write(dir: &Path, parts: &[&str]) -> Result<(), ModelError> {
    let mut m = Manifest {
        parts: BTreeMap::new(),
    };
    for name in parts {
        m.parts.insert(name.to_string(), part(&dir.join(name))?);
    }
    let path = dir.join(MANIFEST_JSON);
    let json = serde_json::to_string_pretty(&m).map_err(|e| ModelError::Checkpoint {
        path: path.clone(),
        reason: e.to_string(),
    })?;
    crate::files::write_atomic(&path, json.as_bytes()).map_err(io_err(&path))
}

/// Where a model folder's files come from: the folder itself, or its files
/// already fetched into memory (the browser build, which has no file
/// system), named as in the folder.
#[derive(Debug, Clone)]
pub enum ModelFiles {
    Dir(std::path::PathBuf),
    Memory {
        /// The folder the files came from (named in errors).
        dir: std::path::PathBuf,
        files: BTreeMap<String, Vec<u8>>,
    },
}

impl ModelFiles {
    /// The folder (named in errors).
    pub fn dir(&self) -> &Path {
        match self {
            Self::Dir(d) | Self::Memory { dir: d, .. } => d,
        }
    }

    /// The bytes of file `name`; `Ok(None)` when the folder has no such file.
    pub fn get(&self, name: &str) -> Result<Option<Vec<u8>>, ModelError> {
        match self {
            Self::Dir(dir) => {
                let path = dir.join(name);
                match std::fs::read(&path) {
                    Ok(d) => Ok(Some(d)),
                    Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
                    Err(e) => Err(io_err(&path)(e)),
                }
            }
            Self::Memory { files, .. } => Ok(files.get(name).cloned()),
        }
    }

    /// The bytes of file `name`, which must exist.
    pub fn require(&self, name: &str) -> Result<Vec<u8>, ModelError> {
        let path = self.dir().join(name);
        self.get(name)?.ok_or_else(|| {
            io_err(&path)(std::io::Error::new(
                std::io::ErrorKind::NotFound,
                "No such file or directory",
            ))
        })
    }
}

/// A model folder being loaded: each part is read once, and checked against
/// the manifest when the folder has one.
pub struct Parts {
    files: ModelFiles,
    manifest: Option<Manifest>,
}

impl Parts {
    pub fn open(dir: &Path) -> Result<Self, ModelError> {
        Self::from_files(ModelFiles::Dir(dir.to_path_buf()))
    }

    /// A model folder's files, from wherever they are.
    pub fn from_files(files: ModelFiles) -> Result<Self, ModelError> {
        let path = files.dir().join(MANIFEST_JSON);
        let manifest = match files.get(MANIFEST_JSON)? {
            Some(bytes) => {
                Some(
                    serde_json::from_slice(&bytes).map_err(|e| ModelError::Checkpoint {
                        path: path.clone(),
                        reason: format!("not a model manifest: {e}"),
                    })?,
                )
            }
            None => None,
        };
        Ok(Self { files, manifest })
    }

    /// The files the parts are read from.
    pub fn files(&self) -> &ModelFiles {
        &self.files
    }

    /// The bytes of part `name`.
    pub fn read(&self, name: &str) -> Result<Vec<u8>, ModelError> {
        let path = self.files.dir().join(name);
        let data = self.files.require(name)?;
        let Some(m) = &self.manifest else {
            return Ok(data);
        };
        let want = m.parts.get(name).ok_or_else(|| ModelError::Checkpoint {
            path: self.files.dir().join(MANIFEST_JSON),
            reason: format!("does not list `{name}`: the folder's parts come from different saves"),
        })?;
        let got = Part {
            bytes: data.len() as u64,
            crc32: crc32fast::hash(&data),
        };
        if got != *want {
            return Err(ModelError::Checkpoint {
                path,
                reason: format!(
                    "{} bytes with CRC-32 {:08x}, but {MANIFEST_JSON} lists {} bytes with {:08x}: \
                     this part and the rest of the folder come from different saves (a save cut short?); train again",
                    got.bytes, got.crc32, want.bytes, want.crc32
                ),
            });
        }
        Ok(data)
    }

    /// Part `name` as UTF-8 text.
    pub fn read_text(&self, name: &str) -> Result<String, ModelError> {
        String::from_utf8(self.read(name)?).map_err(|e| ModelError::Checkpoint {
            path: self.files.dir().join(name),
            reason: format!("not UTF-8 text: {e}"),
        })
    }
}
