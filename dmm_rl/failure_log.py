"""Failure logs of a real machine into a :class:`~dmm_rl.FailureMemory`: CSV, NPZ or the memory's own file.

Each failure is one state vector and one action encoding (one-hot for a discrete action, raw for a continuous
one). The formats:

- CSV: a header line names the columns. By default the state is in columns ``s0, s1, ...`` and the action in
  ``a0, a1, ...`` (numbered from 0 without gaps); other columns (time, episode, ...) are ignored. Or name the
  columns with ``state_cols`` / ``action_cols``. With ``discrete_actions=n`` the action is one column of
  integer indices in ``[0, n)``, stored one-hot.
- NPZ: arrays ``states`` ``[N, state_dim]`` and ``actions`` ``[N, action_dim]`` (or ``[N]`` indices with
  ``discrete_actions``).
- ``.pt``: a file written by :meth:`FailureMemory.save`.

A log of every step, safe ones included (the data a safety critic is pretrained on by TD, as Recovery RL's
offline transitions), is read by :func:`load_transitions`: a CSV with the state and next-state columns, the
action index, the failure mark and the episode's end flags, into a TensorDict of transitions.

A machine logs its sensors in their own units; ``state_divisor`` divides each state column by a number to
give the agent's observation units (e.g. the peg task's force N, hole, angle deg by its ``SCALE``), so that
the imported points lie where the agent's own failures do. :func:`write_csv` writes a memory back as such a
log (the inverse: states multiplied by the same numbers, a discrete action as its index).

Every row is checked (the number of fields, numbers, finiteness, the float range of the memory, the dims asked
for, the action indices) before anything is stored: a bad file raises a ``ValueError`` naming the file, the
row and the column, and no memory is made.

Examples:
    >>> from dmm_rl.failure_log import load_failures
    >>> memory = load_failures("tests/fixtures/failures.csv", sigma=0.3)  # columns s0..s3, a0, a1
    >>> len(memory), memory.state_dim, memory.action_dim
    (6, 4, 2)
"""

from __future__ import annotations

import csv
import os
import re
import zipfile
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict

from dmm_rl import validation
from dmm_rl.memory import FailureMemory

FORMATS = {".csv": "csv", ".npz": "npz", ".pt": "pt", ".pth": "pt"}
_DEFAULT_CAPACITY = 100_000


@dataclass
class _Table:
    """Parsed rows before any check: ``states`` ``[N, S]``, ``actions`` ``[N, A]`` (``[N, 1]`` indices for
    discrete actions), float64; how to name a row and each column in an error."""

    states: np.ndarray
    actions: np.ndarray
    columns: dict[str, list[str]]  # "states" / "actions" -> a label per column
    row: Callable[[int], str]  # a 0-based row index -> its label


