"""The K-UBM lift, Koopman matrix and multi-step loss in PyTorch: the reference
that kubm's candle implementation is checked and timed against.

    python3 kubm_torch.py fixture OUT.safetensors    # weights, a batch, the loss and every gradient
    python3 kubm_torch.py checkpoint OUT_DIR         # a small model trained here, in kubm's model-folder layout,
                                                     # with the plan it gives (plan.safetensors)
    python3 kubm_torch.py bench --windows W.safetensors --epochs N --batch-size B --threads T [--loss FORM]
                                                     # training time on the same windows, as JSON, with
                                                     # every epoch's time

Tensor names and layouts are kubm's (PyTorch's): lift.0/2/4 are nn.Linear layers
of an nn.Sequential with ReLUs between them; koopman.weight is K with
z_{t+1} = K z_t. The loss is the mean over windows of the sum over l = 1..H and
latent coordinates of (K^l z_t - z_{t+l})^2.
"""

import argparse
import json
import os
import time

import numpy as np
import torch
from safetensors.torch import load_file, save_file


class Kubm(torch.nn.Module):
    def __init__(self, d_xi, hidden, lift_dim, identity_init=True):
        super().__init__()
        layers, fan_in = [], d_xi
        for h in hidden:
            layers += [torch.nn.Linear(fan_in, h), torch.nn.ReLU()]
            fan_in = h
        layers.append(torch.nn.Linear(fan_in, lift_dim))
        self.lift = torch.nn.Sequential(*layers)
        d_z = d_xi + lift_dim
        self.koopman = torch.nn.Linear(d_z, d_z, bias=False)
        if identity_init:
            with torch.no_grad():
                self.koopman.weight.copy_(torch.eye(d_z))

    def latent(self, xi):
        return torch.cat([xi, self.lift(xi)], dim=-1)

    def loss(self, windows):
        b, length, d = windows.shape
        z = self.latent(windows.reshape(b * length, d)).reshape(b, length, -1)
        pred, total = z[:, 0], 0.0
        for l in range(1, length):
            pred = self.koopman(pred)
            total = total + ((pred - z[:, l]) ** 2).sum()
        return total / b

    def loss_stacked(self, windows):
        """The same loss with one product per horizon step for the whole batch
        and one squared difference over all steps (fewer autograd nodes)."""
        b, length, d = windows.shape
        z = self.latent(windows.reshape(b * length, d)).reshape(b, length, -1)
        kt = self.koopman.weight.t()
        pred, preds = z[:, 0], []
        for _ in range(1, length):
            pred = pred @ kt
            preds.append(pred)
        return ((torch.stack(preds, 1) - z[:, 1:]) ** 2).sum() / b

    def loss_powers(self, windows):
        """The same loss from the powers K^1..K^H, every prediction of the batch
        in one batched product."""
        b, length, d = windows.shape
        z = self.latent(windows.reshape(b * length, d)).reshape(b, length, -1)
        k = self.koopman.weight
        powers = [k]
        for _ in range(2, length):
            powers.append(powers[-1] @ k)
        pred = torch.einsum("hij,bj->bhi", torch.stack(powers), z[:, 0])
        return ((pred - z[:, 1:]) ** 2).sum() / b


LOSSES = {"loop": Kubm.loss, "stacked": Kubm.loss_stacked, "powers": Kubm.loss_powers,
          "compiled": Kubm.loss_stacked}


def adam(params, lr):
    """PyTorch's fastest Adam on this build: fused, else multi-tensor."""
    try:
        return torch.optim.Adam(params, lr=lr, fused=True)
    except (RuntimeError, TypeError):
        return torch.optim.Adam(params, lr=lr, foreach=True)


def fixture(out):
    torch.manual_seed(0)
    d_xi, hidden, lift_dim, horizon, batch = 6, [8, 8], 5, 4, 3
    model = Kubm(d_xi, hidden, lift_dim, identity_init=False)
    windows = torch.randn(batch, horizon + 1, d_xi)
    loss = model.loss(windows)
    loss.backward()
    tensors = {name: p.detach().clone() for name, p in model.named_parameters()}
    tensors.update({"grad." + name: p.grad.detach().clone() for name, p in model.named_parameters()})
    tensors["windows"] = windows
    tensors["loss"] = loss.detach().reshape(1)
    save_file({k: v.contiguous() for k, v in tensors.items()}, out)
    print(f"loss {loss.item():.6f}; wrote {out}")


def train(model, windows, epochs, batch_size, lr_lift=5e-4, lr_koopman=5e-5, clip=1.0, seed=0, eig=True,
          loss_form="loop", fast_optim=False, epoch_secs=None):
    lift_params = list(model.lift.parameters())
    make_adam = adam if fast_optim else (lambda p, lr: torch.optim.Adam(p, lr=lr))
    opt_lift = make_adam(lift_params, lr_lift)
    opt_k = make_adam(list(model.koopman.parameters()), lr_koopman)
    loss_fn = LOSSES[loss_form]
    if loss_form == "compiled":
        # Inductor compiles the stacked loss and its backward on the first
        # batches (of each shape), inside the first epoch.
        loss_fn = torch.compile(loss_fn)
    gen = torch.Generator().manual_seed(seed)
    n = windows.shape[0]
    loss_value = float("nan")
    for _ in range(epochs):
        start_epoch = time.perf_counter()
        order = torch.randperm(n, generator=gen)
        total = 0.0
        for start in range(0, n, batch_size):
            batch = windows[order[start:start + batch_size]]
            loss = loss_fn(model, batch)
            opt_lift.zero_grad()
            opt_k.zero_grad()
            loss.backward()
            if clip > 0:
                torch.nn.utils.clip_grad_norm_(list(model.parameters()), clip)
            opt_lift.step()
            opt_k.step()
            total += loss.item() * batch.shape[0]
        loss_value = total / n
        if eig:
            torch.linalg.eigvals(model.koopman.weight.detach().double()).abs().max().item()
        if epoch_secs is not None:
            epoch_secs.append(time.perf_counter() - start_epoch)
    return loss_value


