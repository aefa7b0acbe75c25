#!/usr/bin/env python3
"""Regenerates the model card (model/weights/avery-tiny.card.json and README.md) from a finished
training run, so that no number in the card is typed in.

usage: scripts/update-card.py RUN_DIR SLICE_JSON "COMMAND" VERSION [FULL_EVAL_JSON [PRIOR_SECONDS "PRIOR_NOTE"]]
  RUN_DIR     the `avery train --out` folder (its train-report.json)
  SLICE_JSON  `avery eval --scenes 20 --json` of the shipped weights (the verification slice)
  COMMAND     the exact training command
  VERSION     a label such as v2
  FULL_EVAL_JSON  optional: `avery eval --scenes N --json` of the shipped weights, with the
              per-subject and per-kind breakdowns; it becomes the card's evaluation (on the run's
              slice its numbers must equal the run's; a larger slice, as the LUT uses, is allowed)
  PRIOR_SECONDS, PRIOR_NOTE  optional: when RUN_DIR resumed an earlier invocation of the same
              command, the seconds that invocation spent and what it was; they are added to the
              run's time and stated in the card

The previous card's evaluation moves to `history`, so earlier runs stay on record.

   or: scripts/update-card.py --re-evaluate SLICE_JSON FULL_JSON "NOTE" [--tiers-may-move]
  The same weights measured again after a change outside them (the wire's coding of the latent, say):
  every accuracy must equal the card's, and only the evaluation's other numbers (the latent bytes)
  and the verification slice are replaced, in the JSON and in the README's table; NOTE says why, in
  the card's `re_evaluations`. No history entry: the run is the same. With --tiers-may-move (a
  change to what a tier's packet carries, such as its CLIP features) the tiers' accuracies may
  move, and their values before are kept in the note; everything else must still be equal.

A run from a finished model (`avery train --from WEIGHTS`) must start from the weights of a run in
the previous card's chain (its first command's `--out` folder or a later one's); the card then
lists that chain up to that run, then this one (`command`, `base_train_config`, `from_runs`).
PRIOR_SECONDS is then the chain's time before this run.
"""
import json
import re
import sys


def tier_rows(e):
    """The README's table of paths, from an evaluation."""
    u = e["uncompressed"]
    rows = [f"| uncompressed split | 1.0 | | {u['giou']:.4f} | {u['ciou']:.4f} | {u['avg_iou']:.4f} | 98304 (f32) |"]
    for t in e["tiers"]:
        s = t["scores"]
        step = " (shared step)" if t.get("step") == "shared" else ""
        rows.append(f"| {t['name']} | {t['ratio']} | {t.get('levels') or 256}{step} | {s['giou']:.4f} | {s['ciou']:.4f} | {s['avg_iou']:.4f} | {t['latent_bytes_mean']:.0f} |")
    return rows


TABLE_HEAD = "| path | r | levels | gIoU | cIoU | Average IoU | latent bytes as sent |"


def accuracies(e):
    """Every accuracy of an evaluation, flattened with its path, for comparing two of them."""
    out = {}
    def walk(x, path):
        if isinstance(x, dict):
            for k, v in x.items():
                walk(v, f"{path}.{k}")
        elif isinstance(x, list):
            for i, v in enumerate(x):
                walk(v, f"{path}[{i}]")
        elif isinstance(x, float) and "bytes" not in path:
            out[path] = x
    walk(e, "")
    return out


