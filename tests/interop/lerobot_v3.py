"""LeRobot v3.0 datasets made and read without kubm.

`write OUT` makes a dataset the way LeRobot does (Hugging Face `datasets` for
the frame tables, pandas for the tasks, pyarrow for the episodes metadata,
ffmpeg with SVT-AV1 for one video shared by the episodes); `--bad CASE`
breaks it in one named way. `read DIR` opens a dataset the way LeRobot's
loader (lerobot 0.4, `LeRobotDatasetMetadata` and `LeRobotDataset`) does:
info.json, tasks through pandas, episodes and frames through
`datasets.Dataset.from_parquet` with the features info.json declares, video
frames looked up at `from_timestamp + timestamp` within LeRobot's tolerance.
It prints a JSON summary.
"""

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import datasets
import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

FPS = 10
W, H = 96, 64
JOINTS = ["shoulder", "elbow", "wrist", "finger_a", "finger_b", "finger_c"]
TASKS = ["pick up the cube", "push the block"]
LENGTHS = [40, 55, 30]
TOLERANCE_S = 1e-4


def frame(ep, t):
    """A frame with a square that moves: episode and step can be read back."""
    img = np.zeros((H, W, 3), dtype=np.uint8)
    img[:, :, 0] = 40 + 60 * ep
    img[:, :, 2] = 30
    x = 4 + (t % 40)
    img[10:26, x : x + 16, 1] = 230
    return img


def hf_features(features):
    """LeRobot's get_hf_features_from_features."""
    out = {}
    for key, ft in features.items():
        shape = tuple(ft["shape"])
        if ft["dtype"] == "video":
            continue
        if ft["dtype"] == "image":
            out[key] = datasets.Image()
        elif shape == (1,):
            out[key] = datasets.Value(dtype=ft["dtype"])
        elif len(shape) == 1:
            out[key] = datasets.Sequence(length=shape[0], feature=datasets.Value(dtype=ft["dtype"]))
        else:
            raise SystemExit(f"{key}: shape {shape} not used here")
    return datasets.Features(out)


def encode(frames, path, fps):
    path.parent.mkdir(parents=True, exist_ok=True)
    cmd = ["ffmpeg", "-nostdin", "-y", "-v", "error", "-f", "rawvideo", "-pix_fmt", "rgb24",
           "-s", f"{W}x{H}", "-r", str(fps), "-i", "-", "-c:v", "libsvtav1", "-crf", "30",
           "-g", "2", "-pix_fmt", "yuv420p", str(path)]
    subprocess.run(cmd, input=b"".join(f.tobytes() for f in frames), check=True)


