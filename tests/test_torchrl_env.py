"""The batched TorchRL view: specs, multi-agent keys, resets, and step-for-step equality with
the PettingZoo env and TorchRL's PettingZooWrapper."""

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.libs.pettingzoo import PettingZooWrapper
from torchrl.envs.utils import check_env_specs

from marl.config import SwimmerConfig
from marl.env import parallel_env
from torchrl.envs import TransformedEnv

from marl.torchrl_env import NeighbourObservations, SwimmerEnv, TrainingBound, with_transforms
from test_env import closing_actions


@pytest.mark.parametrize("joint_action", [False, True])
def test_check_env_specs(joint_action):
    check_env_specs(SwimmerEnv(batch_size=4, joint_action=joint_action), seed=0)


def test_neighbour_observations_are_each_swimmers_neighbours_within_reach():
    """`NeighbourObservations(R)`: swimmer k's entry holds the observations of swimmers k - R .. k - 1, k + 1 .. k + R in turn, each followed by a flag,
    1 where that swimmer exists and all zeros past the chain's ends, at resets and steps alike;
    its spec is what the env writes."""
    n, R = 4, 2
    env = with_transforms(SwimmerEnv(batch_size=3, seed=5, n_swimmers=n, sense_chain_ends=True), [NeighbourObservations(R)])
    check_env_specs(env, seed=0)
    td = env.rollout(6, break_when_any_done=False)
    for t in (td, td["next"]):  # the reset's output and the steps'
        obs, nb = t["swimmer", "observation"], t["swimmer", "neighbours"]
        D = obs.shape[-1]
        assert D == 6 and nb.shape == (3, 6, n, 2 * R * (D + 1))  # (systems, steps, ...)
        rows = nb.unflatten(-1, (2 * R, D + 1))
        for k in range(n):
            for j, o in enumerate((-2, -1, 1, 2)):
                if 0 <= k + o < n:
                    assert torch.equal(rows[..., k, j, :D], obs[..., k + o, :]) and bool((rows[..., k, j, D] == 1).all())
                else:
                    assert not rows[..., k, j, :].any()
    with pytest.raises(ValueError, match="reach must be an integer >= 1, got 0"):
        NeighbourObservations(0)


def test_keys_and_partial_resets():
    env = SwimmerEnv(batch_size=3, seed=1)
    td = env.reset()
    assert td["swimmer", "observation"].shape == (3, 2, 4)
    assert td["state"].shape == (3, 5)
    env.reset_to(gaps=[5.2], extended=[[True, False], [True, True]])
    td = env.reset_to(gaps=[5.2], extended=[[True, False], [True, True]])
    td["swimmer", "action"] = torch.tensor([[2, 0], [0, 0], [2, 0]])
    out = env.step(td)["next"]
    assert out["terminated"].squeeze(-1).tolist() == [True, False, True]
    assert out["swimmer", "terminated"].shape == (3, 2, 1) and out["swimmer", "reward"].shape == (3, 2, 1)
    assert out["reward"][0].item() == -1.0 and out["reward"][1].item() == pytest.approx(-0.3)
    gaps_before = env.gaps().copy()
    reset = env.reset(TensorDict({"_reset": out["done"]}, batch_size=[3]))
    assert not reset["done"].any()
    assert env.gaps()[1, 0] == gaps_before[1, 0], "only finished systems are reset"
    assert env.gaps()[0, 0] != gaps_before[0, 0]


START = dict(gaps=[9.0], extended=[[True, True], [True, True]])


def _front_swims(t: int) -> torch.Tensor:
    # Per-swimmer actions: the back swimmer (0) idles, the front one (1) swims the N-G stroke,
    # so gap 1 opens step by step.
    return torch.tensor([[0, 1 + t % 2]])


