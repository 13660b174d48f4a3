"""Checkpoints: resume equals the uninterrupted run bit for bit; kills lose nothing; bad files are named."""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import multiprocessing
import os
import pickle
import random
import shutil
import signal
import time
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Composite, OneHot, Unbounded
from torchrl.envs import EnvBase, StepCounter, TransformedEnv

from dmm_rl import FailureMemory
from dmm_rl.agents.dqn import DMMConfig, DQNConfig, make_trainer, train
from dmm_rl.comparison.runner import run_comparison
from dmm_rl.experiments.recipe import checkpoint_options
from dmm_rl.runs import checkpoint
from dmm_rl.runs.checkpoint import CheckpointError
from dmm_rl.runs.config import ShieldConfig
from dmm_rl.runs.training import Trainer, TrainResult

DMM = DMMConfig(sigma=0.3, lam=0.5, aggregate="max", state_scale=(2.4, 3.0, 0.21, 3.0))
SHORT = DQNConfig(
    max_frames=1536,
    learning_starts=256,
    frames_per_batch=128,
    updates_per_batch=8,
    target_update_every=16,
    buffer_size=2048,
    eval_every=512,
    eval_episodes=2,
    test_episodes=2,
    hidden=(32, 32),
    progress=False,
    dmm=DMM,
    repeat_kernel=DMM,  # the repeats' memory must resume bit for bit too
)
# A run that saves after every small batch, never evaluates and never ends: the child of the kill test.
LOOP = dataclasses.replace(
    SHORT,
    max_frames=10**9,
    frames_per_batch=32,
    learning_starts=64,
    batch_size=32,
    updates_per_batch=2,
    buffer_size=1024,
    eval_every=10**9,
    target_return=None,
    checkpoint_every=32,
    log_dir=None,
    dmm=dataclasses.replace(DMM, capacity=4096),  # small files: many saves a second
)


class Crash(Exception):
    pass


@contextlib.contextmanager
def crash_at(monkeypatch, frames: int):
    """Inside, a run raises :class:`Crash` at its first log line once it has ``frames`` frames: it dies
    after the lines of the batches before are logged, between two checkpoints."""
    log = Trainer._log

    def crash_later(self, name, value):
        if self.result.frames >= frames:
            raise Crash
        log(self, name, value)

    monkeypatch.setattr(Trainer, "_log", crash_later)
    try:
        yield
    finally:
        monkeypatch.undo()


def assert_resumes_bit_for_bit(
    train, base, tmp_path, monkeypatch, *, every: int, crash: int, **kwargs
) -> tuple[TrainResult, TrainResult]:
    """A run of ``base`` that crashes at ``crash`` frames and resumes from its last checkpoint (one every
    ``every`` frames) ends as the uninterrupted run: the same results, parameters and saved state."""
    ref = train(
        dataclasses.replace(
            base,
            log_dir=str(tmp_path / "ref"),
            checkpoint_every=10**9,
            checkpoint_dir=str(tmp_path / "ref_ck"),
        ),
        **kwargs,
    )
    config = dataclasses.replace(
        base, log_dir=str(tmp_path / "run"), checkpoint_every=every, checkpoint_dir=str(tmp_path / "ck")
    )
    with pytest.raises(Crash), crash_at(monkeypatch, crash):
        train(config, **kwargs)
    resumed = train(config, resume=tmp_path / "ck", **kwargs)
    for name in ("losses", "train_episodes", "eval_history", "test_returns", "failures"):
        assert getattr(resumed, name) == getattr(ref, name), name
    for p, q in zip(ref.actor.parameters(), resumed.actor.parameters()):
        assert torch.equal(p, q)
    same(final_state(tmp_path / "ref_ck"), final_state(tmp_path / "ck"))
    return ref, resumed


def same(a, b, path="state") -> None:
    """Asserts two nested state dicts are equal: tensors bit for bit, everything else with ==."""
    if isinstance(a, dict):
        assert a.keys() == b.keys(), path
        for key in a:
            same(a[key], b[key], f"{path}.{key}")
    elif isinstance(a, torch.Tensor):
        assert a.dtype == b.dtype and a.shape == b.shape and torch.equal(a, b), path
    elif isinstance(a, (list, tuple)):
        assert type(a) is type(b) and len(a) == len(b), path
        for i, (x, y) in enumerate(zip(a, b)):
            same(x, y, f"{path}[{i}]")
    else:
        assert a == b, path


