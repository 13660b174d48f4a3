"""The ``dmm-rl`` command: one subcommand per job, each a ``_<name>(args) -> exit code`` function.

    dmm-rl compare TASK [--agents ...] [--num-seeds N | --seeds ...] [--frames F] [--backend ray] ...
    dmm-rl import-failures FILE --out MEMORY [--sigma S] [--state-cols ...] [--action-cols ...]
        [--divide-by ...]
    dmm-rl export-failures MEMORY --out LOG.csv [--state-cols ...] [--action-col NAME] [--multiply-by ...]

A new subcommand adds its parser in :func:`build_parser` and its function beside the others.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from dmm_rl import experiments
from dmm_rl.comparison.runner import RunError
from dmm_rl.failure_log import load_failures, write_csv
from dmm_rl.memory import FailureMemory


def build_parser() -> argparse.ArgumentParser:
    """The ``dmm-rl`` argument parser with all subcommands."""
    parser = argparse.ArgumentParser(prog="dmm-rl", description="dmm_rl: failure-aware RL on TorchRL.")
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    cmp = commands.add_parser(
        "compare",
        help="train agents x seeds on a task and write the tables, evidence and figures",
        description="Runs every (agent, seed) of a task as its own process (or Ray task) and writes "
        "runs.csv, summary.md, evidence.md, results.json and the figures. The options after TASK are the "
        "task's (see dmm-rl compare TASK --help).",
        add_help=True,
    )
    cmp.add_argument("task", choices=experiments.names(), help="the experiment")
    cmp.add_argument("options", nargs=argparse.REMAINDER, help="the task's options")
    cmp.set_defaults(run=_compare)

    imp = commands.add_parser(
        "import-failures",
        help="read a failure log (CSV, NPZ or a memory .pt) into a FailureMemory file",
        description="Reads failures (state, action) from a CSV with a header, an NPZ with arrays 'states' "
        "and 'actions', or a FailureMemory .pt; checks every row, and writes a FailureMemory file for "
        "DMMConfig.initial_memory. A bad file is rejected whole, naming its row and column.",
    )
    imp.add_argument("file", metavar="FILE", help="the failure log: .csv, .npz or .pt")
    imp.add_argument("--out", required=True, metavar="MEMORY", help="the FailureMemory file to write (.pt)")
    imp.add_argument("--sigma", type=float, default=0.5, help="the kernel's sigma (default 0.5)")
    imp.add_argument("--aggregate", choices=["sum", "max", "noisy_or"], default="sum", help="default sum")
    imp.add_argument("--capacity", type=int, help="ring size (default max(100000, rows))")
    imp.add_argument("--state-scale", type=float, nargs="+", metavar="X", help="per-dim state scale")
    imp.add_argument("--state-cols", nargs="+", metavar="NAME", help="CSV state columns (default s0 s1 ...)")
    imp.add_argument(
        "--action-cols", nargs="+", metavar="NAME", help="CSV action columns (default a0 a1 ...)"
    )
    imp.add_argument("--discrete-actions", type=int, metavar="N", help="the action is an index in [0, N)")
    imp.add_argument("--state-dim", type=int, help="fail unless the file's state has this dim")
    imp.add_argument("--action-dim", type=int, help="fail unless the file's action encoding has this dim")
    imp.add_argument("--format", choices=["csv", "npz", "pt"], help="when the suffix does not say it")
    imp.add_argument(
        "--divide-by",
        type=float,
        nargs="+",
        metavar="X",
        help="divide each state column by X (the sensors' units to the agent's observation units)",
    )
    imp.set_defaults(run=_import_failures)

    exp = commands.add_parser(
        "export-failures",
        help="write a FailureMemory file as a CSV failure log (what import-failures reads)",
        description="Writes the failures of a FailureMemory file as a CSV with a header, oldest first: the "
        "states (optionally multiplied back to the sensors' units) and the action, as an index with "
        "--action-col or as columns a0, a1, ...",
    )
    exp.add_argument("memory", metavar="MEMORY", help="a FailureMemory file (.pt)")
    exp.add_argument("--out", required=True, metavar="LOG", help="the CSV file to write")
    exp.add_argument("--state-cols", nargs="+", metavar="NAME", help="state column names (default s0 s1 ...)")
    exp.add_argument(
        "--action-col", metavar="NAME", help="write a one-hot action as its index in this column"
    )
    exp.add_argument(
        "--multiply-by", type=float, nargs="+", metavar="X", help="multiply each state column by X"
    )
    exp.set_defaults(run=_export_failures)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Runs ``dmm-rl`` with ``argv`` (default: the command line); returns the exit code."""
    args = build_parser().parse_args(argv)
    try:
        return args.run(args)
    except (ValueError, OSError, RunError) as err:  # bad input (or every run failed): one line, no traceback
        print(f"dmm-rl {args.command}: error: {err}", file=sys.stderr)
        return 1


def _compare(args: argparse.Namespace) -> int:
    experiments.load(args.task).main(args.options)
    return 0


def _import_failures(args: argparse.Namespace) -> int:
    kwargs = {"sigma": args.sigma, "aggregate": args.aggregate, "state_scale": args.state_scale}
    if args.capacity is not None:
        kwargs["capacity"] = args.capacity
    memory = load_failures(
        args.file,
        state_cols=args.state_cols,
        action_cols=args.action_cols,
        discrete_actions=args.discrete_actions,
        state_dim=args.state_dim,
        action_dim=args.action_dim,
        file_format=args.format,
        state_divisor=args.divide_by,
        **kwargs,
    )
    memory.save(args.out)
    print(
        f"imported {len(memory)} failures (state_dim {memory.state_dim}, action_dim {memory.action_dim}) "
        f"from {args.file} into {args.out}"
    )
    return 0


def _export_failures(args: argparse.Namespace) -> int:
    memory = FailureMemory.load(args.memory)
    rows = write_csv(
        memory,
        args.out,
        state_cols=args.state_cols,
        action_col=args.action_col,
        state_multiplier=args.multiply_by,
    )
    print(f"exported {rows} failures from {args.memory} into {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