def test_training_bound_ends_an_episode_where_the_paper_goes_on():
    """Up to the bound the rewards are the task's; the step that takes the gap to the bound is
    terminated with r_terminate (root and every swimmer), the task's own env is not."""
    from marl.config import SwimmerConfig

    sc, bound = SwimmerConfig(), 14.0  # gap 1 swings over ~4 radii in a stroke, from 9
    plain = SwimmerEnv(batch_size=1, seed=2)
    bounded = TransformedEnv(SwimmerEnv(batch_size=1, seed=2), TrainingBound(bound, 2, sc.d_lower, sc.d_upper, sc.r_terminate))
    tp, tb = plain.reset_to(**START), bounded.reset_to(**START)
    for t in range(2000):
        tp[("swimmer", "action")], tb[("swimmer", "action")] = _front_swims(t), _front_swims(t)
        op, ob = plain.step(tp)["next"], bounded.step(tb)["next"]
        gap = sc.d_lower + op["state"][0, 4].item() * (sc.d_upper - sc.d_lower)
        assert not op["terminated"].any(), "the paper's task goes on at these gaps"
        if gap >= bound:
            break
        assert not ob["done"].any() and not ob[("swimmer", "done")].any()
        assert ob["reward"].item() == op["reward"].item()
        tp, tb = op, ob
    else:
        raise AssertionError("gap 1 should have opened past the bound")
    assert t > 5, "the start is below the bound"
    for key in ("terminated", "done"):
        assert ob[key].all() and ob[("swimmer", key)].all(), key
    assert not ob["truncated"].any()
    assert ob["reward"].item() == sc.r_terminate and (ob[("swimmer", "reward")] == sc.r_terminate).all()


def test_training_bound_episodes_restart_from_a_reset():
    """A rollout that goes on through the bound's termination resets the system there (the
    collectors' step_and_maybe_reset), into the reset range."""
    from marl.config import SwimmerConfig

    sc = SwimmerConfig()
    env = TransformedEnv(SwimmerEnv(batch_size=1, seed=2), TrainingBound(31.0, 2, sc.d_lower, sc.d_upper, sc.r_terminate))
    steps = iter(range(10**6))
    policy = lambda td: td.set(("swimmer", "action"), _front_swims(next(steps)))
    roll = env.rollout(400, policy, auto_reset=False, break_when_any_done=False, tensordict=env.reset_to(gaps=[30.9], extended=[[True, True], [True, True]]))
    ends = roll[("next", "terminated")].reshape(-1).nonzero().reshape(-1)
    assert len(ends) >= 1
    first = ends[0].item()
    gap_after = sc.d_lower + roll["state"][0, first + 1, 4].item() * (sc.d_upper - sc.d_lower)
    assert sc.reset_gap_low <= gap_after < sc.reset_gap_high, gap_after


def test_pettingzoo_wrapper_returns_a_changing_state():
    wrapped = PettingZooWrapper(parallel_env(), return_state=True, use_mask=False, categorical_actions=True)
    check_env_specs(wrapped, seed=0)
    # Both swimmers toggle an arm every step, so the arm states change every step.
    policy = lambda td: td.set(("swimmer", "action"), torch.tensor([1, 2]))
    roll = wrapped.rollout(20, policy=policy, break_when_any_done=False)
    state = roll["next", "state"]
    assert state.shape == (20, 5)
    assert (state[1:] != state[:-1]).any(-1).all(), "state changes at every step"


