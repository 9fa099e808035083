"""The game of DESIGN.md §1 as Gymnasium (1.x) environments.

Two classes, one game: ``DiffTetrisEnv`` (one board, a ``gymnasium.Env`` that wraps
``engine.TetrisGame``) and ``DiffTetrisVectorEnv`` (N boards stepped together over the
engine's batch axis, a ``gymnasium.vector.VectorEnv`` with next-step autoreset).

Spaces (single env)::

    observation  Dict(board=MultiBinary((20, 10)), piece=Discrete(7), next_piece=Discrete(7))
                 board: (20, 10) int8 0/1, row 0 is the top; pieces in id order I J L O S Z T
    action       Discrete(40), action id a = r * 10 + x (rotation r, left column x)

``info`` carries ``action_mask`` ((40,) int8, the feasible actions of the current piece),
``score``, ``lines``, ``steps`` and ``termination`` (None while the episode runs, else
``"game_over"``, ``"max_steps"`` or ``"infeasible_action"``). ``action_masks()`` returns
the same mask as bool, the method sb3-contrib's ``MaskablePPO`` looks for (single env:
``(40,)``; vector env: ``(N, 40)``, the shape MaskablePPO stacks from an sb3 ``VecEnv``).

Piece sequences are those of ``difftetris eval``: ``reset(seed=s, options={"episode": i})``
plays the pieces of ``engine.episode_rng(s, i)``, i.e. episode ``i`` of an eval run seeded
``s``. The vector env's sub-env ``j`` plays episodes ``e0 + j + k * num_envs`` (k = 0, 1, ...)
of the run seeded ``s``, where ``e0 = options.get("episode", 0)``.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.error import ResetNeeded
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from . import engine as T

REWARD_MODES = ("rl", "points")
"""``rl``: DESIGN §1 reward (points + 0.2 per placement, -10 on game over); ``points``: points."""
DEFAULT_MAX_STEPS = 2000
SEED_RANGE = 2**31
"""``reset(seed=None)`` draws the run seed from ``np_random`` in ``[0, SEED_RANGE)``."""
_RESET_OPTIONS = ("episode",)


def observation_space() -> spaces.Dict:
    """The single-board observation space: board (20, 10) 0/1, piece and next piece ids."""
    return spaces.Dict({
        "board": spaces.MultiBinary((T.ROWS, T.COLS)),
        "piece": spaces.Discrete(T.N_PIECES),
        "next_piece": spaces.Discrete(T.N_PIECES),
    })


def _check_reward(reward: str) -> str:
    if reward not in REWARD_MODES:
        raise ValueError(f"unknown reward mode {reward!r}; choose one of {', '.join(REWARD_MODES)}")
    return reward


def _check_max_steps(max_steps: int) -> int:
    if isinstance(max_steps, bool) or not isinstance(max_steps, int | np.integer) or max_steps < 1:
        raise ValueError(f"max_steps must be a positive integer, got {max_steps!r}")
    return int(max_steps)


def _episode_option(options: dict[str, Any] | None) -> int:
    """The ``episode`` reset option (default 0); unknown option names are an error."""
    options = options or {}
    unknown = sorted(set(options) - set(_RESET_OPTIONS))
    if unknown:
        raise ValueError(f"unknown reset option(s) {unknown}; supported: {list(_RESET_OPTIONS)}")
    episode = options.get("episode", 0)
    if isinstance(episode, bool) or not isinstance(episode, int | np.integer) or episode < 0:
        raise ValueError(f"options['episode'] must be a non-negative integer, got {episode!r}")
    return int(episode)


def _render_ansi(board: np.ndarray, piece: int, next_piece: int, score: int, steps: int) -> str:
    """A text board: ``#`` filled, ``.`` empty, row 0 first, then a status line."""
    lines = ["".join("#" if c else "." for c in row) for row in np.asarray(board, dtype=bool)]
    lines.append(f"piece {T.PIECE_NAMES[piece]}  next {T.PIECE_NAMES[next_piece]}  "
                 f"score {score}  steps {steps}")
    return "\n".join(lines) + "\n"


RGB_CELL = 16
"""Pixels per board cell of the ``"rgb_array"`` frame (the last one a dark grid line)."""
_RGB_EMPTY, _RGB_FILLED, _RGB_GRID = (24, 24, 32), (200, 200, 210), (56, 56, 64)