if sys.argv[1:2] == ["--re-evaluate"]:
    slice_path, full_path, note = sys.argv[2:5]
    tiers_may_move = sys.argv[5:6] == ["--tiers-may-move"]
    card_path = "model/weights/avery-tiny.card.json"
    card = json.load(open(card_path))
    sl, full = json.load(open(slice_path)), json.load(open(full_path))
    for old, new, what in [(card["eval"], full, "evaluation"), (card["verify_slice"], sl, "verification slice")]:
        assert old["scenes"] == new["scenes"], f"the {what} covers {new['scenes']} scenes, the card's {old['scenes']}"
        a, b = accuracies(old), accuracies(new)
        assert a.keys() == b.keys(), f"the {what} has other fields than the card's"
        moved = [k for k in a if abs(a[k] - b[k]) > 1e-9 and not (tiers_may_move and k.startswith(".tiers["))]
        assert not moved, f"the {what}'s accuracies moved (other weights?): {moved[:5]}"
    entry = {"note": note, "latent_bytes_mean_before": [t["latent_bytes_mean"] for t in card["eval"]["tiers"]]}
    if tiers_may_move:
        entry["tiers_avg_iou_before"] = [t["scores"]["avg_iou"] for t in card["eval"]["tiers"]]
    card.setdefault("re_evaluations", []).append(entry)
    card["eval"], card["verify_slice"] = full, sl
    json.dump(card, open(card_path, "w"), indent=2)
    readme = open("model/weights/README.md").read()
    table = re.compile(r"\| path \| r \| levels .*?\n\|---.*?\n((?:\|.*\n)+)")
    assert table.search(readme), "no table of paths in the README"
    readme = table.sub(lambda m: TABLE_HEAD + "\n|---|---|---|---|---|---|---|\n" + "\n".join(tier_rows(full)) + "\n", readme, count=1)
    open("model/weights/README.md", "w").write(readme)
    print("card re-evaluated:", [round(t["latent_bytes_mean"]) for t in full["tiers"]])
    sys.exit(0)

if len(sys.argv) < 5:
    sys.exit("usage: scripts/update-card.py RUN_DIR SLICE_JSON \"COMMAND\" VERSION [FULL_EVAL_JSON [PRIOR_SECONDS \"PRIOR_NOTE\"]] (see the file's docstring)")
run, slice_path, cmd, version = sys.argv[1:5]
rep = json.load(open(f"{run}/train-report.json"))
card_path = "model/weights/avery-tiny.card.json"
old = json.load(open(card_path))
sl = json.load(open(slice_path))
cfg = rep["config"]
# A run from a finished model (`avery train --from`) trains the answers phase and the every-path
# mask phase only. Its card describes a chain: the from-scratch run (`base_train_config`), then each
# `--from` run in order (`from_runs`), each starting from the weights the one before wrote. The new
# run joins the chain after the run whose weights it starts from (replacing any after that one).
# The command from scratch is every command of the chain joined by `&&`.
def out_weights(command):
    """The weights file an `avery train` command writes (its `--out` folder's)."""
    words = command.split()
    return f"{words[words.index('--out') + 1]}/avery-tiny.safetensors"


def old_chain(old):
    """The previous card's base command and config and its `--from` runs."""
    if not old.get("base_train_config"):
        return old["command"], old["train_config"], []
    commands = old["command"].split(" && ")
    runs = old.get("from_runs") or [{
        # Cards before `from_runs` held one `--from` run, its losses marked " (--from)".
        "config": old["train_config"],
        "command": commands[1],
        "seconds": old["train_seconds_parts"]["this_invocation"],
        "final_losses": [[n[: -len(" (--from)")], l] for n, l in old["final_losses"] if n.endswith(" (--from)")],
    }]
    return commands[0], old["base_train_config"], runs


tuned = cfg if cfg.get("from") else None
from_runs = []
if tuned:
    base_cmd, cfg, chain = old_chain(old)
    outputs = [out_weights(base_cmd)] + [out_weights(r["command"]) for r in chain]
    assert tuned["from"] in outputs, f"{tuned['from']} is none of the chain's weights ({', '.join(outputs)})"
    from_runs = chain[: outputs.index(tuned["from"])] + [{"config": tuned, "command": cmd, "seconds": rep["seconds"], "final_losses": rep["final_losses"]}]
    cmd = " && ".join([base_cmd] + [r["command"] for r in from_runs])
    base_losses = [l for l in old["final_losses"] if "(--from" not in l[0]]
