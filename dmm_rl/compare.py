"""Run agents x seeds, then tabulate and plot them: the shared body of every recipe.

Each (agent, seed) run is independent, so runs go to a pool of worker processes (one torch thread each);
``workers=1`` runs them in this process with a per-run progress bar. With a checkpoint folder each run saves
its checkpoints in ``<folder>/<agent>_seed<seed>``, and ``resume`` continues every run from its own.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import io
import json
import math
import multiprocessing
import os
import statistics
import warnings
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path

import numpy as np
from tqdm.auto import tqdm

from dmm_rl import atomic, checkpoint, stats
from dmm_rl.dqn import DMMConfig, DQNConfig, EnvFactory, TrainResult, train
from dmm_rl.evidence import Protocol, evidence_rows, measure_rows, plot_evidence


class RunError(RuntimeError):
    """A run that raised: names the agent and the seed, so that the failing run can be rerun alone."""


def run_one(
    config: DQNConfig,
    make_env: EnvFactory | None = None,
    make_eval_env: EnvFactory | None = None,
    resume: bool = False,
    memory_dir: str | os.PathLike | None = None,
) -> TrainResult:
    """One training run, with the modules dropped so that the result pickles small. With ``resume`` it
    continues from the run's latest checkpoint, or starts afresh when it has none yet. With ``memory_dir``
    a DQN-DMM run saves its final failure memory as ``<memory_dir>/<run_name>.pt`` (for a warm start).
    An exception in the run (its env raising, say) comes back as a :class:`RunError` naming the run and
    its seed, with the original as its cause."""
    try:
        if config.name == "sb3":  # the tuned peer: SB3's DQN with the same settings and measurements
            from dmm_rl.sb3_peer import train_sb3

            result = train_sb3(config, make_env, make_eval_env)
        else:
            found = checkpoint.latest(config.checkpoint_root) if resume else None
            result = train(config, make_env, make_eval_env, resume=found)
    except Exception as err:
        raise RunError(
            f"run {config.run_name} (agent {config.agent}, seed {config.seed}) failed: "
            f"{type(err).__name__}: {err}"
        ) from err
    if memory_dir is not None and result.memory is not None:
        result.memory.save(Path(memory_dir) / f"{config.run_name}.pt")
    result.actor = result.memory = None
    return result


def run_comparison(
    base: DQNConfig,
    agents: dict[str, DMMConfig | None],
    seeds: Sequence[int],
    make_env: EnvFactory | None = None,
    workers: int = 1,
    make_eval_env: EnvFactory | None = None,
    checkpoint_dir: str | os.PathLike | None = None,
    resume: bool = False,
    memory_dir: str | os.PathLike | None = None,
    backend: str = "local",
    ray_address: str | None = None,
) -> list[TrainResult]:
    """Trains every agent (name -> its DMM settings, None for plain DQN) on every seed.

    The env factories (see :func:`~dmm_rl.dqn.train`) must pickle (module-level functions or
    ``functools.partial``) when ``workers > 1``. With ``checkpoint_dir``, each run keeps its checkpoints
    (every ``base.checkpoint_every`` frames) in ``checkpoint_dir/<agent>_seed<seed>``; ``resume`` continues
    each run from there (a run without a checkpoint yet starts afresh). With ``memory_dir`` each DQN-DMM run
    saves its final failure memory there (:func:`run_one`). The agent named ``"sb3"`` runs SB3's DQN
    (:func:`dmm_rl.sb3_peer.train_sb3`). A run that raises is left out with a warning that names its agent and
    seed (:class:`RunError`; all failing raises). ``backend="ray"`` runs every (agent, seed) as a Ray task
    (one CPU each) instead of in local processes: on the cluster at ``ray_address``
    (``ray.init(address=...)``), or, when None, on a Ray of ``workers`` CPUs started on this machine (unless
    one is running already).
    Results come back ordered by agent, then seed.
    """
    if resume and (checkpoint_dir is None or not Path(checkpoint_dir).is_dir()):
        raise FileNotFoundError(
            f"run_comparison: resume needs an existing checkpoint_dir, got {checkpoint_dir!r}."
        )
    configs = [
        dataclasses.replace(base, name=name, dmm=dmm, seed=seed, progress=base.progress and workers == 1)
        for name, dmm in agents.items()
        for seed in seeds
    ]
    if checkpoint_dir is not None:
        configs = [
            dataclasses.replace(c, checkpoint_dir=str(Path(checkpoint_dir) / c.run_name)) for c in configs
        ]
    run_args = (make_env, make_eval_env, resume, memory_dir)
    show = base.progress
    if backend == "ray":
        outcomes = _run_on_ray(configs, run_args, ray_address, workers, show)
    elif backend != "local":
        raise ValueError(f"run_comparison: backend must be 'local' or 'ray', got {backend!r}.")
    elif workers == 1:
        outcomes = [_outcome(run_one, c, *run_args) for c in tqdm(configs, desc="runs", disable=not show)]
    else:
        outcomes = []
        with ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn")) as pool:
            futures = [pool.submit(_outcome, run_one, c, *run_args) for c in configs]
            for future in tqdm(as_completed(futures), total=len(futures), desc="runs", disable=not show):
                outcomes.append(future.result())
    results = [r for r in outcomes if isinstance(r, TrainResult)]
    failed = [str(r) for r in outcomes if not isinstance(r, TrainResult)]
    if failed and not results:
        raise RunError("every run failed:\n" + "\n".join(failed))
    if failed:  # the others are kept: a sweep loses only the runs that raised, and says which
        message = f"{len(failed)} of {len(configs)} runs failed and are left out:\n" + "\n".join(failed)
        warnings.warn(message, RuntimeWarning, stacklevel=2)
    order = {name: i for i, name in enumerate(agents)}
    return sorted(results, key=lambda r: (order[r.agent], r.seed))


def _outcome(run, *args) -> TrainResult | RunError:
    """``run(*args)``'s result, or the :class:`RunError` it raised (so one failing run does not stop the
    others)."""
    try:
        return run(*args)
    except RunError as err:
        return err


def _run_on_ray(
    configs: Sequence[DQNConfig], run_args: tuple, address: str | None, workers: int, show: bool
) -> list[TrainResult]:
    """Every config as a Ray task of one CPU; ray is an optional extra (``pip install "dmm_rl[ray]"``)."""
    try:
        import ray
    except ImportError as err:
        raise ImportError('the ray backend needs ray: pip install "dmm_rl[ray]"') from err
    if not ray.is_initialized():  # a cluster's address, or a Ray of `workers` CPUs started on this machine
        cpus = {"num_cpus": workers} if address is None else {}
        ray.init(address=address, include_dashboard=False, log_to_driver=False, **cpus)
    task = ray.remote(num_cpus=1)(_outcome)
    pending = [task.remote(run_one, c, *run_args) for c in configs]
    results = []
    with tqdm(total=len(pending), desc="runs (ray)", disable=not show) as bar:
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            results += ray.get(done)
            bar.update(len(done))
    return results


def recipe_parser(doc: str, agents: Sequence[str], frames: int, out: str) -> argparse.ArgumentParser:
    """The options every recipe shares: ``--agent``, ``--seeds``, ``--frames``, ``--workers``, ``--out`` and
    the checkpoint options; a recipe adds its own."""
    parser = argparse.ArgumentParser(description=doc, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--agent", "--agents", nargs="+", default=["dqn", "dmm"], choices=list(agents))
    seeds = parser.add_mutually_exclusive_group()
    seeds.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2], help="the seeds (default 0 1 2)")
    seeds.add_argument("--num-seeds", type=int, metavar="N", help="seeds 0 .. N-1 instead of --seeds")
    parser.add_argument("--frames", type=int, default=frames, help="env steps per run at most")
    parser.add_argument("--workers", type=int, default=2, help="runs in parallel (one core each)")
    parser.add_argument("--out", default=out)
    parser.add_argument(
        "--backend", choices=["local", "ray"], default="local", help="local processes, or Ray tasks"
    )
    parser.add_argument(
        "--sigma", type=float, nargs="+", help="sweep: each DMM agent at each of these sigmas"
    )
    parser.add_argument("--lam", type=float, nargs="+", help="sweep: each DMM agent at each of these lambdas")
    parser.add_argument(
        "--ray-address", help="the Ray cluster to use (ray.init(address=...)); default: a local Ray"
    )
    add_checkpoint_arguments(parser)
    return parser


def sweep_agents(
    agents: dict[str, DMMConfig | None],
    sigmas: Sequence[float] | None = None,
    lams: Sequence[float] | None = None,
) -> dict[str, DMMConfig | None]:
    """Each DMM agent at every (sigma, lam) of the grid, named ``"<agent>[sigma=..,lam=..]"`` (a value left
    as None keeps the agent's own); agents without DMM stay as they are."""
    if not sigmas and not lams:
        return dict(agents)
    out: dict[str, DMMConfig | None] = {}
    for name, dmm in agents.items():
        if dmm is None:
            out[name] = None
            continue
        for sigma in sigmas or [dmm.sigma]:
            for lam in lams or [dmm.lam]:
                out[f"{name}[sigma={sigma:g},lam={lam:g}]"] = dataclasses.replace(dmm, sigma=sigma, lam=lam)
    return out


def runner_options(args: argparse.Namespace) -> dict:
    """:func:`run_comparison`'s keyword arguments from the parsed recipe options (the seeds, workers,
    backend and the checkpoint options)."""
    return {
        "seeds": list(range(args.num_seeds)) if args.num_seeds is not None else args.seeds,
        "workers": args.workers,
        "backend": args.backend,
        "ray_address": args.ray_address,
        **checkpoint_options(args, args.out),
    }


def report(
    results: Sequence[TrainResult], out: str | os.PathLike, title: str, protocol: Protocol | None = None
) -> dict[str, Path]:
    """Prints the summary and per-run tables (and the evidence table with a ``protocol``) and writes the
    outputs (:func:`write_outputs`)."""
    print(format_table(summary_rows(results)), "\n")
    print(format_table(run_rows(results)))
    if protocol is not None:
        print("\n" + format_table(evidence_rows(results, protocol)))
    paths = write_outputs(results, out, title, protocol)
    print("\nwrote", ", ".join(str(p) for p in paths.values()))
    return paths


def add_checkpoint_arguments(parser: argparse.ArgumentParser) -> None:
    """The checkpoint options every recipe takes: ``--checkpoint-every N`` and ``--resume DIR``."""
    parser.add_argument(
        "--checkpoint-every",
        type=int,
        metavar="N",
        help="save a checkpoint of each run every N frames, in <out>/checkpoints/<agent>_seed<seed>",
    )
    parser.add_argument(
        "--resume",
        metavar="DIR",
        help="continue the runs from their checkpoints in DIR (e.g. <out>/checkpoints); new ones go there",
    )


def checkpoint_options(args: argparse.Namespace, out: str | os.PathLike) -> dict:
    """:func:`run_comparison`'s ``checkpoint_dir`` and ``resume`` from the parsed recipe options."""
    if args.resume is None and args.checkpoint_every is None:
        return {}
    return {
        "checkpoint_dir": args.resume or str(Path(out) / "checkpoints"),
        "resume": args.resume is not None,
    }


# -- tables -------------------------------------------------------------------------------------------------
def run_rows(results: Sequence[TrainResult]) -> list[dict]:
    """One row per run: frames to solve, final greedy test mean and max, failures, speed."""
    return [
        {
            "agent": r.agent,
            "seed": r.seed,
            "frames": r.frames,
            "frames_to_solve": r.frames_to_solve,
            "test_mean": round(statistics.fmean(r.test_returns), 1) if r.test_returns else None,
            "test_max": max(r.test_returns) if r.test_returns else None,
            "failures": r.failures,
            "env_steps_per_s": round(r.env_steps_per_s),
        }
        for r in results
    ]


def summary_rows(results: Sequence[TrainResult]) -> list[dict]:
    """One row per agent: solved runs, median frames to solve (unsolved runs count as +inf, so the median
    is "not reached" when half or more never solved), mean of the seeds' test means, failures."""
    rows = []
    for agent in dict.fromkeys(r.agent for r in results):
        runs = [r for r in results if r.agent == agent]
        solve = sorted(r.frames_to_solve if r.frames_to_solve is not None else float("inf") for r in runs)
        median = statistics.median(solve)
        test_means = [statistics.fmean(r.test_returns) for r in runs if r.test_returns]
        rows.append(
            {
                "agent": agent,
                "runs": len(runs),
                "solved": sum(r.frames_to_solve is not None for r in runs),
                "median_frames_to_solve": None if median == float("inf") else int(median),
                "mean_frames_to_solve_ci95": _mean_ci(solve),
                "test_mean": round(statistics.fmean(test_means), 1) if test_means else None,
                "test_mean_sd": round(statistics.stdev(test_means), 1) if len(test_means) > 1 else None,
                "failures_mean": round(statistics.fmean(r.failures for r in runs), 1),
                "env_steps_per_s": round(statistics.fmean(r.env_steps_per_s for r in runs)),
            }
        )
    return rows


def _mean_ci(solve: Sequence[float]) -> str | None:
    """ "mean (low-high)" of the frames to solve when every run solved; None otherwise (a censored run has no
    frame count to average: the "solved" column says how many did)."""
    if not solve or any(math.isinf(v) for v in solve):
        return None
    low, high = stats.bootstrap_ci(solve, "mean")
    return f"{statistics.fmean(solve):.0f} ({low:.0f}-{high:.0f})"


def format_table(rows: Sequence[dict]) -> str:
    """A GitHub-markdown table of ``rows`` (dicts; a key missing from a row is shown as "-")."""
    if not rows:
        return ""
    keys = list(dict.fromkeys(k for row in rows for k in row))
    cells = [[("-" if row.get(k) is None else str(row[k])) for k in keys] for row in rows]
    lines = ["| " + " | ".join(keys) + " |", "|" + "|".join("---" for _ in keys) + "|"]
    lines += ["| " + " | ".join(c) + " |" for c in cells]
    return "\n".join(lines)


# -- files --------------------------------------------------------------------------------------------------
def write_outputs(
    results: Sequence[TrainResult],
    out_dir: str | os.PathLike,
    title: str,
    protocol: Protocol | None = None,
) -> dict[str, Path]:
    """Writes runs.csv, summary.md, results.json and curves.png under ``out_dir``, and with a ``protocol``
    evidence.md (IQM and CIs per agent, the measures per run) and evidence.png; returns their paths."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    runs, summary = run_rows(results), summary_rows(results)
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=list(runs[0]))
    writer.writeheader()
    writer.writerows(runs)
    paths = {
        "runs": out / "runs.csv",
        "summary": out / "summary.md",
        "json": out / "results.json",
        "png": out / "curves.png",
    }
    atomic.write_text(paths["runs"], buf.getvalue())
    atomic.write_text(paths["summary"], format_table(summary) + "\n\n" + format_table(runs) + "\n")
    payload = {"title": title, "summary": summary, "runs": [r.to_dict() for r in results]}
    if protocol is not None:
        evidence = evidence_rows(results, protocol)
        payload["protocol"] = {
            "task": protocol.task,
            "threshold": protocol.threshold,
            "budget": protocol.budget,
            "baseline": protocol.baseline,
        }
        payload["evidence"] = evidence
        paths["evidence"], paths["evidence_png"] = out / "evidence.md", out / "evidence.png"
        tables = (format_table(t) for t in (evidence, measure_rows(results, protocol)))
        atomic.write_text(paths["evidence"], f"# {title}\n\n" + "\n\n".join(tables) + "\n")
        plot_evidence(results, protocol, paths["evidence_png"], title)
    atomic.write_text(paths["json"], json.dumps(payload, indent=1))
    plot_curves(results, paths["png"], title)
    return paths


def _curve(points: Sequence[tuple[int, float]], grid: np.ndarray, smooth: int) -> np.ndarray:
    """A run's (frames, value) points, smoothed by a trailing moving average over ``smooth`` points, as a
    step function on ``grid``; NaN before the first and after the last point (a run that stopped at its
    target has no data past it)."""
    if not points:
        return np.full(len(grid), np.nan)
    frames, values = np.array(points, dtype=float).T
    if smooth > 1:
        values = np.convolve(values, np.ones(smooth), "full")[: len(values)] / np.minimum(
            np.arange(1, len(values) + 1), smooth
        )
    curve = stats.step_curve(list(zip(frames, values)), grid, initial=np.nan)
    return np.where(grid > frames[-1], np.nan, curve)


def plot_curves(results: Sequence[TrainResult], path: Path, title: str) -> None:
    """Training return (10-episode moving average), greedy eval return (mean and band of +-1 sd over seeds)
    and the final 10-episode test returns per agent, in the style of the paper's Fig. 5."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    agents = list(dict.fromkeys(r.agent for r in results))
    # an even grid plus each run's last frame, so that a run's final (solving) value is drawn
    grid = np.union1d(np.linspace(0, max(r.frames for r in results), 200), [r.frames for r in results])
    fig, axes = plt.subplots(1, 3, figsize=(15, 4), gridspec_kw={"width_ratios": [2, 2, 1]})
    for agent, color in zip(agents, plt.rcParams["axes.prop_cycle"].by_key()["color"]):
        runs = [r for r in results if r.agent == agent]
        for ax, attr, smooth in ((axes[0], "train_episodes", 10), (axes[1], "eval_history", 1)):
            curves = np.stack([_curve(getattr(r, attr), grid, smooth) for r in runs])
            with warnings.catch_warnings():  # all-NaN columns (no run has data there) stay NaN
                warnings.simplefilter("ignore", RuntimeWarning)
                mean, sd = np.nanmean(curves, 0), np.nanstd(curves, 0)
            ax.plot(grid, mean, color=color, label=f"{agent} ({len(runs)} seeds)")
            ax.fill_between(grid, mean - sd, mean + sd, color=color, alpha=0.2)
        tests = [ret for r in runs for ret in r.test_returns]
        axes[2].boxplot(
            tests,
            positions=[agents.index(agent)],
            widths=0.6,
            patch_artist=True,
            boxprops={"facecolor": color, "alpha": 0.4},
        )
    axes[0].set(title="training episode return (10-ep. mean)", xlabel="env steps", ylabel="return")
    axes[1].set(title="greedy evaluation return", xlabel="env steps")
    axes[2].set(title="final greedy test returns", xticks=range(len(agents)), xticklabels=agents)
    axes[0].legend()
    fig.suptitle(title)
    fig.tight_layout()
    with atomic.atomic_open(path) as f:
        fig.savefig(f, format="png", dpi=110)
    plt.close(fig)


def load_protocol(path: str | os.PathLike) -> Protocol | None:
    """The :class:`~dmm_rl.evidence.Protocol` a ``results.json`` was judged by (None when it has none); its
    task's experiment module gives back the per-episode failure count."""
    saved = json.loads(Path(path).read_text()).get("protocol")
    if saved is None:
        return None
    episode_failures = None
    if saved.get("task") is not None:
        from dmm_rl import experiments

        episode_failures = experiments.load(saved["task"]).episode_failures
    return Protocol(
        saved["threshold"], saved["budget"], episode_failures, saved.get("baseline", "dqn"), saved.get("task")
    )


def load_results(path: str | os.PathLike) -> tuple[list[TrainResult], str]:
    """The runs and title of a ``results.json`` written by :func:`write_outputs`."""
    payload = json.loads(Path(path).read_text())
    pairs = ("eval_history", "train_episodes")
    runs = [
        TrainResult(**{k: [tuple(p) for p in v] if k in pairs else v for k, v in r.items()})
        for r in payload["runs"]
    ]
    return runs, payload["title"]


def merge_results(paths: Sequence[str | os.PathLike]) -> tuple[list[TrainResult], str]:
    """The runs of several ``results.json`` files as one comparison (e.g. agents run as separate commands);
    a run (agent, seed) found twice is an error. The title is the first file's."""
    runs, titles = [], []
    for path in paths:
        found, title = load_results(path)
        runs += found
        titles.append(title)
    seen = [(r.agent, r.seed) for r in runs]
    twice = sorted({run for run in seen if seen.count(run) > 1})
    if twice:
        raise ValueError(f"merge_results: runs {twice} are in more than one of {list(map(str, paths))}.")
    return runs, titles[0]


def main(argv: Sequence[str] | None = None) -> None:
    """``python -m dmm_rl.compare RESULTS.json [MORE.json ...] [--out DIR]``: the tables and figure again
    from saved runs (several files are merged into one comparison)."""
    parser = argparse.ArgumentParser(description=main.__doc__)
    parser.add_argument("results", nargs="+", help="results.json files written by recipes")
    parser.add_argument("--out", help="folder for the outputs (default: the first results.json's folder)")
    parser.add_argument("--title", help="the figures' title (default: the first file's)")
    parser.add_argument(
        "--task",
        choices=["cartpole", "shower", "peg"],
        help="judge the runs by this task's protocol (threshold, failure count) when the file has none",
    )
    parser.add_argument(
        "--budget", type=int, help="with --task: env steps per run (default: the longest run)"
    )
    parser.add_argument("--seeds", type=int, nargs="+", help="keep only the runs of these seeds")
    parser.add_argument("--agents", nargs="+", help="keep only the runs of these agents, in this order")
    args = parser.parse_args(argv)
    results, title = merge_results(args.results)
    if args.seeds is not None:
        results = [r for r in results if r.seed in args.seeds]
    if args.agents is not None:
        missing = sorted(set(args.agents) - {r.agent for r in results})
        if missing:
            parser.error(f"--agents: no runs of {missing} in {args.results}")
        results = sorted(
            (r for r in results if r.agent in args.agents), key=lambda r: args.agents.index(r.agent)
        )
    protocol, title = load_protocol(args.results[0]), args.title or title
    if args.task is not None:
        from dmm_rl import experiments

        task = experiments.load(args.task)
        budget = args.budget or max(r.frames for r in results)
        protocol = Protocol(task.TARGET, budget, task.episode_failures, task=args.task)
    paths = write_outputs(results, args.out or Path(args.results[0]).parent, title, protocol)
    print(format_table(summary_rows(results)))
    print("wrote", ", ".join(str(p) for p in paths.values()))


if __name__ == "__main__":
    main()
