"""The training game of the critic: ``n`` section-1 games stepped side by side.

Only Tetris here (restarts and transitions; the rules and the rewards are the
engine's ``play_step`` and ``placement_reward``); the learning algorithm is
``planning.dqn_training``.
"""

from __future__ import annotations

import numpy as np

from . import engine as T

TRAIN_SEED_OFFSET = 1_000_000
"""Training episode ``i`` of seed ``s`` is game episode ``i`` of run seed ``s + TRAIN_SEED_OFFSET``
(``engine.episode_rng``), so a critic never trains on the piece sequences of an evaluation
run with a small seed."""


class TrainGames:
    """``n`` section-1 games played side by side, restarted as they end.

    Game ``i`` (0, 1, 2, ... in the order games start) is ``engine.TetrisGame(seed +
    TRAIN_SEED_OFFSET, i)``: same rules, same piece order, same environment reward; the
    ``shaped`` reward is DESIGN §6's (``engine.REWARDS``). A game reaching ``max_steps``
    placements is *truncated*, not terminal: its last transition still bootstraps.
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
        self.mask = T.valid_mask_rows(self.rows, self.piece)
        """``(n, 40)`` the feasible actions of each game's current piece."""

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
        """``(n, 40)`` the feasible actions of each game's current piece (a copy)."""
        return self.mask.copy()

    def step(self, actions: np.ndarray) -> dict[str, np.ndarray]:
        """Play one feasible action in every game; restart the finished ones.

        Returns the transition arrays (``reward``, ``next_rows``, ``next_piece``,
        ``next_next_piece``, ``next_mask``, ``terminal``) and ``finished``: a list of
        ``(score, steps)`` of the games that ended on this step.
        """
        before = self.rows
        s = T.play_step(before, self.piece, actions, self.next_piece, mask=self.mask,
                        steps=self.steps, max_steps=self.max_steps)
        if not s.feasible.all():
            raise ValueError(f"TrainGames.step: infeasible action in game(s) "
                             f"{np.flatnonzero(~s.feasible).tolist()}")
        after, terminal = s.rows, s.game_over
        new_piece = self.next_piece.copy()
        new_next = np.array([int(r.integers(T.N_PIECES)) for r in self.rngs], dtype=np.int64)
        reward = T.placement_reward(self.reward_kind, before, after, s.lines, terminal)
        self.rows, self.piece, self.next_piece = after, new_piece, new_next
        self.steps = s.steps
        self.score += s.points
        self.mask = s.next_mask
        out = {"reward": reward.astype(np.float32), "next_rows": after.copy(),
               "next_piece": new_piece.copy(), "next_next_piece": new_next.copy(),
               "next_mask": s.next_mask & ~terminal[:, None], "terminal": terminal.copy()}
        finished = []
        ended = np.flatnonzero(terminal | s.truncated)
        for i in ended:
            finished.append((int(self.score[i]), int(self.steps[i])))
            self._reset(int(i))
        if ended.size:
            self.mask[ended] = T.valid_mask_rows(self.rows[ended], self.piece[ended])
        out["finished"] = finished
        return out