def write(out: Path, bad: str, images: bool):
    rng = np.random.default_rng(7)
    cam = "observation.images.top"
    features = {
        "observation.state": {"dtype": "float32", "shape": [6], "names": JOINTS},
        "action": {"dtype": "float32", "shape": [6 if bad != "action-dim" else 4], "names": None},
        "timestamp": {"dtype": "float32", "shape": [1], "names": None},
        "frame_index": {"dtype": "int64", "shape": [1], "names": None},
        "episode_index": {"dtype": "int64", "shape": [1], "names": None},
        "index": {"dtype": "int64", "shape": [1], "names": None},
        "task_index": {"dtype": "int64", "shape": [1], "names": None},
        "next.success": {"dtype": "bool", "shape": [1], "names": None},
    }
    if images:
        features[cam] = {"dtype": "image", "shape": [H, W, 3], "names": ["height", "width", "channel"]}
    else:
        features[cam] = {
            "dtype": "video", "shape": [H, W, 3], "names": ["height", "width", "channels"],
            "info": {"video.height": H, "video.width": W, "video.codec": "av1",
                     "video.pix_fmt": "yuv420p", "video.is_depth_map": False, "video.fps": FPS,
                     "video.channels": 3, "has_audio": False},
        }
    feats = hf_features(features)
    out.mkdir(parents=True)
    # Episodes 0 and 1 in data file 0, episode 2 in data file 1.
    files = {0: [0, 1], 1: [2]}
    index = 0
    episodes = []
    video_frames = []
    for file_index, eps in files.items():
        table = {k: [] for k in feats}
        for ep in eps:
            n = LENGTHS[ep]
            q = np.cumsum(rng.normal(0, 0.02, size=(n, 6)), axis=0).astype(np.float32)
            a = np.vstack([q[1:], q[-1:]]) if bad != "action-dim" else q[:, :4]
            start = index
            for t in range(n):
                table["observation.state"].append(q[t].tolist())
                table["action"].append(a[t].tolist())
                table["timestamp"].append(t / FPS)
                table["frame_index"].append(t)
                table["episode_index"].append(ep)
                table["index"].append(index)
                table["task_index"].append(ep % 2)
                table["next.success"].append(t == n - 1 and ep != 1)
                if images:
                    import io
                    from PIL import Image
                    buf = io.BytesIO()
                    Image.fromarray(frame(ep, t)).save(buf, format="PNG")
                    table[cam].append({"bytes": buf.getvalue(), "path": None})
                index += 1
            length = n + (5 if bad == "length-mismatch" and ep == 1 else 0)
            row = {
                "episode_index": ep, "tasks": [TASKS[ep % 2]], "length": length,
                "data/chunk_index": 0, "data/file_index": file_index,
                "dataset_from_index": start, "dataset_to_index": start + length,
                "meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0,
                "stats/observation.state/mean": q.mean(axis=0).astype(np.float64).tolist(),
            }
            if not images:
                row.update({
                    f"videos/{cam}/chunk_index": 0, f"videos/{cam}/file_index": 0,
                    f"videos/{cam}/from_timestamp": len(video_frames) / FPS,
                    f"videos/{cam}/to_timestamp": (len(video_frames) + n) / FPS,
                })
                video_frames.extend(frame(ep, t) for t in range(n))
            episodes.append(row)
        path = out / f"data/chunk-000/file-{file_index:03d}.parquet"
        path.parent.mkdir(parents=True, exist_ok=True)
        datasets.Dataset.from_dict(table, features=feats).to_parquet(str(path))
    if not images:
        if bad == "short-video":
            video_frames = video_frames[: len(video_frames) - 12]
        encode(video_frames, out / f"videos/{cam}/chunk-000/file-000.mp4", FPS)
    meta = out / "meta"
    (meta / "episodes/chunk-000").mkdir(parents=True)
    pq.write_table(pa.Table.from_pylist(episodes), meta / "episodes/chunk-000/file-000.parquet")
    pd.DataFrame({"task_index": [0, 1]}, index=pd.Index(TASKS, name="task")).to_parquet(meta / "tasks.parquet")
    info = {
        "codebase_version": "v2.1" if bad == "v2.1" else "v3.0",
        "robot_type": "so100_follower", "total_episodes": 3, "total_frames": index,
        "total_tasks": 2, "chunks_size": 1000, "data_files_size_in_mb": 100,
        "video_files_size_in_mb": 200, "fps": FPS, "splits": {"train": "0:2", "test": "2:3"},
        "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
        "video_path": None if images else "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4",
        "features": features,
    }
    if bad != "missing-info":
        (meta / "info.json").write_text(json.dumps(info, indent=4))
    json.dump({"episodes": 3, "frames": index, "lengths": LENGTHS}, sys.stdout)


def frame_times(path):
    out = subprocess.run(["ffprobe", "-v", "error", "-select_streams", "v:0", "-show_entries",
                          "frame=best_effort_timestamp_time", "-of", "csv=p=0", str(path)],
                         check=True, capture_output=True, text=True).stdout
    # One line per frame; some codecs add empty fields after the time.
    return np.array([float(line.split(",")[0]) for line in out.split() if line.split(",")[0]])