def test_three_views_agree_step_for_step():
    seed, steps = 11, 4000
    actions = closing_actions(steps, 4)

    pz = parallel_env()
    obs, _ = pz.reset(seed=seed)
    wrapped = PettingZooWrapper(parallel_env(), return_state=True, use_mask=False, categorical_actions=True)
    wtd = wrapped.reset(seed=seed)
    batched = SwimmerEnv(batch_size=1, seed=seed)
    btd = batched.reset()

    def same_obs(pz_obs, wtd, btd):
        o = np.stack([pz_obs["swimmer_0"], pz_obs["swimmer_1"]])
        np.testing.assert_array_equal(o, wtd["swimmer", "observation"].numpy())
        np.testing.assert_array_equal(o, btd["swimmer", "observation"][0].numpy())
        np.testing.assert_array_equal(pz.state(), btd["state"][0].numpy())

    same_obs(obs, wtd, btd)
    ends = 0
    for t in range(steps):
        a = actions[t]
        obs, rew, term, trunc, _ = pz.step({"swimmer_0": int(a[0]), "swimmer_1": int(a[1])})
        wtd["swimmer", "action"] = torch.as_tensor(a)
        wout = wrapped.step(wtd)["next"]
        btd["swimmer", "action"] = torch.as_tensor(a)[None]
        bout = batched.step(btd)["next"]
        same_obs(obs, wout, bout)
        r = rew["swimmer_0"]
        assert np.float32(r) == wout["swimmer", "reward"][0].item() == bout["reward"][0].item()
        done = term["swimmer_0"] or trunc["swimmer_0"]
        assert done == wout["done"].item() == bout["done"].item()
        assert term["swimmer_0"] == wout["terminated"].item() == bout["terminated"].item()
        if done:
            ends += 1
            obs, _ = pz.reset()
            wtd = wrapped.reset()
            btd = batched.reset(TensorDict({"_reset": bout["done"]}, batch_size=[1]))
            same_obs(obs, wtd, btd)
        else:
            wtd, btd = wout, bout
    assert ends >= 2, f"the sequence crosses terminations and resets ({ends})"


def test_bad_actions_raise_value_error():
    env = SwimmerEnv(batch_size=2)
    td = env.reset()
    td["swimmer", "action"] = torch.tensor([[0, 3], [0, 0]])
    with pytest.raises(ValueError, match="3"):
        env.step(td)
    joint = SwimmerEnv(batch_size=2, joint_action=True)
    td = joint.reset()
    td["action"] = torch.tensor([8, 0])
    with pytest.raises(ValueError, match="8"):
        joint.step(td)
    with pytest.raises(ValueError, match="batch_size"):
        SwimmerEnv(batch_size=0)


def test_swimmers_can_sense_their_neighbours_arms_in_both_views():
    from pettingzoo.test import parallel_api_test

    parallel_api_test(parallel_env(n_swimmers=3, sense_neighbour_arms=True), num_cycles=200)
    env = SwimmerEnv(batch_size=2, n_swimmers=3, sense_neighbour_arms=True)
    check_env_specs(env)
    ext = [[True, False], [False, True], [True, True]]
    td = env.reset_to(gaps=[12.0, 15.0], extended=ext)
    obs = td["swimmer", "observation"][0].numpy()
    assert obs.shape == (3, 8)
    np.testing.assert_array_equal(obs[:, :2], np.array(ext, np.float32))
    # Behind, then ahead; nothing on the far sides.
    np.testing.assert_array_equal(obs[:, 4:6], np.array([[0, 0], ext[0], ext[1]], np.float32))
    np.testing.assert_array_equal(obs[:, 6:8], np.array([ext[1], ext[2], [0, 0]], np.float32))
    pz = parallel_env(n_swimmers=3, sense_neighbour_arms=True)
    o, _ = pz.reset(seed=0, options={"gaps": [12.0, 15.0], "extended": ext})
    for k in range(3):
        np.testing.assert_array_equal(o[f"swimmer_{k}"], obs[k])


