"""The networks' input features."""

import dataclasses

import numpy as np
import pytest
import torch

from marl import algorithms, models
from marl.train_config import TrainConfig, swimmer_config


def build(mode, n=2, hidden=(16, 16), obs_encoding="rbf", sense_neighbour_arms=False, **options):
    """The (actor, critic) of a mode's algorithm for a config with these settings."""
    cfg = dataclasses.replace(TrainConfig(), mode=mode, n_swimmers=n, hidden=hidden, obs_encoding=obs_encoding,
                              sense_neighbour_arms=sense_neighbour_arms, **options)
    algorithms.get(mode).check(cfg)
    return algorithms.make(cfg, swimmer_config(cfg)).networks()


def test_gap_features_are_gaussians_and_never_subnormal():
    """The radial-basis features are exp(-z^2 / 2) of the gap's distance z (in widths) from
    each centre, exactly 0 beyond the cutoff, and never a float32 subnormal (which would slow
    every matrix product that reads them) anywhere in the gap range or beyond it."""
    d_lower, d_upper = 5.0, 70.0
    f = models.GapFeatures([0, 1], d_lower, d_upper)
    x = torch.rand(20000, 2) * 1.4 - 0.2  # scaled gaps, a fifth beyond each end
    out = f(x)
    assert out.shape == (20000, 2 + f.n_out)
    assert torch.equal(out[:, :2], x)
    rbf = out[:, 2:].double().reshape(20000, 2, -1)
    d = d_lower + (d_upper - d_lower) * x.double()
    z = (d[..., None] - f.centres.double()) / f.width
    exact = torch.exp(-0.5 * z**2)
    assert float((rbf - exact).abs().max()) < 1e-6
    assert torch.all(rbf[z.abs() >= f.CUTOFF] == 0)
    inside = z.abs() < f.CUTOFF
    assert torch.all(rbf[inside] > 0)
    tiny = torch.finfo(torch.float32).tiny
    raw = out[:, 2:]
    assert not torch.any((raw != 0) & (raw.abs() < tiny)), "subnormal features"
    # Without the cutoff this range of gaps does reach the subnormals: the test can fail.
    plain = torch.exp(-0.5 * z.float() ** 2)
    assert torch.any((plain != 0) & (plain < tiny))


def test_mappo_options_share_the_actor_and_hand_the_teams_value_to_each_swimmer():
    """share_actor: one parameter set for every swimmer, told apart by the swimmer index, still
    decentralized in execution (a row's logits read only that swimmer's observation); the
    critic on the joint state gives every swimmer the team's one value."""
    own, _ = build("ctde")
    shared, critic = build("ctde", share_actor=True)
    n_own = sum(p.numel() for p in own.parameters())
    n_shared = sum(p.numel() for p in shared.parameters())
    assert n_shared < 0.6 * n_own  # one MLP (with 2 more inputs, the index) instead of two
    net = shared.module[0].module
    obs = torch.rand(5, 2, 4)
    same = obs.clone()
    same[:, 1] = obs[:, 0]  # both swimmers observe the same: the index still tells them apart
    logits = net(same)
    assert not torch.allclose(logits[:, 0], logits[:, 1])
    other = obs.clone()
    other[:, 1] = torch.rand(5, 4)
    torch.testing.assert_close(net(other)[:, 0], net(obs)[:, 0])
    from tensordict import TensorDict

    td = TensorDict({"state": torch.rand(5, 5), ("swimmer", "observation"): obs}, batch_size=[5])
    v = critic(td)["swimmer", "state_value"]
    assert v.shape == (5, 2, 1)
    torch.testing.assert_close(v[:, 0], v[:, 1])
    with pytest.raises(ValueError, match="--critic-input must be one of \\['state', 'neighbours'\\], got 'state\\+obs'"):
        build("ctde", critic_input="state+obs")
    with pytest.raises(ValueError, match="centralized"):
        build("centralized", share_actor=True)