def load_failures(
    path: str | os.PathLike,
    *,
    state_cols: Sequence[str] | None = None,
    action_cols: Sequence[str] | None = None,
    discrete_actions: int | None = None,
    state_dim: int | None = None,
    action_dim: int | None = None,
    file_format: str | None = None,
    state_divisor: Sequence[float] | None = None,
    **memory_kwargs: Any,
) -> FailureMemory:
    """Reads the failures of a CSV, NPZ or FailureMemory file into a new :class:`FailureMemory`.

    Args:
        path: the file; its suffix (``.csv``, ``.npz``, ``.pt``) gives the format unless ``file_format`` does.
        state_cols, action_cols: CSV column names of the state and the action (default ``s0..``, ``a0..``).
        discrete_actions: the number of discrete actions when the action is an index (stored one-hot).
        state_dim, action_dim: the dims the file must have (e.g. your env's); default: whatever it holds.
        file_format: ``"csv"``, ``"npz"`` or ``"pt"``, for a file whose suffix says otherwise.
        state_divisor: one finite number != 0 per state column (CSV, NPZ): the states are divided by it
            (sensor units to the agent's observation units); None keeps them as they are.
        **memory_kwargs: for :class:`FailureMemory` (``sigma``, ``state_scale``, ``aggregate``, ``capacity``,
            ...). The capacity defaults to ``max(100_000, rows)``; one smaller than the rows is an error.

    Raises:
        ValueError: a bad file, naming the file and, for a bad value, its row and column.
    """
    path = Path(path)
    kind = file_format or FORMATS.get(path.suffix.lower())
    if kind not in FORMATS.values():
        raise ValueError(
            f"{path}: unknown failure-log format {file_format or path.suffix!r}; use a .csv, .npz or .pt "
            f"file (or file_format='csv' | 'npz' | 'pt')."
        )
    if discrete_actions is not None:
        validation.integer(discrete_actions, "discrete_actions", "load_failures")
    if kind == "pt":
        if state_divisor is not None:
            raise ValueError(f"{path}: state_divisor applies to CSV and NPZ logs, not to a saved memory.")
        dims = {k: v for k, v in (("state_dim", state_dim), ("action_dim", action_dim)) if v is not None}
        try:
            return FailureMemory.load(path, **dims, **memory_kwargs)
        except ValueError as err:
            message = str(err)
            raise ValueError(message if str(path) in message else f"{path}: {message}") from None
    if kind == "csv":
        table = _read_csv(path, state_cols, action_cols, discrete_actions is not None)
    else:
        table = _read_npz(path, discrete_actions is not None)
    if state_divisor is not None:
        table.states = table.states / _divisor(path, state_divisor, table.states.shape[1])
    states, actions = _checked(path, table, discrete_actions, memory_kwargs.get("dtype", torch.float32))
    for name, array, want in (("state", states, state_dim), ("action", actions, action_dim)):
        if want is not None and array.shape[1] != want:
            raise ValueError(
                f"{path}: holds {name} dim {array.shape[1]}, but {name}_dim={want} was asked for."
            )
    rows = len(states)
    capacity = validation.integer(
        memory_kwargs.pop("capacity", max(_DEFAULT_CAPACITY, rows)), "capacity", "load_failures"
    )
    if rows > capacity:
        raise ValueError(f"{path}: holds {rows} failures, more than capacity={capacity}; nothing imported.")
    memory = FailureMemory(states.shape[1], actions.shape[1], capacity=capacity, **memory_kwargs)
    memory.add(torch.from_numpy(states), torch.from_numpy(actions))
    return memory