def _render_rgb(board: np.ndarray) -> np.ndarray:
    """The board as an ``(20 * RGB_CELL, 10 * RGB_CELL, 3)`` uint8 image, row 0 at the top:
    light cells filled, dark cells empty, a grid line at each cell's right and bottom edge."""
    cells = np.where(np.asarray(board, dtype=bool)[..., None],
                     np.array(_RGB_FILLED, np.uint8), np.array(_RGB_EMPTY, np.uint8))
    img = np.repeat(np.repeat(cells, RGB_CELL, axis=0), RGB_CELL, axis=1)
    img[RGB_CELL - 1::RGB_CELL] = _RGB_GRID
    img[:, RGB_CELL - 1::RGB_CELL] = _RGB_GRID
    return img


class DiffTetrisEnv(gym.Env[dict[str, Any], int]):
    """One episode at a time of the DESIGN §1 game (a wrapped ``engine.TetrisGame``).

    Args:
        max_steps: placements after which the episode is truncated (default 2000); if that
            last placement ends the game, the episode is terminated instead.
        reward: ``"rl"`` (points + 0.2 per placement, -10 on game over) or ``"points"``.
        render_mode: None, ``"ansi"`` (``render()`` returns the board as text) or
            ``"rgb_array"`` (the board as an image, for video recorders; the mode
            stable-baselines3's ``make_vec_env`` asks for by default).

    ``step(a)`` with an infeasible action ends the episode (terminated, reward 0, board
    unchanged, ``info["termination"] == "infeasible_action"``); an action outside
    ``action_space`` raises ``ValueError``.
    """

    metadata = {"render_modes": ["ansi", "rgb_array"], "render_fps": 4}  # fps: of recorded video

    def __init__(
        self, max_steps: int = DEFAULT_MAX_STEPS, reward: str = "rl", render_mode: str | None = None
    ) -> None:
        self.max_steps = _check_max_steps(max_steps)
        self.reward_mode = _check_reward(reward)
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"unknown render_mode {render_mode!r}; "
                             "choose None, 'ansi' or 'rgb_array'")
        self.render_mode = render_mode
        self.observation_space = observation_space()
        self.action_space = spaces.Discrete(T.N_ACTIONS)
        self._game: T.TetrisGame | None = None
        self._mask = np.zeros(T.N_ACTIONS, dtype=bool)

    @property
    def game(self) -> T.TetrisGame:
        """The engine game being played (its ``seed`` and ``episode`` identify the pieces)."""
        if self._game is None:
            raise ResetNeeded("call reset() before using the environment")
        return self._game

    def _obs(self) -> dict[str, Any]:
        g = self.game
        return {"board": g.board.astype(np.int8), "piece": int(g.piece),
                "next_piece": int(g.next_piece)}

    def _info(self) -> dict[str, Any]:
        g = self.game
        return {"action_mask": self._mask.astype(np.int8), "score": int(g.score),
                "lines": int(g.lines), "steps": int(g.steps), "termination": g.termination}

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, Any], dict[str, Any]]:
        """Start episode ``options["episode"]`` (default 0) of the run seeded ``seed``.

        ``seed=None`` draws the run seed from ``self.np_random`` (gymnasium seeding), so a
        seeded reset followed by unseeded ones is reproducible.
        """
        super().reset(seed=seed)
        episode = _episode_option(options)
        run_seed = int(self.np_random.integers(SEED_RANGE)) if seed is None else int(seed)
        self._game = T.TetrisGame(run_seed, episode, self.max_steps)
        self._mask = self._game.valid_actions()
        return self._obs(), self._info()

    def step(self, action: int) -> tuple[dict[str, Any], float, bool, bool, dict[str, Any]]:
        """Place the current piece by ``action`` (0..39); returns the gymnasium 5-tuple."""
        try:
            ok = self.action_space.contains(action)
        except (OverflowError, TypeError):
            ok = False
        if not ok:
            raise ValueError(f"action must be an integer in 0..{T.N_ACTIONS - 1}, got {action!r}")
        game = self.game
        if game.done:
            raise ResetNeeded(f"the episode is over ({game.termination}); call reset()")
        result = game.step(int(action))
        reward = result.reward if self.reward_mode == "rl" else float(result.points)
        if result.termination != "infeasible_action":
            self._mask = game.valid_actions()
        truncated = result.termination == "max_steps"
        terminated = result.done and not truncated
        return self._obs(), float(reward), terminated, truncated, self._info()

    def action_masks(self) -> np.ndarray:
        """``(40,)`` bool: the feasible actions of the current piece on the current board.

        The same mask as ``info["action_mask"]`` (there int8), under the name sb3-contrib's
        ``MaskablePPO`` looks up through wrappers (``env.get_wrapper_attr("action_masks")``),
        so no ``ActionMasker`` wrapper is needed. A fresh array each call (safe to keep).
        Raises ``ResetNeeded`` before the first ``reset()``.
        """
        self.game  # noqa: B018  (raises ResetNeeded before reset)
        return self._mask.copy()

    def render(self) -> str | np.ndarray | None:
        """``"ansi"``: the board as 20 lines of ``#``/``.`` plus a status line;
        ``"rgb_array"``: the board as a ``(320, 160, 3)`` uint8 image; else None."""
        if self.render_mode is None:
            return None
        g = self.game
        if self.render_mode == "rgb_array":
            return _render_rgb(g.board)
        return _render_ansi(g.board, g.piece, g.next_piece, g.score, g.steps)


