#!/usr/bin/env python3
"""A scripted expert's success rate, stepped directly, without a client.

The bridge records demonstrations in real time (`kubm bridge record`, 4-40 s
per episode); choosing an expert's settings needs hundreds of episodes. This
steps the same robot driver and expert as fast as MuJoCo runs, with each
target passed through the bridge's own last line (`kubm_bridge.last_line`:
the speed limit from the last command and the position limits), so a rate
measured here is the rate `kubm bridge record` then measures on the same seeds.

    MUJOCO_GL=egl python3 bridges/adroit/check_expert.py --task door --seeds 0-49
    MUJOCO_GL=egl python3 bridges/adroit/check_expert.py --task door --seeds 1000-1029 --perturb object@30

With `--mean-of A-B` it steps instead the per-step mean of the commands the expert
gives on seeds A-B (its demonstrations' train split, e.g. 0-39 of `kubm bridge
record --episodes 50 --test-fraction 0.2`), sent open loop on `--seeds`: the "mean
of the training commands" baseline, without the client's plan checks (`kubm bridge
eval --mean-of` refuses a mean whose jerk leaves the limits).
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, "..", "python"))
sys.path.insert(0, HERE)

import kubm_bridge  # noqa: E402
from adroit_bridge import AdroitRobot  # noqa: E402
from experts import EXPERTS  # noqa: E402


def seed_range(text: str, flag: str = "--seeds") -> range:
    """`A-B` (both included) or a single seed, given to `flag`."""
    try:
        a, _, b = text.partition("-")
        lo, hi = int(a), int(b or a)
    except ValueError:
        raise SystemExit(f"{flag} {text}: expected A-B or one seed, whole numbers") from None
    if lo < 0 or hi < lo:
        raise SystemExit(f"{flag} {text}: expected 0 <= A <= B")
    return range(lo, hi + 1)


def perturbation(text: str | None) -> list[dict]:
    """`object@T` or `goal@T`, as the bridge's Reset carries them."""
    if not text:
        return []
    kind, _, tick = text.partition("@")
    if kind not in ("object", "goal") or not tick.isdigit():
        raise SystemExit(f"--perturb {text}: expected object@T or goal@T with T a tick")
    return [dict(kind=kind, tick=int(tick))]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--task", default="door", help=f"one of {', '.join(EXPERTS)}")
    ap.add_argument("--seeds", default="0-49", help="reset seeds, A-B (both included)")
    ap.add_argument("--perturb", help="object@T or goal@T")
    ap.add_argument("--no-limit", action="store_true", help="send the expert's targets as they are")
    ap.add_argument("--mean-of", help="step the per-step mean of the expert's commands on these seeds (A-B) instead")
    args = ap.parse_args(argv)
    if args.task not in EXPERTS:
        raise SystemExit(f"--task {args.task}: expected one with a scripted expert: {', '.join(EXPERTS)}")
    seeds, perturb = seed_range(args.seeds), perturbation(args.perturb)
    mean_seeds = seed_range(args.mean_of, "--mean-of") if args.mean_of else None
    robot = AdroitRobot(args.task, frame_size=0, n_points=16)
    dt = robot.u.dt
    t0 = time.monotonic()

    def episode(seed, perturbations, command):
        """Commands sent in one episode; `command(tick)` gives each target."""
        try:
            robot.reset(seed, perturbations)
        except ValueError as e:
            raise SystemExit(f"--perturb {args.perturb}: {e}") from None
        last, sent = list(robot.initial_command()), []
        while not robot.task_over():
            target = command(len(sent))
            last = list(target) if args.no_limit else kubm_bridge.last_line(target, last, robot.limits, dt)
            robot.command(last)
            sent.append(last)
        return sent

    expert = lambda _tick: robot.expert_command()  # noqa: E731
    policy, what = expert, f"{args.task} expert"
    if mean_seeds is not None:
        mean = np.mean([episode(s, [], expert) for s in mean_seeds], axis=0)
        policy = lambda tick: list(mean[min(tick, len(mean) - 1)])  # noqa: E731
        what = f"mean of the {args.task} expert's commands on seeds {mean_seeds.start}-{mean_seeds.stop - 1}"
    failed = []
    for seed in seeds:
        episode(seed, perturb, policy)
        if not robot.episode_success():
            failed.append(seed)
    n = len(seeds)
    print(
        f"{what}: {n - len(failed)}/{n} episodes succeed (seeds {seeds.start}-{seeds.stop - 1}"
        f"{', ' + args.perturb if args.perturb else ''}{', no speed limit' if args.no_limit else ''}; "
        f"failed: {', '.join(map(str, failed)) or 'none'}; {time.monotonic() - t0:.0f} s)"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