def load_transitions(
    path: str | os.PathLike,
    *,
    discrete_actions: int,
    state_divisor: Sequence[float] | None = None,
    action_col: str = "action",
    failure_col: str = "violation",
    terminated_col: str = "terminated",
    truncated_col: str = "truncated",
    next_prefix: str = "next_",
) -> TensorDict:
    """Reads a machine's CSV log of transitions, one row per step, into a TensorDict ``[N]`` in TorchRL's
    layout: ``"observation"``, ``"action"`` (one-hot, long), and under ``"next"`` the ``"observation"``,
    the ``"failure"`` mark, ``"terminated"``, ``"truncated"``, ``"done"`` and a zero ``"reward"``.

    The state's columns are those of the header that have a ``next_prefix`` partner (``force_N`` and
    ``next_force_N``), in the header's order; the action is one column of indices in ``[0,
    discrete_actions)``; the failure, terminated and truncated columns hold 0 or 1. ``state_divisor``
    divides both states' columns (sensor units to the agent's observation units), as :func:`load_failures`.

    Raises:
        ValueError: a bad file (a missing column, a bad number, a flag other than 0/1, an action out of
            range), naming the file, the row and the column; nothing is read.
    """
    path = Path(path)
    validation.integer(discrete_actions, "discrete_actions", "load_transitions")
    try:
        with open(path, newline="") as f:
            reader = csv.reader(f)
            header = [name.strip() for name in next(reader, [])]
            rows = [(reader.line_num, fields) for fields in reader if fields]
    except UnicodeDecodeError as err:
        raise ValueError(f"{path}: not a text (CSV) file ({err}).") from None
    except csv.Error as err:
        raise ValueError(f"{path}: not a readable CSV file ({err}).") from None
    states = [n for n in header if next_prefix + n in header]
    flags = (failure_col, terminated_col, truncated_col)
    missing = [n for n in (action_col, *flags) if n not in header]
    if not states or missing:
        raise ValueError(
            f"{path}: a transition log needs state columns with {next_prefix!r} partners and the columns "
            f"{[action_col, *flags]}; its header {header} lacks {missing or 'the state columns'}."
        )
    index = {name: i for i, name in enumerate(header)}
    wanted = [*states, *(next_prefix + n for n in states), action_col, *flags]
    values = np.empty((len(rows), len(wanted)))
    for r, (line, fields) in enumerate(rows):
        where = f"{path}: row {r + 1} (line {line})"
        if len(fields) != len(header):
            raise ValueError(f"{where}: {len(fields)} fields, the header has {len(header)}.")
        values[r] = [_number(where, name, fields[index[name]]) for name in wanted]
        bad = [n for n, v in zip(wanted, values[r]) if not np.isfinite(v)]
        bad += [n for n, v in zip(flags, values[r, -3:]) if v not in (0.0, 1.0)]
        action = values[r, 2 * len(states)]
        if not (action == round(action) and 0 <= action < discrete_actions):
            bad.append(action_col)
        if bad:
            raise ValueError(
                f"{where}, column {bad[0]!r}: {fields[index[bad[0]]].strip()!r} is not finite, not a 0/1 "
                f"flag or not an action index in [0, {discrete_actions}); nothing read."
            )
    dim = len(states)
    divisor = _divisor(path, state_divisor, dim) if state_divisor is not None else np.ones(dim)
    obs, next_obs = values[:, :dim] / divisor, values[:, dim : 2 * dim] / divisor
    as_flag = [torch.from_numpy(values[:, -3 + k] == 1)[:, None] for k in range(3)]
    actions = torch.from_numpy(values[:, 2 * dim].astype(np.int64))
    return TensorDict(
        {
            "observation": torch.from_numpy(obs).float(),
            "action": torch.nn.functional.one_hot(actions, discrete_actions),
            "next": {
                "observation": torch.from_numpy(next_obs).float(),
                "failure": as_flag[0],
                "terminated": as_flag[1],
                "truncated": as_flag[2],
                "done": as_flag[1] | as_flag[2],
                "reward": torch.zeros(len(rows), 1),
            },
        },
        [len(rows)],
    )


