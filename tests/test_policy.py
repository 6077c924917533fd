"""`marl.policy`: a trained run acting in a plain PettingZoo loop, decentralized where its mode is."""

import dataclasses

import numpy as np
import pytest
import torch

from marl import joint
from marl.env import parallel_env
from marl.evaluate import paper_start, rollout
from marl.policy import load
from marl.run_folder import load_checkpoint, save_checkpoint
from marl.train import train
from marl.train_config import TrainConfig

TINY = dict(total_steps=2048, steps_per_update=1024, n_envs=16, minibatch_size=256, epochs=2, eval_every=2048,
            eval_steps=64, eval_episodes=1, compile=False)


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """Three short runs trained in this process: ctde with the neighbours' arms sensed, the
    paper's centralized agent, and ctde with the paper's observation and MAPPO's shared actor
    (one network, a one-hot swimmer index)."""
    root = tmp_path_factory.mktemp("runs")
    out = {}
    mappo = dict(mode="ctde", sense_neighbour_arms=False, share_actor=True)
    for name, extra in (("ctde", dict(mode="ctde", sense_neighbour_arms=True)), ("centralized", dict(mode="centralized")), ("shared", mappo)):
        cfg = dataclasses.replace(TrainConfig(), seed=5, **TINY, **extra)
        train(cfg, root / name, progress=False)
        out[name] = root / name
        # A two-update actor picks the same action almost everywhere. A copy of the run whose
        # actor is fitted to the N-G stroke (each swimmer toggles arm 1 when its arms agree,
        # arm 2 when they differ) changes its actions every step, which the replay tests need
        # to tell the execution paths apart.
        ck = load_checkpoint(root / name / "best.pt")
        save_checkpoint(root / f"{name}-stroke" / "best.pt", {**ck, "actor": _fit_stroke(load(root / name)).state_dict()})
        out[f"{name}-stroke"] = root / f"{name}-stroke"
    return out


def _fit_stroke(policy, steps=300):
    """The policy's actor, fitted by cross-entropy to the N-G stroke on random inputs."""
    gen = torch.Generator().manual_seed(0)
    net, n = policy.actor.module[0].module, policy.n_swimmers
    opt = torch.optim.Adam(net.parameters(), lr=3e-3)
    for _ in range(steps):
        if policy.mode == "centralized":
            x = torch.rand(256, 3 * n - 1, generator=gen)
            x[:, : 2 * n] = (x[:, : 2 * n] > 0.5).float()
            arms = x[:, : 2 * n].reshape(-1, n, 2)
            target = torch.from_numpy(joint.encode(np.where((arms[..., 0] == arms[..., 1]).numpy(), 1, 2)))
        else:
            x = torch.rand(256, n, policy.config.agent_obs_dim, generator=gen)
            x[..., :2] = (x[..., :2] > 0.5).float()
            target = torch.where(x[..., 0] == x[..., 1], 1, 2)
        loss = torch.nn.functional.cross_entropy(net(x).reshape(-1, net(x).shape[-1]), target.reshape(-1))
        opt.zero_grad()
        loss.backward()
        opt.step()
    return policy.actor


def _pettingzoo_replay(policy, steps):
    """The policy in a plain PettingZoo loop from the paper's start: gaps (T+1, N-1) and the
    actions taken (T, N)."""
    env = parallel_env(**policy.env_config())
    obs, infos = env.reset(seed=0, options=paper_start(policy.n_swimmers))
    gaps, actions = [infos["swimmer_0"]["gaps"]], []
    while env.agents and len(actions) < steps:
        state = env.state() if policy.mode == "centralized" else None
        act = policy.act(obs, state=state)
        actions.append([act[a] for a in policy.agents])
        obs, rewards, terms, truncs, infos = env.step(act)
        gaps.append(infos["swimmer_0"]["gaps"])
    return np.array(gaps), np.array(actions)


