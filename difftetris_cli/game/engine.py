"""The Tetris engine of DESIGN.md sections 1-2, batched over boards.

Every public function takes arrays with a leading batch axis: boards are
``(B, 20, 10)`` bool (row 0 is the top), pieces and actions are ``(B,)`` ints.
Internally a board is also kept as ``(B, 20)`` integers, one 10-bit row mask per
row (bit ``c`` is column ``c``); the planner's hot loop stays in that form, and
``pack_rows`` / ``unpack_rows`` convert between the two.

Action id ``a = r * 10 + x``: rotation ``r`` (see ``ROTATIONS``), left column
``x`` of the piece's bounding box.

The rules live here once: ``play_step`` is one placement on B boards (feasibility, drop,
clear, points, game over including "the next piece has no feasible action", step count
and the ``max_steps`` cap), played by ``TetrisGame``, the Gymnasium envs and the critic's
training games; ``env_reward`` and ``shaped_reward`` are DESIGN §1's and §6's rewards.
``PlanReplay`` plays H placements on N boards one position at a time (the samplers choose
each position's actions from its masks) and ``replay_plans`` plays given plans; every
sampler, reranker and training-window check that simulates a plan uses them.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from . import kernels, seeds
from .pieces import (  # noqa: F401  (the engine's API: re-exported)
    _BIT,
    _POPCOUNT,
    COLS,
    FULL_ROW,
    N_ACTIONS,
    N_PIECES,
    PIECE_HEIGHTS,
    PIECE_NAMES,
    PIECE_ROWS,
    POINTS,
    ROTATIONS,
    ROWS,
    STATIC_FEASIBLE,
)


# --------------------------------------------------------------------------- conversions
def pack_rows(boards: np.ndarray) -> np.ndarray:
    """``(B, 20, 10)`` bool -> ``(B, 20)`` int32 row masks."""
    return (np.asarray(boards, dtype=np.int32) @ _BIT).astype(np.int32)


def unpack_rows(rows: np.ndarray) -> np.ndarray:
    """``(B, 20)`` int row masks -> ``(B, 20, 10)`` bool boards."""
    return ((np.asarray(rows)[..., None] >> np.arange(COLS)) & 1).astype(bool)


def pack_board_bytes(board: np.ndarray) -> bytes:
    """One ``(20, 10)`` bool board -> the registry's 25-byte ``numpy.packbits`` form."""
    return np.packbits(np.asarray(board, dtype=bool).reshape(-1)).tobytes()


def unpack_board_bytes(blob: bytes) -> np.ndarray:
    """Inverse of ``pack_board_bytes``."""
    bits = np.unpackbits(np.frombuffer(blob, dtype=np.uint8))[: ROWS * COLS]
    return bits.reshape(ROWS, COLS).astype(bool)


# --------------------------------------------------------------------------- row-mask core
def valid_mask_rows(rows: np.ndarray, pieces: np.ndarray) -> np.ndarray:
    """Feasible actions, ``(B, 20)`` row masks and ``(B,)`` pieces -> ``(B, 40)`` bool
    (compiled: ``kernels.valid_masks``)."""
    return kernels.valid_masks(np.asarray(rows), np.asarray(pieces, dtype=np.int64))


_DROP_OFFSETS = np.arange(ROWS + 1)[:, None] + np.arange(4)[None, :]  # (21, 4)
_NO_PIECES = np.zeros(0, dtype=np.int64)