# `later_batch` (left out of a configuration at 0: the same) is the batch of every phase after stage 0.
later_batch = cfg.get("later_batch") or cfg["batch"]
later_note = f" (stage 0; {later_batch} in every later phase)" if later_batch != cfg["batch"] else ""
cell_weight = cfg.get("answer_cell_weight", 1.0)  # left out of the run's configuration at 1
cell_prefix = "" if cell_weight == 1.0 else f"{cell_weight:g} * "
cell_term = "the per-cell Context loss" if cell_weight == 1.0 else f"{cell_weight:g} times the per-cell Context loss"
# The decoder's refining convolution is part of the model's configuration, kept in the run's state.
refine = json.load(open(f"{run}/state.json"))["model"]["decoder"].get("refine_kernel", 0)
refine_note = f" and a {refine}x{refine} residual convolution over them at the mask's resolution" if refine else ""
mask_note = (
    f"\n- Mask phase ({cfg['mask_steps']} steps, lr {cfg['mask_lr']:g}): the mask decoder"
    + (f" (with its {refine}x{refine} refining convolution, which starts at zero and trains only here)" if refine else "")
    + " and the\n  shared encoder tail after the split's first block (blocks 2-3 and the neck) train on the mask loss and the\n"
    "  IoU-head MSE; the encoder's head, the split's first block and the Context path are frozen."
    if cfg.get("mask_steps")
    else ""
)
prior_seconds = float(sys.argv[6]) if len(sys.argv) > 6 else 0.0
prior_note = sys.argv[7] if len(sys.argv) > 7 else ""
total_seconds = rep["seconds"] + prior_seconds
e = rep["eval"]
if len(sys.argv) > 5:
    full = json.load(open(sys.argv[5]))
    if full["scenes"] == e["scenes"]:
        assert abs(full["uncompressed"]["avg_iou"] - e["uncompressed"]["avg_iou"]) < 1e-9, "full eval disagrees with the run"
        assert abs(full["answer_accuracy"] - e["answer_accuracy"]) < 1e-9, "full eval disagrees with the run"
    else:
        assert full["scenes"] > e["scenes"], "the card's evaluation must not be smaller than the run's"
    e = full
u = e["uncompressed"]
target_iou, target_answers = 0.75, 0.85
met = u["avg_iou"] >= target_iou and e["answer_accuracy"] >= target_answers

def weights_text(c):
    """A run's path weights, as text."""
    named = dict(c.get("mask_paths_weights") or [])
    return ", ".join(f"{p.replace(chr(95), chr(32))} {named.get(p, 1)}" for p in ["uncompressed"] + [t["name"] for t in e["tiers"]])


def draws_text(c, phase):
    """The prompts per scene a phase draws when they are not the run's `per_scene` (left out of a
    configuration at 0), as text after a comma; empty otherwise."""
    per = c.get("per_scene", 1)
    if phase == "answers":
        r, q = c.get("answer_requests") or per, c.get("answer_questions") or per
        return "" if (r, q) == (per, per) else f", each scene giving it {r} Insight request{'s' if r != 1 else ''} (for the `<SEG>` MSE) and up to {q} Context questions"
    r = c.get("mask_paths_requests") or per
    return "" if r == per else f", up to {r} Insight requests per scene"


def path_weights_text(c):
    """The every-path phase's path weights, as text after a comma; empty at equal weights."""
    return f", each turn's batches weighed by path ({weights_text(c)}), interleaved" if c.get("mask_paths_weights") else ""


def from_run_text(c):
    """What one `--from` run trains, as text."""
    batch = c.get("later_batch") or c["batch"]
    return ", then ".join(from_run_parts(c)) + (f", at batch {batch}" if batch != cfg["batch"] else "")


