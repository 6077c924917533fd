"""The PettingZoo view: PettingZoo's own checkers, seeding, spaces, rendering and errors."""

import numpy as np
import pytest
from pettingzoo.test import api_test, parallel_api_test, parallel_seed_test

from marl import joint
from marl.env import JointActionEnv, env as aec_env, parallel_env
from marl.strokes import ng_action

PAPER_START = {"gaps": [20.0], "extended": [[True, True], [True, True]]}


def test_pettingzoo_parallel_api():
    parallel_api_test(parallel_env(), num_cycles=2000)


def test_pettingzoo_seed_test():
    parallel_seed_test(parallel_env, num_cycles=500)


def test_pettingzoo_aec_api():
    api_test(aec_env(), num_cycles=500)


def closing_actions(steps, seed):
    """Random actions, with stretches where the back swimmer swims the N-G stroke at an idle
    front one, so that episodes end by collision."""
    actions = np.random.default_rng(seed).integers(0, 3, (steps, 2))
    for t in range(steps):
        if t % 1000 >= 400:
            actions[t] = [ng_action(t), 0]
    return actions


def rollout(e, seed, steps, actions):
    """Observations, rewards and flags over `steps` steps, resetting (without a seed) at ends."""
    obs, _ = e.reset(seed=seed)
    trace, ends = [], 0
    for t in range(steps):
        if not e.agents:
            obs, _ = e.reset()
            ends += 1
        act = {a: int(actions[t, k]) for k, a in enumerate(e.agents)}
        obs, rew, term, trunc, _ = e.step(act)
        trace.append((np.stack(list(obs.values())), list(rew.values()), list(term.values()), list(trunc.values())))
    return trace, ends


def test_seeded_runs_agree_over_thousands_of_steps_and_resets():
    actions = closing_actions(5000, 0)
    a, ends = rollout(parallel_env(), 42, 5000, actions)
    b, _ = rollout(parallel_env(), 42, 5000, actions)
    c, _ = rollout(parallel_env(), 43, 5000, actions)
    assert ends >= 2, "the run crosses several episode ends"
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x[0], y[0])
        assert x[1:] == y[1:]
    assert any(not np.array_equal(x[0], y[0]) for x, y in zip(a, c))


def test_observations_rewards_and_flags_have_the_promised_types():
    e = parallel_env()
    obs, infos = e.reset(seed=1)
    for _ in range(3000):
        if not e.agents:
            obs, infos = e.reset()
        obs, rew, term, trunc, infos = e.step({a: e.action_space(a).sample() for a in e.agents})
        for a in obs:
            assert obs[a].dtype == np.float32 and e.observation_space(a).contains(obs[a])
            assert type(rew[a]) is float and type(term[a]) is bool and type(trunc[a]) is bool
            assert set(infos[a]) == {"displacement", "centroid", "gaps", "collided"}
        assert e.state_space.contains(e.state())
    assert e.state().shape == (5,)


def test_observation_encoding_and_reward():
    e = parallel_env()
    obs, infos = e.reset(seed=0, options=PAPER_START)
    g = (20.0 - 5.0) / 65.0
    np.testing.assert_allclose(obs["swimmer_0"], [1, 1, 1, g], rtol=1e-6)
    np.testing.assert_allclose(obs["swimmer_1"], [1, 1, g, 1], rtol=1e-6)
    np.testing.assert_allclose(e.state(), [1, 1, 1, 1, g], rtol=1e-6)
    obs, rew, *_, infos = e.step({"swimmer_0": 1, "swimmer_1": 0})
    total = infos["swimmer_0"]["displacement"] + infos["swimmer_1"]["displacement"]
    assert rew["swimmer_0"] == rew["swimmer_1"] == pytest.approx(total, abs=1e-7)
    assert obs["swimmer_0"][0] == 0.0, "arm 1 is now contracted"


