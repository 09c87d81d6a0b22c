"""Writes CoTracker-style point tracks with NumPy: tracks [1, T, N, 2] float32 and
visibility [1, T, N] bool, in a compressed .npz.

Usage: python3 make_tracks.py OUT.npz T N [LAYOUT]

LAYOUT `fortran` saves the same values as separate .npy files beside OUT
instead, as arrays often come out of other code: tracks Fortran-ordered,
big-endian float64, visibility as a float16 score.
"""

import sys

import numpy as np


def main(out, steps, points, layout):
    t = np.arange(steps)[:, None]
    k = np.arange(points)[None, :]
    tracks = np.stack([10 + t + k + 0 * k, 20 + 2 * t + 0 * k], axis=-1).astype(np.float32)[None]
    visibility = ((t + k) % 5 != 0)[None]
    if layout == "fortran":
        f = np.asfortranarray(tracks[0].astype(">f8"))
        assert f.flags.f_contiguous and not f.flags.c_contiguous
        np.save(out.replace(".npz", "_tracks.npy"), f)
        np.save(out.replace(".npz", "_visibility.npy"), visibility[0].astype(np.float16) * 0.9)
    else:
        np.savez_compressed(out, tracks=tracks, visibility=visibility)


if __name__ == "__main__":
    main(sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), sys.argv[4] if len(sys.argv) > 4 else "")