def from_run_parts(c):
    """What one `--from` run trains, phase by phase."""
    parts = []
    if c.get("answer_steps"):
        parts.append(
            f"{c['answer_steps']} steps of the answers phase, lr {c['answer_lr']:g}, {c.get('answer_cell_weight', 1.0):g} times the per-cell Context loss, "
            f"{c['answer_seg_weight']:g} times the `<SEG>` MSE to the weights it starts from (the auxiliary Context head, which a shipped model does not hold, from its seeded start)"
            + draws_text(c, "answers")
        )
    if c.get("mask_paths_steps"):
        parts.append(f"{c['mask_paths_steps']} steps of the every-path mask phase, lr {c['mask_paths_lr']:g}, each turn's batches weighed by path ({weights_text(c)}), interleaved" + draws_text(c, "mask_paths"))
    return parts


def from_losses(k, losses):
    """A `--from` run's losses, named after their place in the chain."""
    mark = " (--from)" if k == 0 else f" (--from {k + 1})"
    return [[f"{n}{mark}", l] for n, l in losses]


def breakdown(e):
    """Per-subject masks and per-kind answers, when the evaluation has them."""
    out = ""
    if e.get("by_subject"):
        out += "\n### Uncompressed masks by subject\n\n| subject | requests | gIoU | cIoU | Average IoU |\n|---|---|---|---|---|\n"
        for r in e["by_subject"]:
            sc = r["scores"]
            out += f"| {r['subject']} | {sc['samples']} | {sc['giou']:.4f} | {sc['ciou']:.4f} | {sc['avg_iou']:.4f} |\n"
    if e.get("answers_by_kind"):
        out += "\n### Answers by question kind\n\n| kind | questions | accuracy |\n|---|---|---|\n"
        for r in e["answers_by_kind"]:
            out += f"| {r['kind']} | {r['questions']} | {r['accuracy']:.4f} |\n"
    return out


def stage0_trace(run, steps=500):
    """The run's stage-0 losses up to `steps`, from its state.json (kept by `avery train`)."""
    try:
        losses = json.load(open(f"{run}/state.json"))["losses"]
    except (OSError, ValueError, KeyError):
        return []
    return [l for l in losses if l[0] == "stage0" and l[1] <= steps]


history = old.get("history", [])
if old.get("eval"):
    history.insert(0, {
        "version": old.get("version", "v1"),
        "command": old.get("command"),
        "train_seconds": old.get("train_seconds"),
        "avg_iou": old["eval"]["uncompressed"]["avg_iou"],
        "tiers_avg_iou": [t["scores"]["avg_iou"] for t in old["eval"]["tiers"]],
        "answer_accuracy": old["eval"]["answer_accuracy"],
        "reproductions": old.get("reproductions", []),
    })

