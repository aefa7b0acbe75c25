#!/usr/bin/env python3
"""Where a training run's time went, from the log `avery train` writes (its tracing lines on
stderr, e.g. the log of `scripts/retrain.sh`): each phase's wall time and its median seconds per
100 steps, one invocation after another. Nothing is typed in: every number is a difference of two
logged timestamps.

usage: scripts/phase-times.py LOG [LOG ...]

A phase runs from its `phase phase=NAME done=D total=N` line to the next phase's (or the end of the
invocation: its last logged line, which is the final evaluation's). A new invocation starts at a
`Running `...avery train`` line (cargo's), so a chain of commands in one log reads as several.
"""
import re
import statistics
import sys
from datetime import datetime

STAMP = re.compile(r"^(\d{4}-\d\d-\d\dT\d\d:\d\d:\d\d\.\d+)Z")
PHASE = re.compile(r'phase phase="?([\w-]+)"? done=(\d+) total=(\d+)')
STEP = re.compile(r"training step=(\d+)")
RUNNING = re.compile(r"Running `.*avery train.*--out (\S+)")


def stamp(line):
    m = STAMP.match(line)
    return datetime.fromisoformat(m.group(1)[:26]) if m else None


def invocations(lines):
    """Per invocation: its `--out`, its phases [(name, done, total, start)] and steps [(step, t)], its last stamp."""
    runs, current, last = [], None, None
    for line in lines:
        if m := RUNNING.search(line):
            current = {"out": m.group(1), "phases": [], "steps": [], "end": None}
            runs.append(current)
            continue
        t = stamp(line)
        if t is None:
            continue
        if current is None:
            current = {"out": "?", "phases": [], "steps": [], "end": None}
            runs.append(current)
        current["end"] = t
        if m := PHASE.search(line):
            current["phases"].append((m.group(1), int(m.group(2)), int(m.group(3)), t))
        elif m := STEP.search(line):
            current["steps"].append((int(m.group(1)), t))
    return runs


def report(run):
    print(f"invocation --out {run['out']}")
    total = 0.0
    phases = run["phases"]
    for i, (name, done, steps, start) in enumerate(phases):
        end = phases[i + 1][3] if i + 1 < len(phases) else run["end"]
        seconds = (end - start).total_seconds()
        total += seconds
        inside = [(s, t) for s, t in run["steps"] if start <= t <= end]
        per100 = [
            (b[1] - a[1]).total_seconds() * 100 / (b[0] - a[0])
            for a, b in zip(inside, inside[1:])
            if b[0] > a[0]
        ]
        rate = f"{statistics.median(per100):6.1f} s per 100 steps" if per100 else "  (no step lines)"
        print(f"  {name:<22} {steps - done:>6} steps {seconds / 60:7.1f} min {rate}")
    print(f"  {'all phases':<22} {'':>6}       {total / 60:7.1f} min")
    return total


def main():
    if len(sys.argv) < 2:
        sys.exit(__doc__)
    lines = []
    for path in sys.argv[1:]:
        try:
            with open(path, encoding="utf-8", errors="replace") as f:
                lines.extend(f)
        except OSError as e:
            print(f"error: {path}: {e.strerror}", file=sys.stderr)
            sys.exit(2)
    runs = [run for run in invocations(lines) if run["phases"]]
    if not runs:
        print("error: no `phase phase=...` line: not a log of `avery train`", file=sys.stderr)
        sys.exit(2)
    grand = sum(report(run) for run in runs)
    print(f"all invocations: {grand / 60:.1f} min")


if __name__ == "__main__":
    main()
