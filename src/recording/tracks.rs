//! Point tracks made by a tracker outside kubm (CoTracker-style arrays) and
//! attaching them to an episode.

use std::path::Path;

use super::RecordingError;
use super::episode::{Episode, Tracks};
use super::npy::{NpyArray, npz_member, npz_members, parse_npy};

fn tracks_err(path: &Path, reason: impl Into<String>) -> RecordingError {
    RecordingError::Tracks {
        path: path.to_path_buf(),
        reason: reason.into(),
    }
}

fn read(path: &Path) -> Result<Vec<u8>, RecordingError> {
    std::fs::read(path).map_err(|source| RecordingError::Io {
        path: path.to_path_buf(),
        cause: source,
    })
}

/// Loads point tracks: either a `.npz` with `tracks` `[T, N, 2]` (or `[1, T, N, 2]`)
/// and optional `visibility` `[T, N]` (or `[1, T, N]`), or a `.npy` of tracks plus an
/// optional separate `.npy` of visibility. Missing visibility means every point visible.
/// Visibility may be boolean or a score; values above 0.5 count as visible.
pub fn load_point_tracks(
    tracks_path: &Path,
    visibility_path: Option<&Path>,
) -> Result<Tracks, RecordingError> {
    let bytes = read(tracks_path)?;
    let is_zip = bytes.starts_with(b"PK");
    let (tracks, vis) = if is_zip {
        let t = npz_member(&bytes, "tracks")
            .map_err(|e| tracks_err(tracks_path, e.to_string()))?
            .ok_or_else(|| {
                tracks_err(
                    tracks_path,
                    format!(
                        "no `tracks` array in the archive (members: {:?})",
                        npz_members(&bytes)
                    ),
                )
            })?;
        let v =
            npz_member(&bytes, "visibility").map_err(|e| tracks_err(tracks_path, e.to_string()))?;
        (t, v)
    } else {
        (
            parse_npy(&bytes).map_err(|e| tracks_err(tracks_path, e.to_string()))?,
            None,
        )
    };
    let vis = match (vis, visibility_path) {
        (_, Some(p)) => Some((
            parse_npy(&read(p)?).map_err(|e| tracks_err(p, e.to_string()))?,
            p,
        )),
        (Some(v), None) => Some((v, tracks_path)),
        (None, None) => None,
    };
    tracks_from_arrays(tracks_path, &tracks, vis.as_ref().map(|(v, p)| (v, *p)))
}

fn squeeze_batch(shape: &[usize], rank: usize) -> Option<Vec<usize>> {
    match shape.len() {
        r if r == rank => Some(shape.to_vec()),
        r if r == rank + 1 && shape[0] == 1 => Some(shape[1..].to_vec()),
        _ => None,
    }
}

/// Builds tracks from arrays already read.
pub fn tracks_from_arrays(
    tracks_path: &Path,
    tracks: &NpyArray,
    visibility: Option<(&NpyArray, &Path)>,
) -> Result<Tracks, RecordingError> {
    let shape = squeeze_batch(&tracks.shape, 3)
        .filter(|s| s[2] == 2)
        .ok_or_else(|| {
            tracks_err(
                tracks_path,
                format!(
                    "`tracks`: expected shape [T, N, 2] or [1, T, N, 2], found {:?}",
                    tracks.shape
                ),
            )
        })?;
    let (t, n) = (shape[0], shape[1]);
    if t == 0 || n == 0 {
        return Err(tracks_err(
            tracks_path,
            format!(
                "`tracks`: expected at least one step and one point, found {:?}",
                tracks.shape
            ),
        ));
    }
    if let Some(i) = tracks.data.iter().position(|x| !x.is_finite()) {
        return Err(tracks_err(
            tracks_path,
            format!(
                "`tracks`[step {}][point {}]: expected finite pixel coordinates, found {}",
                i / (2 * n),
                (i / 2) % n,
                tracks.data[i]
            ),
        ));
    }
    let points_px = tracks
        .data
        .chunks_exact(2)
        .map(|c| [c[0] as f32, c[1] as f32])
        .collect();
    let visible = match visibility {
        None => vec![true; t * n],
        Some((v, vpath)) => {
            let vshape = squeeze_batch(&v.shape, 2).ok_or_else(|| {
                tracks_err(
                    vpath,
                    format!(
                        "`visibility`: expected shape [T, N] or [1, T, N], found {:?}",
                        v.shape
                    ),
                )
            })?;
            if vshape != [t, n] {
                return Err(tracks_err(
                    vpath,
                    format!(
                        "`visibility`: expected shape [{t}, {n}] to match `tracks`, found {:?}",
                        v.shape
                    ),
                ));
            }
            if v.data.iter().any(|x| x.is_nan()) {
                return Err(tracks_err(
                    vpath,
                    "`visibility`: expected booleans or scores, found NaN",
                ));
            }
            v.data.iter().map(|&x| x > 0.5).collect()
        }
    };
    Ok(Tracks {
        n_points: n,
        points_px,
        visible,
    })
}

/// Attaches tracks to an episode; the number of steps must match.
pub fn attach_tracks(
    episode: &mut Episode,
    tracks: Tracks,
    tracks_path: &Path,
) -> Result<(), RecordingError> {
    if tracks.steps() != episode.len() {
        return Err(tracks_err(
            tracks_path,
            format!(
                "`tracks`: {} steps, but the episode has {} steps (one track row per camera frame expected)",
                tracks.steps(),
                episode.len()
            ),
        ));
    }
    episode.tracks = Some(tracks);
    Ok(())
}