def final_state(root: Path) -> dict:
    state = checkpoint.load_torch(checkpoint.latest(root) / "state.pt")
    del state["trainer"]["loop"]  # the time spent and the next checkpoint's frames differ with the cadence
    for key in ("wall_time_s", "env_steps_per_s"):
        del state["trainer"]["result"][key]
    envs = [state["agent"]["env"], state["eval_env"]]
    if "collection" in state:  # an asynchronous run: the worker's env too
        envs.append(state["collection"]["worker"]["agent"]["env"])
    for env in envs:  # a pickle's bytes depend on object identities
        env["state"] = pickle.dumps(pickle.loads(env["state"]))
    return state


def warm_memory(path: Path, n: int = 5000) -> str:
    """A saved memory of ``n`` CartPole-like failures: enough that the memory takes its indexed path, and
    the replay buffer's DMMReward keeps partial penalties (the cache a resume must carry bit for bit)."""
    g = torch.Generator().manual_seed(0)
    memory = FailureMemory(4, 2, capacity=10_000)
    states = torch.randn(n, 4, generator=g) * torch.tensor([1.0, 1.0, 0.15, 1.5])
    memory.add(states, torch.eye(2)[torch.randint(2, (n,), generator=g)])
    memory.save(path)
    return str(path)


@pytest.mark.slow  # training runs
@pytest.mark.parametrize(
    "warm, asynchronous, steps_before, shield",
    [
        (False, False, 1, False),
        (True, False, 1, False),
        (False, True, 1, False),
        (False, False, 8, False),
        (False, True, 8, False),
        (False, False, 1, True),
        (False, False, 1, "rate"),
        (False, False, 1, "white"),
    ],
    ids=["dense", "indexed-cached", "async", "kstep", "kstep-async", "shield", "rate-shield", "white"],
)
def test_resume_equals_uninterrupted_run(tmp_path, monkeypatch, warm, asynchronous, steps_before, shield):
    base = dataclasses.replace(SHORT, async_collection=asynchronous)
    if steps_before > 1:  # the recorder's per-env history of the last k steps must be in the checkpoint
        base = dataclasses.replace(base, dmm=dataclasses.replace(DMM, steps_before=steps_before, decay=0.8))
    if shield == "white":  # the running statistics and the scale they set
        base = dataclasses.replace(base, dmm=dataclasses.replace(DMM, state_scale=None, running_scale=True))
    elif shield == "rate":  # the visits, written at every step, and the mask they make
        rate = ShieldConfig(rule="rate", probe=0.2)
        base = dataclasses.replace(base, dmm=dataclasses.replace(DMM, aggregate="sum", shield=rate))
    elif shield:  # the mask in the collector's observation, the probes' draws, the weakened weights
        base = dataclasses.replace(base, dmm=dataclasses.replace(DMM, shield=ShieldConfig(probe=0.2)))
    if warm:
        dmm = dataclasses.replace(DMM, capacity=10_000, initial_memory=warm_memory(tmp_path / "warm.pt"))
        base = dataclasses.replace(base, dmm=dmm)
    # the reference saves once, at its end, so that its whole state can be compared
    ref = train(
        dataclasses.replace(
            base,
            log_dir=str(tmp_path / "ref"),
            checkpoint_every=10**9,
            checkpoint_dir=str(tmp_path / "ref_ck"),
        )
    )
    config = dataclasses.replace(
        base, log_dir=str(tmp_path / "run"), checkpoint_every=512, checkpoint_dir=str(tmp_path / "ck")
    )
    with pytest.raises(Crash), crash_at(monkeypatch, 896):  # 384 frames after the checkpoint at 512
        train(config)
    assert checkpoint.latest(tmp_path / "ck").name == "ckpt-000000000512"
    run_logs = tmp_path / "run" / "dmm_seed0" / "scalars"
    assert (run_logs / "train" / "loss.csv").read_text().count("\n") > 3  # lines past the checkpoint

    resumed = train(config, resume=tmp_path / "ck")
    assert resumed.frames == ref.frames == 1536
    for name in ("losses", "train_episodes", "eval_history", "test_returns", "failures", "frames_to_solve"):
        assert getattr(resumed, name) == getattr(ref, name), name
    assert resumed.losses and resumed.failures > 0 and len(resumed.memory) == len(ref.memory)
    if steps_before == 1:
        assert len(resumed.memory) - 5000 * warm == resumed.failures
    assert resumed.memory.penalty_path == ("indexed" if warm else "dense")
    for p, q in zip(ref.actor.parameters(), resumed.actor.parameters()):
        assert torch.equal(p, q)
    assert torch.equal(ref.memory.states, resumed.memory.states)
    # Q-network, target network, optimizer, memory, eps, counters, envs, RNG: the same bits at the end
    same(final_state(tmp_path / "ref_ck"), final_state(tmp_path / "ck"))
    # every CSV log holds the same lines: none twice, none lost
    ref_logs = tmp_path / "ref" / "dmm_seed0" / "scalars"
    files = sorted(p.relative_to(ref_logs) for p in ref_logs.rglob("*.csv"))
    assert files == sorted(p.relative_to(run_logs) for p in run_logs.rglob("*.csv")) and files
    for name in files:
        assert (ref_logs / name).read_bytes() == (run_logs / name).read_bytes(), name