def read(root: Path):
    info = json.loads((root / "meta/info.json").read_text())
    if info["codebase_version"] != "v3.0":
        raise SystemExit(f"codebase_version {info['codebase_version']}")
    tasks = pd.read_parquet(root / "meta/tasks.parquet")
    cache = tempfile.mkdtemp()
    try:
        ep_paths = sorted((root / "meta/episodes").glob("*/*.parquet"))
        episodes = datasets.Dataset.from_parquet([str(p) for p in ep_paths], cache_dir=cache)
        feats = hf_features(info["features"])
        data_paths = sorted((root / "data").glob("*/*.parquet"))
        frames = datasets.Dataset.from_parquet([str(p) for p in data_paths], features=feats, cache_dir=cache)
        if len(frames) != info["total_frames"] or len(episodes) != info["total_episodes"]:
            raise SystemExit(f"{len(frames)} frames / {len(episodes)} episodes, info says "
                             f"{info['total_frames']} / {info['total_episodes']}")
        video_keys = [k for k, f in info["features"].items() if f["dtype"] == "video"]
        summary = {"episodes": len(episodes), "frames": len(frames), "lengths": [], "tasks": [],
                   "first_state": [], "last_action": [], "video_frames_checked": 0,
                   "columns": sorted(frames.column_names), "success": []}
        times = {}
        for ep in episodes:
            a, b = ep["dataset_from_index"], ep["dataset_to_index"]
            if b - a != ep["length"]:
                raise SystemExit(f"episode {ep['episode_index']}: length {ep['length']}, rows {a}:{b}")
            rows = frames.select(range(a, b))
            if list(rows["episode_index"]) != [ep["episode_index"]] * (b - a):
                raise SystemExit(f"episode {ep['episode_index']}: rows {a}:{b} belong to other episodes")
            ts = np.array(rows["timestamp"], dtype=np.float64)
            if len(ts) > 1 and np.abs(np.diff(ts) - 1 / info["fps"]).max() > TOLERANCE_S:
                raise SystemExit(f"episode {ep['episode_index']}: timestamps not 1/fps apart")
            task = tasks.iloc[rows[0]["task_index"]].name
            summary["lengths"].append(b - a)
            summary["tasks"].append(task)
            summary["first_state"].append([float(x) for x in rows[0]["observation.state"]])
            summary["last_action"].append([float(x) for x in rows[-1]["action"]])
            summary["success"].append(bool(rows[-1]["next.success"]) if "next.success" in rows.column_names else None)
            for key in video_keys:
                rel = info["video_path"].format(video_key=key, chunk_index=ep[f"videos/{key}/chunk_index"],
                                                file_index=ep[f"videos/{key}/file_index"])
                if rel not in times:
                    times[rel] = frame_times(root / rel)
                query = ep[f"videos/{key}/from_timestamp"] + ts
                dist = np.abs(times[rel][None, :] - query[:, None]).min(axis=1)
                if dist.max() >= TOLERANCE_S:
                    raise SystemExit(f"episode {ep['episode_index']}: a frame {dist.max():.6f} s from its query "
                                     f"(LeRobot's tolerance is {TOLERANCE_S} s)")
                summary["video_frames_checked"] += len(query)
        stats = json.loads((root / "meta/stats.json").read_text()) if (root / "meta/stats.json").exists() else {}
        summary["stats"] = sorted(stats)
        json.dump(summary, sys.stdout)
    finally:
        shutil.rmtree(cache, ignore_errors=True)


def main():
    p = argparse.ArgumentParser()
    sub = p.add_subparsers(dest="cmd", required=True)
    w = sub.add_parser("write")
    w.add_argument("out", type=Path)
    w.add_argument("--bad", default="", choices=["", "missing-info", "v2.1", "short-video",
                                                  "length-mismatch", "action-dim"])
    w.add_argument("--images", action="store_true", help="frames as PNG in the parquet files")
    r = sub.add_parser("read")
    r.add_argument("dir", type=Path)
    a = p.parse_args()
    if a.cmd == "write":
        write(a.out, a.bad, a.images)
    else:
        read(a.dir)


if __name__ == "__main__":
    main()
