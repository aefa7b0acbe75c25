#!/usr/bin/env python3
"""Records on the model card a fresh run of the card's recipe: what it took and what it scored, next
to the shipped numbers, so a newcomer knows the spread to expect. Nothing is typed in: the numbers
come from the run's train-report.json and an `avery eval` of its weights.

usage: scripts/add-reproduction.py [--chain] RUN_DIR FULL_EVAL_JSON "NOTE" [PRIOR_SECONDS]
  --chain         RUN_DIR is the RUNS_DIR given to `scripts/retrain.sh`: the card's whole chain of
                  commands, each in its folder moved under it. The time is the sum of every link's
                  train-report.json (each listed), the recipe is compared link by link, and FULL_EVAL_JSON
                  scores the last link's weights
  RUN_DIR         the reproduction's `avery train --out` folder (its train-report.json)
  FULL_EVAL_JSON  `avery eval --weights RUN_DIR/avery-tiny.safetensors --scenes N --json`, N the
                  card's evaluation size
  NOTE            what differed (machine, seed, code), in a sentence
  PRIOR_SECONDS   optional: when RUN_DIR resumed an earlier invocation (say, another run's stage 0
                  at phase 1), the seconds that invocation spent; they are added to the time

The entry says whether the run's final weights are the shipped file byte for byte
(`weights_identical`). A chain whose weights are identical retimes the card: its time is then the
shipped weights' time measured in one go on one machine, and the card's status says so.

Re-running with the same RUN_DIR replaces its entry. The card's README gets a "Reproductions"
section, rewritten from the card's JSON each time.
"""
import hashlib
import json
import sys

args = sys.argv[1:]
chain = args[:1] == ["--chain"]
if chain:
    args = args[1:]
if len(args) < 3:
    sys.exit(__doc__)
run, eval_path, note = args[:3]
prior_seconds = float(args[3]) if len(args) > 3 else 0.0
card_path, readme_path = "model/weights/avery-tiny.card.json", "model/weights/README.md"
shipped_weights = "model/weights/avery-tiny.safetensors"
card = json.load(open(card_path))
CARD_RUNS = "/root/avery-runs"


def moved(path):
    """A card's run folder as `scripts/retrain.sh RUN_DIR` placed it."""
    return run.rstrip("/") + path[len(CARD_RUNS):] if path.startswith(CARD_RUNS + "/") else path


def flag(command, name):
    words = command.split()
    return words[words.index(name) + 1] if name in words else None


if chain:
    links = [moved(flag(c, "--out")) for c in card["command"].split(" && ")]
    reports = [json.load(open(f"{link}/train-report.json")) for link in links]
    rep, last_dir = reports[-1], links[-1]
    prior_seconds += sum(r["seconds"] for r in reports[:-1])
else:
    rep, last_dir = json.load(open(f"{run}/train-report.json")), run
    links, reports = [run], [rep]


def sha256(path):
    with open(path, "rb") as f:
        return hashlib.sha256(f.read()).hexdigest()


weights_identical = sha256(f"{last_dir}/avery-tiny.safetensors") == sha256(shipped_weights)
ev = json.load(open(eval_path))
shipped = card["eval"]
assert ev["scenes"] == shipped["scenes"] and ev["split"] == shipped["split"], "score the reproduction on the card's slice"

STAGE0 = ("batch", "stage0_steps", "lr", "weight_decay", "warmup", "train_scenes", "per_scene", "shards", "ema", "mask_loss")

def knobs(cfg, keys=None):
    """The recipe's flags (all, or `keys`) without the seed, which the table shows on its own; a
    `--from` folder as the card names it, so a chain moved elsewhere compares equal."""
    out = {k: v for k, v in cfg.items() if k != "seed" and (keys is None or k in keys)}
    if chain and isinstance(out.get("from"), str) and out["from"].startswith(run.rstrip("/") + "/"):
        out["from"] = CARD_RUNS + out["from"][len(run.rstrip("/")):]
    return out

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
    "weights_identical": weights_identical,
    "cpu": rep.get("cpu", ""),
    "final_losses": rep["final_losses"],
    "avg_iou": ev["uncompressed"]["avg_iou"],
    "tiers_avg_iou": [t["scores"]["avg_iou"] for t in ev["tiers"]],
    "answer_accuracy": ev["answer_accuracy"],
}
if chain:
    entry["links"] = [{"run": link, "seconds": r["seconds"]} for link, r in zip(links, reports)]
    # The first link is the from-scratch run: its stage 0 and stage 1 are the card's base run's.
    base = card.get("base_train_config", card["train_config"])
    entry["same_stage0_as_card"] = knobs(reports[0]["config"], STAGE0) == knobs(base, STAGE0)
    later = [r["config"] for r in card.get("from_runs", [])]
    entry["same_recipe_as_card"] = (
        len(later) == len(reports) - 1
        and knobs(reports[0]["config"]) == knobs(base)
        and all(knobs(r["config"]) == knobs(c) for r, c in zip(reports[1:], later))
    )
entries = [r for r in card.get("reproductions", []) if r["run"] != run] + [entry]
card["reproductions"] = entries
retime = chain and weights_identical and entry["same_recipe_as_card"]
if retime:
    # The same weights, byte for byte, timed in one go: that is the card's time now.
    old_seconds = card["train_seconds"]
    card["train_seconds_composed"] = card.get("train_seconds_composed", old_seconds)
    card["train_seconds"] = entry["train_seconds"]
    card["train_seconds_one_machine"] = {"run": run, "cpu": entry["cpu"], "links": entry["links"]}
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
if retime:
    minutes = " + ".join(f"{l['seconds'] / 60:.1f}" for l in entry["links"])
    retimed = (f" Retrained from scratch in one go on one machine (`scripts/retrain.sh`, {entry['cpu']}), the chain"
               f" gives these weights byte for byte in {entry['train_seconds'] / 60:.1f} min ({minutes}),"
               f" {'over' if entry['train_seconds'] > 3600 else 'within'} the issue's 60"
               f" (composed from the runs that first made them, on two machines: {card['train_seconds_composed'] / 60:.1f} min).")
    at = md.find(" The run took ")
    at = at if at >= 0 else md.find(" Retrained from scratch in one go")
    if at >= 0:
        end = md.find("\n", at)
        stop = md.find(" Most flood-synth", at)
        end = stop if 0 <= stop < end else end
        md = md[:at] + retimed + md[end:]
    # The command's own line said how the composed runs were timed; say how this one was.
    at = md.find("\nCommand (")
    if at >= 0:
        end = md.find("\n", at + 1)
        md = (md[:at] + f"\nCommand ({entry['train_seconds'] / 60:.1f} min in one go ({minutes}) on one 2-core machine, {entry['cpu']},"
              f" by `scripts/retrain.sh`; {card['train_seconds_composed'] / 60:.1f} min as the runs that first made these weights were composed):" + md[end:])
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