def checkpoint(out_dir):
    torch.manual_seed(1)
    d_q, d_feat, hidden, lift_dim, horizon = 3, 2, [16], 6, 5
    d_xi = d_q + d_feat
    # A smooth toy system: rotations of the state, so there is something to learn.
    t = torch.arange(40, dtype=torch.float32)
    seqs = []
    for k in range(6):
        phase = 0.3 * k
        cols = [torch.sin(0.1 * t + phase + j) for j in range(d_xi)]
        seqs.append(torch.stack(cols, dim=1))
    windows = torch.cat([s.unfold(0, horizon + 1, 1).permute(0, 2, 1) for s in seqs])
    model = Kubm(d_xi, hidden, lift_dim)
    loss = train(model, windows, epochs=20, batch_size=32, lr_lift=3e-3, lr_koopman=3e-4, eig=False)
    os.makedirs(out_dir, exist_ok=True)
    save_file({k: v.detach().contiguous() for k, v in model.state_dict().items()}, os.path.join(out_dir, "kubm.safetensors"))
    meta = {
        "format": 1, "kubm_version": "pytorch " + torch.__version__, "seed": 1, "features": "external",
        "kubm": {"hidden": hidden, "lift_dim": lift_dim, "horizon": horizon, "lr_lift": 3e-3, "lr_koopman": 3e-4,
                 "separate_koopman_lr": True, "identity_init": True, "clip_grad_norm": 1.0,
                 "stop_gradient_targets": False, "epochs": 20, "batch_size": 32},
        "flow_ae": None, "d_q": d_q, "d_feat": d_feat, "d_goal": 0, "d_xi": d_xi, "d_z": d_xi + lift_dim,
        "scale": 1.0, "image_width_px": None, "image_height_px": None,
        "joint_names": [f"j{i}" for i in range(d_q)], "task": "toy", "dt_secs": 0.1,
        "trained_on": ["kubm_torch.py checkpoint"], "command": "python3 kubm_torch.py checkpoint",
        "epochs_done": 20, "final_train_loss": loss, "final_val_loss": None,
    }
    with open(os.path.join(out_dir, "model.json"), "w") as f:
        json.dump(meta, f, indent=2)
    with torch.no_grad():
        xi0 = seqs[0][0]
        z = model.latent(xi0[None])[0]
        actions, features = [], []
        for _ in range(30):
            z = model.koopman(z)
            actions.append(z[:d_q].clone())
            features.append(z[d_q:d_xi].clone())
    save_file({"xi0": xi0.contiguous(), "actions": torch.stack(actions), "features": torch.stack(features)},
              os.path.join(out_dir, "plan.safetensors"))
    print(f"trained to loss {loss:.5f}; wrote {out_dir}")


def bench(args):
    torch.set_num_threads(args.threads)
    w = load_file(args.windows)
    windows = w["windows"].float()
    meta = json.loads(open(args.windows + ".json").read())
    model = Kubm(windows.shape[2], meta["hidden"], meta["lift_dim"])
    fast = args.loss != "loop"
    epoch_secs = []
    start = time.perf_counter()
    loss = train(model, windows, args.epochs, args.batch_size, seed=args.seed, loss_form=args.loss,
                 fast_optim=fast, epoch_secs=epoch_secs)
    secs = time.perf_counter() - start
    print(json.dumps({"secs": secs, "epoch_secs": epoch_secs, "final_loss": loss,
                      "threads": torch.get_num_threads(), "torch": torch.__version__,
                      "windows": list(windows.shape), "loss": args.loss}))


def main():
    p = argparse.ArgumentParser()
    sub = p.add_subparsers(dest="cmd", required=True)
    sub.add_parser("fixture").add_argument("out")
    sub.add_parser("checkpoint").add_argument("out_dir")
    b = sub.add_parser("bench")
    b.add_argument("--windows", required=True)
    b.add_argument("--epochs", type=int, default=5)
    b.add_argument("--batch-size", type=int, default=128)
    b.add_argument("--threads", type=int, default=2)
    b.add_argument("--seed", type=int, default=0)
    b.add_argument("--loss", choices=sorted(LOSSES), default="stacked",
                   help="loop: the loss as written, per-step sums, default Adam; stacked / powers: "
                        "the same loss batched, with fused Adam; compiled: stacked under torch.compile")
    a = p.parse_args()
    {"fixture": lambda: fixture(a.out), "checkpoint": lambda: checkpoint(a.out_dir), "bench": lambda: bench(a)}[a.cmd]()


if __name__ == "__main__":
    main()
