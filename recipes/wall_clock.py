"""Wall-clock to a solved policy: the seconds each run of a stop-on-solve comparison took, per agent.

    dmm-rl compare cartpole --agents dmm sb3 --seeds 0 1 2 3 4 --frames 50000 --async --workers 1 \
        --out results/async/wallclock
    python recipes/wall_clock.py results/async/wallclock/results.json --baseline sb3 \
        --out recipes/results/cartpole/wallclock

A run of a comparison without ``--no-stop`` ends at its first greedy evaluation at the solve threshold, so
its ``wall_time_s`` (training and evaluations) is its wall-clock to a solved policy; a run that never solves
counts at its whole time (and is marked). Run the comparison with ``--workers 1`` on an otherwise idle
machine, or the times measure the neighbours. Per agent: the IQM over seeds with its 95% CI, the mean, env
steps/s, and P(faster than the baseline) with its CI. Prints the table; writes ``<out>/wall_clock.md``
and ``.json``.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from dmm_rl import atomic
from dmm_rl.comparison import stats
from dmm_rl.comparison.evidence import interval
from dmm_rl.comparison.report import format_table, read_results


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("results", nargs="+", help="results.json of stop-on-solve comparisons")
    parser.add_argument("--baseline", help="the agent to compare with (default: the first)")
    parser.add_argument("--out", required=True)
    args = parser.parse_args(argv)

    runs, _, _ = read_results(args.results, "recipes/wall_clock.py")
    agents = list(dict.fromkeys(r.agent for r in runs))
    baseline = args.baseline or agents[0]
    if baseline not in agents:
        parser.error(f"no runs of the baseline {baseline!r}; the agents are {agents}")
    seconds = {a: [r.wall_time_s for r in runs if r.agent == a] for a in agents}
    rows = []
    for agent in agents:
        mine = [r for r in runs if r.agent == agent]
        row = {
            "agent": agent,
            "runs": len(mine),
            "solved": f"{sum(r.frames_to_solve is not None for r in mine)}/{len(mine)}",
            "seconds to solve (IQM)": interval(seconds[agent]),
            "mean s": f"{sum(seconds[agent]) / len(mine):.0f}",
            "per seed": " ".join(f"{r.seed}:{r.wall_time_s:.0f}" for r in mine),
            "env steps/s": f"{sum(r.frames for r in mine) / sum(seconds[agent]):.0f}",
        }
        if agent != baseline:
            p = stats.probability_of_improvement(seconds[agent], seconds[baseline], higher_is_better=False)
            row[f"P(faster than {baseline})"] = f"{p['point']:.2f} [{p['low']:.2f}, {p['high']:.2f}]"
        rows.append(row)
    table = format_table(rows)
    print(table)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    atomic.write_text(out / "wall_clock.md", table + "\n")
    atomic.write_json(out / "wall_clock.json", {"baseline": baseline, "rows": rows})
    print("wrote", out / "wall_clock.md", out / "wall_clock.json")


if __name__ == "__main__":
    main()