card = {
    "model": "avery-tiny",
    "version": version,
    "weights": "model/weights/avery-tiny.safetensors (f16)",
    "status": ("meets" if met else "below") + f" the issue's targets (Average IoU >= {target_iou}, answer accuracy >= {target_answers})",
    "data": f"flood-synth train split, base seed {cfg['seed']}, scenes 0..{cfg['train_scenes']}, 128x128; each step {cfg['batch']} scenes{later_note} with up to {cfg.get('per_scene', 1)} Insight requests and {cfg.get('per_scene', 1)} Context questions each (the encoders run once per scene), plus dense labels of all 24 subject channels of every scene, drawn deterministically by step",
    "recipe": {
        "stage0": "all but bottlenecks: LISA mask loss (2*BCE + 0.5*Dice) + answer loss + IoU-head MSE + dense auxiliary losses (image embedding -> 64x64 labels of 24 channels; Context patch tokens -> per-cell labels); AdamW, warmup + cosine" + (f"; ends on the weights' moving average (decay {cfg['ema']})" if cfg.get("ema") else ""),
        **({"mask": f"{cfg['mask_steps']} steps: the mask decoder" + (f" with its {refine}x{refine} refining convolution (zero at the start; stage 0 trains the decoder without it)" if refine else "") + f" and the shared encoder tail after the split's first block on the mask loss + IoU-head MSE (encoder head, first tail block and Context path frozen), lr {cfg['mask_lr']:g}"} if cfg.get("mask_steps") else {}),
        "stage1": "per tier: initialise the bottleneck as the PCA projection of the split activation and the tier's own first tail block as a copy of the shared one, distill both (MSE to the split activation + to the unsplit image embedding, quantizer in the loop), then fine-tune the decoder and the tail block on the mask loss + the dense image loss",
        **({"mask_paths": f"{cfg['mask_paths_steps']} steps, last: the mask decoder and the shared encoder tail after the split's first block on the mask loss + IoU-head MSE of every path in turn (the uncompressed split, then each tier's restored latent through its own frozen bottleneck and tail block), lr {cfg['mask_paths_lr']:g}" + path_weights_text(cfg) + draws_text(cfg, "mask_paths")} if cfg.get("mask_paths_steps") else {}),
        **({"answers": f"{cfg['answer_steps']} steps: the Context encoder, text encoder and reasoner on the answer loss + {cell_prefix}the per-cell Context loss + {cfg['answer_seg_weight']:g} * MSE of each Insight request's <SEG> embedding to the phase's starting weights' (image encoder, decoder and bottlenecks frozen), lr {cfg['answer_lr']:g}" + draws_text(cfg, "answers")} if cfg.get("answer_steps") else {}),
        **({"from_runs": [f"then, from the weights before (`--from`): {from_run_text(r['config'])}" for r in from_runs]} if from_runs else {}),
    },
    "command": cmd,
    "train_cpu": rep.get("cpu", ""),
    "train_config": tuned or cfg,
    **({"base_train_config": cfg, "from_runs": from_runs} if tuned else {}),
    "train_seconds": total_seconds,
    "train_seconds_parts": {"this_invocation": rep["seconds"], "prior": prior_seconds, "prior_note": prior_note},
    "final_losses": (base_losses + [l for k, r in enumerate(from_runs) for l in from_losses(k, r["final_losses"])]) if tuned else rep["final_losses"],
    "eval": e,
    "train_report_eval": rep["eval"],
    "verify_slice": sl,
    "verify_command": old.get("verify_command", "cargo run --release --bin avery -- eval --scenes 20 --json"),
    "history": history,
    # The first stage-0 losses, so a run on another machine can tell within minutes whether it is
    # on this card's trajectory (`scripts/compare-trajectory.py`).
    "stage0_trace": old.get("stage0_trace", []) if tuned else stage0_trace(run),
}
# The issue also bounds each tier's loss against the uncompressed split at 5 points.
tier_losses = [(t["name"], (u["avg_iou"] - t["scores"]["avg_iou"]) * 100) for t in e["tiers"]]
card["tier_loss_points"] = {name: round(loss, 2) for name, loss in tier_losses}
json.dump(card, open(card_path, "w"), indent=2)

# A shared step: the widest channel of a frame spans the levels, the others the same step.
shared_note = ", one step for all of a frame's channels" if any(t.get("step") == "shared" for t in e["tiers"]) else ""

rows = tier_rows(e)

def steps_note(key, default):
    """Per-tier step counts that differ from the default, as text."""
    extra = cfg.get(key) or []
    return f" ({', '.join(f'{n} for {name.replace(chr(95), chr(32))}' for name, n in extra)})" if extra else ""
def earlier_reproductions(history):
    """The fresh runs recorded against the previous cards' recipes: the spread a newcomer should
    expect does not go away when the card moves on. Labels are relative to the card they were
    compared with, which is the one that held them."""
    out = ""
    for h in history:
        reps = h.get("reproductions") or []
        if not reps:
            continue
        out += f"\n## Reproductions of {h['version']}'s recipe (recorded on its card)\n\n| run | seed | time | Average IoU | tiers | answer accuracy | what differed |\n|---|---|---|---|---|---|---|\n"
        for r in reps:
            recipe = "" if r["same_recipe_as_card"] else " (same stage 0, other stage 1)" if r["same_stage0_as_card"] else " (other flags)"
            out += (f"| `{r['run']}`{recipe} | {r['seed']} | {r['train_seconds'] / 60:.1f} min | {r['avg_iou']:.4f} | "
                    + " / ".join(f"{x:.4f}" for x in r["tiers_avg_iou"])
                    + f" | {r['answer_accuracy']:.4f} | {r['note']} |\n")
        break  # the latest card that had any; older ones stay in the JSON
    return out