def place_rows(
    rows: np.ndarray, pieces: np.ndarray, actions: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Hard-drop, lock and clear, on row masks. The actions must be feasible.

    Returns ``(rows_after (B,20), lines (B,), game_over (B,))`` where
    ``game_over`` is the row-0 rule (any cell of row 0 filled after clearing). Compiled
    (``kernels.place_masks``); the rows keep their integer type.
    """
    new, lines, over, _ = kernels.place_masks(
        np.asarray(rows), np.asarray(pieces, dtype=np.int64),
        np.asarray(actions, dtype=np.int64), _NO_PIECES, False)
    return new, lines, over


def landing_rows(rows: np.ndarray, pieces: np.ndarray, actions: np.ndarray) -> np.ndarray:
    """Row index of the bounding box's top where each piece locks, ``(B,)``."""
    shapes = PIECE_ROWS[np.asarray(pieces, dtype=np.int64), np.asarray(actions, dtype=np.int64)]
    padded = np.concatenate([rows, np.full((rows.shape[0], 4), FULL_ROW, rows.dtype)], axis=1)
    collide = np.any(padded[:, _DROP_OFFSETS] & shapes[:, None, :], axis=-1)
    collide[:, ROWS] = True
    return np.argmax(collide[:, 1:], axis=1)


def column_heights_rows(rows: np.ndarray) -> np.ndarray:
    """``(B, 20)`` row masks -> ``(B, 10)`` column heights."""
    filled = ((rows[:, :, None] >> np.arange(COLS)) & 1).astype(bool)  # (B, 20, 10)
    first = np.argmax(filled, axis=1)
    return np.where(filled.any(axis=1), ROWS - first, 0)


def features_rows(rows: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``holes, height, bump, max_h`` of DESIGN §2, each ``(B,)`` int."""
    heights = column_heights_rows(rows)
    filled = _POPCOUNT[rows].sum(axis=1)
    holes = heights.sum(axis=1) - filled
    bump = np.abs(np.diff(heights, axis=1)).sum(axis=1)
    return holes, heights.sum(axis=1), bump, heights.max(axis=1)


HEURISTIC_WEIGHTS = {"lines": 5.0, "holes": -0.8, "height": -0.05, "bump": -0.03, "max_h": -0.02}
DEFAULT_DEATH_PENALTY = 100.0


def heuristic_score_rows(
    rows: np.ndarray,
    lines: np.ndarray,
    dead: np.ndarray | None = None,
    death_penalty: float = DEFAULT_DEATH_PENALTY,
) -> np.ndarray:
    """The section-2 rollout score of boards after ``lines`` cleared lines, ``(B,)`` float64."""
    holes, height, bump, max_h = features_rows(rows)
    w = HEURISTIC_WEIGHTS
    v = (
        w["lines"] * np.asarray(lines, dtype=np.float64)
        + w["holes"] * holes
        + w["height"] * height
        + w["bump"] * bump
        + w["max_h"] * max_h
    )
    if dead is not None:
        v = v - death_penalty * np.asarray(dead, dtype=np.float64)
    return v


# --------------------------------------------------------------------------- rewards
ENV_STEP_REWARD = 0.2
"""DESIGN §1's environment reward: a placement earns its points plus this ..."""
GAME_OVER_REWARD = -10.0
"""... and this when it ends the game (§1); §6's shaped reward ends a game the same way."""
SHAPED_LINE_REWARD = np.array([0.0, 2.0, 6.0, 15.0, 40.0])
"""The shaped reward's bonus for 0..4 cleared lines (DESIGN §6, the original code's)."""
REWARDS = ("env", "shaped", "points")
"""The rewards of a placement: ``env_reward`` (DESIGN §1), ``shaped_reward`` (§6) and
``points_reward`` (§1's, with §6's board terms as shaping)."""


def env_reward(points: np.ndarray, game_over: np.ndarray) -> np.ndarray:
    """DESIGN §1: ``points + 0.2``, and -10 more where the placement ended the game;
    ``(B,)`` float64."""
    return (np.asarray(points, dtype=np.float64) + ENV_STEP_REWARD
            + GAME_OVER_REWARD * np.asarray(game_over, dtype=np.float64))


def board_shaping(before: np.ndarray, after: np.ndarray) -> np.ndarray:
    """DESIGN §6's board terms of a placement: ``-2 d(holes) - 0.05 d(height)
    - 0.02 d(bump)`` from the board ``before`` it to the one ``after``; ``(B,)`` float64."""
    h0, he0, b0, _ = features_rows(before)
    h1, he1, b1, _ = features_rows(after)
    return -2.0 * (h1 - h0) - 0.05 * (he1 - he0) - 0.02 * (b1 - b0)


def points_reward(before: np.ndarray, after: np.ndarray, lines: np.ndarray,
                  game_over: np.ndarray) -> np.ndarray:
    """The game's points as the reward, shaped: DESIGN §1's ``env_reward`` (the points
    {1:2, 2:5, 3:15, 4:60} + 0.2, -10 at a game over) plus §6's board terms
    (``board_shaping``); ``(B,)`` float64. The board terms telescope along an episode (a
    difference of one board function), so over a game they add only the last board's
    value minus the first's: the points stay what is paid for."""
    return env_reward(POINTS[lines], game_over) + board_shaping(before, after)


def shaped_reward(before: np.ndarray, after: np.ndarray, lines: np.ndarray,
                  game_over: np.ndarray) -> np.ndarray:
    """DESIGN §6 (the original code's): ``{1:2, 2:6, 3:15, 4:40}[lines] - 2 d(holes)
    - 0.05 d(height) - 0.02 d(bump)`` from the board ``before`` the placement to the one
    ``after`` it, and -10 more where it ended the game; ``(B,)`` float64."""
    h0, he0, b0, _ = features_rows(before)
    h1, he1, b1, _ = features_rows(after)
    r = (SHAPED_LINE_REWARD[lines] - 2.0 * (h1 - h0) - 0.05 * (he1 - he0)
         - 0.02 * (b1 - b0))
    return r + GAME_OVER_REWARD * np.asarray(game_over, dtype=np.float64)


def placement_reward(kind: str, before: np.ndarray, after: np.ndarray, lines: np.ndarray,
                     game_over: np.ndarray) -> np.ndarray:
    """The reward ``kind`` (one of ``REWARDS``) of placements from ``before`` to ``after``."""
    if kind == "env":
        return env_reward(POINTS[lines], game_over)
    if kind == "shaped":
        return shaped_reward(before, after, lines, game_over)
    if kind == "points":
        return points_reward(before, after, lines, game_over)
    raise ValueError(f"unknown reward {kind!r}; choose one of {', '.join(REWARDS)}")


# --------------------------------------------------------------------------- one step of the rules
TERMINATIONS = ("game_over", "max_steps", "infeasible_action")
"""Why an episode ended (DESIGN §1, §6)."""


class _NoTimer:
    """``timer`` when none is given: every stage is one shared do-nothing context."""

    _null = contextlib.nullcontext()

    def stage(self, name: str) -> contextlib.nullcontext:
        return self._null


_NO_TIMER = _NoTimer()

PlaceFn = Callable[[np.ndarray, np.ndarray, np.ndarray],
                   tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]
"""A placement that also measures something: ``place_rows``' arguments and results plus a
``(B,)`` float term per placement (``game.expert.placement_terms``: El-Tetris' terms)."""


@dataclass
class Step:
    """One placement on each of B boards under the rules of DESIGN §1 (``play_step``).

    A board whose action was infeasible is left as it was: no placement, 0 lines and
    points, not game over, not counted, and ``next_mask`` is its current piece's mask
    (that piece is still to be placed).
    """

    feasible: np.ndarray  # (B,) bool: the action was feasible, and was played
    rows: np.ndarray  # (B, 20) int32: the boards after the drop, the lock and the clear
    lines: np.ndarray  # (B,) int64: lines cleared
    points: np.ndarray  # (B,) int64: POINTS[lines]
    game_over: np.ndarray  # (B,) bool: row 0 filled, or no feasible action for the next piece
    next_mask: np.ndarray | None  # (B, 40) the next piece's feasible actions (None: not given)
    steps: np.ndarray | None  # (B,) placements made, this one included (None: not counted)
    truncated: np.ndarray | None  # (B,) reached max_steps and the game goes on
    terms: np.ndarray | None  # (B,) float64: the ``place`` function's terms (None: no place)

    @property
    def termination(self) -> np.ndarray:
        """``(B,)`` object: None where the game goes on, else its ``TERMINATIONS`` reason."""
        out = np.full(self.feasible.shape[0], None, dtype=object)
        out[~self.feasible] = "infeasible_action"
        out[self.game_over] = "game_over"
        if self.truncated is not None:
            out[self.truncated] = "max_steps"
        return out


def play_step(rows: np.ndarray, pieces: np.ndarray, actions: np.ndarray,
              next_pieces: np.ndarray | None = None, *, mask: np.ndarray | None = None,
              steps: np.ndarray | None = None, max_steps: int | None = None,
              place: PlaceFn | None = None, timer: Any = None) -> Step:
    """The rules of DESIGN §1 for one placement on each of B boards: ``actions (B,)`` of
    ``pieces (B,)`` on ``rows (B, 20)``; an infeasible action is not played.

    ``mask (B, 40)``: the pieces' feasible actions on ``rows`` when already known (else
    computed). ``next_pieces (B,)``: the piece each board places next; given, its mask
    is computed (``Step.next_mask``) and a board where it has no feasible action is game
    over; without it only the row-0 rule applies. ``steps (B,)``: placements made before
    this one, counted on in ``Step.steps``; with ``max_steps``, ``Step.truncated`` marks
    the boards that reach the cap and whose game goes on (a last placement that ends
    the game is ``game_over``). ``place``: used instead of ``place_rows``, its per-placement
    terms in ``Step.terms``. ``timer``: an object whose ``stage(name)`` is a context
    manager (``planning.timing``); the placement is timed as ``simulation``, the masks as
    ``masks``.
    """
    timer = _NO_TIMER if timer is None else timer
    pieces = np.asarray(pieces, dtype=np.int64)
    actions = np.asarray(actions, dtype=np.int64)
    b = rows.shape[0]
    if mask is None:
        with timer.stage("masks"):
            mask = valid_mask_rows(rows, pieces)
    feasible = mask[np.arange(b), actions]
    every = bool(feasible.all())
    ok = slice(None) if every else np.flatnonzero(feasible)
    if next_pieces is not None:
        next_pieces = np.asarray(next_pieces, dtype=np.int64)[ok]
    new, lines, over, next_mask, terms = _place_feasible(
        rows[ok], pieces[ok], actions[ok], next_pieces, place, timer)
    if not every:  # back to all B boards; the infeasible ones as they were
        new = _scatter(rows.astype(np.int32), ok, new)
        lines = _scatter(np.zeros(b, np.int64), ok, lines)
        over = _scatter(np.zeros(b, bool), ok, over)
        if next_mask is not None:
            next_mask = _scatter(mask.copy(), ok, next_mask)
        if terms is not None:
            terms = _scatter(np.zeros(b, np.float64), ok, terms)
    truncated = None
    if steps is not None:
        steps = np.asarray(steps, dtype=np.int64) + feasible
        if max_steps is not None:
            truncated = feasible & ~over & (steps >= max_steps)
    return Step(feasible, new, lines, POINTS[lines], over, next_mask, steps, truncated, terms)


def _place_feasible(rows: np.ndarray, pieces: np.ndarray, actions: np.ndarray,
                    next_pieces: np.ndarray | None, place: PlaceFn | None, timer: Any
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray | None,
                               np.ndarray | None]:
    """The core of ``play_step`` on boards whose actions are all feasible: ``(rows, lines,
    game_over, next_mask or None, terms or None)``."""
    if place is None and timer is _NO_TIMER:  # the placement and the next mask in one pass
        with_next = next_pieces is not None
        new, lines, over, next_mask = kernels.place_masks(
            rows, np.asarray(pieces, dtype=np.int64), np.asarray(actions, dtype=np.int64),
            next_pieces if with_next else _NO_PIECES, with_next)
        return new, lines, over, next_mask if with_next else None, None
    with timer.stage("simulation"):
        if place is None:
            new, lines, over = place_rows(rows, pieces, actions)
            terms = None
        else:
            new, lines, over, terms = place(rows, pieces, actions)
    next_mask = None
    if next_pieces is not None:
        with timer.stage("masks"):
            next_mask = valid_mask_rows(new, next_pieces)
        over = over | ~next_mask.any(axis=1)
    return new, lines, over, next_mask, terms


def _scatter(full: np.ndarray, idx: np.ndarray, part: np.ndarray) -> np.ndarray:
    full[idx] = part
    return full


# --------------------------------------------------------------------------- replaying plans
class PlanReplay:
    """N plans played side by side on the real rules, one position at a time.

    Row i starts on board ``rows[i]`` and at position h places ``pieces[i, h]``; where
    ``pieces[i, h + 1]`` is given it is the next piece, so a row on which it has no
    feasible action is dead (DESIGN §1, and §5's imagined game over). A row stops for
    good when its game ends (``dead``; also before its first placement if its first
    piece has no feasible action), when it plays an infeasible action (``usable`` False,
    nothing placed), or when ``stop`` ends its plan. ``mask`` holds the feasible actions
    of the piece each row still playing places next, so a sampler masks its logits with
    ``mask[live()]``, chooses, and calls ``play``; ``replay_plans`` plays given plans.

    Args:
        rows: ``(N, 20)`` start boards, or one ``(1, 20)`` board for all ``n`` rows.
        pieces: ``(N, P)`` pieces per row and position, or ``(P,)`` shared by all rows.
        n: the number of rows (default: that of ``rows``).
        lines, terms: starting values of the sums (default 0).
        place: a ``PlaceFn`` whose terms are summed in ``terms`` (else ``place_rows``).
        reward, gamma: with ``reward`` (one of ``REWARDS``), ``discounted_return`` sums
            ``gamma ** h`` times the reward of the placement at position h.
        timer: as ``play_step``'s (the start mask is timed as ``masks``).

    Attributes (``(N,)`` unless said): ``rows (N, 20)`` the board each row is on (the last
    one before it stopped), ``lines``, ``points``, ``placements`` made, ``dead``,
    ``usable``, ``terms`` (float64; None without ``place``), ``discounted_return``
    (float64; None without ``reward``), ``mask (N, 40)``, ``position`` (positions played).
    """

    def __init__(self, rows: np.ndarray, pieces: np.ndarray, n: int | None = None, *,
                 lines: np.ndarray | None = None, terms: np.ndarray | None = None,
                 place: PlaceFn | None = None, reward: str | None = None, gamma: float = 1.0,
                 timer: Any = None):
        rows = np.asarray(rows, dtype=np.int32).reshape(-1, ROWS)
        n = rows.shape[0] if n is None else int(n)
        pieces = np.asarray(pieces, dtype=np.int64)
        shared = pieces.ndim == 1
        if not (shared or (pieces.ndim == 2 and pieces.shape[0] == n)) \
                or rows.shape[0] not in (1, n):
            raise ValueError(f"PlanReplay: {n} rows need (1 or {n}, 20) boards and ({n}, P) "
                             f"or (P,) pieces (got {rows.shape} and {pieces.shape})")
        if reward is not None and reward not in REWARDS:
            raise ValueError(f"unknown reward {reward!r}; choose one of {', '.join(REWARDS)}")
        self.pieces = pieces
        """``(P,)`` shared by all rows, or ``(N, P)``: the piece of each position."""
        self._shared = shared
        self.n_positions = pieces.shape[-1]
        self.place, self.reward, self.gamma = place, reward, float(gamma)
        self.timer = _NO_TIMER if timer is None else timer
        one_board = rows.shape[0] == 1 and n != 1
        self.rows = np.repeat(rows, n, axis=0) if one_board else rows.copy()
        with self.timer.stage("masks"):
            if self.n_positions == 0:  # no position to play
                self.mask = np.zeros((n, N_ACTIONS), dtype=bool)
            elif one_board and shared:  # one board, one piece: one mask
                self.mask = np.repeat(valid_mask_rows(rows, pieces[:1]), n, axis=0)
            else:
                first = np.full(n, pieces[0]) if shared else pieces[:, 0]
                self.mask = valid_mask_rows(self.rows, first)
        self.dead = ~self.mask.any(axis=1) if self.n_positions else np.zeros(n, dtype=bool)
        self.usable = np.ones(n, dtype=bool)
        self.active = ~self.dead
        """``(N,)`` the row still plays: not dead, usable, its plan not stopped."""
        self.lines = np.zeros(n, np.int64) if lines is None else np.array(lines, np.int64)
        self.points = np.zeros(n, dtype=np.int64)
        self._stopped_at = np.zeros(n, dtype=np.int64)
        """``(N,)`` for a row no longer playing, the placements it made."""
        self.terms = None
        if place is not None:
            self.terms = np.zeros(n, np.float64) if terms is None else np.array(terms, np.float64)
        self.discounted_return = None if reward is None else np.zeros(n, dtype=np.float64)
        self.position = 0

    @property
    def placements(self) -> np.ndarray:
        """``(N,)`` placements made (a row still playing made one per position)."""
        return np.where(self.active, self.position, self._stopped_at)

    @property
    def death_step(self) -> np.ndarray:
        """``(N,)`` placements made when the row's game ended (0: it had no first move),
        -1 where it did not end."""
        return np.where(self.dead, self.placements, -1)

    def live(self) -> np.ndarray:
        """Indices of the rows still playing, in increasing order."""
        return np.flatnonzero(self.active)

    def stop(self, idx: np.ndarray) -> None:
        """End the plans of rows ``idx`` (still playing) here; nothing else about them
        changes."""
        self.active[idx] = False
        self._stopped_at[idx] = self.position

    def play(self, idx: np.ndarray, actions: np.ndarray, checked: bool = False) -> np.ndarray:
        """The rows still playing, ``idx = live()``, place ``actions`` at the next position.

        Returns ``(len(idx),)`` bool: the action was feasible. A row whose action is
        infeasible places nothing and becomes unusable. ``checked``: the caller chose
        every action among ``mask[idx]``'s (a masked sampler), so the check is skipped."""
        h = self.position
        if h >= self.n_positions:
            raise ValueError(f"PlanReplay: no piece for position {h}")
        actions = np.asarray(actions, dtype=np.int64)
        if checked:
            feasible = np.ones(idx.size, dtype=bool)
        else:
            feasible = self.mask[idx, actions]
            if not feasible.all():  # those rows stop here; the step sees the feasible ones
                bad = idx[~feasible]
                self.usable[bad] = False
                self.active[bad] = False
                self._stopped_at[bad] = h
                idx, actions = idx[feasible], actions[feasible]
        self.position = h + 1
        if idx.size == 0:
            return feasible
        last = h + 1 == self.n_positions  # no next piece given: only the row-0 rule
        if self._shared:
            piece = np.full(idx.size, self.pieces[h])
            nxt = None if last else np.full(idx.size, self.pieces[h + 1])
        else:
            piece = self.pieces[idx, h]
            nxt = None if last else self.pieces[idx, h + 1]
        before = self.rows[idx]
        new, lines, over, next_mask, terms = _place_feasible(before, piece, actions, nxt,
                                                             self.place, self.timer)
        self.rows[idx] = new
        if lines.any():  # most placements clear nothing
            self.lines[idx] += lines
            self.points[idx] += POINTS[lines]
        if next_mask is not None:
            self.mask[idx] = next_mask
        self.dead[idx] = over
        ended = idx[over]
        self.active[ended] = False
        self._stopped_at[ended] = h + 1
        if terms is not None:
            self.terms[idx] += terms
        if self.discounted_return is not None:
            r = placement_reward(self.reward, before, new, lines, over)
            self.discounted_return[idx] += self.gamma ** h * r
        return feasible


def replay_plans(rows: np.ndarray, actions: np.ndarray, pieces: np.ndarray, *,
                 place: PlaceFn | None = None, reward: str | None = None, gamma: float = 1.0,
                 masks: np.ndarray | None = None, timer: Any = None) -> PlanReplay:
    """Play the plans ``actions (N, H)`` from ``rows`` (``(N, 20)``, or one ``(1, 20)``
    board for all) with ``pieces`` (``(N, P)`` or shared ``(P,)``, P >= H; a column H is
    the piece after the plan, for the death rule): a ``PlanReplay`` played to the end.
    Action -1 ends a plan there. ``masks (N, H, 40)``: where given, each played
    position's feasibility mask is written into it (the rest is left as it is).
    """
    actions = np.asarray(actions, dtype=np.int64)
    n, horizon = actions.shape
    rep = PlanReplay(rows, pieces, n, place=place, reward=reward, gamma=gamma, timer=timer)
    ends_early = bool((actions < 0).any())
    for h in range(horizon):
        live = rep.live()
        a = actions[live, h]
        if ends_early:
            ends = a < 0
            if ends.any():
                rep.stop(live[ends])
                live, a = live[~ends], a[~ends]
        if live.size == 0:
            break
        if masks is not None:
            masks[live, h] = rep.mask[live]
        rep.play(live, a)
    return rep


# --------------------------------------------------------------------------- bool-board API
def valid_mask(boards: np.ndarray, pieces: np.ndarray) -> np.ndarray:
    """``(B, 20, 10)`` bool boards, ``(B,)`` pieces -> ``(B, 40)`` feasible-action mask."""
    return valid_mask_rows(pack_rows(boards), pieces)


def place(
    boards: np.ndarray, pieces: np.ndarray, actions: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Hard-drop feasible actions: ``(boards (B,20,10), lines (B,), game_over (B,))``."""
    out, lines, over = place_rows(pack_rows(boards), pieces, actions)
    return unpack_rows(out), lines, over


def features(boards: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``holes, height, bump, max_h`` of ``(B, 20, 10)`` boards, each ``(B,)``."""
    return features_rows(pack_rows(boards))


def heuristic_score(
    boards: np.ndarray,
    lines: np.ndarray,
    dead: np.ndarray | None = None,
    death_penalty: float = DEFAULT_DEATH_PENALTY,
) -> np.ndarray:
    """Section-2 score of ``(B, 20, 10)`` boards; ``dead`` rows lose ``death_penalty``."""
    return heuristic_score_rows(pack_rows(boards), lines, dead, death_penalty)


# --------------------------------------------------------------------------- the real game
def episode_rng(seed: int, episode: int) -> np.random.Generator:
    """Piece generator of episode ``episode`` of a run seeded ``seed`` (common random numbers)."""
    return np.random.default_rng([int(seed), int(episode), seeds.PIECES])


@dataclass
class StepResult:
    lines: int
    points: int
    reward: float
    done: bool
    termination: str | None


@dataclass
class TetrisGame:
    """One episode of the real game: board, current and next piece, score and termination.

    Pieces are i.i.d. uniform, drawn from ``episode_rng(seed, episode)``: the first
    draw is the current piece, the second the next piece, then one draw per placement.
    """

    seed: int
    episode: int
    max_steps: int = 2000
    rows: np.ndarray = field(init=False)
    piece: int = field(init=False)
    next_piece: int = field(init=False)
    score: int = field(init=False, default=0)
    lines: int = field(init=False, default=0)
    steps: int = field(init=False, default=0)
    done: bool = field(init=False, default=False)
    termination: str | None = field(init=False, default=None)

    def __post_init__(self) -> None:
        self.rng = episode_rng(self.seed, self.episode)
        self.rows = np.zeros((1, ROWS), dtype=np.int32)
        self.piece = int(self.rng.integers(N_PIECES))
        self.next_piece = int(self.rng.integers(N_PIECES))

    @property
    def board(self) -> np.ndarray:
        """The ``(20, 10)`` bool board."""
        return unpack_rows(self.rows)[0]

    def valid_actions(self) -> np.ndarray:
        """``(40,)`` bool feasibility of the current piece."""
        return valid_mask_rows(self.rows, np.array([self.piece]))[0]

    def step(self, action: int) -> StepResult:
        """Execute ``action`` for the current piece. An infeasible action ends the episode
        (``infeasible_action``) without a placement."""
        if self.done:
            raise RuntimeError("episode is over")
        s = play_step(self.rows, np.array([self.piece]), np.array([action]),
                      np.array([self.next_piece]), steps=np.array([self.steps]),
                      max_steps=self.max_steps)
        self.termination = s.termination[0]
        self.done = self.termination is not None
        if not s.feasible[0]:
            return StepResult(0, 0, 0.0, True, self.termination)
        self.rows = s.rows
        n_lines, points = int(s.lines[0]), int(s.points[0])
        self.score += points
        self.lines += n_lines
        self.steps = int(s.steps[0])
        self.piece = self.next_piece
        self.next_piece = int(self.rng.integers(N_PIECES))
        reward = float(env_reward(s.points, s.game_over)[0])
        return StepResult(n_lines, points, reward, self.done, self.termination)


# --------------------------------------------------------------------------- describing a placement
def action_text(action: int) -> str:
    """``r=1 x=3`` for action id 13."""
    return f"r={action // COLS} x={action % COLS}"


def placement(board: np.ndarray, piece: int, action: int) -> dict[str, Any]:
    """Simulate the executed action on ``board`` ``(20, 10)``.

    Returns ``feasible``; when feasible also ``cells`` (``(20, 10)`` bool, the locked
    piece), ``cleared`` (row indices full after the lock), ``after`` (the board after
    clearing) and ``lines``.
    """
    rows = pack_rows(board[None])
    if not valid_mask_rows(rows, np.array([piece]))[0, action]:
        return {"feasible": False}
    top = int(landing_rows(rows, np.array([piece]), np.array([action]))[0])
    cells = np.zeros((ROWS, COLS), dtype=bool)
    for i in range(int(PIECE_HEIGHTS[piece, action])):
        mask = int(PIECE_ROWS[piece, action, i])
        cells[top + i] = [(mask >> c) & 1 == 1 for c in range(COLS)]
    locked = board | cells
    after, lines, _ = place_rows(rows, np.array([piece]), np.array([action]))
    return {"feasible": True, "cells": cells,
            "cleared": [int(y) for y in np.flatnonzero(locked.all(axis=1))],
            "after": unpack_rows(after)[0], "lines": int(lines[0])}
