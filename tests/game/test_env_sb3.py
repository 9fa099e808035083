"""The envs in RL libraries: ``action_masks()`` is the mask of the current state, the
``"rgb_array"`` frame draws the board, and sb3-contrib's MaskablePPO, on an env built by
stable-baselines3's ``make_vec_env``, finds the masks without an ``ActionMasker`` wrapper and
never acts outside them."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.error import ResetNeeded

import difftetris_cli  # noqa: F401  (registers DiffTetris-v0)
from difftetris_cli.game.env import RGB_CELL, DiffTetrisEnv, DiffTetrisVectorEnv


class RecordMasks(gym.Wrapper):
    """Records, before every step, the mask the agent is offered (the env's
    ``action_masks()``) and the engine's own feasibility of the current piece, then the
    action taken and the step's ``termination``. Defines no ``action_masks`` itself, so
    MaskablePPO's lookup goes through it to the env."""

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self.offered: list[np.ndarray] = []
        self.truth: list[np.ndarray] = []
        self.actions: list[int] = []
        self.terminations: list[str | None] = []

    def step(self, action):
        self.offered.append(self.env.get_wrapper_attr("action_masks")())
        self.truth.append(self.env.unwrapped.game.valid_actions())
        self.actions.append(int(action))
        out = self.env.step(action)
        self.terminations.append(out[4]["termination"])
        return out


def random_legal(mask: np.ndarray, rng: np.random.Generator) -> int:
    return int(rng.choice(np.flatnonzero(mask)))


def test_single_env_action_masks_is_the_current_mask():
    env = DiffTetrisEnv(max_steps=30)
    with pytest.raises(ResetNeeded):
        env.action_masks()
    rng = np.random.default_rng(0)
    obs, info = env.reset(seed=3)
    done, steps = False, 0
    while not done:
        mask = env.action_masks()
        assert mask.dtype == np.bool_ and mask.shape == (40,)
        np.testing.assert_array_equal(mask, env.game.valid_actions())
        np.testing.assert_array_equal(mask, info["action_mask"].astype(bool))
        mask[:] = False  # the caller's copy: the env's mask is untouched
        assert env.action_masks().any()
        obs, _, terminated, truncated, info = env.step(random_legal(env.action_masks(), rng))
        done, steps = terminated or truncated, steps + 1
    np.testing.assert_array_equal(env.action_masks(), info["action_mask"].astype(bool))
    assert steps > 1
    # an infeasible action leaves board and piece, hence the mask, as they were
    env.reset(seed=3)
    before = env.action_masks()
    _, _, terminated, _, info = env.step(int(np.flatnonzero(~before)[0]))
    assert terminated and info["termination"] == "infeasible_action"
    np.testing.assert_array_equal(env.action_masks(), before)
    # found through gymnasium.make's wrappers, as MaskablePPO looks it up
    made = gym.make("DiffTetris-v0")
    made.reset(seed=3)
    np.testing.assert_array_equal(made.get_wrapper_attr("action_masks")(), before)


def test_vector_env_action_masks_is_the_batched_mask():
    n = 6
    envs = DiffTetrisVectorEnv(n, max_steps=12)
    with pytest.raises(ResetNeeded):
        envs.action_masks()
    rng = np.random.default_rng(1)
    obs, info = envs.reset(seed=5)
    ended = 0
    for _ in range(40):
        masks = envs.action_masks()
        assert masks.dtype == np.bool_ and masks.shape == (n, 40)
        np.testing.assert_array_equal(masks, info["action_mask"].astype(bool))
        masks[:] = False  # a copy
        masks = envs.action_masks()
        actions = np.array([random_legal(m, rng) if m.any() else 0 for m in masks])
        obs, _, terminated, truncated, info = envs.step(actions)
        ended += int((terminated | truncated).sum())
        assert not (info["termination"] == "infeasible_action").any()
    assert ended >= n  # the autoreset path was taken


def test_rgb_array_render_draws_the_board():
    env = gym.make("DiffTetris-v0", render_mode="rgb_array")
    env.reset(seed=2)
    rng = np.random.default_rng(2)
    for _ in range(6):
        env.step(random_legal(env.unwrapped.action_masks(), rng))
    board = env.unwrapped.game.board
    img = env.render()
    assert img.dtype == np.uint8 and img.shape == (20 * RGB_CELL, 10 * RGB_CELL, 3)
    centres = img[RGB_CELL // 2::RGB_CELL, RGB_CELL // 2::RGB_CELL].astype(int).sum(axis=-1)
    assert board.any() and not board.all()
    filled, empty = centres[board.astype(bool)], centres[~board.astype(bool)]
    assert filled.min() > empty.max()  # filled cells drawn light, empty ones dark
    with pytest.raises(ValueError, match="render_mode"):
        DiffTetrisEnv(render_mode="human")


def test_maskable_ppo_takes_only_masked_actions():
    pytest.importorskip("sb3_contrib", reason="sb3-contrib not installed (pip install -e '.[dev]')")
    from sb3_contrib import MaskablePPO
    from sb3_contrib.common.maskable.utils import get_action_masks, is_masking_supported
    from stable_baselines3.common.env_util import make_vec_env

    # sb3's usual constructor (it asks for render_mode="rgb_array"): Monitor, then RecordMasks
    venv = make_vec_env("DiffTetris-v0", n_envs=2, seed=0, env_kwargs={"max_steps": 40},
                        wrapper_class=RecordMasks)
    recorders = venv.envs
    assert all(isinstance(r, RecordMasks) for r in recorders)
    assert is_masking_supported(venv)  # the env's own method: no ActionMasker
    model = MaskablePPO("MultiInputPolicy", venv, n_steps=64, batch_size=64, n_epochs=2,
                        seed=0, device="cpu")
    model.learn(total_timesteps=384)  # 3 rollouts of 2 x 64 steps, each followed by an update

    steps = 0
    for rec in recorders:
        assert len(rec.actions) >= 128
        for offered, truth, action in zip(rec.offered, rec.truth, rec.actions, strict=True):
            np.testing.assert_array_equal(offered, truth)
            assert truth[action], f"action {action} taken outside the mask"
        assert "infeasible_action" not in rec.terminations
        assert {"game_over", "max_steps"} & set(rec.terminations)  # episodes ended and reset
        steps += len(rec.actions)
    assert steps >= 384

    # what MaskablePPO gets from a VecEnv is the (n_envs, 40) stack of the sub-envs' masks
    masks = get_action_masks(venv)
    assert masks.shape == (2, 40)
    np.testing.assert_array_equal(masks, [r.unwrapped.game.valid_actions() for r in recorders])

    # the trained policy, acting batched on the vector env through its action_masks()
    envs = gym.make_vec("DiffTetris-v0", num_envs=4, max_steps=40)
    obs, _ = envs.reset(seed=0)
    for _ in range(60):
        masks = envs.action_masks()
        actions, _ = model.predict(obs, action_masks=masks, deterministic=True)
        live = masks.any(axis=1)  # a sub-env that just ended ignores its action
        assert masks[np.arange(4), actions][live].all()
        obs, _, _, _, info = envs.step(actions)
        assert not (info["termination"] == "infeasible_action").any()
