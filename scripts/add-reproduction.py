#!/usr/bin/env python3
"""Records on the model card a fresh run of the card's recipe: what it took and what it scored, next
to the shipped numbers, so a newcomer knows the spread to expect. Nothing is typed in: the numbers
come from the run's train-report.json and an `avery eval` of its weights.

usage: scripts/add-reproduction.py RUN_DIR FULL_EVAL_JSON "NOTE" [PRIOR_SECONDS]
  RUN_DIR         the reproduction's `avery train --out` folder (its train-report.json)
  FULL_EVAL_JSON  `avery eval --weights RUN_DIR/avery-tiny.safetensors --scenes N --json`, N the
                  card's evaluation size
  NOTE            what differed (machine, seed, code), in a sentence
  PRIOR_SECONDS   optional: when RUN_DIR resumed an earlier invocation (say, another run's stage 0
                  at phase 1), the seconds that invocation spent; they are added to the time

Re-running with the same RUN_DIR replaces its entry. The card's README gets a "Reproductions"
section, rewritten from the card's JSON each time.
"""
import json
import sys

run, eval_path, note = sys.argv[1:4]
prior_seconds = float(sys.argv[4]) if len(sys.argv) > 4 else 0.0
card_path, readme_path = "model/weights/avery-tiny.card.json", "model/weights/README.md"
card = json.load(open(card_path))
rep = json.load(open(f"{run}/train-report.json"))
ev = json.load(open(eval_path))
shipped = card["eval"]
assert ev["scenes"] == shipped["scenes"] and ev["split"] == shipped["split"], "score the reproduction on the card's slice"

STAGE0 = ("batch", "stage0_steps", "lr", "weight_decay", "warmup", "train_scenes", "per_scene", "shards", "ema", "mask_loss")

def knobs(cfg, keys=None):
    """The recipe's flags (all, or `keys`) without the seed, which the table shows on its own."""
    return {k: v for k, v in cfg.items() if k != "seed" and (keys is None or k in keys)}

def levels(e):
    """The tiers' quantization levels an evaluation scored (a stage-1 setting of the model's configuration)."""
    return [(t["name"], t.get("levels")) for t in e["tiers"]]

entry = {
    "run": run,
    "note": note,
    "seed": rep["config"]["seed"],
    "same_recipe_as_card": knobs(rep["config"]) == knobs(card["train_config"]) and levels(ev) == levels(shipped),
    # A card of a run from a finished model (`--from`) keeps its base's stage 0.
    "same_stage0_as_card": knobs(rep["config"], STAGE0) == knobs(card.get("base_train_config", card["train_config"]), STAGE0),
    "train_seconds": rep["seconds"] + prior_seconds,
    "train_seconds_parts": {"this_invocation": rep["seconds"], "prior": prior_seconds},
    "cpu": rep.get("cpu", ""),
    "final_losses": rep["final_losses"],
    "avg_iou": ev["uncompressed"]["avg_iou"],
    "tiers_avg_iou": [t["scores"]["avg_iou"] for t in ev["tiers"]],
    "answer_accuracy": ev["answer_accuracy"],
}
entries = [r for r in card.get("reproductions", []) if r["run"] != run] + [entry]
card["reproductions"] = entries
json.dump(card, open(card_path, "w"), indent=2)

u = shipped["uncompressed"]["avg_iou"]
rows = [f"| shipped ({card['version']}) | {card['train_config']['seed']} | {card['train_seconds'] / 60:.1f} min | {u:.4f} | "
        + " / ".join(f"{t['scores']['avg_iou']:.4f}" for t in shipped["tiers"])
        + f" | {shipped['answer_accuracy']:.4f} | |"]
for r in entries:
    recipe = "" if r["same_recipe_as_card"] else " (same stage 0, other stage 1)" if r["same_stage0_as_card"] else " (other flags)"
    rows.append(f"| `{r['run']}`{recipe} | {r['seed']} | {r['train_seconds'] / 60:.1f} min | {r['avg_iou']:.4f} | "
                + " / ".join(f"{x:.4f}" for x in r["tiers_avg_iou"])
                + f" | {r['answer_accuracy']:.4f} | {r['note']} |")
section = f"""## Reproductions (fresh runs of this recipe, written by `scripts/add-reproduction.py`)

| run | seed | time | Average IoU | tiers | answer accuracy | what differed |
|---|---|---|---|---|---|---|
""" + "\n".join(rows) + "\n\n"

md = open(readme_path).read()
start = md.find("## Reproductions (")
if start >= 0:
    end = md.find("\n## ", start + 1)
    md = md[:start] + md[end + 1:]
# This card's own reproductions come before those of earlier cards' recipes (`update-card.py`).
at = md.find("## Reproductions of ")
at = at if at >= 0 else md.find("## Earlier runs")
md = md[:at] + section + md[at:] if at >= 0 else md + "\n" + section
open(readme_path, "w").write(md)
print("reproduction recorded:", entry["avg_iou"], entry["tiers_avg_iou"], entry["answer_accuracy"])