def test_render_modes():
    e = parallel_env(render_mode="ansi")
    e.reset(seed=0, options=PAPER_START)
    line = e.render()
    assert line.count("o") == 6 and "20.00" in line
    e = parallel_env(render_mode="rgb_array")
    e.reset(seed=0, options=PAPER_START)
    img = e.render()
    assert img.dtype == np.uint8 and img.ndim == 3 and img.shape[2] == 3
    blue = np.all(img == (31, 119, 180), axis=-1)
    red = np.all(img == (214, 39, 40), axis=-1)
    assert blue.sum() > 50 and red.sum() > 50, "both swimmers' spheres are drawn"
    assert np.all(img[img.shape[0] // 2, blue[img.shape[0] // 2].argmax() :][:5] != 255), "arms drawn"
    with pytest.raises(ValueError, match="render_mode"):
        parallel_env(render_mode="human")


@pytest.mark.parametrize(
    "options, needle",
    [
        ({"gaps": [float("nan")]}, "NaN"),
        ({"gaps": [-3.0]}, "-3"),
        ({"gaps": [1.0]}, "overlap"),
        ({"gaps": [5.0]}, "5 < gap < 70"),
        ({"gaps": [80.0]}, "80"),
        ({"gaps": [10.0, 11.0]}, "1 numbers"),
        ({"extended": [[True, 1], [True, True]]}, "booleans"),
        ({"extended": [[True, True]]}, "2 pairs"),
    ],
)
def test_bad_reset_options_raise_value_error(options, needle):
    with pytest.raises(ValueError, match=None) as err:
        parallel_env().reset(seed=0, options=options)
    assert needle in str(err.value)


def test_bad_actions_and_settings_raise_value_error():
    e = parallel_env()
    e.reset(seed=0)
    for bad, needle in [(3, "3"), (-1, "-1"), (1.0, "1.0"), (True, "True"), ("1", "'1'")]:
        with pytest.raises(ValueError, match=None) as err:
            e.step({"swimmer_0": bad, "swimmer_1": 0})
        assert needle in str(err.value)
    with pytest.raises(ValueError, match="missing"):
        e.step({"swimmer_0": 0})
    with pytest.raises(ValueError, match="d_lower"):
        parallel_env(d_lower=7.0)
    with pytest.raises(ValueError, match="d_soft"):
        parallel_env(d_soft=80.0)
    with pytest.raises(ValueError, match="unknown setting"):
        parallel_env(gap=3)
    e.reset(seed=0, options={"gaps": [5.2], "extended": [[True, False], [True, True]]})
    _, rew, term, *_ = e.step({"swimmer_0": 2, "swimmer_1": 0})
    assert term["swimmer_0"] and rew["swimmer_0"] == -1.0
    with pytest.raises(RuntimeError, match="reset"):
        e.step({"swimmer_0": 0, "swimmer_1": 0})


def test_joint_action_encoding():
    codes = joint.decode(np.arange(8), 2)
    assert codes.tolist() == [[1, 0], [2, 0], [0, 1], [1, 1], [2, 1], [0, 2], [1, 2], [2, 2]]
    np.testing.assert_array_equal(joint.encode(codes), np.arange(8))
    assert joint.n_joint_actions(3) == 26
    # Chains of any length the core decodes: every code 0-2, "all idle" absent.
    for n in (3, 8, 9):
        j = np.arange(joint.n_joint_actions(n))
        codes = joint.decode(j, n)
        assert codes.shape == (len(j), n) and codes.min() == 0 and codes.max() == 2
        np.testing.assert_array_equal(joint.encode(codes), j)
    assert joint.decode(np.int64(0), 2).tolist() == [1, 0]
    with pytest.raises(ValueError, match="-1"):
        joint.decode(np.array([0, -1]), 2)
    with pytest.raises(ValueError, match="8"):
        joint.decode(8, 2)
    with pytest.raises(ValueError, match="all idle"):
        joint.encode([0, 0])


def test_joint_action_env_is_a_valid_gymnasium_env_on_the_same_task():
    from gymnasium.utils.env_checker import check_env

    je = JointActionEnv()
    check_env(je, skip_render_check=True)
    s, _ = je.reset(seed=3, options=PAPER_START)
    pe = parallel_env()
    pe.reset(seed=3, options=PAPER_START)
    for j in [0, 5, 3, 7, 1]:
        s, r, te, tr, _ = je.step(j)
        a = joint.decode(j, 2)
        _, rew, *_ = pe.step({"swimmer_0": int(a[0]), "swimmer_1": int(a[1])})
        np.testing.assert_array_equal(s, pe.state())
        assert r == rew["swimmer_0"]


def test_arm_configurations_round_trip_and_follow_the_kernel_bits():
    """arm_config numbers arm states as the kernel's step table (bit 2k + j: swimmer k, arm
    j + 1); config_arms inverts it, for pairs and chains, and refuses what is out of range."""
    for n in (2, 3):
        for c in range(4**n):
            arms = joint.config_arms(c, n)
            assert int(joint.arm_config(np.array(arms))) == c
    assert joint.config_arms(1, 2) == [[True, False], [False, False]]
    assert joint.config_arms(4, 2) == [[False, False], [True, False]]
    with pytest.raises(ValueError, match="16"):
        joint.config_arms(16, 2)
