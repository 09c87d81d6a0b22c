"""Writes CoTracker-style point tracks with NumPy: tracks [1, T, N, 2] float32 and
visibility [1, T, N] bool, in a compressed .npz.

Usage: python3 make_tracks.py OUT.npz T N
"""

import sys

import numpy as np


def main(out, steps, points):
    t = np.arange(steps)[:, None]
    k = np.arange(points)[None, :]
    tracks = np.stack([10 + t + k + 0 * k, 20 + 2 * t + 0 * k], axis=-1).astype(np.float32)[None]
    visibility = ((t + k) % 5 != 0)[None]
    np.savez_compressed(out, tracks=tracks, visibility=visibility)


if __name__ == "__main__":
    main(sys.argv[1], int(sys.argv[2]), int(sys.argv[3]))