def _train_in_child(config: DQNConfig, resume: Path | None) -> None:
    torch.set_num_threads(1)  # the fork-safe setting (as torch's DataLoader workers)
    train(config, resume=resume)


def _pointer_step(root: Path) -> int:
    try:
        return int((root / checkpoint.POINTER).read_text().split("-")[1])
    except FileNotFoundError:
        return -1


@pytest.mark.slow
def test_sigkilled_saver_always_leaves_a_complete_checkpoint(tmp_path, capsys):
    """20 times: a child trains and saves a checkpoint every 32 frames (resuming the last one); once it has
    saved a new one it is SIGKILLed at a random moment. Every checkpoint on disk must then verify, the latest
    must load whole into a trainer, and none that was complete before the kill may be lost."""
    root = tmp_path / "ck"
    config = dataclasses.replace(LOOP, checkpoint_dir=str(root))
    context = multiprocessing.get_context("fork")  # no re-import per child: 20 children in seconds
    rng = random.Random(6)
    verifier = make_trainer(config)
    steps, phases = [], {"writing": 0, "deleting": 0}
    try:
        for _ in range(20):
            before = _pointer_step(root)
            child = context.Process(target=_train_in_child, args=(config, root if before >= 0 else None))
            child.start()
            deadline = time.monotonic() + 120
            while _pointer_step(root) == before:
                assert child.is_alive(), f"the child died by itself (exit code {child.exitcode})"
                assert time.monotonic() < deadline, "the child saved no checkpoint in 120 s"
                time.sleep(0.002)
            time.sleep(rng.uniform(0.0, 0.35))  # about one delete-collect-train-write cycle
            seen = _pointer_step(root)
            os.kill(child.pid, signal.SIGKILL)
            child.join()
            assert child.exitcode == -signal.SIGKILL
            phases["writing"] += any(root.glob(".tmp-ckpt-*"))  # killed while writing a checkpoint's files
            phases["deleting"] += any(root.glob(".tmp-del-*"))  # ... or while deleting an old one
            for folder in root.glob("ckpt-*"):  # whatever is visible under a checkpoint name is complete
                checkpoint.open_checkpoint(folder)
            folder = verifier.checkpointer.load(root)
            step = int(folder.name.split("-")[1])
            assert step == verifier.result.frames >= seen > before, (step, seen, before)
            assert len(verifier.agent.buffer) == min(step, config.buffer_size)
            steps.append(step)
    finally:
        verifier.close()
    assert len(steps) == 20
    with capsys.disabled():
        print(
            f"\nkill test: 20 runs SIGKILLed, {len(steps)} latest checkpoints verified and loaded "
            f"(frames {steps[0]}..{steps[-1]}); killed while writing a checkpoint {phases['writing']}x, "
            f"while deleting an old one {phases['deleting']}x; none lost"
        )


# -- bad files ----------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def saved(tmp_path_factory) -> Path:
    """A checkpoint folder of a short LOOP-like run (its final one, with a filled buffer)."""
    root = tmp_path_factory.mktemp("saved") / "ck"
    train(dataclasses.replace(LOOP, max_frames=128, checkpoint_dir=str(root)))
    return checkpoint.latest(root)


@pytest.fixture(scope="module")
def loader():
    trainer = make_trainer(LOOP)
    yield trainer
    trainer.close()


