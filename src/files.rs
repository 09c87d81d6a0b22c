//! Writing files whole or not at all. Every output of kubm (recordings, model
//! parts, reports, plots, frames) goes through [`write_atomic_with`]: a
//! uniquely named temporary file in the target's own folder, flushed and
//! synced, given ordinary permissions, then renamed over the target. A killed
//! run leaves the old file or the new one, never half of one, and two outputs
//! of one command never share a temporary name.

use std::io::Write;
use std::path::Path;

/// The folder a file is written into (`.` for a bare file name).
fn parent_of(path: &Path) -> &Path {
    match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p,
        _ => Path::new("."),
    }
}

/// Writes `bytes` to `path` atomically.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    write_atomic_with(path, |f| f.write_all(bytes))
}

/// Writes `path` atomically through `write`, which fills the temporary file.
pub fn write_atomic_with(
    path: &Path,
    write: impl FnOnce(&mut std::io::BufWriter<&mut std::fs::File>) -> std::io::Result<()>,
) -> std::io::Result<()> {
    let mut tmp = temp_beside(path)?;
    {
        let mut buffered = std::io::BufWriter::with_capacity(1 << 20, tmp.as_file_mut());
        write(&mut buffered)?;
        buffered.flush()?;
    }
    finish(tmp, path)
}

/// Writes `path` atomically through `write`, which is given the temporary
/// file's path (for writers that take a path, such as safetensors); `io`
/// turns an I/O error of the temporary file or the rename into an `E`.
pub fn write_atomic_path<E>(
    path: &Path,
    write: impl FnOnce(&Path) -> Result<(), E>,
    io: impl Fn(std::io::Error) -> E,
) -> Result<(), E> {
    let tmp = temp_beside(path).map_err(&io)?;
    write(tmp.path())?;
    finish(tmp, path).map_err(io)
}

fn temp_beside(path: &Path) -> std::io::Result<tempfile::NamedTempFile> {
    let name = path
        .file_name()
        .map_or_else(|| "out".into(), |n| n.to_string_lossy().into_owned());
    tempfile::Builder::new()
        .prefix(&format!(".{name}."))
        .suffix(".tmp")
        .tempfile_in(parent_of(path))
}

fn finish(tmp: tempfile::NamedTempFile, path: &Path) -> std::io::Result<()> {
    // By path, not through the handle: a writer given the path may have
    // replaced the file. Temporary files are private (0600); give the output
    // ordinary permissions, or those of the file it replaces.
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        let mode = std::fs::metadata(path)
            .map(|m| m.permissions().mode())
            .unwrap_or(0o644);
        std::fs::set_permissions(tmp.path(), std::fs::Permissions::from_mode(mode))?;
    }
    std::fs::File::open(tmp.path())?.sync_all()?;
    tmp.persist(path).map_err(|e| e.error)?;
    Ok(())
}