@pytest.mark.parametrize("who", ["none", "head"])
def test_followers_that_sense_only_their_leader_see_what_a_pairs_rear_swimmer_sees(who):
    """sense_behind "none" / "head": the fields of the neighbour behind read as absent (gap 1,
    arms 0, presence 0) at resets and steps, in both views, for every swimmer ("none") or
    every swimmer with a neighbour ahead ("head"), while every other field and the joint
    state are those of full sensing ("all"); so a chain's middle swimmer sees what a pair's
    rear swimmer sees of the same leader, and the head what a pair's front swimmer sees."""
    from pettingzoo.test import parallel_api_test

    sensing = {"sense_neighbour_arms": True, "sense_chain_ends": True}
    parallel_api_test(parallel_env(n_swimmers=3, sense_behind=who, **sensing), num_cycles=200)
    blind, full = (SwimmerEnv(batch_size=2, n_swimmers=3, seed=4, sense_behind=b, **sensing) for b in (who, "all"))
    check_env_specs(blind)
    layout = SwimmerConfig(**sensing).layout
    behind = [f.column for f in layout.fields if f.name in ("gap_behind", "behind_arm_1", "behind_arm_2", "has_behind")]
    absent = torch.tensor([layout.fields[c].absent for c in behind])
    blinded = [0, 1, 2] if who == "none" else [0, 1]  # the swimmers that read the one behind as absent
    ext = [[True, False], [False, True], [True, True]]
    tds = [env.reset_to(gaps=[12.0, 15.0], extended=ext) for env in (blind, full)]
    actions = torch.tensor([[1, 2, 0], [2, 0, 1]])
    for step in range(4):
        b, f = (td["swimmer", "observation"] for td in tds)
        assert f[:, 1:, layout.column("has_behind")].eq(1).all(), "full sensing sees the swimmers behind"
        expected = f.clone()
        for k in blinded:
            expected[:, k, behind] = absent
        torch.testing.assert_close(b, expected, rtol=0, atol=0, msg=f"step {step}")
        torch.testing.assert_close(tds[0]["state"], tds[1]["state"], rtol=0, atol=0)
        for td in tds:
            td["swimmer", "action"] = actions
        tds = [env.step(td)["next"] for td, env in zip(tds, (blind, full))]
    start = {"gaps": [12.0, 15.0], "extended": ext}
    chain, _ = parallel_env(n_swimmers=3, sense_behind=who, **sensing).reset(seed=0, options=start)
    pair, _ = parallel_env(n_swimmers=2, sense_behind=who, **sensing).reset(seed=0, options={"gaps": [15.0], "extended": ext[1:]})
    full_pair, _ = parallel_env(n_swimmers=2, **sensing).reset(seed=0, options={"gaps": [15.0], "extended": ext[1:]})
    np.testing.assert_array_equal(pair["swimmer_0"], full_pair["swimmer_0"])  # a pair's rear swimmer has no one behind anyway
    if who == "head":  # a pair senses as with "all"
        np.testing.assert_array_equal(pair["swimmer_1"], full_pair["swimmer_1"])
    np.testing.assert_array_equal(chain["swimmer_1"], pair["swimmer_0"])
    np.testing.assert_array_equal(chain["swimmer_2"], pair["swimmer_1"])
    with pytest.raises(ValueError, match='sense_behind "ahead": expected "all", "head" or "none"'):
        parallel_env(n_swimmers=3, sense_behind="ahead")


def test_a_share_of_the_training_resets_is_the_papers_start():
    """`reset_start_share`: that share of the random resets (the batch's first and the ones
    after an episode ends) is the paper's evaluation start, every arm extended and every gap
    `marl.evaluate.PAPER_GAP`; the others are draws from the reset range; 0 leaves the draws as
    they were; a share outside [0, 1] is refused naming it."""
    from marl.evaluate import PAPER_GAP, paper_start

    def resets(share, n=3, batch=256):
        env = SwimmerEnv(batch_size=batch, seed=4, n_swimmers=n, reset_start_share=share)
        env.reset()
        return env.gaps().copy()

    start = paper_start(3)
    gaps = resets(1.0)
    assert np.all(gaps == PAPER_GAP) and start["gaps"] == [PAPER_GAP, PAPER_GAP]
    env = SwimmerEnv(batch_size=4, seed=4, n_swimmers=3, reset_start_share=1.0)
    td = env.reset()
    assert torch.all(env.reset_to(**start)["state"] == td["state"])  # every arm extended too
    gaps = resets(0.5)
    at_start = np.all(gaps == PAPER_GAP, axis=1)
    assert 90 < at_start.sum() < 166, at_start.sum()
    assert np.all((gaps[~at_start] >= 6.0) & (gaps[~at_start] < 30.0))
    np.testing.assert_array_equal(resets(0.0), SwimmerEnv(batch_size=256, seed=4, n_swimmers=3).gaps())
    with pytest.raises(ValueError, match="reset_start_share = 1.5"):
        SwimmerEnv(batch_size=2, reset_start_share=1.5)