def _corrupt(folder: Path, case: str) -> Path:
    """Spoils one file of ``folder`` in the way ``case`` says; returns the file the error must name."""
    manifest = folder / checkpoint.MANIFEST
    state = folder / "state.pt"
    buffer_file = max(
        (p for p in (folder / "buffer").rglob("*") if p.is_file()), key=lambda p: p.stat().st_size
    )
    noise = random.Random(0)
    if case == "truncated state":
        state.write_bytes(state.read_bytes()[: state.stat().st_size // 2])
        return state
    if case == "truncated buffer":
        buffer_file.write_bytes(buffer_file.read_bytes()[:-7])
        return buffer_file
    if case == "random bytes state":
        state.write_bytes(noise.randbytes(state.stat().st_size))
        return state
    if case == "random bytes manifest":
        manifest.write_bytes(noise.randbytes(300))
        return manifest
    data = json.loads(manifest.read_text())
    if case == "wrong version":
        data["format_version"] = 99
    elif case == "unreadable state, valid checksum":  # a file this code did not write, hashed as if it had
        state.write_bytes(b"not a torch file at all")
        data["files"]["state.pt"] = {"bytes": state.stat().st_size, "sha256": checkpoint._hash(state)}
    manifest.write_text(json.dumps(data))
    return state if case.startswith("unreadable") else manifest


@pytest.mark.parametrize(
    "case, message",
    [
        ("truncated state", "truncated"),
        ("truncated buffer", "truncated"),
        ("random bytes state", "corrupt"),
        ("random bytes manifest", "not a readable checkpoint manifest"),
        ("wrong version", "format version 99, this dmm_rl reads version 2"),
        ("unreadable state, valid checksum", "not a readable checkpoint file"),
    ],
)
def test_bad_checkpoint_files_name_the_file(saved, loader, tmp_path, case, message):
    folder = shutil.copytree(saved, tmp_path / saved.name)
    bad = _corrupt(folder, case)
    with pytest.raises(CheckpointError, match=message) as info:
        loader.checkpointer.load(folder)
    assert str(bad) in str(info.value)
    assert info.value.__cause__ is None  # the message is the whole story, not a pickle traceback


def test_checkpoint_of_other_dims_or_settings_is_refused(saved):
    manifest = str(saved / checkpoint.MANIFEST)
    for config, message in (
        # Acrobot: 6 observations, 3 actions (no DMM, and no repeats by CartPole's kernel)
        (dataclasses.replace(LOOP, env_id="Acrobot-v1", dmm=None, repeat_kernel=None), "dims"),
        (dataclasses.replace(LOOP, lr=1e-4), "other settings .*lr: saved 0.0023, now 0.0001"),
    ):
        trainer = make_trainer(config)
        try:
            with pytest.raises(CheckpointError, match=message) as info:
                trainer.checkpointer.load(saved)
            assert manifest in str(info.value)
        finally:
            trainer.close()


def test_missing_or_garbled_pointer(tmp_path, loader):
    with pytest.raises(CheckpointError, match="no such checkpoint folder"):
        loader.checkpointer.load(tmp_path / "nowhere")
    (tmp_path / "empty").mkdir()
    with pytest.raises(CheckpointError, match="holds no checkpoint"):
        loader.checkpointer.load(tmp_path / "empty")
    (tmp_path / "empty" / checkpoint.POINTER).write_text("../../etc")
    with pytest.raises(CheckpointError, match=f"{tmp_path / 'empty' / 'latest'}: does not name a checkpoint"):
        loader.checkpointer.load(tmp_path / "empty")


def test_fresh_start_over_a_checkpoint_is_refused(saved):
    with pytest.raises(CheckpointError, match="a checkpoint of this run exists; continue it with resume="):
        train(dataclasses.replace(LOOP, max_frames=128, checkpoint_dir=str(saved.parent)))


def test_a_second_writer_of_a_run_is_refused_until_the_first_closes(tmp_path):
    """One process writes a run's checkpoints at a time, from its first save on (a resumed run beside a
    killed comparison's worker that still trains the same run would move ``latest`` back and forth)."""
    config = dataclasses.replace(LOOP, max_frames=128, checkpoint_dir=str(tmp_path / "run"))
    first, second = make_trainer(config), make_trainer(config)
    try:
        first.checkpointer.save()
        with pytest.raises(CheckpointError, match=rf"run: another process \(pid {os.getpid()}\) is writing"):
            second.checkpointer.save()
        first.close()
        checkpoint.lock(tmp_path / "run").close()  # free once the first is closed
    finally:
        first.close()
        second.close()


# -- the atomic scheme --------------------------------------------------------------------------------------
def test_save_is_all_or_nothing_and_keeps_the_newest(tmp_path):
    root = tmp_path / "ck"

    def write(n):
        return lambda folder: (folder / "data.bin").write_bytes(bytes([n]) * 1000)

    def broken(folder):
        (folder / "data.bin").write_bytes(b"half")
        raise OSError("disk full")

    checkpoint.save(root, 1, write(1), meta={"n": 1})
    with pytest.raises(OSError, match="disk full"):
        checkpoint.save(root, 2, broken, meta={})
    assert sorted(p.name for p in root.iterdir()) == ["ckpt-000000000001", "latest"]
    folder, manifest = checkpoint.open_checkpoint(root)
    assert manifest["meta"] == {"n": 1} and (folder / "data.bin").read_bytes() == bytes([1]) * 1000
    (root / ".tmp-ckpt-000000000002-x").mkdir()  # a save killed mid-way: cleared by the next one
    for n in (2, 3):
        checkpoint.save(root, n, write(n), meta={}, keep=2)
    assert sorted(p.name for p in root.iterdir()) == ["ckpt-000000000002", "ckpt-000000000003", "latest"]
    assert checkpoint.latest(root).name == "ckpt-000000000003"
    with pytest.raises(CheckpointError, match="current checkpoint already"):
        checkpoint.save(root, 3, write(3), meta={})


# -- env state ----------------------------------------------------------------------------------------------
class RandomWalk(EnvBase):
    """A native TorchRL env whose state (position, its own generator) is in no state_dict."""

    def __init__(self) -> None:
        super().__init__()
        self.observation_spec = Composite(observation=Unbounded(shape=(1,)))
        self.action_spec = OneHot(2)
        self.reward_spec = Unbounded(shape=(1,))
        self._generator = torch.Generator().manual_seed(0)
        self._position = torch.zeros(1)

    def _reset(self, tensordict=None, **kwargs):
        self._position = torch.randn(1, generator=self._generator)
        return TensorDict(observation=self._position.clone(), done=torch.zeros(1, dtype=torch.bool))

    def _step(self, tensordict):
        step = (
            tensordict["action"].long().argmax().float() * 2
            - 1
            + 0.1 * torch.randn(1, generator=self._generator)
        )
        self._position = self._position + step
        done = self._position.abs() > 3
        return TensorDict(observation=self._position.clone(), reward=-self._position.abs(), done=done)

    def _set_seed(self, seed):
        self._generator.manual_seed(seed)


class RandomWalkWithState(RandomWalk):
    """The same env with the optional pair of methods that dmm_rl.runs.checkpoint uses."""

    def env_state(self) -> dict:
        return {"position": self._position.clone(), "generator": self._generator.get_state()}

    def load_env_state(self, state: dict) -> None:
        self._position = state["position"].clone()
        self._generator.set_state(state["generator"])


def test_native_env_needs_state_methods():
    for probe in (checkpoint.check_env_state, checkpoint.env_state):
        with pytest.raises(CheckpointError, match="cannot save the state of RandomWalk: .*env_state()"):
            probe(TransformedEnv(RandomWalk(), StepCounter()))
    checkpoint.check_env_state(TransformedEnv(RandomWalkWithState(), StepCounter()))
    env = TransformedEnv(RandomWalkWithState(), StepCounter())
    carrier = env.rollout(5, break_when_any_done=False, return_contiguous=False)[-1]["next"]
    blob = checkpoint.env_state(env)
    runs = []
    for _ in range(2):  # the same random actions from the same env state: the same walk
        torch.manual_seed(0)
        runs.append(env.rollout(20, auto_reset=False, tensordict=carrier.clone(), break_when_any_done=False))
        checkpoint.load_env_state(env, blob)
    after, again = runs
    assert torch.equal(after["next", "observation"], again["next", "observation"])


# -- recipes ------------------------------------------------------------------------------------------------
@pytest.mark.slow
def test_comparison_checkpoints_each_run_and_resumes(tmp_path):
    base = dataclasses.replace(LOOP, max_frames=96, eval_every=64, eval_episodes=1, test_episodes=2)
    agents, root = {"dqn": None, "dmm": DMM}, tmp_path / "ck"
    with pytest.raises(FileNotFoundError, match="resume needs an existing checkpoint_dir"):
        run_comparison(base, agents, [0], checkpoint_dir=root, resume=True)
    first = run_comparison(base, agents, [0], checkpoint_dir=root)
    assert sorted(p.name for p in root.iterdir()) == ["dmm_seed0", "dqn_seed0"]
    again = run_comparison(base, agents, [0], checkpoint_dir=root, resume=True)  # finished: only the test
    assert [r.test_returns for r in again] == [r.test_returns for r in first]
    assert [r.train_episodes for r in again] == [r.train_episodes for r in first]

    parser = argparse.Namespace(checkpoint_every=None, resume=None)
    assert checkpoint_options(parser, "results/x") == {}
    parser.checkpoint_every = 500
    assert checkpoint_options(parser, "results/x") == {
        "checkpoint_dir": "results/x/checkpoints",
        "resume": False,
    }
    parser.resume = str(root)
    assert checkpoint_options(parser, "results/x") == {"checkpoint_dir": str(root), "resume": True}