class DiffTetrisVectorEnv(VectorEnv):
    """``num_envs`` games stepped together: one ``engine.play_step`` per ``step`` over the
    ``(N, 20)`` row masks of all boards (the rules ``TetrisGame.step`` plays too).

    Spaces are the single env's batched by ``gymnasium.vector.utils.batch_space``:
    observation ``board`` (N, 20, 10) int8, ``piece`` and ``next_piece`` (N,) int64; action
    ``MultiDiscrete([40] * N)``. ``info``: ``action_mask`` (N, 40) int8, ``score``,
    ``lines``, ``steps`` (N,) int64 and ``termination`` (N,) object (None or the reason);
    every key is present for every sub-env, so there are no ``_key`` masks.

    Episodes: after ``reset(seed=s, options={"episode": e0})`` sub-env ``j`` plays
    episodes ``e0 + j + k * N`` of the run seeded ``s`` (k = 0, 1, ... counts its
    episodes), the same games as ``DiffTetrisEnv().reset(seed=s, options={"episode": e})``.

    Autoreset is ``NEXT_STEP``: the step after a sub-env reports terminated or truncated
    ignores its action and starts its next episode (reward 0, terminated and truncated
    False, the reset observation).
    """

    metadata = {"autoreset_mode": AutoresetMode.NEXT_STEP, "render_modes": []}

    def __init__(
        self, num_envs: int, max_steps: int = DEFAULT_MAX_STEPS, reward: str = "rl",
        render_mode: str | None = None,
    ) -> None:
        if isinstance(num_envs, bool) or not isinstance(num_envs, int | np.integer) or num_envs < 1:
            raise ValueError(f"num_envs must be a positive integer, got {num_envs!r}")
        if render_mode is not None:
            raise ValueError(f"DiffTetrisVectorEnv has no render modes, got {render_mode!r}")
        self.num_envs = int(num_envs)
        self.max_steps = _check_max_steps(max_steps)
        self.reward_mode = _check_reward(reward)
        self.render_mode = None
        self.single_observation_space = observation_space()
        self.single_action_space = spaces.Discrete(T.N_ACTIONS)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)

        n = self.num_envs
        self.run_seed: int | None = None
        self.first_episode = 0
        self.rows = np.zeros((n, T.ROWS), dtype=np.int32)
        self.piece = np.zeros(n, dtype=np.int64)
        self.next_piece = np.zeros(n, dtype=np.int64)
        self.score = np.zeros(n, dtype=np.int64)
        self.lines = np.zeros(n, dtype=np.int64)
        self.steps = np.zeros(n, dtype=np.int64)
        self.episode = np.zeros(n, dtype=np.int64)
        """``(N,)`` episode index (of the run) each sub-env is playing."""
        self.termination = np.full(n, None, dtype=object)
        self._episode_count = np.zeros(n, dtype=np.int64)
        self._rngs: list[np.random.Generator] = []
        self._mask = np.zeros((n, T.N_ACTIONS), dtype=bool)
        self._autoreset = np.zeros(n, dtype=bool)

    def _start(self, envs: np.ndarray) -> None:
        """Start the next episode of sub-envs ``envs`` (indices), as ``TetrisGame`` does."""
        assert self.run_seed is not None
        episodes = self.first_episode + envs + self._episode_count[envs] * self.num_envs
        self.episode[envs] = episodes
        self._episode_count[envs] += 1
        self.rows[envs] = 0
        self.score[envs] = self.lines[envs] = self.steps[envs] = 0
        self.termination[envs] = None
        for j, e in zip(envs.tolist(), episodes.tolist(), strict=True):
            rng = T.episode_rng(self.run_seed, e)
            self._rngs[j] = rng
            self.piece[j] = rng.integers(T.N_PIECES)
            self.next_piece[j] = rng.integers(T.N_PIECES)

    def _obs(self) -> dict[str, np.ndarray]:
        return {"board": T.unpack_rows(self.rows).astype(np.int8), "piece": self.piece.copy(),
                "next_piece": self.next_piece.copy()}

    def _info(self) -> dict[str, np.ndarray]:
        return {"action_mask": self._mask.astype(np.int8), "score": self.score.copy(),
                "lines": self.lines.copy(), "steps": self.steps.copy(),
                "termination": self.termination.copy()}

    def action_masks(self) -> np.ndarray:
        """``(N, 40)`` bool: row ``j`` is the feasible actions of sub-env ``j``'s current
        piece on its current board (``info["action_mask"]`` as bool).

        The shape sb3-contrib's ``get_action_masks`` builds from an sb3 ``VecEnv`` (one
        ``action_masks()`` per sub-env, stacked), so ``MaskablePPO.predict(obs,
        action_masks=envs.action_masks())`` acts on all N boards at once. A sub-env that
        has just ended has the mask of its final board (possibly all False); its next
        action is ignored by the autoreset, so any action will do there.
        Raises ``ResetNeeded`` before the first ``reset()``.
        """
        if self.run_seed is None:
            raise ResetNeeded("call reset() before action_masks()")
        return self._mask.copy()

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
        """Reset every sub-env; sub-env ``j`` starts episode ``e0 + j`` of the run seeded
        ``seed`` (``e0 = options["episode"]``, default 0; ``seed=None``: drawn from
        ``self.np_random``). Only one integer seed is accepted (not a list)."""
        if seed is not None and (isinstance(seed, bool) or not isinstance(seed, int | np.integer)):
            raise ValueError(f"seed must be an integer or None, got {seed!r}")
        super().reset(seed=None if seed is None else int(seed))
        self.first_episode = _episode_option(options)
        self.run_seed = int(self.np_random.integers(SEED_RANGE)) if seed is None else int(seed)
        self._rngs = [np.random.default_rng(0)] * self.num_envs  # replaced by _start
        self._episode_count[:] = 0
        self._autoreset[:] = False
        self._start(np.arange(self.num_envs))
        self._mask = T.valid_mask_rows(self.rows, self.piece)
        return self._obs(), self._info()

    def step(
        self, actions: np.ndarray
    ) -> tuple[dict[str, np.ndarray], np.ndarray, np.ndarray, np.ndarray, dict[str, np.ndarray]]:
        """Step all sub-envs with ``actions`` (N,) ints in 0..39; returns the batched
        ``(obs, rewards (N,) float64, terminated (N,) bool, truncated (N,) bool, info)``."""
        if self.run_seed is None:
            raise ResetNeeded("call reset() before step()")
        try:
            ok = self.action_space.contains(actions)
        except (OverflowError, TypeError, ValueError):
            ok = False
        if not ok:
            raise ValueError(f"actions must be {self.num_envs} integers in 0..{T.N_ACTIONS - 1}, "
                             f"got {actions!r}")
        actions = np.asarray(actions, dtype=np.int64)
        n = self.num_envs
        rewards = np.zeros(n, dtype=np.float64)
        terminated = np.zeros(n, dtype=bool)
        truncated = np.zeros(n, dtype=bool)

        resetting = np.flatnonzero(self._autoreset)
        live = np.flatnonzero(~self._autoreset)
        if live.size:  # the rules: engine.play_step, as TetrisGame.step
            s = T.play_step(self.rows[live], self.piece[live], actions[live],
                            self.next_piece[live], mask=self._mask[live],
                            steps=self.steps[live], max_steps=self.max_steps)
            self.rows[live] = s.rows
            self.score[live] += s.points
            self.lines[live] += s.lines
            self.steps[live] = s.steps
            self._mask[live] = s.next_mask
            placed = live[s.feasible]
            self.piece[placed] = self.next_piece[placed]
            for j in placed.tolist():  # one draw per placement, from each game's own generator
                self.next_piece[j] = self._rngs[j].integers(T.N_PIECES)
            points, over = s.points[s.feasible], s.game_over[s.feasible]
            rewards[placed] = T.env_reward(points, over) if self.reward_mode == "rl" else points
            terminated[live] = s.game_over | ~s.feasible
            truncated[live] = s.truncated
            self.termination[live] = s.termination
        if resetting.size:
            self._start(resetting)
            self._mask[resetting] = T.valid_mask_rows(self.rows[resetting], self.piece[resetting])
        self._autoreset = terminated | truncated
        return self._obs(), rewards, terminated, truncated, self._info()
