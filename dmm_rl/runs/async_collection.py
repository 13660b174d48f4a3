"""Collection overlapped with learning: a run's collector in a worker process, one batch ahead of the learner.

The worker builds the same agent from the run's config and env factory and steps its TorchRL ``Collector``
(its training env with the recorder, its policy with the exploration). While the learner trains on batch
``k``, the worker collects batch ``k + 1`` with the policy weights the learner had after batch ``k - 1``: a
policy lag of exactly one batch, at fixed points, so a run stays deterministic per seed (the worker's random
stream is its own, so a run is not the sequential run of the same seed). The worker's recorder writes its
own memory, which its readers (failure-aware exploration, a penalty at collection time) see at once, as in a
sequential run; the points it added travel back with their batch and are added to the learner's memory in
the same order, so that the learner's memory after batch ``k`` holds what a sequential run's would.

A checkpoint waits for the batch in flight and saves it with the worker's state (its agent, env and random
streams): a resumed run is the uninterrupted one, bit for bit on CPU.
"""

from __future__ import annotations

import multiprocessing
import pickle
import random
import traceback
from collections.abc import Callable, Iterator
from typing import Any

import numpy
import torch
from tensordict import TensorDict, TensorDictBase

from dmm_rl.memory import FailureMemory
from dmm_rl.runs import checkpoint
from dmm_rl.runs.config import RunConfig

Failures = tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None  # states, actions, weights


class CollectionError(RuntimeError):
    """The collection worker failed or died; the message holds its traceback or exit code."""


def new_failures(memory: FailureMemory | None, total_before: int) -> Failures:
    """The points ``memory`` gained since its ``total_added`` was ``total_before``, oldest first."""
    if memory is None:
        return None
    added = int(memory.total_added) - total_before
    if added == 0:
        return None
    if added > memory.capacity:
        raise CollectionError(
            f"{added} failure points in one batch overflow the memory's capacity {memory.capacity}: give it "
            "a capacity of at least frames_per_batch * steps_before."
        )
    slots = (torch.arange(added) + total_before) % memory.capacity
    return memory.states[slots].clone(), memory.actions[slots].clone(), memory.weights[slots].clone()


def _send(connection, message: tuple) -> None:
    """Pickles to bytes (tensors copied): cheaper for small batches than sharing each tensor's storage."""
    connection.send_bytes(pickle.dumps(message, protocol=pickle.HIGHEST_PROTOCOL))


def _recv(connection) -> tuple:
    return pickle.loads(connection.recv_bytes())


def _worker(connection, agent_class: type, config: RunConfig, make_env: Callable) -> None:
    """The worker's loop: builds the agent, then answers "collect", "state", "load" and "close"."""
    try:
        torch.set_num_threads(config.num_threads)
        torch.manual_seed(config.seed)  # and numpy's and Python's: a worker's global streams are its own
        numpy.random.seed(config.seed)
        random.seed(config.seed)
        base_env = make_env()
        base_env.set_seed(config.seed)
        agent = agent_class(config, base_env)
        batches = iter(agent.collector)
        _send(connection, ("ready", None))
        while True:
            command, payload = _recv(connection)
            if command == "collect":
                agent.actor.load_state_dict(payload)
                before = int(agent.memory.total_added) if agent.memory is not None else 0
                data = next(batches)
                agent.collected(data)
                _send(connection, ("batch", (data, new_failures(agent.memory, before))))
            elif command == "state":
                _send(connection, ("state", {"agent": agent.state_dict(), "rng": checkpoint.rng_state()}))
            elif command == "load":
                agent.load_state_dict(payload["agent"])
                checkpoint.set_rng_state(payload["rng"])
                _send(connection, ("loaded", None))
            elif command == "close":
                agent.collector.shutdown()
                base_env.close()
                return
    except Exception:  # noqa: BLE001 - everything goes back to the learner, which raises it
        _send(connection, ("error", traceback.format_exc()))


