"""The Gymnasium environments: same game as the engine, gymnasium API, vector autoreset."""

from __future__ import annotations

import ast
import importlib
import subprocess
import sys
import warnings
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.error import ResetNeeded
from gymnasium.utils.env_checker import check_env

import difftetris_cli
from difftetris_cli.game import engine as T
from difftetris_cli.game.env import DiffTetrisEnv, DiffTetrisVectorEnv
from difftetris_cli.game.expert import expert_scores


def expert_action(board: np.ndarray, piece: int, next_piece: int) -> int:
    return expert_scores(T.pack_rows(board[None]), piece, next_piece, "eltetris", 100.0).action


def assert_same_state(obs: dict, info: dict, game: T.TetrisGame) -> None:
    np.testing.assert_array_equal(obs["board"], game.board.astype(np.int8))
    assert obs["board"].dtype == np.int8 and obs["board"].shape == (20, 10)
    assert (obs["piece"], obs["next_piece"]) == (game.piece, game.next_piece)
    assert (info["score"], info["lines"], info["steps"]) == (game.score, game.lines, game.steps)
    assert info["termination"] == game.termination
    np.testing.assert_array_equal(info["action_mask"], game.valid_actions().astype(np.int8))


# --------------------------------------------------------------------------- registration
def test_make_by_module_id_and_plain_id():
    env = gym.make("difftetris_cli:DiffTetris-v0")
    assert isinstance(env.unwrapped, DiffTetrisEnv)
    env = gym.make("DiffTetris-v0", max_steps=7, reward="points")
    assert (env.unwrapped.max_steps, env.unwrapped.reward_mode) == (7, "points")
    assert env.observation_space == gym.spaces.Dict({
        "board": gym.spaces.MultiBinary((20, 10)),
        "piece": gym.spaces.Discrete(7), "next_piece": gym.spaces.Discrete(7)})
    assert env.action_space == gym.spaces.Discrete(40)
    vec = gym.make_vec("DiffTetris-v0", num_envs=3, max_steps=5)
    assert isinstance(vec, DiffTetrisVectorEnv) and vec.num_envs == 3 and vec.max_steps == 5


def test_registration_is_idempotent_and_gymnasium_is_optional():
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        importlib.reload(difftetris_cli)
        importlib.reload(difftetris_cli)
    assert difftetris_cli.__version__ == "0.1.0"
    code = ("import sys; sys.modules['gymnasium'] = None; import difftetris_cli; "
            "print(difftetris_cli.__version__)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "0.1.0"


def test_game_layer_imports_nothing_above_it():
    tree = ast.parse(Path(T.__file__).with_name("env.py").read_text())
    names = [n.module or "" for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)]
    names += [a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names]
    above = ("planning", "runs", "evaluation", "analysis", "benchmarking", "cli")
    assert not [m for m in names if any(k in m for k in above)]


# --------------------------------------------------------------------------- env checker
def test_check_env_unwrapped_no_warnings():
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(gym.make("DiffTetris-v0").unwrapped)  # also checks render_mode="ansi"
        check_env(DiffTetrisEnv(max_steps=50, reward="points"), skip_render_check=True)


def test_check_env_made_env_only_warns_about_its_wrappers():
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(gym.make("difftetris_cli:DiffTetris-v0"))
    messages = [str(w.message) for w in caught]
    assert all("different from the unwrapped version" in m for m in messages), messages


# --------------------------------------------------------------------------- same game as eval
@pytest.mark.parametrize("reward", ["rl", "points"])
def test_expert_play_matches_tetris_game(reward):
    env = DiffTetrisEnv(reward=reward)
    obs, info = env.reset(seed=11, options={"episode": 3})
    game = T.TetrisGame(11, 3, 2000)
    assert_same_state(obs, info, game)
    cleared = 0
    for _ in range(60):
        a = expert_action(obs["board"], obs["piece"], obs["next_piece"])
        score_before = game.score
        result = game.step(a)
        obs, r, terminated, truncated, info = env.step(a)
        assert_same_state(obs, info, game)
        expected = result.reward if reward == "rl" else float(game.score - score_before)
        assert r == expected and isinstance(r, float)
        assert r == (T.POINTS[result.lines] + (0.2 if reward == "rl" else 0.0))
        assert not (terminated or truncated)
        cleared += result.lines
    assert cleared > 0  # line-clear rewards were exercised


def test_pieces_follow_episode_rng():
    for seed, episode in [(0, 0), (5, 17)]:
        rng = T.episode_rng(seed, episode)
        draws = [int(rng.integers(7)) for _ in range(12)]
        env = DiffTetrisEnv()
        obs, _ = env.reset(seed=seed, options={"episode": episode})
        seen = [obs["piece"], obs["next_piece"]]
        for _ in range(10):
            obs, *_ = env.step(expert_action(obs["board"], obs["piece"], obs["next_piece"]))
            seen.append(obs["next_piece"])
        assert seen == draws
    o_a, _ = DiffTetrisEnv().reset(seed=0)
    o_b, _ = DiffTetrisEnv().reset(seed=0, options={"episode": 0})
    assert (o_a["piece"], o_a["next_piece"]) == (o_b["piece"], o_b["next_piece"])


