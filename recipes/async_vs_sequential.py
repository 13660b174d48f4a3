"""Asynchronous vs sequential training, same agents and seeds: does overlapping collection with learning (a
policy lag of one batch) cost sample efficiency?

    python recipes/async_vs_sequential.py results/async/cartpole_s0-4/results.json \
        results/async/cartpole_s5-9/results.json --sequential recipes/results/cartpole/evidence.md \
        --out recipes/results/cartpole/async

The asynchronous runs are saved comparisons (``results.json``, from ``dmm-rl compare TASK --async``); the
sequential ones are the per-run table of a curated ``evidence.md`` (the runs the README reports; their raw
files were not kept, and the table gives AUC to one decimal). Per agent and measure (steps to solve, AUC,
training failures): the IQM with its 95% CI in each mode, and P(an asynchronous run beats a sequential one)
with its CI. The rule of the issue: the asynchronous mode may become the default only if no measure is worse
with its CI excluding 0.5. Prints the table and the verdict; writes ``<out>/async_vs_sequential.md`` and
``.json``.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from dmm_rl import atomic, experiments, stats
from dmm_rl.evidence import LOWER_IS_BETTER, Protocol, run_measures
from dmm_rl.report import format_table, merge_results

MEASURES = ("steps_to_solve", "auc", "failures")


def sequential_runs(evidence: Path) -> list[dict]:
    """The per-run rows (agent, seed, measures) of an ``evidence.md``'s run table."""
    lines = evidence.read_text().splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith("| agent | seed |"))
    header = [h.strip() for h in lines[start].strip("|").split("|")]
    rows = []
    for line in lines[start + 2 :]:
        if not line.startswith("|"):
            break
        cells = dict(zip(header, (c.strip() for c in line.strip("|").split("|"))))
        rows.append(
            {
                "agent": cells["agent"],
                "seed": int(cells["seed"]),
                "stays_solved": cells["stays_solved"] == "True",
                **{m: float(cells[m]) for m in MEASURES},
            }
        )
    return rows


def interval(values: list[float]) -> str:
    est = stats.interval_estimate(values, "iqm")
    digits = 0 if abs(est["point"]) >= 100 else 2
    return f"{est['point']:.{digits}f} [{est['low']:.{digits}f}, {est['high']:.{digits}f}]"


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("results", nargs="+", help="the asynchronous runs' results.json files")
    parser.add_argument("--sequential", required=True, help="evidence.md of the sequential runs")
    parser.add_argument("--task", default="cartpole", choices=experiments.names())
    parser.add_argument("--out", required=True)
    args = parser.parse_args()

    runs, _, protocol = merge_results(args.results)
    protocol = protocol or Protocol(experiments.load(args.task).target, max(r.frames for r in runs))
    asynchronous = [run_measures(r, protocol) for r in runs]
    sequential = sequential_runs(Path(args.sequential))
    rows, worse = [], []
    for agent in dict.fromkeys(m["agent"] for m in asynchronous):
        a = [m for m in asynchronous if m["agent"] == agent]
        seeds = {m["seed"] for m in a}
        s = [m for m in sequential if m["agent"] == agent and m["seed"] in seeds]
        if len(s) != len(a):
            parser.error(f"{args.sequential}: no sequential runs of {agent} for every seed {sorted(seeds)}")
        row = {
            "agent": agent,
            "runs": len(a),
            "stays_solved (seq / async)": " / ".join(
                str(sum(m["stays_solved"] for m in runs)) for runs in (s, a)
            ),
        }
        for name in MEASURES:
            lower = LOWER_IS_BETTER.get(name, False)
            p = stats.probability_of_improvement(
                [m[name] for m in a], [m[name] for m in s], higher_is_better=not lower
            )
            row[f"{name} seq"] = interval([m[name] for m in s])
            row[f"{name} async"] = interval([m[name] for m in a])
            row[f"P(async better): {name}"] = f"{p['point']:.2f} [{p['low']:.2f}, {p['high']:.2f}]"
            if p["high"] < 0.5:
                worse.append(f"{agent} {name}")
        rows.append(row)
    verdict = (
        "asynchronous is worse on: " + ", ".join(worse) + " (its CI excludes 0.5): it stays off by default"
        if worse
        else "no measure is worse with its CI excluding 0.5: the asynchronous mode meets the rule"
    )
    table = format_table(rows)
    print(table + "\n\n" + verdict)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    atomic.write_text(out / "async_vs_sequential.md", f"{table}\n\n{verdict}\n")
    atomic.write_json(out / "async_vs_sequential.json", {"rows": rows, "verdict": verdict, "worse": worse})
    print("wrote", out / "async_vs_sequential.md", out / "async_vs_sequential.json")


if __name__ == "__main__":
    main()