def test_a_neighbourhood_critic_reads_the_swimmers_within_its_reach_at_any_length():
    """critic_input="neighbours": one network for every swimmer, at any chain length (built
    for a pair, it values each swimmer of a chain of five); a swimmer's value moves with its
    neighbours within the reach and not with a swimmer beyond it; swimmers that see the same
    (all observations alike, both neighbours present) get the same value, the chain's ends
    (a flag missing) another."""
    from tensordict import TensorDict

    from marl.torchrl_env import NeighbourObservations

    _, critic = build("ctde", share_actor=True, swimmer_index=False, sense_chain_ends=True, critic_input="neighbours", critic_reach=1)
    window = NeighbourObservations(1)
    value = lambda obs: critic(TensorDict({("swimmer", "observation"): obs, ("swimmer", "neighbours"): window.neighbours(obs)},
                                          batch_size=[obs.shape[0]]))["swimmer", "state_value"]
    obs = torch.rand(7, 5, 6)
    v = value(obs)
    assert v.shape == (7, 5, 1)
    near, far = obs.clone(), obs.clone()
    near[:, 1] = torch.rand(7, 6)
    far[:, 2] = torch.rand(7, 6)
    assert not torch.allclose(value(near)[:, 0], v[:, 0])
    torch.testing.assert_close(value(far)[:, 0], v[:, 0])
    alike = obs[:, :1].expand(7, 5, 6).contiguous()
    va = value(alike)
    torch.testing.assert_close(va[:, 1], va[:, 2])
    torch.testing.assert_close(va[:, 1], va[:, 3])
    assert not torch.allclose(va[:, 0], va[:, 1]) and not torch.allclose(va[:, 0], va[:, 4])


def test_checkpoints_of_a_shared_network_load_after_a_compiled_call():
    """A compiled call of TorchRL's MultiAgentMLP with shared parameters leaves a second copy
    of them in its state_dict (under ``_empty_net``), which a fresh network refuses; what a
    checkpoint saves (`module_state`) leaves it out and `load_module_state` reads either."""
    from tensordict import TensorDict

    from marl.run_folder import load_module_state, module_state

    kw = dict(share_actor=True)  # the actor: one MultiAgentMLP shared by the swimmers
    actor, _ = build("ctde", **kw)
    net = actor.module[0]
    td = TensorDict({("swimmer", "observation"): torch.rand(5, 2, 4)}, batch_size=[5])
    before = len(net.state_dict())
    torch.compile(lambda td: net(td))(td.clone())
    grown = net.state_dict()
    assert len(grown) > before, "the compiled call should leave the duplicates (else this test tests nothing)"
    fresh = build("ctde", **kw)[0].module[0]
    with pytest.raises(RuntimeError, match="_empty_net"):
        fresh.load_state_dict(grown)
    assert len(module_state(net)) == before
    load_module_state(fresh, grown)
    torch.testing.assert_close(fresh(td.clone())["swimmer", "logits"], net(td.clone())["swimmer", "logits"])


@pytest.mark.parametrize("mode, encoding, share", [("centralized", "raw", False), ("centralized", "rbf", False), ("ctde", "raw", False),
                                                   ("ctde", "rbf", False), ("ippo", "raw", True)])