def random_legal_episode(seed: int, episode: int, rng: np.random.Generator, max_steps=2000):
    """Play random legal actions to the end; returns (actions, final TetrisGame)."""
    game, actions = T.TetrisGame(seed, episode, max_steps), []
    while not game.done:
        a = int(rng.choice(np.flatnonzero(game.valid_actions())))
        actions.append(a)
        game.step(a)
    return actions, game


def test_game_over_reward_and_termination():
    actions, game = random_legal_episode(2, 1, np.random.default_rng(0))
    assert game.termination == "game_over"
    env, replay = DiffTetrisEnv(), T.TetrisGame(2, 1, 2000)
    obs, info = env.reset(seed=2, options={"episode": 1})
    for i, a in enumerate(actions):
        assert info["action_mask"][a] == 1
        result = replay.step(a)
        obs, r, terminated, truncated, info = env.step(a)
        assert terminated == (i == len(actions) - 1) and not truncated
        assert r == result.reward
    assert info["termination"] == "game_over"
    assert r == pytest.approx(T.POINTS[result.lines] + 0.2 - 10.0)
    with pytest.raises(ResetNeeded):
        env.step(actions[0])
    # points mode: no death penalty, no per-placement bonus
    env = DiffTetrisEnv(reward="points")
    env.reset(seed=2, options={"episode": 1})
    total = sum(env.step(a)[1] for a in actions)
    assert total == game.score


def test_truncation_and_game_over_priority():
    env = DiffTetrisEnv(max_steps=3)
    obs, _ = env.reset(seed=4)
    for i in range(3):
        obs, r, terminated, truncated, info = env.step(
            expert_action(obs["board"], obs["piece"], obs["next_piece"]))
        assert (terminated, truncated) == (False, i == 2)
    assert info["termination"] == "max_steps" and info["steps"] == 3 and r == pytest.approx(0.2)
    # the last allowed placement ends the game: terminated, not truncated
    actions, game = random_legal_episode(3, 0, np.random.default_rng(1))
    env = DiffTetrisEnv(max_steps=len(actions))
    env.reset(seed=3, options={"episode": 0})
    for a in actions:
        _, r, terminated, truncated, info = env.step(a)
    assert (terminated, truncated, info["termination"]) == (True, False, "game_over")


def test_infeasible_action_terminates_without_placement():
    env = DiffTetrisEnv()
    obs, info = env.reset(seed=0)
    assert info["action_mask"][9] == 0  # r=0 at x=9: every piece is at least 2 wide
    obs2, r, terminated, truncated, info2 = env.step(9)
    assert (r, terminated, truncated) == (0.0, True, False)
    assert info2["termination"] == "infeasible_action" and info2["steps"] == 0
    np.testing.assert_array_equal(obs2["board"], obs["board"])
    assert (obs2["piece"], obs2["next_piece"]) == (obs["piece"], obs["next_piece"])
    np.testing.assert_array_equal(info2["action_mask"], info["action_mask"])


@pytest.mark.parametrize("action", [40, -1, 1.0, "3", None, np.int64(40), np.array([1])])
def test_invalid_action_raises_value_error(action):
    env = DiffTetrisEnv()
    env.reset(seed=0)
    with pytest.raises(ValueError, match="0..39"):
        env.step(action)
    env.step(np.int64(int(np.flatnonzero(env.game.valid_actions())[0])))  # numpy ints are fine


def test_constructor_and_reset_validation():
    with pytest.raises(ValueError, match="reward"):
        DiffTetrisEnv(reward="shaped")
    with pytest.raises(ValueError, match="reward"):
        DiffTetrisVectorEnv(2, reward="shaped")
    with pytest.raises(ValueError, match="max_steps"):
        DiffTetrisEnv(max_steps=0)
    with pytest.raises(ValueError, match="option"):
        DiffTetrisEnv().reset(seed=0, options={"epsiode": 1})
    with pytest.raises(ValueError, match="episode"):
        DiffTetrisEnv().reset(seed=0, options={"episode": -1})
    with pytest.raises(ResetNeeded):
        DiffTetrisEnv().step(0)


def test_unseeded_reset_uses_np_random():
    env = DiffTetrisEnv()
    env.reset()  # never seeded: gymnasium draws a random np_random
    assert 0 <= env.game.seed < 2**31 and env.game.episode == 0
    env.reset(seed=123)
    env.reset()
    first = (env.game.seed, env.game.episode)
    env.reset(seed=123)
    env.reset()
    assert (env.game.seed, env.game.episode) == first
    env.reset(seed=123)
    assert env.game.seed == 123