@pytest.mark.parametrize("name", ["ctde", "centralized", "ctde-stroke", "centralized-stroke", "shared-stroke"])
def test_a_pettingzoo_loop_replays_the_torchrl_trajectory(runs, name):
    """The same run's policy, stepped swimmer by swimmer through the PettingZoo env, follows
    the trajectory that `marl.evaluate` replays through the batched TorchRL env."""
    policy = load(runs[name], deterministic=True)
    assert policy.mode == {"shared": "ctde"}.get(name.split("-")[0], name.split("-")[0])
    steps = 300
    gaps, actions = _pettingzoo_replay(policy, steps)
    trace = rollout(policy.actor, policy.mode, policy.config, steps, deterministic=True)
    alive = int(trace["alive"][:, 0].sum())
    assert len(actions) == alive
    np.testing.assert_allclose(gaps, trace["gaps"][: alive + 1, 0], rtol=0, atol=1e-9)
    arms = trace["arms"][: alive + 1, 0]  # (T+1, N, 2): which arms were toggled follows from them
    toggled = arms[1:] != arms[:-1]
    expected = np.where(toggled[..., 0], 1, np.where(toggled[..., 1], 2, 0))
    np.testing.assert_array_equal(actions, expected)
    if name.endswith("stroke"):
        assert len(set(map(tuple, actions))) > 1, "the replay should change actions"


@pytest.mark.parametrize("name", ["ctde-stroke", "shared-stroke"])
def test_a_swimmers_action_depends_only_on_its_own_observation(runs, name):
    """ctde executes decentrally: changing what another swimmer observes never changes
    swimmer k's action, while changing swimmer k's own observation can (also for one actor
    shared by the swimmers)."""
    policy = load(runs[name], deterministic=True)
    rng = np.random.default_rng(0)
    dim = policy.config.agent_obs_dim

    def draw():
        return rng.uniform(0, 1, dim).astype(np.float32)

    own_changes = 0
    for _ in range(200):
        obs = {a: draw() for a in policy.agents}
        base = policy.act(obs)
        for k, a in enumerate(policy.agents):
            other = policy.agents[1 - k]
            assert policy.act({**obs, other: draw()})[a] == base[a]
            own_changes += policy.act({**obs, a: draw()})[a] != base[a]
    assert own_changes > 0, "a swimmer's own observation should matter"


def test_stochastic_acting_samples_the_actors_distribution(runs):
    policy = load(runs["ctde"], deterministic=False)
    obs = {a: np.full(policy.config.agent_obs_dim, 0.5, np.float32) for a in policy.agents}
    torch.manual_seed(0)
    draws = np.array([[policy.act(obs)[a] for a in policy.agents] for _ in range(400)])
    logits = policy.actor.module[0].module(torch.from_numpy(np.stack([obs[a] for a in policy.agents])))
    p = torch.softmax(logits, -1).detach().numpy()
    for k in range(policy.n_swimmers):
        freq = np.bincount(draws[:, k], minlength=3) / len(draws)
        np.testing.assert_allclose(freq, p[k], atol=0.08)


def test_bad_observations_are_refused_clearly(runs):
    ctde, central = load(runs["ctde"]), load(runs["centralized"])
    obs = {a: np.zeros(ctde.config.agent_obs_dim, np.float32) for a in ctde.agents}
    with pytest.raises(ValueError, match="swimmer_1"):
        ctde.act({"swimmer_0": obs["swimmer_0"]})
    with pytest.raises(ValueError, match="expected 8 finite numbers, got shape \\(4,\\)"):
        ctde.act({**obs, "swimmer_1": np.zeros(4)})
    with pytest.raises(ValueError, match="non-finite"):
        ctde.act({**obs, "swimmer_1": np.full(8, np.nan)})
    cobs = {a: np.zeros(4, np.float32) for a in central.agents}
    with pytest.raises(ValueError, match="state=env.state"):
        central.act(cobs)
    with pytest.raises(ValueError, match="state: expected 5"):
        central.act(cobs, state=np.zeros(3))
    with pytest.raises(FileNotFoundError, match="no checkpoint"):
        load(runs["ctde"], checkpoint="nope.pt")