class AsyncCollection:
    """The batches of ``agent``'s run, collected one batch ahead in a worker process (see the module
    docstring). Iterate it as a collector; ``close()`` stops the worker.

    Args:
        agent_class: the agent class the worker builds (as :func:`dmm_rl.runs.run.build` does).
        config: the run's settings (``frame_budget`` sets the number of batches).
        make_env: a picklable factory of the untransformed training env.
        agent: the learner's agent: its actor's weights go to the worker, the worker's failures to its memory.
    """

    def __init__(self, agent_class: type, config: RunConfig, make_env: Callable, agent: Any) -> None:
        self.agent = agent
        self.batches = config.frame_budget // config.frames_per_batch
        self.requested = self.delivered = 0
        self.in_flight = False
        self.pending: tuple[TensorDictBase, Failures] | None = None  # received, not yet given to the learner
        context = multiprocessing.get_context("spawn")
        self._connection, child = context.Pipe()
        self._process = context.Process(
            target=_worker, args=(child, agent_class, config, make_env), daemon=True, name="dmm_rl-collector"
        )
        try:
            self._process.start()
        except Exception as err:  # noqa: BLE001 - spawn pickles the factory: say which part must pickle
            raise ValueError(
                f"async_collection: the env factory, the config and the agent class go to the collection "
                f"worker by pickling, and one does not pickle ({type(err).__name__}: {err}); use a "
                "module-level function or a functools.partial of one."
            ) from err
        finally:
            child.close()
        self._expect("ready")

    def __iter__(self) -> Iterator[TensorDictBase]:
        while self.delivered < self.batches:
            if self.pending is None:
                if not self.in_flight:
                    self._request()
                self.pending = self._receive()
            (data, failures), self.pending = self.pending, None
            self.delivered += 1
            if failures is not None and self.agent.memory is not None:
                self.agent.memory.add(*failures)
            if self.requested < self.batches:
                self._request()  # the next batch, with the weights after the previous one's updates
            yield data

    def _request(self) -> None:
        _send(self._connection, ("collect", self.agent.actor.state_dict()))
        self.requested += 1
        self.in_flight = True

    def _receive(self) -> tuple[TensorDictBase, Failures]:
        batch = self._expect("batch")
        self.in_flight = False
        return batch

    def _expect(self, reply: str) -> Any:
        try:
            kind, payload = _recv(self._connection)
        except (EOFError, OSError):
            self._process.join(timeout=5)
            raise CollectionError(
                f"the collection worker died (exit code {self._process.exitcode})."
            ) from None
        if kind == "error":
            raise CollectionError(f"the collection worker failed:\n{payload}")
        if kind != reply:
            raise CollectionError(f"the collection worker answered {kind!r}, expected {reply!r}.")
        return payload

    # -- state ----------------------------------------------------------------------------------------
    def state_dict(self) -> dict:
        """The worker's state after the batch in flight (waited for) and that batch, not yet learned."""
        if self.in_flight:
            self.pending = self._receive()
        _send(self._connection, ("state", None))
        pending = None
        if self.pending is not None:
            data, failures = self.pending
            pending = {"data": data.to_dict(), "batch_size": list(data.batch_size), "failures": failures}
        return {
            "worker": self._expect("state"),
            "pending": pending,
            "requested": self.requested,
            "delivered": self.delivered,
        }

    def load_state_dict(self, state: dict) -> None:
        if self.in_flight:  # a batch asked for before the load belongs to the old state
            self._receive()
        _send(self._connection, ("load", state["worker"]))
        self._expect("loaded")
        pending = state["pending"]
        self.pending = None
        if pending is not None:
            data = TensorDict.from_dict(pending["data"], batch_size=pending["batch_size"])
            self.pending = (data, pending["failures"])
        self.requested, self.delivered = state["requested"], state["delivered"]

    def close(self) -> None:
        """Stops the worker (after the batch it may be collecting)."""
        if not self._process.is_alive():
            return
        try:
            if self.in_flight:
                self._receive()
            _send(self._connection, ("close", None))
        except (CollectionError, OSError):
            pass
        self._process.join(timeout=30)
        if self._process.is_alive():
            self._process.terminate()
            self._process.join()
        self._connection.close()
