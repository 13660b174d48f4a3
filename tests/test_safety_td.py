"""The safety critic's warm start by TD on a log of transitions (Recovery RL's offline pretraining): the log's
reader, the TD targets it learns (a failure's risk 1, a safe step's gamma_risk times the least risk after
it, a safe end's 0, a truncation bootstrapped), and the failure-point fit kept where no transitions are
given."""

from __future__ import annotations

import csv
import dataclasses

import pytest
import torch

from dmm_rl.agents import safety
from dmm_rl.agents.dqn import DQNConfig
from dmm_rl.experiments import peg_insertion
from dmm_rl.failure_log import load_transitions
from dmm_rl.runs import run

HEADER = ["s0", "s1", "s2", "s3", "action", "violation", "terminated", "truncated"]
HEADER += ["next_s0", "next_s1", "next_s2", "next_s3"]
A, B, C, D, E = ([0.0] * 4, [1.0, 0, 0, 0], [0, 1.0, 0, 0], [0, 0, 1.0, 0], [0, 0, 0, 1.0])
# A -a0-> B (safe); from B both actions fail; C ends safely (insertion) by both; D -a0-> B truncated;
# A -a1-> C (safe)
STEPS = [
    (A, 0, 0, 0, 0, B),
    (B, 0, 1, 0, 0, B),
    (B, 1, 1, 0, 0, B),
    (C, 0, 0, 1, 0, C),
    (C, 1, 0, 1, 0, C),
    (D, 0, 0, 0, 1, B),
    (A, 1, 0, 0, 0, C),
]


def write_log(path, steps=STEPS, scale=1.0) -> str:
    with open(path, "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(HEADER)
        for s, a, fail, term, trunc, n in steps:
            writer.writerow([*(scale * v for v in s), a, fail, term, trunc, *(scale * v for v in n)])
    return str(path)


def test_a_transition_log_is_read_in_torchrls_layout(tmp_path):
    td = load_transitions(
        write_log(tmp_path / "log.csv", scale=2.0), discrete_actions=2, state_divisor=[2] * 4
    )
    assert td.batch_size == torch.Size([7])
    assert torch.equal(td["observation"][1], torch.tensor(B)) and torch.equal(
        td["next", "observation"][0], torch.tensor(B)
    )
    assert td["action"].tolist()[:3] == [[1, 0], [1, 0], [0, 1]]
    assert td["next", "failure"].reshape(-1).tolist() == [False, True, True, False, False, False, False]
    assert td["next", "done"].reshape(-1).tolist() == [False, False, False, True, True, True, False]


@pytest.mark.parametrize(
    ("row", "message"),
    [
        ((A, 0, 2, 0, 0, B), "'violation'"),
        ((A, 3, 0, 0, 0, B), "'action'"),
        ((A, 0.5, 0, 0, 0, B), "'action'"),
        (([float("nan"), 0, 0, 0], 0, 0, 0, 0, B), "'s0'"),
    ],
)
def test_a_bad_transition_log_is_refused_by_row_and_column(tmp_path, row, message):
    path = write_log(tmp_path / "bad.csv", [STEPS[0], row])
    with pytest.raises(ValueError, match=f"row 2 .*column {message}"):
        load_transitions(path, discrete_actions=2)


def test_a_transition_log_needs_its_columns(tmp_path):
    path = tmp_path / "points.csv"
    path.write_text("s0,s1,action\n0,0,1\n")
    with pytest.raises(ValueError, match="next_"):
        load_transitions(path, discrete_actions=2)


def cartpole_critic(log: str | None, failures: str | None = None, **settings) -> safety.SafeDQN:
    base = DQNConfig(hidden=(16,), learning_starts=64, log_dir=None, progress=False, target_return=None)
    config = safety.SafetyCriticConfig(
        hidden=(32, 32),
        lr=3e-3,
        target_update_every=20,
        initial_transitions=log,
        initial_log=failures,
        **settings,
    )
    fields = {f.name: getattr(base, f.name) for f in dataclasses.fields(base)}
    return safety.SafeDQN(safety.SafeDQNConfig(**fields, safety=config), run.gym_env("CartPole-v1"))


def test_td_pretraining_learns_the_logged_transitions_risks(tmp_path):
    torch.manual_seed(0)
    agent = cartpole_critic(write_log(tmp_path / "log.csv"), td_steps=3000)
    assert agent.pretrained_transitions == 7 and agent.pretrained_states == 0
    with torch.no_grad():
        risk = safety.risk_of(agent.risk_net, torch.tensor([A, B, C, D]))
    gamma = agent.config.safety.gamma_risk
    assert risk[1].tolist() == pytest.approx([1.0, 1.0], abs=0.1)  # both of B's actions fail
    assert risk[0, 0] == pytest.approx(gamma * 1.0, abs=0.1)  # safe, then the least risk after it is 1
    assert risk[2].tolist() == pytest.approx([0.0, 0.0], abs=0.1)  # a safe end: no risk after it
    assert risk[0, 1] == pytest.approx(0.0, abs=0.1)  # safe into C, whose least risk is 0
    assert risk[3, 0] == pytest.approx(gamma * 1.0, abs=0.1)  # a truncation is bootstrapped, not an end


def test_td_pretraining_is_seeded_and_leaves_torchs_generator_and_threads_alone(tmp_path):
    log = write_log(tmp_path / "log.csv")
    nets = []
    for _ in range(2):
        torch.manual_seed(1)
        agent = cartpole_critic(log, td_steps=50)
        nets.append(agent.risk_net(torch.tensor([A, B])))
        after = torch.rand(1)
    torch.manual_seed(1)
    threads = torch.get_num_threads()
    cartpole_critic(log, td_steps=0)
    assert torch.equal(nets[0], nets[1]) and torch.equal(torch.rand(1), after)
    assert torch.get_num_threads() == threads  # the run's threads while pretraining, then given back


def test_without_transitions_the_failure_points_are_fitted_as_before(tmp_path):
    from dmm_rl import FailureMemory

    memory = FailureMemory(4, 2, sigma=0.1, aggregate="max")
    memory.add(torch.tensor([B]), torch.eye(2)[[1]])
    memory.save(tmp_path / "points.pt")
    agent = cartpole_critic(None, str(tmp_path / "points.pt"), pretrain_steps=300)
    assert agent.pretrained_states == 1 and agent.pretrained_transitions == 0
    with torch.no_grad():
        risk = safety.risk_of(agent.risk_net, torch.tensor([B]))[0]
    assert float(risk[1]) > 0.8 and abs(float(risk[0])) < 0.2


def test_the_peg_tasks_warm_critic_reads_the_donors_transitions():
    warm = peg_insertion.FORCE_AGENTS["safety-critic-warm"].configure(peg_insertion.BASE).safety
    assert warm.initial_transitions == peg_insertion.FORCE_TRANSITIONS and warm.td_steps == 10_000
    td = load_transitions(
        warm.initial_transitions, discrete_actions=6, state_divisor=warm.transitions_divisor
    )
    assert len(td) == 6000 and int(td["next", "failure"].sum()) == 208
    # its violations are the machine's failure log's, row for row, up to where the rerun parted from it
    points = list(csv.reader(open(peg_insertion.FORCE_LOG)))[1:]
    failing = td["observation"][td["next", "failure"].reshape(-1)] * torch.tensor(peg_insertion.SCALE)
    logged = torch.tensor([[float(v) for v in row[:3]] for row in points])
    assert torch.allclose(failing[:178], logged[:178], atol=1e-4)
