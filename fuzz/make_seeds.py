"""Writes the seed inputs of the `load_model` and `configs` fuzz targets.

Usage: python3 make_seeds.py [KUBM_MODEL_FOLDER]
Small hand-made models of each kind (K-UBM, KODex, reactive); with a folder
written by `kubm train`, also that model as it is (with and without its
manifest). The input format is the one `fuzz_targets/load_model.rs` reads: a
kind byte, then the parts joined by SEPARATOR.
"""

import json
import os
import struct
import sys
import zlib

SEPARATOR = b"\n--kubm-part--\n"
HERE = os.path.dirname(os.path.abspath(__file__))


def safetensors(tensors, dtype="F32"):
    fmt, size = {"F32": ("<f", 4), "F64": ("<d", 8)}[dtype]
    header, data = {}, b""
    for name, (shape, values) in sorted(tensors.items()):
        raw = b"".join(struct.pack(fmt, v) for v in values)
        header[name] = {"dtype": dtype, "shape": shape, "data_offsets": [len(data), len(data) + len(raw)]}
        data += raw
    h = json.dumps(header).encode()
    h += b" " * (-len(h) % 8)
    return struct.pack("<Q", len(h)) + h + data


def tensor(*shape):
    n = 1
    for d in shape:
        n *= d
    return (list(shape), [0.01 * ((i * 7) % 11 - 5) for i in range(n)])


def common(d_q):
    return {"joint_names": [f"j{i}" for i in range(d_q)], "dt_secs": 0.05, "task": "relocate",
            "trained_on": ["seed.mcap"]}


def kubm_seed():
    meta = {"format": 1, "kubm_version": "0.1.0", "seed": 0, "features": "external",
            "kubm": {"hidden": [3], "lift_dim": 2, "horizon": 5, "lr_lift": 5e-4, "lr_koopman": 5e-5,
                     "separate_koopman_lr": True, "identity_init": True, "clip_grad_norm": 1.0,
                     "stop_gradient_targets": False, "epochs": 2, "batch_size": 8,
                     "koopman_refit": "validated", "koopman_refit_ridges": [1e-6, 1e-2]},
            "flow_ae": None, "d_q": 2, "d_feat": 1, "d_goal": 1, "d_xi": 4, "d_z": 6, "scale": 0.5,
            "image_width_px": None, "image_height_px": None, **common(2), "command": "kubm train",
            "epochs_done": 2, "final_train_loss": 0.1, "final_val_loss": 0.1,
            "koopman_refit": {"ridge": 1e-6, "pairs": 8, "data": ["seed.mcap"], "from": "kubm train"},
            "koopman_selection": {"holdout_demos": 2, "on_validation": True, "kept_ridge": 1e-6,
                                  "candidates": [{"ridge": None, "holdout_mse": 0.2},
                                                 {"ridge": 1e-6, "holdout_mse": 0.1}]}}
    w = safetensors({"lift.0.weight": tensor(3, 4), "lift.0.bias": tensor(3), "lift.2.weight": tensor(2, 3),
                     "lift.2.bias": tensor(2), "koopman.weight": tensor(6, 6)})
    return bytes([0]) + json.dumps(meta).encode() + SEPARATOR + w


def kodex_seed():
    # V1 lift of n_h = 2, n_o = 2: 2*2 + 2*2 + 1 + 2 + 2 = 13.
    meta = {"variant": "v1", "n_h": 2, "n_o": 2, "d_feat": 1, "d_goal": 1, "scale": 0.5, "ridge": 1e-6,
            "features": "external", "flow_model": None, **common(2), "pairs": 10}
    return bytes([1]) + json.dumps(meta).encode() + SEPARATOR + safetensors(
        {"koopman.weight": tensor(13, 13)}, "F64")


def reactive_seed():
    d_in = 2 * (2 + 1) + 1
    meta = {"format": 1, "kubm_version": "0.1.0", "seed": 0,
            "config": {"hidden": [4], "chunk": 2, "epochs": 1, "batch_size": 8, "lr": 1e-3},
            "d_q": 2, "d_feat": 1, "d_goal": 1, "input_mean": [0.0] * d_in, "input_std": [1.0] * d_in,
            "output_std": [0.1, 0.2], "flow_model": None, **common(2), "samples": 10, "final_loss": 0.5}
    w = safetensors({"policy.0.weight": tensor(4, d_in), "policy.0.bias": tensor(4),
                     "policy.2.weight": tensor(4, 4), "policy.2.bias": tensor(4)})
    return bytes([2]) + json.dumps(meta).encode() + SEPARATOR + w


def trained_seeds(folder):
    parts = [open(os.path.join(folder, n), "rb").read()
             for n in ["model.json", "kubm.safetensors", "flow_ae.safetensors", "manifest.json"]]
    # The command and training files name this machine's paths: not needed.
    meta = json.loads(parts[0])
    meta["trained_on"], meta["command"] = ["seed.mcap"], "kubm train"
    plain = [json.dumps(meta, indent=2).encode()] + parts[1:3]
    names = ["model.json", "kubm.safetensors", "flow_ae.safetensors"]
    manifest = {"parts": {n: {"bytes": len(p), "crc32": zlib.crc32(p)} for n, p in zip(names, plain)}}
    return {"kubm_flow": bytes([0]) + SEPARATOR.join(plain),
            "kubm_flow_manifest": bytes([0]) + SEPARATOR.join(plain + [json.dumps(manifest).encode()])}


def config_seeds():
    return {
        "train": b"\x00[kubm]\nhidden = [32]\nlift_dim = 16\nepochs = 3\nlr_lift = 0.001\n"
                 b"clip_grad_norm = 1.0\n[flow_ae]\nbatch_size = 32\nhidden_channels = 8\nlr_decay = 0.99\n",
        "train_refit": b"\x00[kubm]\nkoopman_refit = \"validated\"\nkoopman_refit_ridges = [1e-6, 0.01]\n"
                       b"epochs = 2\n[flow_ae]\noutput_bias_from_data = false\n",
        "monitor": b"\x0a" + b"metric = \"centroid\"\nreplan = true\nhorizon = 100\nmin_visible = 8\n"
                   b"[rule]\nthreshold = 8.0\ndebounce = 2\n[splice]\nsearch_steps = 10\n",
        "topics": b"\x02[topics]\njoint_states = \"/robot/joint_states\"\nimage = \"/cam/image/compressed\"\n"
                  b"[episode]\ntask = \"pour\"\nsplit = \"test\"\n",
    }


def main():
    out = os.path.join(HERE, "corpus", "load_model")
    seeds = {"kubm_external": kubm_seed(), "kodex": kodex_seed(), "reactive": reactive_seed()}
    if len(sys.argv) > 1:
        seeds.update(trained_seeds(sys.argv[1]))
    for name, data in seeds.items():
        open(os.path.join(out, name), "wb").write(data)
    out = os.path.join(HERE, "corpus", "configs")
    for name, data in config_seeds().items():
        open(os.path.join(out, name), "wb").write(data)


if __name__ == "__main__":
    main()