hist_rows = [
    f"| {h['version']} | {h['train_seconds'] / 60:.0f} min | {h['avg_iou']:.4f} | "
    + " / ".join(f"{x:.4f}" for x in h["tiers_avg_iou"])
    + f" | {h['answer_accuracy']:.4f} |"
    for h in history
    if h.get("train_seconds")
]
status = (
    f"**Status: meets the accuracy targets** (Average IoU >= {target_iou}, answer accuracy >= {target_answers})."
    if met
    else f"**Status: still below the targets** (Average IoU >= {target_iou}, answer accuracy >= {target_answers})."
)
over = [f"{name} loses {loss:.1f}" for name, loss in tier_losses if loss > 5.0]
if over:
    status += " Tiers over the 5-point loss limit against uncompressed: " + ", ".join(over) + " points."

if total_seconds > 3600:
    status += f" The run took {total_seconds / 60:.1f} min here, over the issue's 60 (see the command below)."
else:
    status += f" The run took {total_seconds / 60:.1f} min here, within the issue's 60"
    if not over:
        status += " and no tier loses over 5 points (" + " / ".join(f"{loss:.2f}" for _, loss in tier_losses) + ")"
    status += "."
answers_note = (
    f"\n- Answers ({cfg['answer_steps']} steps, lr {cfg['answer_lr']:g}): the Context encoder, text encoder and reasoner train on the\n"
    f"  answer loss and {cell_term}, plus {cfg['answer_seg_weight']:g} times the MSE between each Insight request's `<SEG>`\n"
    "  embedding and the one the phase's starting weights give; the image encoder, decoder and bottlenecks are frozen"
    + draws_text(cfg, "answers") + "."
    if cfg.get("answer_steps")
    else ""
)
mask_paths_note = (
    f"\n- Every path's masks, last ({cfg['mask_paths_steps']} steps, lr {cfg['mask_paths_lr']:g}): the mask decoder and the shared encoder\n"
    "  tail after the split's first block train on the mask loss and the IoU-head MSE, each step on one path in turn: the\n"
    "  uncompressed split, then each tier's latent as the server restores it (its bottleneck and own tail block frozen)"
    + path_weights_text(cfg) + draws_text(cfg, "mask_paths") + "."
    if cfg.get("mask_paths_steps")
    else ""
)
from_notes = "".join(f"\n- Then, from the weights above (command {k + 2}, `--from`): {from_run_text(r['config'])}." for k, r in enumerate(from_runs))
later_phases_note = f"\n- Every phase after stage 0 trains on batches of {later_batch} scenes (`--later-batch`), split into the same shards." if later_batch != cfg["batch"] else ""
ema_note = (f"; stage 0 ends on the exponential moving average of its weights (decay {cfg['ema']}), not the last step's" if cfg.get("ema") else "")
timing_note = (f": {prior_seconds / 60:.1f} min of {prior_note}, then {rep['seconds'] / 60:.1f} min " + ("for the last command" if tuned else "resuming it") if prior_seconds else "")
chain_note = (
    f"\nThe {len(from_runs) + 1} commands as one (each resumes its own run folder, so rerunning it goes on where it stopped;\n"
    "`RUNS_DIR` moves every folder together): `scripts/retrain.sh [RUNS_DIR]`.\n"
    if from_runs
    else ""
)
md = f"""# Model card: avery-tiny ({version})

The built-in model of AVERY mesh: SAM-style image encoder (128 px, 8 px patches, 4 blocks of width
96, split@1), CLIP-style context encoder (the 128 px frame through a convolutional stem to one token
per 16 px cell, 3 layers of width 64), word-level text encoder, fusion reasoner (the frame's
tokens a prefix that never sees the prompt, as in LISA's causal LLM) with a counting
readout, SAM-style mask decoder (16 upscaled channels{refine_note}), and one learned bottleneck per tier
(r = 0.25 / 0.10 / 0.05, its codes at the tier's own number of levels{shared_note}), each with its own copy of the first tail block. Shipped as f16
safetensors (`avery-tiny.safetensors`). Every number below was produced by the commands shown
(this file is written by `scripts/update-card.py` from the run's `train-report.json`) and is
re-checked by `cargo test -p avery-train --test shipped` and `avery lut verify`.

{status} Most flood-synth targets are small at 128 px (26-116 pixels on average for people,
vehicles, boats and debris; `cargo run --release -p flood-synth --example target_stats`).

## Data
{card['data']}. Scored on val scenes 0..{e['scenes']} (base seed 0).

## Recipe
- Stage 0 ({cfg['stage0_steps']} steps, batch {cfg['batch']} in {cfg.get('shards', 1)} parallel shard(s) whose gradients are averaged, up to {cfg.get('per_scene', 1)} requests and questions per scene): everything but
  the bottlenecks; LISA's mask loss (2*BCE + 0.5*Dice, stable BCE), the answer-head loss, an IoU-head
  MSE, and two training-only dense heads (not shipped): the image embedding predicts the 64x64 map of
  all 24 subject channels, the Context patch tokens their cell's labels. AdamW, lr {cfg['lr']}, warm-up then cosine{ema_note}.{later_phases_note}{mask_note}
- Stage 1 per tier: the bottleneck starts as the PCA projection of the split activation onto its
  kept channels (`train/src/pca.rs`) and its own tail block as a copy of the shared block 1; then
  {cfg['distill_steps']} steps{steps_note('tier_distill_steps', cfg['distill_steps'])} distill both (MSE to the split activation and to the unsplit image embedding,
  the tier's quantizer (its levels{' for the widest channel, one step for all' if shared_note else ' per channel'}) in the loop with a straight-through gradient, lr {cfg.get('lr_bottleneck', 0.001)}), then
  {cfg['finetune_steps']} steps{steps_note('tier_finetune_steps', cfg['finetune_steps'])} fine-tune the decoder and the tail block on the mask loss and the dense loss with
  everything else frozen (lr {cfg.get('lr_bottleneck', 0.001) * 0.3:g}). The tail blocks after the first are shared.{answers_note}{mask_paths_note}{from_notes}

Command ({total_seconds / 60:.1f} min on this 2-core machine{(' (' + rep['cpu'] + ')') if rep.get('cpu') else ''}{timing_note}):

```
{cmd}
```
{chain_note}
## Measured (val scenes 0..{e['scenes']}, {u['samples']} Insight requests, {e['answer_questions']} Context questions)

""" + TABLE_HEAD + """
|---|---|---|---|---|---|---|
""" + "\n".join(rows) + f"""

Everything is scored as a worker receives it: the Context features through the wire's 8-bit codes
(an Insight packet's at its tier's grid: whole for high_accuracy, CLIP patch tokens averaged in 2x2
blocks for balanced and 4x4 for high_throughput, `TierConfig::context_pool`), each tier's latent at
its own levels; answered as a worker answers, a sector summary as the counts the
reasoner gives when asked about each of its four subjects (`AveryModel::context_answers`). Context answer accuracy (key facts): {e['answer_accuracy']:.4f}. Intent (Context vs Insight) accuracy: {e['intent_accuracy']:.4f}.
""" + breakdown(e) + earlier_reproductions(history) + f"""
## Earlier runs (from the previous cards; each scored on its own card's slice)

| run | time | Average IoU | tiers | answer accuracy |
|---|---|---|---|---|
""" + "\n".join(hist_rows + ["| v0 | 65 min | 0.2295 | 0.2196 / 0.2107 / 0.1984 | 0.4253 |"]) + f"""

Re-check: `cargo run --release --bin avery -- eval --scenes {e['scenes']}` and `... lut verify`.
"""
open("model/weights/README.md", "w").write(md)
print("card updated:", u["avg_iou"], [t["scores"]["avg_iou"] for t in e["tiers"]], e["answer_accuracy"])