def _divisor(path: Path, divisor: Sequence[float], state_dim: int) -> np.ndarray:
    """``divisor`` as an array of ``state_dim`` finite non-zero numbers, or a ValueError saying why not."""
    try:
        values = np.asarray(divisor, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise ValueError(f"{path}: state_divisor must be numbers, got {divisor!r}.") from None
    if len(values) != state_dim:
        raise ValueError(
            f"{path}: state_divisor has {len(values)} numbers, the states have {state_dim} columns."
        )
    if not (np.isfinite(values) & (values != 0)).all():
        raise ValueError(f"{path}: state_divisor must be finite and non-zero, got {values.tolist()}.")
    return values


def write_csv(
    memory: FailureMemory,
    path: str | os.PathLike,
    *,
    state_cols: Sequence[str] | None = None,
    action_col: str | None = None,
    state_multiplier: Sequence[float] | None = None,
) -> int:
    """Writes the failures of ``memory`` as a CSV log that :func:`load_failures` reads back: a header, then
    one row per failure, oldest first. States are multiplied by ``state_multiplier`` (the observation units
    back to the sensors'; import with the same numbers as ``state_divisor``); with ``action_col`` the action
    (one-hot) is written as its index in that one column, else as columns ``a0, a1, ...``. Returns the rows.
    """
    path = Path(path)
    n, slots = len(memory), memory.capacity
    order = (
        torch.arange(n) if int(memory.total_added) <= slots else (torch.arange(n) + memory.total_added) % n
    )
    states = memory.states[order].double().numpy()
    actions = memory.actions[order].double().numpy()
    state_cols = list(state_cols) if state_cols is not None else [f"s{j}" for j in range(memory.state_dim)]
    if len(state_cols) != memory.state_dim:
        raise ValueError(f"write_csv: {len(state_cols)} state_cols for a state of dim {memory.state_dim}.")
    if state_multiplier is not None:
        states = states * _divisor(path, state_multiplier, memory.state_dim)
    if action_col is not None:
        one_hot = ((actions == 0) | (actions == 1)).all(1) & (actions.sum(1) == 1)
        if not one_hot.all():
            raise ValueError(
                "write_csv: action_col needs one-hot actions; write continuous ones as a0, a1, ..."
            )
        action_values, action_cols = actions.argmax(1)[:, None], [action_col]
    else:
        action_values, action_cols = actions, [f"a{j}" for j in range(memory.action_dim)]
    rows = [[*(f"{v:.9g}" for v in s), *(f"{v:.9g}" for v in a)] for s, a in zip(states, action_values)]
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow([*state_cols, *action_cols])
        writer.writerows(rows)
    return len(rows)


def _checked(
    path: Path, table: _Table, discrete_actions: int | None, dtype: torch.dtype
) -> tuple[np.ndarray, np.ndarray]:
    """Every value finite and within the memory dtype's range (beyond it, it would be stored as inf), every
    action index an integer in range; returns the states and the action encodings."""
    limit = torch.finfo(dtype).max
    for part, array in (("states", table.states), ("actions", table.actions)):
        finite = np.isfinite(array)
        bad = np.argwhere(~finite | (np.abs(np.where(finite, array, 0.0)) > limit))
        if len(bad):
            i, j = (int(k) for k in bad[0])
            problem = "not finite" if not finite[i, j] else f"beyond the {str(dtype)[6:]} range of the memory"
            raise ValueError(
                f"{path}: {table.row(i)}, column {table.columns[part][j]}: {array[i, j]:g} is {problem}; "
                f"nothing imported."
            )
    if discrete_actions is None:
        return table.states, table.actions
    index = table.actions[:, 0]
    bad = np.flatnonzero((index != np.round(index)) | (index < 0) | (index >= discrete_actions))
    if len(bad):
        i = int(bad[0])
        raise ValueError(
            f"{path}: {table.row(i)}, column {table.columns['actions'][0]}: {index[i]:g} is not an action "
            f"index in [0, {discrete_actions}); nothing imported."
        )
    return table.states, np.eye(discrete_actions)[index.astype(np.int64)]


# -- formats ------------------------------------------------------------------------------------------------
def _read_csv(
    path: Path, state_cols: Sequence[str] | None, action_cols: Sequence[str] | None, discrete: bool
) -> _Table:
    try:
        with open(path, newline="") as f:
            reader = csv.reader(f)
            header = next(reader, None)
            if header is None:
                raise ValueError(f"{path}: empty; a CSV failure log starts with a header naming its columns.")
            header = [name.strip() for name in header]
            dupes = sorted({n for n in header if header.count(n) > 1})
            if dupes:
                raise ValueError(f"{path}: the header names column(s) {dupes} more than once.")
            columns = {
                "states": _columns(path, header, state_cols, "s", "state_cols"),
                "actions": _columns(path, header, action_cols, "a", "action_cols"),
            }
            if discrete and len(columns["actions"]) != 1:
                raise ValueError(
                    f"{path}: discrete_actions needs one action column of indices, got {columns['actions']}."
                )
            index = {name: i for i, name in enumerate(header)}
            values: dict[str, list[list[float]]] = {"states": [], "actions": []}
            lines = []
            for fields in reader:
                if not fields:  # a blank line
                    continue
                lines.append(reader.line_num)
                where = f"{path}: row {len(lines)} (line {reader.line_num})"
                if len(fields) != len(header):
                    raise ValueError(f"{where}: {len(fields)} fields, the header has {len(header)}.")
                for part, names in columns.items():
                    values[part].append([_number(where, name, fields[index[name]]) for name in names])
    except UnicodeDecodeError as err:
        raise ValueError(f"{path}: not a text (CSV) file ({err}).") from None
    except csv.Error as err:
        raise ValueError(f"{path}: not a readable CSV file ({err}).") from None
    arrays = {
        part: np.array(values[part], dtype=np.float64).reshape(-1, len(names))
        for part, names in columns.items()
    }
    labels = {part: [repr(n) for n in names] for part, names in columns.items()}
    return _Table(arrays["states"], arrays["actions"], labels, lambda i: f"row {i + 1} (line {lines[i]})")


def _columns(
    path: Path, header: list[str], chosen: Sequence[str] | None, prefix: str, option: str
) -> list[str]:
    """The named columns (all in the header), or the numbered ``<prefix>0, <prefix>1, ...`` ones."""
    if chosen is not None:
        chosen = list(chosen)
        missing = [name for name in chosen if name not in header]
        if not chosen or missing:
            raise ValueError(
                f"{path}: {option} names column(s) {missing or chosen} not in its header {header}."
            )
        return chosen
    numbered = sorted((int(m.group(1)), n) for n in header if (m := re.fullmatch(rf"{prefix}(\d+)", n)))
    if not numbered:
        raise ValueError(
            f"{path}: no columns {prefix}0, {prefix}1, ... in its header {header}; name them so, or pass "
            f"{option} (--{option.replace('_', '-')})."
        )
    if [i for i, _ in numbered] != list(range(len(numbered))):
        raise ValueError(
            f"{path}: columns {[n for _, n in numbered]} must be numbered {prefix}0, {prefix}1, ... "
            f"without gaps."
        )
    return [n for _, n in numbered]


def _number(where: str, column: str, cell: str) -> float:
    """A cell's number; non-finite values pass here and are rejected, with the others, by ``_checked``."""
    text = cell.strip()
    if not text:
        raise ValueError(f"{where}, column {column!r}: empty; nothing imported.")
    try:
        return float(text)
    except ValueError:
        raise ValueError(
            f"{where}, column {column!r}: not a number ({text[:40]!r}); nothing imported."
        ) from None


def _read_npz(path: Path, discrete: bool) -> _Table:
    try:
        with np.load(path, allow_pickle=False) as npz:
            arrays = {name: npz[name] for name in npz.files}
    except FileNotFoundError:
        raise
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as err:
        raise ValueError(f"{path}: not a readable NPZ file ({type(err).__name__}: {err}).") from None
    for name in ("states", "actions"):
        if name not in arrays:
            raise ValueError(f"{path}: has no array {name!r} (it has {sorted(arrays)}).")
    states, actions = arrays["states"], arrays["actions"]
    if discrete and actions.ndim == 1:
        actions = actions[:, None]
    for name, array in (("states", states), ("actions", actions)):
        if array.ndim != 2 or (name == "actions" and discrete and array.shape[1] != 1):
            want = "[N] or [N, 1] action indices" if name == "actions" and discrete else "2 dims [N, dim]"
            raise ValueError(f"{path}: array {name!r} has shape {array.shape}, expected {want}.")
        if array.dtype.kind not in "biuf":
            raise ValueError(f"{path}: array {name!r} has dtype {array.dtype}, expected numbers.")
    if len(states) != len(actions):
        raise ValueError(f"{path}: {len(states)} states but {len(actions)} actions.")
    labels = {
        name: [f"{j} of {name!r}" for j in range(a.shape[1])]
        for name, a in (("states", states), ("actions", actions))
    }
    return _Table(states.astype(np.float64), actions.astype(np.float64), labels, lambda i: f"row {i}")
