#!/usr/bin/env python3
"""Builds a run folder at the end of an earlier run's stage 0, at the start of a mask phase, so a
recipe that changes only what comes after stage 0 (a mask phase, a refining convolution in the
decoder, stage 1, the answers phase) can be tried or shipped without redoing stage 0, which never
reads those settings (ARCHITECTURE.md, "which checkpoint a stage-1 resume needs").

usage: scripts/mask-phase-start.py RUN AUX_CHECKPOINT OUT MASK_STEPS MASK_LR REFINE_KERNEL [FIELD=VALUE ...]
  RUN             a finished `avery train --out` folder with an answers phase: its
                  answers-start.safetensors holds its stage-0 weights (stage 1 only changes the
                  bottlenecks, which each tier's distillation starts afresh) and its state.json
                  the configuration and stage-0 losses
  AUX_CHECKPOINT  a checkpoint.safetensors taken after stage 0 and before the answers phase of a
                  run with the same stage 0 (its aux.* heads as stage 0 left them)
  OUT             the new folder (must not exist), at phase 1 (the mask phase), step 0
  MASK_STEPS, MASK_LR   the mask phase (--mask-steps, --mask-lr)
  REFINE_KERNEL   the decoder's refining convolution (the model's refine_kernel; 0: none). Its
                  kernel and bias start at zero, as a fresh run's do.
  FIELD=VALUE     other training fields to set, as JSON values (e.g. answer_cell_weight=20)
Resume OUT with the run's command plus the flags that match.
"""
import json
import os
import sys

from safetensors_io import load, save


def zeros(shape):
    n = 1
    for d in shape:
        n *= d
    return ("F32", list(shape), b"\0" * (4 * n))


def main():
    if len(sys.argv) < 7:
        sys.exit(__doc__)
    run, aux_checkpoint, out = sys.argv[1], sys.argv[2], sys.argv[3]
    mask_steps, mask_lr, refine = int(sys.argv[4]), float(sys.argv[5]), int(sys.argv[6])
    state = json.load(open(os.path.join(run, "state.json")))
    start, _ = load(os.path.join(run, "answers-start.safetensors"))
    aux, meta = load(aux_checkpoint)
    aux = {k: v for k, v in aux.items() if k.startswith("aux.")}
    if not aux:
        sys.exit(f"{aux_checkpoint} has no aux.* heads")
    tensors = {**start, **aux}
    model = state["model"]
    if refine:
        # The second upscaling's channels: the refining convolution maps them to themselves.
        up2 = model["decoder"]["upscale_channels"][1]
        tensors["mask_decoder.output_refine.weight"] = zeros((up2, up2, refine, refine))
        tensors["mask_decoder.output_refine.bias"] = zeros((up2,))
        model["decoder"]["refine_kernel"] = refine
    config = state["config"]
    config["mask_steps"], config["mask_lr"] = mask_steps, mask_lr
    for field in sys.argv[7:]:
        key, value = field.split("=", 1)
        config[key] = json.loads(value)
    os.makedirs(out)
    save(os.path.join(out, "checkpoint.safetensors"), tensors, meta)
    state["losses"] = [l for l in state["losses"] if l[0] == "stage0"]
    state["phase"], state["step"], state["optimizer_t"] = 1, 0, 0
    json.dump(state, open(os.path.join(out, "state.json"), "w"))
    print(f"{out}: {len(tensors)} tensors, {len(state['losses'])} stage-0 losses; resume with --mask-steps {mask_steps} --mask-lr {mask_lr:g}")


main()
