"""The training game of the critic: ``n`` section-1 games stepped side by side.

Only Tetris here (rules, rewards, restarts); the learning algorithm is
``planning.dqn_training``.
"""

from __future__ import annotations

import numpy as np

from . import engine as T

TRAIN_SEED_OFFSET = 1_000_000
"""Training episode ``i`` of seed ``s`` is game episode ``i`` of run seed ``s + TRAIN_SEED_OFFSET``
(``engine.episode_rng``), so a critic never trains on the piece sequences of an evaluation
run with a small seed."""
REWARDS = ("env", "shaped")
"""Rewards of the training game: DESIGN §1's environment reward, or §6's shaped one."""
SHAPED_LINE_REWARD = np.array([0.0, 2.0, 6.0, 15.0, 40.0])
"""The original code's shaped reward for 0..4 cleared lines (DESIGN §6)."""
TOP_OUT_REWARD = -10.0
ENV_STEP_REWARD = 0.2
"""DESIGN §1: points + 0.2 per placement, -10 on game over."""


class TrainGames:
    """``n`` section-1 games played side by side, restarted as they end.

    Game ``i`` (0, 1, 2, ... in the order games start) is ``engine.TetrisGame(seed +
    TRAIN_SEED_OFFSET, i)``: same rules, same piece order, same environment reward; the
    ``shaped`` reward is DESIGN §6's. A game reaching ``max_steps`` placements is
    *truncated*, not terminal: its last transition still bootstraps.
    """

    def __init__(self, n: int, seed: int, max_steps: int, reward: str = "env"):
        self.n, self.seed, self.max_steps, self.reward_kind = n, seed, max_steps, reward
        self.rows = np.zeros((n, T.ROWS), dtype=np.int32)
        self.piece = np.zeros(n, dtype=np.int64)
        self.next_piece = np.zeros(n, dtype=np.int64)
        self.steps = np.zeros(n, dtype=np.int64)
        self.score = np.zeros(n, dtype=np.int64)
        self.rngs: list[np.random.Generator] = [np.random.default_rng(0)] * n
        self.started = 0
        for i in range(n):
            self._reset(i)

    def _reset(self, i: int) -> None:
        rng = T.episode_rng(self.seed + TRAIN_SEED_OFFSET, self.started)
        self.started += 1
        self.rngs[i] = rng
        self.rows[i] = 0
        self.piece[i] = int(rng.integers(T.N_PIECES))
        self.next_piece[i] = int(rng.integers(T.N_PIECES))
        self.steps[i] = 0
        self.score[i] = 0

    def valid_mask(self) -> np.ndarray:
        return T.valid_mask_rows(self.rows, self.piece)

    def step(self, actions: np.ndarray) -> dict[str, np.ndarray]:
        """Play one feasible action in every game; restart the finished ones.

        Returns the transition arrays (``reward``, ``next_rows``, ``next_piece``,
        ``next_next_piece``, ``next_mask``, ``terminal``) and ``finished``: a list of
        ``(score, steps)`` of the games that ended on this step.
        """
        before = self.rows
        after, lines, over = T.place_rows(before, self.piece, actions)
        points = T.POINTS[lines]
        new_piece = self.next_piece.copy()
        new_next = np.array([int(r.integers(T.N_PIECES)) for r in self.rngs], dtype=np.int64)
        next_mask = T.valid_mask_rows(after, new_piece)
        terminal = over | ~next_mask.any(axis=1)
        if self.reward_kind == "env":
            reward = points + ENV_STEP_REWARD + TOP_OUT_REWARD * terminal
        else:
            reward = shaped_reward(before, after, lines, terminal)
        next_mask = next_mask & ~terminal[:, None]
        self.rows, self.piece, self.next_piece = after, new_piece, new_next
        self.steps += 1
        self.score += points
        out = {"reward": reward.astype(np.float32), "next_rows": after.copy(),
               "next_piece": new_piece.copy(), "next_next_piece": new_next.copy(),
               "next_mask": next_mask, "terminal": terminal.copy()}
        finished = []
        for i in np.flatnonzero(terminal | (self.steps >= self.max_steps)):
            finished.append((int(self.score[i]), int(self.steps[i])))
            self._reset(int(i))
        out["finished"] = finished
        return out


def shaped_reward(before: np.ndarray, after: np.ndarray, lines: np.ndarray,
                  terminal: np.ndarray) -> np.ndarray:
    """DESIGN §6 (the original code's): ``{1:2, 2:6, 3:15, 4:40}[lines] - 2 d(holes)
    - 0.05 d(height) - 0.02 d(bump)``, plus -10 on a top-out, ``(B,)`` float64."""
    h0, he0, b0, _ = T.features_rows(before)
    h1, he1, b1, _ = T.features_rows(after)
    r = (SHAPED_LINE_REWARD[lines] - 2.0 * (h1 - h0) - 0.05 * (he1 - he0)
         - 0.02 * (b1 - b0))
    return r + TOP_OUT_REWARD * np.asarray(terminal, dtype=np.float64)
