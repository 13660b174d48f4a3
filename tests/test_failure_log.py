"""Failure logs in: CSV and NPZ fixtures, the own format, the CLI; every kind of bad file rejected whole."""

from __future__ import annotations

import re
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from dmm_rl import FailureMemory
from dmm_rl.cli import main
from dmm_rl.failure_log import load_failures

FIXTURES = Path(__file__).parent / "fixtures"
STATES = torch.tensor(
    [
        [0.0412, 0.5731, -0.2143, -1.2040],
        [-0.1377, -0.3822, 0.2118, 0.9015],
        [0.0245, -0.6145, 0.2097, 1.6512],
        [2.3981, 1.0342, 0.0551, 0.2170],
        [-0.0814, 0.1930, -0.2140, -0.6604],
        [0.0561, 0.9877, -0.2105, -1.8523],
    ]
)
ACTIONS = torch.eye(2)[[0, 1, 1, 1, 0, 0]]
NAMED = {"state_cols": ["cart_x", "cart_v", "pole_angle", "pole_v"], "action_cols": ["action"]}


def test_csv_fixture_default_columns():
    memory = load_failures(FIXTURES / "failures.csv", sigma=0.3, aggregate="max")
    assert (len(memory), memory.state_dim, memory.action_dim) == (6, 4, 2)
    assert torch.equal(memory.states[:6], STATES) and torch.equal(memory.actions[:6], ACTIONS)
    assert float(memory.sigma) == pytest.approx(0.3) and memory.aggregate == "max"
    assert memory.capacity == 100_000


def test_csv_fixture_named_columns_and_action_indices():
    memory = load_failures(FIXTURES / "machine_log.csv", **NAMED, discrete_actions=2, state_dim=4)
    assert len(memory) == 3
    assert torch.equal(memory.states[:3], STATES[[0, 1, 3]]) and torch.equal(
        memory.actions[:3], ACTIONS[[0, 1, 3]]
    )


def test_npz_fixture_and_own_format(tmp_path):
    memory = load_failures(FIXTURES / "failures.npz", capacity=10)
    assert len(memory) == 5 and memory.capacity == 10
    assert torch.equal(memory.states[:5], STATES[:5]) and torch.equal(memory.actions[:5], ACTIONS[:5])
    memory.save(tmp_path / "memory.pt")
    again = load_failures(tmp_path / "memory.pt", sigma=0.2)
    assert torch.equal(again.states[:5], STATES[:5]) and float(again.sigma) == pytest.approx(0.2)
    np.savez(tmp_path / "indices.npz", states=STATES.numpy(), actions=np.array([0, 1, 1, 1, 0, 0]))
    indexed = load_failures(tmp_path / "indices.npz", discrete_actions=2)
    assert torch.equal(indexed.actions[:6], ACTIONS)


def test_load_failures_reads_a_csv_log():
    memory = load_failures(FIXTURES / "failures.csv", sigma=0.3)
    assert torch.equal(memory.states[:6], STATES)


HEADER = "episode,s0,s1,s2,s3,a0,a1\n"
GOOD = "0,0.1,0.2,0.3,0.4,1,0\n"


@pytest.mark.parametrize(
    "rows, message",
    [
        (GOOD + "1,0.1,abc,0.3,0.4,0,1\n", r"row 2 \(line 3\), column 's1': not a number \('abc'\)"),
        (GOOD + GOOD + "2,0.1,0.2,nan,0.4,0,1\n", r"row 3 \(line 4\), column 's2': nan is not finite"),
        (GOOD + "1,0.1,0.2,0.3,-inf,0,1\n", r"row 2 \(line 3\), column 's3': -inf is not finite"),
        ("0,0.1,0.2,0.3,0.4,,0\n", r"row 1 \(line 2\), column 'a0': empty"),
        (GOOD + "1,0.1,0.2,0.3,0.4,0\n", r"row 2 \(line 3\): 6 fields, the header has 7"),
        (GOOD + "1,0.1,0.2,0.3,0.4,0,1,9\n", r"row 2 \(line 3\): 8 fields, the header has 7"),
        (
            GOOD + "\n1,1e39,0.2,0.3,0.4,0,1\n",
            r"row 2 \(line 4\), column 's0': 1e\+39 is beyond the float32 range",
        ),
    ],
    ids=["not a number", "nan", "inf", "empty cell", "too few fields", "too many fields", "out of range"],
)
def test_bad_csv_row_is_named_and_nothing_imported(tmp_path, rows, message):
    path = tmp_path / "log.csv"
    path.write_text(HEADER + rows)
    with pytest.raises(ValueError, match=message) as info:
        load_failures(path)
    assert str(path) in str(info.value)


@pytest.mark.parametrize(
    "header, kwargs, message",
    [
        ("x,y,a0,a1\n", {}, "no columns s0, s1, ... in its header"),
        ("s0,s2,a0,a1\n", {}, r"columns \['s0', 's2'\] must be numbered s0, s1, ... without gaps"),
        ("s0,s0,a0\n", {}, r"names column\(s\) \['s0'\] more than once"),
        (
            HEADER,
            {"state_cols": ["s0", "speed"]},
            r"state_cols names column\(s\) \['speed'\] not in its header",
        ),
        (HEADER, {"state_dim": 3}, "holds state dim 4, but state_dim=3 was asked for"),
        (HEADER, {"discrete_actions": 2}, "discrete_actions needs one action column"),
        ("", {}, "empty; a CSV failure log starts with a header"),
    ],
    ids=[
        "no state columns",
        "gap",
        "duplicate",
        "unknown column",
        "wrong dims",
        "two action columns",
        "empty",
    ],
)
def test_bad_csv_schema(tmp_path, header, kwargs, message):
    path = tmp_path / "log.csv"
    path.write_text(header + (GOOD if header == HEADER else ""))
    with pytest.raises(ValueError, match=message) as info:
        load_failures(path, **kwargs)
    assert str(path) in str(info.value)


