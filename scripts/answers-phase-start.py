#!/usr/bin/env python3
"""Builds a run folder at an earlier run's answers-phase start, so an answers-phase recipe (its
length, --answer-cell-weight) can be tried or shipped without redoing stage 0 and stage 1, which
never read those flags (ARCHITECTURE.md, "which checkpoint a stage-1 resume needs").

usage: scripts/answers-phase-start.py RUN AUX_CHECKPOINT OUT STEPS [CELL_WEIGHT]
  RUN             a finished `avery train --out` folder with an answers phase: its
                  answers-start.safetensors (the weights at the phase's start) and state.json
  AUX_CHECKPOINT  a checkpoint.safetensors taken at the answers phase's start (step 0) of a run with the same stage 0
                  (the aux.* heads at the phase's start; the final checkpoint's are trained further)
  OUT             the new folder (must not exist), at the answers phase (7, or 8 after a
                  mask phase), step 0, with RUN's configuration,
                  --answer-steps STEPS and --answer-cell-weight CELL_WEIGHT (default 1), and
                  RUN's losses before the phase. Resume it with RUN's command and those flags.
"""
import json
import os
import shutil
import sys

from safetensors_io import load, save


def main():
    if len(sys.argv) not in (5, 6):
        sys.exit(__doc__)
    run, aux_checkpoint, out, steps = sys.argv[1], sys.argv[2], sys.argv[3], int(sys.argv[4])
    weight = float(sys.argv[5]) if len(sys.argv) == 6 else 1.0
    state = json.load(open(os.path.join(run, "state.json")))
    if not state["config"].get("answer_steps"):
        sys.exit(f"{run} has no answers phase")
    start, _ = load(os.path.join(run, "answers-start.safetensors"))
    aux, meta = load(aux_checkpoint)
    aux = {k: v for k, v in aux.items() if k.startswith("aux.")}
    if not aux:
        sys.exit(f"{aux_checkpoint} has no aux.* heads")
    os.makedirs(out)
    save(os.path.join(out, "checkpoint.safetensors"), {**start, **aux}, meta)
    shutil.copy(os.path.join(run, "answers-start.safetensors"), out)
    state["losses"] = [l for l in state["losses"] if l[0] != "answers"]
    # Stage 0, the mask phase if the run has one, then two phases per tier.
    answers = 1 + (1 if state["config"].get("mask_steps") else 0) + 2 * len(state["model"]["tiers"])
    state["phase"], state["step"], state["optimizer_t"] = answers, 0, 0
    state["config"]["answer_steps"] = steps
    state["config"].pop("answer_cell_weight", None)
    if weight != 1.0:
        state["config"]["answer_cell_weight"] = weight
    json.dump(state, open(os.path.join(out, "state.json"), "w"))
    print(f"{out}: {len(start) + len(aux)} tensors, {len(state['losses'])} losses before the answers phase; resume with --answer-steps {steps}" + (f" --answer-cell-weight {weight:g}" if weight != 1.0 else ""))


main()
