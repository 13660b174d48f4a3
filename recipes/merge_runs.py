"""Merges saved comparisons into one results file, renaming agents (``--rename OLD=NEW`` applies to the
one file given after it: repeat it before each file to rename) and keeping only ``--seeds``: the
committed runs of the peers judged beside new runs under distinct names.

    python recipes/merge_runs.py OUT.json.gz [--seeds 0 1 2] [--rename OLD=NEW] IN.json.gz ...
"""

from __future__ import annotations

import gzip
import json
import sys


def main(argv: list[str]) -> None:
    out, rest = argv[0], argv[1:]
    seeds, rename, runs, head = None, {}, [], None
    i = 0
    while i < len(rest):
        arg = rest[i]
        if arg == "--seeds":
            seeds = set()
            i += 1
            while i < len(rest) and rest[i].isdigit():
                seeds.add(int(rest[i]))
                i += 1
            continue
        if arg == "--rename":
            old, new = rest[i + 1].split("=")
            rename = {old: new}
            i += 2
            continue
        opener = gzip.open if arg.endswith(".gz") else open
        with opener(arg, "rt") as f:
            data = json.load(f)
        head = head or data
        for run in data["runs"]:
            if seeds is None or run["seed"] in seeds:
                runs.append(dict(run, agent=rename.get(run["agent"], run["agent"])))
        rename = {}
        i += 1
    merged = {"title": head["title"], "protocol": head["protocol"], "runs": runs}
    with gzip.open(out, "wt") as f:
        json.dump(merged, f)


if __name__ == "__main__":
    main(sys.argv[1:])
