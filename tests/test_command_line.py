"""Bad input on the command line: every entry point refuses it with one line naming it and a non-zero exit,
before any run starts and before anything is written (``dmm-rl`` is :func:`dmm_rl.cli.main`, ``python -m
dmm_rl.compare`` is :func:`dmm_rl.compare.main`; one case runs the installed console script itself)."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from dmm_rl import cli, compare
from dmm_rl.comparison import report
from dmm_rl.runs.training import TrainResult

RECIPES = Path(__file__).resolve().parents[1] / "recipes"


def refused(capsys, argv: list[str], out: Path, wanted: str) -> str:
    """Runs ``dmm-rl argv``: it must exit non-zero with one error line holding ``wanted``, writing nothing."""
    try:
        code = cli.main(argv)
    except SystemExit as exit_:  # argparse's errors
        code = exit_.code
    err = capsys.readouterr().err.strip().splitlines()
    assert code not in (0, None), err
    assert err and wanted in err[-1] and "Traceback" not in "\n".join(err), err
    assert not out.exists(), "the refused command wrote its output folder"
    return err[-1]


@pytest.mark.parametrize(
    "options, wanted",
    [
        (["cartpole", "--agents", "dmm", "--sigma", "0"], "DMMConfig: sigma must be a finite number > 0"),
        (["cartpole", "--agents", "dmm", "--sigma", "nan"], "--sigma: must be a finite number, got 'nan'"),
        (["cartpole", "--agents", "dmm", "--lam", "-1"], "DMMConfig: lam must be a finite number >= 0"),
        (
            ["shower", "--agents", "dqn", "--seeds", "1", "1", "--frames", "300"],
            "--seeds: 1 given more than once",
        ),
        (["shower", "--agents", "dqn", "dqn"], "--agents: dqn given more than once"),
        (["cartpole", "--workers", "0"], "argument --workers: must be an integer >= 1, got '0'"),
        (["cartpole", "--frames", "-5"], "argument --frames: must be an integer >= 1, got '-5'"),
        (["cartpole", "--num-seeds", "0"], "argument --num-seeds: must be an integer >= 1"),
        (["cartpole", "--checkpoint-every", "0"], "argument --checkpoint-every: must be an integer >= 1"),
        (["peg", "--force-limit", "-3"], "--force-limit must be a finite number of newtons > 0"),
        (["cartpole", "--resume", "no/such/folder"], "resume needs an existing checkpoint_dir"),
    ],
)
def test_compare_refuses_bad_options_before_any_run(tmp_path, capsys, options, wanted):
    out = tmp_path / "out"
    refused(capsys, ["compare", *options, "--out", str(out)], out, wanted)


def test_failure_log_commands_refuse_bad_files_and_options(tmp_path, capsys):
    out = tmp_path / "memory.pt"
    refused(capsys, ["import-failures", str(tmp_path / "missing.csv"), "--out", str(out)], out, "missing.csv")
    log = tmp_path / "log.csv"
    log.write_text("s0,s1,a0\n0.1,0.2,1\n0.3,oops,0\n")
    refused(capsys, ["import-failures", str(log), "--out", str(out)], out, "row 2 (line 3), column 's1'")
    log.write_text("s0,s1,a0\n0.1,0.2,1\n")
    refused(capsys, ["import-failures", str(log), "--out", str(out), "--sigma", "0"], out, "sigma")
    csv = tmp_path / "log_out.csv"
    refused(capsys, ["export-failures", str(tmp_path / "missing.pt"), "--out", str(csv)], csv, "missing.pt")
    (tmp_path / "bad.pt").write_bytes(b"not a memory")
    refused(capsys, ["export-failures", str(tmp_path / "bad.pt"), "--out", str(csv)], csv, "bad.pt")


def judged(capsys, argv: list[str], out: Path, wanted: str) -> None:
    """``python -m dmm_rl.compare argv`` exits non-zero with one line holding ``wanted``, writing nothing."""
    with pytest.raises(SystemExit) as exit_:
        compare.main([*argv, "--out", str(out)])
    message = str(exit_.value.code) if isinstance(exit_.value.code, str) else capsys.readouterr().err
    assert exit_.value.code != 0 and wanted in message and "\n" not in message.strip(), message
    assert not out.exists()


def test_judging_refuses_missing_bad_and_twice_counted_files(tmp_path, capsys):
    out = tmp_path / "out"
    judged(capsys, [str(tmp_path / "missing.json")], out, "missing.json: no such results file")
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"title": "t", "runs": 3}))
    judged(capsys, [str(bad)], out, "bad.json: a results file holds a list of runs under 'runs', got int")
    bad.write_text("{not json")
    judged(capsys, [str(bad)], out, "bad.json: not a readable results file")
    bad.write_text(json.dumps({"title": "t", "runs": [{"agent": "dqn", "colour": "red"}]}))
    judged(capsys, [str(bad)], out, "bad.json: run 0 is not a run's result")
    good = tmp_path / "a.json"
    run = TrainResult(agent="dqn", seed=1, frames=10, frames_to_solve=None, eval_history=[(10, 1.0)])
    report.write_outputs([run], tmp_path / "a", "a", report.Protocol(1.0, 10))
    shutil.copy(tmp_path / "a" / "results.json", good)
    judged(capsys, [str(good), str(good)], out, f"agent dqn seed 1 in {good} and {good}")


@pytest.mark.slow  # a fresh interpreter per command
def test_the_installed_commands_refuse_with_one_line(tmp_path):
    for command in (
        [shutil.which("dmm-rl") or "dmm-rl", "compare", "cartpole", "--workers", "0"],
        [sys.executable, str(RECIPES / "cartpole.py"), "--agents", "dmm", "--sigma", "0"],
        [sys.executable, "-m", "dmm_rl.compare", str(tmp_path / "missing.json")],
    ):
        done = subprocess.run(command, capture_output=True, text=True, cwd=tmp_path, timeout=300)
        lines = done.stderr.strip().splitlines()
        assert done.returncode != 0 and "error:" in lines[-1] and "Traceback" not in done.stderr, done.stderr
        assert list(tmp_path.iterdir()) == [], "a refused command wrote something"


def test_fast_turns_on_fused_adam_and_the_compiled_step():
    from dmm_rl.agents.dqn import DQNConfig
    from dmm_rl.experiments.recipe import base_config, parse_options, task_parser

    parser = task_parser("doc", ["dqn"], frames=100, out="out", task="t")
    for argv, fast in (([], False), (["--fast"], True)):
        config = base_config(DQNConfig(), parse_options(parser, argv), 1.0)
        assert config.fused_adam is fast and config.compile is fast