def test_action_mask_matches_valid_mask_rows():
    env = DiffTetrisEnv()
    obs, info = env.reset(seed=9)
    rng = np.random.default_rng(9)
    for _ in range(15):
        expected = T.valid_mask_rows(T.pack_rows(obs["board"][None]), np.array([obs["piece"]]))[0]
        np.testing.assert_array_equal(info["action_mask"], expected.astype(np.int8))
        assert info["action_mask"].dtype == np.int8 and info["action_mask"].shape == (40,)
        obs, _, terminated, _, info = env.step(int(rng.choice(np.flatnonzero(expected))))
        if terminated:
            break


def test_ansi_render():
    env = DiffTetrisEnv(render_mode="ansi")
    obs, _ = env.reset(seed=1)
    obs, *_ = env.step(expert_action(obs["board"], obs["piece"], obs["next_piece"]))
    text = env.render()
    assert len(text.splitlines()) == 21 and text.count("#") == int(obs["board"].sum()) == 4
    assert DiffTetrisEnv().render() is None


# --------------------------------------------------------------------------- vector env
def test_vector_spaces_and_metadata():
    vec = DiffTetrisVectorEnv(4)
    assert vec.metadata["autoreset_mode"] == gym.vector.AutoresetMode.NEXT_STEP
    assert vec.single_action_space == gym.spaces.Discrete(40)
    assert vec.action_space == gym.spaces.MultiDiscrete([40] * 4)
    assert vec.single_observation_space == DiffTetrisEnv().observation_space
    obs, info = vec.reset(seed=0)
    assert obs in vec.observation_space and obs["board"].shape == (4, 20, 10)
    assert obs["board"].dtype == np.int8
    assert info["action_mask"].shape == (4, 40) and info["action_mask"].dtype == np.int8
    for bad in [np.array([0, 0, 0, 40]), np.array([-1, 0, 0, 0]), np.zeros(3, int),
                np.zeros(4) + 0.5]:
        with pytest.raises(ValueError, match="0..39"):
            vec.step(bad)


def test_vector_env_matches_single_envs_with_autoreset():
    n, seed, max_steps = 4, 21, 18
    vec = DiffTetrisVectorEnv(n, max_steps=max_steps)
    obs, info = vec.reset(seed=seed, options={"episode": 5})
    singles = [DiffTetrisEnv(max_steps=max_steps) for _ in range(n)]
    counts = [0] * n
    s_out = [env.reset(seed=seed, options={"episode": 5 + j}) for j, env in enumerate(singles)]
    rng = np.random.default_rng(0)
    done = np.zeros(n, dtype=bool)
    seen = {"game_over": 0, "max_steps": 0, "infeasible_action": 0, "autoreset": 0}
    for _ in range(200):
        for j in range(n):  # the vector env's observation and info are the single envs'
            s_obs, s_info = s_out[j][0], s_out[j][-1]
            for k in ("board", "piece", "next_piece"):
                np.testing.assert_array_equal(obs[k][j], s_obs[k])
            for k in ("action_mask", "score", "lines", "steps", "termination"):
                np.testing.assert_array_equal(info[k][j], s_info[k])
        legal = info["action_mask"].astype(bool)
        actions = np.array([rng.choice(np.flatnonzero(m)) if m.any() else 0 for m in legal])
        actions[rng.random(n) < 0.01] = 9  # sometimes infeasible (never feasible at x=9, r=0)
        actions[done] = 9  # ignored by the autoreset step
        obs, rewards, term, trunc, info = vec.step(actions)
        for j in range(n):
            if done[j]:  # NEXT_STEP autoreset: this step only starts the next episode
                counts[j] += 1
                seen["autoreset"] += 1
                assert (rewards[j], term[j], trunc[j]) == (0.0, False, False)
                assert info["steps"][j] == 0 and info["termination"][j] is None
                s_out[j] = singles[j].reset(seed=seed, options={"episode": 5 + j + counts[j] * n})
            else:
                s_out[j] = singles[j].step(int(actions[j]))
                assert (rewards[j], term[j], trunc[j]) == s_out[j][1:4]
                if term[j] or trunc[j]:
                    seen[info["termination"][j]] += 1
        done = term | trunc
        assert vec.episode.tolist() == [singles[j].game.episode for j in range(n)]
    assert all(v > 0 for v in seen.values()), seen


def test_vector_reset_seed_none_is_reproducible_and_step_needs_reset():
    with pytest.raises(ResetNeeded):
        DiffTetrisVectorEnv(2).step(np.zeros(2, int))
    vec = DiffTetrisVectorEnv(3)
    vec.reset(seed=7)
    a = vec.reset()[0]
    vec.reset(seed=7)
    b = vec.reset()[0]
    for k in a:
        np.testing.assert_array_equal(a[k], b[k])