def test_collection_sampler_draws_what_the_actor_draws(mode, encoding, share):
    """`models.sampler` (the collector's policy) writes the actor's keys and, from the same
    generator state, the same logits and actions as the `ProbabilisticActor` in its random
    mode, with the log-probability of those actions under Categorical(logits) (to float32
    rounding: a log-softmax where Categorical subtracts a logsumexp); it shares the actor's
    parameters (a change of the actor's weights, in place or loaded, changes its logits)."""
    from tensordict import TensorDict
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    from marl.torchrl_env import GROUP

    n, batch = 2, 300
    actor, _ = build(mode, n, obs_encoding=encoding, share_actor=share)
    sampler = models.sampler(actor)
    if mode == "centralized":
        td = TensorDict({"state": torch.randn(batch, 3 * n - 1)}, batch_size=[batch])
        keys = ["logits", "action", "action_log_prob"]
    else:
        obs = torch.randn(batch, n, 4)
        td = TensorDict({GROUP: TensorDict({"observation": obs}, batch_size=[batch, n])}, batch_size=[batch])
        keys = [(GROUP, "logits"), (GROUP, "action"), (GROUP, "action_log_prob")]
    assert sorted(map(str, sampler.out_keys)) == sorted(map(str, actor.out_keys))
    with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
        torch.manual_seed(3)
        want = actor(td.clone())
        torch.manual_seed(3)
        got = sampler(td.clone())
        for k in keys[:2]:
            assert torch.equal(got[k], want[k]), k
        from marl.ppo import policy_entropy

        entropy = float(actor.get_dist(td.clone()).entropy().mean())
        assert policy_entropy(sampler, td) == pytest.approx(entropy, rel=1e-6) and entropy > 0.1
        torch.testing.assert_close(got[keys[2]], want[keys[2]], rtol=0, atol=1e-6)
        dist = torch.distributions.Categorical(logits=got[keys[0]])
        assert torch.allclose(got[keys[2]], dist.log_prob(got[keys[1]]), atol=1e-6)
        # Not a constant draw: the actions spread over the choices.
        assert len(torch.unique(got[keys[1]])) > 1
        before = got[keys[0]].clone()
        for p in actor.parameters():
            p.add_(0.5)
        assert not torch.allclose(sampler(td.clone())[keys[0]], before)
        other, _ = build(mode, n, obs_encoding=encoding, share_actor=share)
        actor.load_state_dict(other.state_dict())
        torch.manual_seed(4)
        want = other(td.clone())
        torch.manual_seed(4)
        got = sampler(td.clone())
        assert torch.equal(got[keys[0]], want[keys[0]]) and torch.equal(got[keys[1]], want[keys[1]])


@pytest.mark.parametrize("mode", ["centralized", "ctde"])
def test_evaluations_replay_the_sampler_as_they_would_the_actor(mode):
    """A training run's evaluation (`evaluate_policy`, which acts with `models.sampler`) gives
    what the replays with the `ProbabilisticActor` itself give: the deterministic replay's
    actions (its most likely ones) and, from the same seed, the stochastic replays' draws."""
    import dataclasses

    from marl.evaluate import evaluate_policy, rollout

    cfg = dataclasses.replace(TrainConfig(), mode=mode, eval_steps=400, eval_episodes=3, seed=2)
    sc = swimmer_config(cfg)
    torch.manual_seed(0)
    algorithm = algorithms.make(cfg, sc)
    actor, _ = algorithm.networks()
    got = evaluate_policy(algorithm, actor, 5)
    from tensordict.nn import TensorDictSequential

    itself = TensorDictSequential(actor)  # the ProbabilisticActor as it is (rollout passes it through)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(cfg.seed * 100_003 + 5)
        det = rollout(itself, mode, sc, cfg.eval_steps, True)
        sto = rollout(itself, mode, sc, cfg.eval_steps, False, batch=cfg.eval_episodes)
    torch.manual_seed(cfg.seed * 100_003 + 5)
    fast = rollout(models.sampler(actor), mode, sc, cfg.eval_steps, False, batch=cfg.eval_episodes)
    for k in ("reward", "gaps", "arms", "alive"):
        np.testing.assert_array_equal(fast[k], sto[k])
    assert len(np.unique(sto["arms"][1:, :, 0, 0] != sto["arms"][:-1, :, 0, 0])) == 2  # the arms move
    assert got["det_steps"] == len(det["reward"]) and got["det_return"] == pytest.approx(float(det["reward"].sum()))
    assert got["stoch_return_mean"] == pytest.approx(float(sto["reward"].sum(0).mean()))
