#!/usr/bin/env python3
"""Keeps a copy of a training run's folder at the start of each phase, while it trains.

`avery train` keeps one rolling checkpoint, so once a phase has begun its start is gone. With a copy
taken at a phase's step 0, that phase and those after it can be rerun alone with another recipe
(train/EXPERIMENTS.md, "The next run (v29)"): copy it to a new folder and resume there.

usage: scripts/keep-phase-starts.py RUN [--every SECONDS]
  RUN      an `avery train --out` folder, being trained (it may not exist yet)
  --every  how often to look at RUN/state.json (default 5 s; every phase lasts minutes)

Writes RUN-phases/pN/ (checkpoint.safetensors, optimizer.safetensors, state.json, and
answers-start.safetensors once it exists) for each phase N seen at step 0, and a line per copy in
RUN-phases/log. Stops when RUN/train-report.json appears.
"""
import json
import os
import shutil
import sys
import time

FILES = ["checkpoint.safetensors", "optimizer.safetensors", "state.json", "answers-start.safetensors"]


def phase_at_start(run):
    """The phase RUN stands at the start of, or None (mid-phase, or state.json being rewritten)."""
    try:
        with open(os.path.join(run, "state.json")) as f:
            state = json.load(f)
    except (OSError, ValueError):
        return None
    return state["phase"] if state.get("step") == 0 else None


def copy_start(run, phase, out):
    """Copies RUN's files to OUT, then checks the state still says PHASE at step 0 (the trainer
    renames a new checkpoint into place, so a copy that raced a write is retried next time)."""
    tmp = out + ".tmp"
    shutil.rmtree(tmp, ignore_errors=True)
    os.makedirs(tmp)
    for name in FILES:
        src = os.path.join(run, name)
        if os.path.exists(src):
            shutil.copy2(src, tmp)
    if phase_at_start(run) != phase:
        shutil.rmtree(tmp)
        return False
    os.replace(tmp, out)
    return True


def main():
    args = sys.argv[1:]
    if not args or args[0].startswith("-"):
        sys.exit(__doc__)
    run = args[0].rstrip("/")
    every = 5.0
    if "--every" in args:
        every = float(args[args.index("--every") + 1])
    phases = run + "-phases"
    os.makedirs(phases, exist_ok=True)
    while not os.path.exists(os.path.join(run, "train-report.json")):
        phase = phase_at_start(run)
        out = os.path.join(phases, f"p{phase}")
        if phase is not None and not os.path.exists(out) and copy_start(run, phase, out):
            with open(os.path.join(phases, "log"), "a") as log:
                log.write(f"{time.strftime('%H:%M:%S')} phase {phase} at step 0 copied to {out}\n")
        time.sleep(every)


if __name__ == "__main__":
    main()