@pytest.mark.parametrize(
    "action, message",
    [
        ("2", r"row 2 \(line 3\), column 'action': 2 is not an action index in \[0, 2\)"),
        ("0.5", "0.5 is not"),
    ],
)
def test_bad_action_index(tmp_path, action, message):
    path = tmp_path / "log.csv"
    path.write_text("cart_x,cart_v,pole_angle,pole_v,action\n0,0,0,0,1\n0,0,0,0," + action + "\n")
    with pytest.raises(ValueError, match=message):
        load_failures(path, **NAMED, discrete_actions=2)


def _npz(path: Path, **arrays) -> Path:
    np.savez(path, **arrays)
    return path


@pytest.mark.parametrize(
    "arrays, kwargs, message",
    [
        ({"states": np.ones((4, 3)), "actions": np.ones((4, 2))}, {"state_dim": 4}, "holds state dim 3"),
        ({"states": np.ones((4, 3))}, {}, r"has no array 'actions' \(it has \['states'\]\)"),
        (
            {"states": np.ones(4), "actions": np.ones((4, 2))},
            {},
            r"'states' has shape \(4,\), expected 2 dims",
        ),
        ({"states": np.ones((4, 3)), "actions": np.ones((3, 2))}, {}, "4 states but 3 actions"),
        (
            {"states": np.array([["a"] * 3] * 4), "actions": np.ones((4, 2))},
            {},
            "dtype <U1, expected numbers",
        ),
        (
            {
                "states": np.array([[0, 0, 0], [0, 0, 0], [0, np.nan, 0], [np.inf, 0, 0]]),
                "actions": np.ones((4, 2)),
            },
            {},
            r"row 2, column 1 of 'states': nan is not finite",
        ),
        (
            {"states": np.ones((4, 3)), "actions": np.array([0, 1, 3, 1])},
            {"discrete_actions": 2},
            r"row 2, column 0 of 'actions': 3 is not an action index in \[0, 2\)",
        ),
    ],
    ids=["wrong dims", "missing array", "wrong ndim", "length mismatch", "strings", "nan", "bad index"],
)
def test_bad_npz(tmp_path, arrays, kwargs, message):
    path = _npz(tmp_path / "log.npz", **arrays)
    with pytest.raises(ValueError, match=message) as info:
        load_failures(path, **kwargs)
    assert str(path) in str(info.value)


@pytest.mark.parametrize("suffix", [".csv", ".npz", ".pt"])
@pytest.mark.parametrize("damage", ["truncated", "random bytes"])
def test_damaged_files_name_the_file(tmp_path, suffix, damage):
    source = {".csv": FIXTURES / "failures.csv", ".npz": FIXTURES / "failures.npz"}.get(suffix)
    path = tmp_path / f"log{suffix}"
    if source is None:
        load_failures(FIXTURES / "failures.csv").save(path)
    else:
        shutil.copy(source, path)
    data = path.read_bytes()
    if damage == "truncated":
        path.write_bytes(data[: len(data) // 2])
    else:
        path.write_bytes(np.random.default_rng(0).bytes(len(data)))
    with pytest.raises(ValueError) as info:
        load_failures(path)
    assert str(path) in str(info.value)


def test_wrong_version_or_dims_of_own_format(tmp_path):
    path = tmp_path / "memory.pt"
    load_failures(FIXTURES / "failures.csv").save(path)
    with pytest.raises(ValueError, match=re.escape(f"{path}: holds state_dim=4, but state_dim=3")):
        load_failures(path, state_dim=3)
    payload = torch.load(path, weights_only=True)
    payload["format_version"] = 99
    torch.save(payload, path)
    with pytest.raises(ValueError, match=re.escape(f"{path}: FailureMemory format version 99")):
        load_failures(path)


def test_unknown_format_and_capacity(tmp_path):
    with pytest.raises(ValueError, match=r"log\.txt: unknown failure-log format '.txt'"):
        load_failures(tmp_path / "log.txt")
    shutil.copy(FIXTURES / "failures.csv", tmp_path / "log.txt")
    assert len(load_failures(tmp_path / "log.txt", file_format="csv")) == 6
    with pytest.raises(ValueError, match="holds 6 failures, more than capacity=4; nothing imported"):
        load_failures(FIXTURES / "failures.csv", capacity=4)


def test_cli_import_failures(tmp_path, capsys):
    out = tmp_path / "memory.pt"
    args = ["import-failures", str(FIXTURES / "machine_log.csv"), "--out", str(out), "--sigma", "0.3"]
    args += ["--state-cols", *NAMED["state_cols"], "--action-cols", "action", "--discrete-actions", "2"]
    assert main(args) == 0
    assert "imported 3 failures (state_dim 4, action_dim 2)" in capsys.readouterr().out
    memory = FailureMemory.load(out)
    assert len(memory) == 3 and float(memory.sigma) == pytest.approx(0.3)
    bad = tmp_path / "bad.csv"
    bad.write_text(HEADER + GOOD + "1,0.1,0.2,oops,0.4,0,1\n")
    assert main(["import-failures", str(bad), "--out", str(tmp_path / "never.pt")]) == 1
    err = capsys.readouterr().err
    assert f"dmm-rl import-failures: error: {bad}: row 2 (line 3), column 's2': not a number" in err
    assert not (tmp_path / "never.pt").exists()
