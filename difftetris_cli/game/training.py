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


def demo_transitions(arrays: dict[str, np.ndarray], reward: str = "env",
                     source: str = "dataset") -> dict[str, np.ndarray]:
    """A teacher dataset's steps as critic transitions: the first placement of every window
    (``game.dataset``: one window per kept step of an episode).

    ``(board_t, c_t, n_t)``, the teacher's ``a_t``, the ``reward`` of that placement
    (``engine.REWARDS``), and the next state: the board the placement leaves with the
    pieces of the window of step t+1 of the same episode, its feasibility mask, and
    whether the placement ended the game. A step with no such window that did not end the
    game (the last step of an episode at its cap, or the step before a window the
    dataset's variant dropped) is left out: its next state is not known. Keys as
    ``ReplayBuffer.add`` takes them. An infeasible recorded action, or a next window whose
    board is not the one the placement leaves, is a one-line ``DatasetError``."""
    from .dataset import DatasetError

    if "episode" not in arrays or "step" not in arrays:
        raise DatasetError(f"{source} does not say which episode and step each window is")
    order = np.lexsort((arrays["step"], arrays["episode"]))
    episode, step = arrays["episode"][order], arrays["step"][order]
    rows = T.pack_rows(arrays["boards"][order])
    piece = arrays["pieces"][order].astype(np.int64)
    next_piece = arrays["next_pieces"][order].astype(np.int64)
    action = arrays["actions"][order, 0].astype(np.int64)
    s = T.play_step(rows, piece, action, next_piece)
    if not s.feasible.all():
        bad = int(order[np.flatnonzero(~s.feasible)[0]])
        raise DatasetError(f"{source}: window {bad} plays an infeasible action "
                           f"{int(arrays['actions'][bad, 0])}")
    linked = np.zeros(len(rows), dtype=bool)  # the window of step t+1 follows in `order`
    linked[:-1] = (episode[1:] == episode[:-1]) & (step[1:] == step[:-1] + 1)
    linked &= ~s.game_over
    after = np.flatnonzero(linked)
    if not (s.rows[after] == rows[after + 1]).all():
        raise DatasetError(f"{source}: a window's board is not the one its previous step's "
                           "placement leaves")
    if not (piece[after + 1] == next_piece[after]).all():
        raise DatasetError(f"{source}: a window's piece is not its previous step's next piece")
    next_next = np.zeros(len(rows), dtype=np.int64)
    next_next[after] = next_piece[after + 1]
    keep = linked | s.game_over
    r = T.placement_reward(reward, rows, s.rows, s.lines, s.game_over)
    out = {"rows": rows, "piece": piece, "next_piece": next_piece, "action": action,
           "reward": r.astype(np.float32), "next_rows": s.rows, "next_next_piece": next_next,
           "next_mask": s.next_mask & ~s.game_over[:, None], "terminal": s.game_over}
    return {k: v[keep] for k, v in out.items()}
