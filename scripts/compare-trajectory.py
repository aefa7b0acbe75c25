#!/usr/bin/env python3
"""Tells whether two training runs follow the same trajectory: the per-step losses of one run
against another's, bit for bit, for the steps both have. A run on a new machine can be checked
against a recorded one after a few minutes instead of after the whole recipe.

usage: scripts/compare-trajectory.py A B
  A, B  each an `avery train --out` folder (its state.json, which keeps every step's loss), a
        trace file with the same "config" and "losses" fields (train/traces/*.json), or the model
        card (model/weights/avery-tiny.card.json, whose "stage0_trace" `update-card.py` keeps)

Exit status: 0 when every common step's loss is equal, 1 when they differ, 2 on bad input.
"""
import json
import os
import sys


def load(path):
    """The run's configuration and its losses keyed by (phase, step), in the order they were kept."""
    file = os.path.join(path, "state.json") if os.path.isdir(path) else path
    try:
        data = json.load(open(file))
        if "train_config" in data:  # the model card: its run's first stage-0 steps
            if not data.get("stage0_trace"):
                print(f"error: {file}: this card keeps no stage0_trace (update-card.py records one from the run's state.json)", file=sys.stderr)
                sys.exit(2)
            # A card of a run from a finished model (`--from`) keeps its base's stage 0.
            return data.get("base_train_config", data["train_config"]), {(phase, step): loss for phase, step, loss in data["stage0_trace"]}
        return data["config"], {(phase, step): loss for phase, step, loss in data["losses"]}
    except (OSError, ValueError, KeyError, TypeError) as e:
        print(f"error: {file}: not a run's state.json or a trace file ({e})", file=sys.stderr)
        sys.exit(2)


if len(sys.argv) != 3:
    print(__doc__, file=sys.stderr)
    sys.exit(2)
(cfg_a, a), (cfg_b, b) = load(sys.argv[1]), load(sys.argv[2])
# checkpoint_every and eval_scenes do not change a step's loss.
ignored = {"checkpoint_every", "eval_scenes"}
flags = sorted(k for k in set(cfg_a) | set(cfg_b) if k not in ignored and cfg_a.get(k) != cfg_b.get(k))
if flags:
    print("the runs' configurations differ in: " + ", ".join(flags) + " (their losses are compared anyway)")
# In training order (A's, as its losses were kept), so the first difference is the earliest step.
common = [k for k in a if k in b]
if not common:
    print("error: the runs have no step in common", file=sys.stderr)
    sys.exit(2)
for key in common:
    if a[key] != b[key]:
        print(f"different trajectories: first differ at {key[0]} step {key[1]}: {a[key]!r} against {b[key]!r} ({len(common)} steps in common)")
        sys.exit(1)
print(f"same trajectory: equal losses at all {len(common)} steps in common")
