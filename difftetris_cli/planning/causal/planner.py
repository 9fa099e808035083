"""``PlannerV2``: the Diffusion-MPC planner on the v2 plan model.

One decision:

1. draw M imagined futures (the pieces after n) from the planner's own generator, shared
   by every candidate (common random numbers: candidates are compared on the same
   futures); ``oracle_pieces`` uses the game's true future instead (M = 1);
2. ``sample_plans_v2``: K *distinct* prefixes over the known pieces c, n by stochastic
   beam search without replacement, each continued greedily by the model under every
   future (one cached step per horizon step);
3. score every (candidate, future) leaf and average over the futures, i.e. the unknown
   pieces are handled as an expectation, not as one draw;
4. play the first action of the best candidate (ties to the lowest index).

Reranks (``--rerank``): ``score`` (the score-seeking teacher's ``tetris`` evaluation of
the plan: its points plus the value of the board it leaves, ``game.score``), ``heuristic``
(DESIGN §2's score at the leaf), ``eltetris``
(El-Tetris per-placement and board terms at the leaf, the same death penalty),
``dqn`` (the critic's value of the leaf, the paper's rule), ``hybrid`` (heuristic plus
alpha times the z-scored critic over the alive candidates) and ``mpc`` (the plan's
discounted rewards, in the reward the critic was trained on -- ``points`` for the shipped
points critic, ``shaped`` for the shipped one -- plus gamma^L times the critic's value of
the leaf).

What is recorded (DESIGN §10): ``rollout_scores`` is the leaf score the heuristic-family
reranks rank by (the heuristic's expectation; El-Tetris' under ``eltetris``), -inf for
slots that hold no usable plan; ``dqn_values`` the critic-based value (dqn, hybrid: the
critic's expected leaf value; mpc: the MPC value) when a critic took part; ``regret``
against ``rollout_scores`` as §6 defines it.
"""

from __future__ import annotations

import copy
import sys
import time

import numpy as np

from ...errors import OptionError
from ...game import engine as T
from ...game import seeds
from ...game.expert import eltetris_board_terms, tetris_params
from ...game.rollout import teacher_rollout
from ...game.score import expectimax_values, plan_values
from ..base import (
    CRITIC_RERANKS,
    Decision,
    PlanState,
    check_horizon,
    decision_regret,
    replayed_plan,
    zscore,
)
from ..critic import DEFAULT_CRITIC_REWARD, NO_MOVE_VALUE
from ..scoring import mpc_values, replay
from ..timing import NO_TIMER, NullTimer, StageTimer
from .model import CompiledStep, PlanModelV2
from .sampler import sample_plans_v2, top_k_stable
from .spec import (
    DEFAULT_FUTURES,
    DEFAULT_GAMMA,
    DEFAULT_TAIL,
    RERANKS,
    ROLLOUT_TOP,
    SEARCH_EXACT_H,
    SEARCH_MAX_H,
    SEARCH_WIDTH,
    TAILS,
    VALUE_RERANKS,
    VALUE_TAIL_TOP,
)

V2_RERANKS = RERANKS


class PlannerV2:
    """K distinct plans of horizon H from the v2 model, scored in expectation over futures."""

    def __init__(self, model: PlanModelV2, K: int = 64, H: int = 4, tau: float = 1.0,
                 constraint: str = "mask", rerank: str = "heuristic", alpha: float = 0.05,
                 death_penalty: float = T.DEFAULT_DEATH_PENALTY, oracle_pieces: bool = False,
                 critic=None, futures: int = DEFAULT_FUTURES, gamma: float = DEFAULT_GAMMA,
                 critic_reward: str | None = None, tail: str = DEFAULT_TAIL, value=None):
        check_horizon(H, model.cfg.horizon, tail)
        if rerank not in V2_RERANKS:
            raise OptionError("rerank", f"must be one of {', '.join(V2_RERANKS)} "
                                        f"(got {rerank!r})")
        if rerank in CRITIC_RERANKS and critic is None:
            raise OptionError("rerank", f"{rerank} needs a critic checkpoint")
        if rerank in VALUE_RERANKS and value is None:
            raise OptionError("rerank", f"{rerank} needs a value model (--value)")
        self.value = value if rerank in VALUE_RERANKS else None
        """``--rerank value``: the learned value of the future (``planning.value``)."""
        self.model = model.eval()
        self.K, self.H, self.tau = K, H, tau
        self.constraint, self.rerank_mode, self.alpha = constraint, rerank, alpha
        self.death_penalty, self.oracle = death_penalty, oracle_pieces
        self.critic = critic if rerank in CRITIC_RERANKS else None
        self.M = 1 if oracle_pieces else int(futures)
        self.gamma = float(gamma)
        # mpc sums the reward the critic's values are returns of (``critic.reward``, read
        # from its checkpoint); ``critic_reward`` overrides it
        self.critic_reward = critic_reward or getattr(self.critic, "reward", DEFAULT_CRITIC_REWARD)
        if tail not in TAILS:
            raise OptionError("tail", f"must be one of {', '.join(TAILS)} (got {tail!r})")
        if tail == "value" and rerank not in VALUE_RERANKS:
            raise OptionError("tail", f"value goes with --rerank value (got {rerank})")
        if tail == "teacher" and rerank != "score":
            raise OptionError("tail", f"teacher goes with --rerank score (got {rerank})")
        if tail == "expectimax" and rerank != "score":
            raise OptionError("tail", f"expectimax goes with --rerank score (got {rerank})")
        if tail == "search" and rerank != "score":
            raise OptionError("tail", f"search goes with --rerank score (got {rerank})")
        if tail in ("expectimax", "teacher", "search") and H < 2:
            raise OptionError("tail", f"{tail} values two known placements: it needs H >= 2")
        if tail == "search" and H > SEARCH_MAX_H:
            raise OptionError("H", f"{H} is too long for --tail search; use at most "
                                   f"{SEARCH_MAX_H}")
        self.tail = tail
        self.rng = np.random.default_rng(0)
        self.search_rng = np.random.default_rng(1)  # --tail search's survival futures
        self.timer: NullTimer | StageTimer = NO_TIMER

    def start_episode(self, seed: int, episode: int) -> None:
        self.rng = np.random.default_rng([int(seed), int(episode), seeds.CAUSAL_PLANNER])
        self.search_rng = np.random.default_rng([int(seed), int(episode),
                                                 seeds.SEARCH_FUTURES])

    def prepare(self) -> None:
        """Under ``--compile`` (``model.CompiledStep``): trace the decode steps now, by
        planning three boards of different heights, so that compiling never lands in a
        timed or recorded decision; the planner's random state is put back. Eager: nothing
        to do (the cached steps run as they are)."""
        step = self.model.block_step
        if not isinstance(step, CompiledStep) or step.warm:
            return
        step.warm = True  # before planning, which calls this again
        t0, rng = time.perf_counter(), copy.deepcopy((self.rng, self.search_rng))
        stacks = np.zeros((3, T.ROWS), dtype=np.int32)
        stacks[1, 14:] = stacks[2, 8:] = T.FULL_ROW & ~0b1000000001  # open side columns
        for i, rows in enumerate(stacks):
            self.plan(PlanState(rows[None], i % T.N_PIECES, (i + 3) % T.N_PIECES))
        self.rng, self.search_rng = rng
        print(f"note: compiled the causal decode steps in {time.perf_counter() - t0:.1f} s",
              file=sys.stderr, flush=True)

    def _futures(self, state: PlanState) -> np.ndarray:
        """``(M, F)`` imagined pieces after n: F = H (the tail, then two after the plan)."""
        F = self.H if self.H >= 2 else 1
        if self.tail == "search":  # none is used: drawn as at H = 2, so H = 3 is
            F = 2  # expectimax's (the survival futures past SEARCH_EXACT_H: their own)
        if self.oracle:
            return state.true_future(F)[None, :]
        return self.rng.integers(T.N_PIECES, size=(self.M, F))

    def _survival_futures(self, state: PlanState) -> np.ndarray:
        """``(M, H - 4)``: the pieces after the two searched ones that ``--tail search``
        past ``SEARCH_EXACT_H`` plays its plans on, from their own generator (the true ones
        under ``oracle_pieces``)."""
        if self.oracle:
            return state.true_future(self.H - 2)[None, 2:]
        return self.search_rng.integers(T.N_PIECES, size=(self.M, self.H - 4))

    def plan(self, state: PlanState) -> Decision:
        self.prepare()  # under --compile, before its first decision's clock starts
        t0 = time.perf_counter()
        timer = self.timer
        futures = self._futures(state)
        if self.tail == "teacher":
            return self._plan_rollout(state, futures, t0)
        if self.tail == "search":
            return self._plan_search(state, futures, t0)
        plans = sample_plans_v2(self.model, state.rows, state.piece, state.next_piece,
                                self.K, self.H, self.tau, self.rng, futures,
                                masked=self.constraint == "mask",
                                eltetris=self.rerank_mode == "eltetris", timer=timer,
                                tail_choice=self._value_tail if self.tail == "value" else None)
        with timer.part("scoring"):  # the sampler times its own parts (decode, engine, tail)
            rollout, critic_value = self._score(state, plans, futures)
            chosen = self._choose(rollout, critic_value, plans)
        return self._decision(state, plans, futures, plans.actions[chosen], chosen, rollout,
                              critic_value, t0)

    def _decision(self, state: PlanState, plans, futures: np.ndarray, actions: np.ndarray,
                  chosen: int, rollout: np.ndarray, critic_value: np.ndarray | None,
                  t0: float) -> Decision:
        """The record of a decision that plays ``actions[0]`` (the chosen plan's H actions,
        under future 0: -1 where it does not go on)."""
        action = int(actions[0])
        scores = rollout.astype(np.float32)
        return Decision(
            action=action if action >= 0 else 0, chosen=chosen,
            n_usable=int(plans.usable.sum()), masked_fraction=plans.masked_fraction,
            rollout_scores=scores,
            dqn_values=None if critic_value is None else critic_value.astype(np.float32),
            regret=decision_regret(scores, chosen),
            latency_ms=(time.perf_counter() - t0) * 1e3,
            # the prefix, then the tail under future 0, for c, n and that future's pieces
            plan=replayed_plan(state.rows, np.r_[max(action, 0), actions[1:]],
                               np.r_[state.piece, state.next_piece, futures[0]][: self.H + 1]))

    def _plan_rollout(self, state: PlanState, futures: np.ndarray, t0: float) -> Decision:
        """``--tail teacher``: a rollout. The K prefixes over the known pieces are valued as
        ``--tail expectimax`` values them (the teacher's ply); the best ``ROLLOUT_TOP`` of
        the alive ones are each played on for H - 2 placements by the fixed rollout policy
        (``game.rollout``: the teacher's two-piece search without its ply) under each of
        the M imagined futures, common to all of them; a prefix's value is its ply value
        minus the death cost times the share of futures in which its rollout dies. The
        prefixes not rolled out are charged the worst share of those that were, so none of
        them beats a rolled-out one. H = 2: no rollout, the expectimax tail exactly."""
        timer = self.timer
        L = 2  # the known prefix (the planner refuses H < 2 with this tail)
        plans = sample_plans_v2(self.model, state.rows, state.piece, state.next_piece,
                                self.K, L, self.tau, self.rng, futures,
                                masked=self.constraint == "mask", timer=timer)
        with timer.part("expectimax"):
            base = expectimax_values(state.rows, plans.actions, np.array([state.piece,
                                     state.next_piece]), plans.prefix_dead,
                                     self.death_penalty, tetris_params().expectimax_plans)
        actions = np.full((self.K, self.H), -1, dtype=np.int64)
        actions[:, :L] = plans.actions
        charge = np.zeros(self.K)
        alive = plans.usable & ~plans.prefix_dead
        top = top_k_stable(np.where(alive, base, -np.inf), ROLLOUT_TOP)
        if self.H > L and top.size:
            with timer.part("tail"):
                M = futures.shape[0]
                ro = teacher_rollout(np.repeat(plans.prefix_rows[top], M, axis=0),
                                     np.tile(futures[:, : self.H - 1], (top.size, 1)))
            share = ro.dead.reshape(top.size, M).mean(axis=1)
            charge[:] = share.max()
            charge[top] = share
            actions[top, L:] = ro.actions.reshape(top.size, M, -1)[:, 0]
        with timer.part("scoring"):
            rollout = np.where(plans.usable, base - self._death_cost() * charge, -np.inf)
            chosen = int(np.argmax(rollout))
        # its plan: the prefix, then its rollout under future 0 (-1 if not rolled out)
        return self._decision(state, plans, futures, actions[chosen], chosen, rollout, None, t0)

    def _plan_search(self, state: PlanState, futures: np.ndarray, t0: float) -> Decision:
        """``--tail search``: the K prefixes over the known pieces, each valued in exact
        expectation over the H - 2 unknown pieces after them (``expectimax_values`` at
        depth H - 2: the teacher's evaluation of the H-placement plan, the best
        continuation of each piece sequence searched, ``SEARCH_WIDTH`` placements a piece).
        Only the teacher's ``expectimax_plans`` best prefixes by their two-placement value
        are searched; the others keep that order below them. H = 2: the two placements'
        value. Up to ``SEARCH_EXACT_H`` no future is imagined. Past it the search is
        H = 4's, and each plan it values is also played on over the M futures' H - 4 pieces
        after the two searched ones, each placed by the evaluation (common to every prefix:
        ``expectimax_values(sampled=...)``); it is charged the death cost times the share of
        the futures in which that game ends. The recorded plan is the known prefix alone
        (its two placements and pieces)."""
        L = 2
        plans = sample_plans_v2(self.model, state.rows, state.piece, state.next_piece,
                                self.K, L, self.tau, self.rng, futures,
                                masked=self.constraint == "mask", timer=self.timer)
        with self.timer.part("expectimax"):
            known = np.array([state.piece, state.next_piece])
            if self.H == L:
                base = plan_values(state.rows, plans.actions, known, plans.prefix_dead,
                                   self.death_penalty)
            else:
                # past SEARCH_EXACT_H: H = 4's search, and the survival of its plans over
                # the futures' H - 4 pieces after the two searched ones
                longer = self.H > SEARCH_EXACT_H
                base = expectimax_values(state.rows, plans.actions, known, plans.prefix_dead,
                                         self.death_penalty, tetris_params().expectimax_plans,
                                         depth=2 if longer else self.H - L, width=SEARCH_WIDTH,
                                         sampled=self._survival_futures(state) if longer
                                         else None)
        with self.timer.part("scoring"):
            rollout = np.where(plans.usable, base, -np.inf)
            chosen = int(np.argmax(rollout))
        # its plan: the two known placements (the searched pieces are every piece)
        return self._decision(state, plans, futures, plans.actions[chosen], chosen, rollout,
                              None, t0)

    # ------------------------------------------------------------------ scoring
    def _score(self, state: PlanState, plans, futures: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray | None]:
        """``(rollout (K,), critic value (K,) or None)``, both -inf where unusable."""
        if self.value is not None:
            return self._score_value(state, plans, futures), None
        if self.tail == "leaf":
            return self._score_leaf(state, plans, futures)
        return self._score_survival(state, plans, futures)

    def _score_survival(self, state: PlanState, plans, futures: np.ndarray
                        ) -> tuple[np.ndarray, np.ndarray | None]:
        """The known prefix is scored exactly (its pieces are the real c and n); the tail
        under each imagined future only says whether the plan survives it: the value is
        the prefix leaf's score minus ``death_penalty`` x (share of futures whose tail
        dies). With H <= 2 there is no tail and this is the prefix's score."""
        K, M = self.K, plans.leaf_rows.shape[1]
        usable = plans.usable
        if self.rerank_mode == "score":  # the teacher's evaluation of the known prefix
            L = min(self.H, 2)
            tail_death = (plans.leaf_dead & ~plans.prefix_dead[:, None]).mean(axis=1)
            known = np.array([state.piece, state.next_piece][:L])
            if self.tail == "expectimax":
                with self.timer.part("expectimax"):
                    base = expectimax_values(state.rows, plans.actions[:, :L], known,
                                             plans.prefix_dead, self.death_penalty,
                                             tetris_params().expectimax_plans)
            else:
                base = plan_values(state.rows, plans.actions[:, :L], known,
                                   plans.prefix_dead, self.death_penalty)
            return np.where(usable, base - self._death_cost() * tail_death, -np.inf), None
        if self.rerank_mode == "eltetris":
            base = (plans.prefix_terms + eltetris_board_terms(plans.prefix_rows)
                    - self.death_penalty * plans.prefix_dead)
        else:
            base = T.heuristic_score_rows(plans.prefix_rows, plans.prefix_lines,
                                          plans.prefix_dead, self.death_penalty)
        tail_death = (plans.leaf_dead & ~plans.prefix_dead[:, None]).mean(axis=1)
        rollout = np.where(usable, base - self.death_penalty * tail_death, -np.inf)
        if self.critic is None:
            return rollout, None
        L = min(self.H, 2)
        seq = np.concatenate([np.full((M, 1), state.piece), np.full((M, 1), state.next_piece),
                              futures], axis=1)
        nxt = seq[:, L:L + 2]  # the (imagined) pieces after the prefix, per future
        rows = np.repeat(plans.prefix_rows, M, axis=0)
        v = self.critic.values(rows, np.tile(nxt[:, 0], K), np.tile(nxt[:, 1], K))
        v = np.where(np.repeat(plans.prefix_dead, M), NO_MOVE_VALUE, v.astype(np.float64))
        if self.rerank_mode == "mpc":
            pieces = np.repeat(seq[None, :, : L + 1], K, axis=0).reshape(K * M, -1)
            acts = np.repeat(plans.actions[:, :L], M, axis=0)
            r = replay(state.rows, acts, pieces, self.gamma, self.critic_reward)
            v = mpc_values(r, v, self.gamma)
        value = v.reshape(K, M).mean(axis=1) - self.death_penalty * tail_death
        return rollout, np.where(usable, value, -np.inf)

    def _score_leaf(self, state: PlanState, plans, futures: np.ndarray
                    ) -> tuple[np.ndarray, np.ndarray | None]:
        """Every (candidate, future) leaf at the end of the tail is scored; the mean."""
        K, M = self.K, plans.leaf_rows.shape[1]
        usable = plans.usable
        leaf_rows = plans.leaf_rows.reshape(K * M, T.ROWS)
        if self.rerank_mode == "mpc":  # the critic's reward along the plan: replay it
            seq = np.concatenate([np.full((M, 1), state.piece), np.full((M, 1), state.next_piece),
                                  futures], axis=1)  # (M, >= H+1)
            pieces = np.repeat(seq[None, :, : self.H + 1], K, axis=0).reshape(K * M, -1)
            r = replay(state.rows, plans.future_actions.reshape(K * M, self.H), pieces,
                       self.gamma, self.critic_reward)
        if self.rerank_mode == "eltetris":  # the sampler summed the placement terms
            per = (plans.leaf_terms.reshape(-1) + eltetris_board_terms(leaf_rows)
                   - self.death_penalty * plans.leaf_dead.reshape(-1)).reshape(K, M)
        elif self.rerank_mode == "score":  # the teacher's evaluation of each whole plan
            seq = np.concatenate([np.full((M, 1), state.piece), np.full((M, 1), state.next_piece),
                                  futures], axis=1)[:, : self.H]
            pieces = np.repeat(seq[None], K, axis=0).reshape(K * M, self.H)
            per = plan_values(state.rows, plans.future_actions.reshape(K * M, self.H), pieces,
                              plans.leaf_dead.reshape(-1), self.death_penalty).reshape(K, M)
        else:
            per = T.heuristic_score_rows(leaf_rows, plans.leaf_lines.reshape(-1),
                                         plans.leaf_dead.reshape(-1),
                                         self.death_penalty).reshape(K, M)
        rollout = np.where(usable, per.mean(axis=1), -np.inf)
        if self.critic is None:
            return rollout, None
        nxt = np.repeat(plans.leaf_pieces[None], K, axis=0).reshape(K * M, 2)
        nxt = np.where(nxt < 0, 0, nxt)
        v = self.critic.values(leaf_rows, nxt[:, 0], nxt[:, 1]).astype(np.float64)
        v = np.where(plans.leaf_dead.reshape(-1), NO_MOVE_VALUE, v)
        if self.rerank_mode == "mpc":
            per_c = mpc_values(r, v, self.gamma).reshape(K, M)
        else:
            per_c = v.reshape(K, M)
        return rollout, np.where(usable, per_c.mean(axis=1), -np.inf)

    def _score_value(self, state: PlanState, plans, futures: np.ndarray) -> np.ndarray:
        """``--rerank value``: the real points along the plan, then the learned value of
        the future at its end, both in the game's points; -inf where unusable.

        With no tail (H <= 2) the known prefix's points plus V at its board, in
        expectation over the 7 pieces that may come next (each one enumerated, the one
        after it too: V's mean over n; a piece with no feasible placement is the death);
        at H = 1 the next piece is n itself (the prefix's death rule checked it).
        With a tail, per imagined future: the points of the prefix and of the model's
        tail under that future, plus V at the leaf with that future's two pieces after
        the plan; the mean over the futures. A plan whose imagined game ends keeps the
        points it made and pays the death penalty: death forfeits the rest."""
        K, M = self.K, plans.leaf_rows.shape[1]
        if self.H <= 2:  # the sampler placed the prefix: its board, points and death
            rows = plans.prefix_rows
            pairs = self.value.pair_values(rows)  # (K, 7, 7): V(b, c, n)
            if self.H == 1:  # n is known: V(b, n, .) over the 7 pieces after it
                ahead = pairs[:, state.next_piece].mean(axis=1)
            else:
                every = np.tile(np.arange(T.N_PIECES), K)
                blocked = ~T.valid_mask_rows(np.repeat(rows, T.N_PIECES, axis=0),
                                             every).any(axis=1).reshape(K, T.N_PIECES)
                ahead = np.where(blocked, -self.death_penalty,
                                 pairs.mean(axis=2)).mean(axis=1)
            value = plans.prefix_points + np.where(plans.prefix_dead, -self.death_penalty,
                                                   ahead)
            return np.where(plans.usable, value, -np.inf)
        # the sampler played every (prefix, future) plan: the leaf, its points and death,
        # with the death rule checked against the future's piece after the plan
        after = np.tile(plans.leaf_pieces, (K, 1))  # (K*M, 2): the two pieces after it
        v = self.value.values(plans.leaf_rows.reshape(K * M, T.ROWS), after[:, 0], after[:, 1])
        dead = plans.leaf_dead.reshape(-1)
        per = plans.leaf_points.reshape(-1) + np.where(dead, -self.death_penalty, v)
        per = np.where(plans.leaf_usable.reshape(-1), per, -np.inf).reshape(K, M)
        return np.where(plans.usable, per.mean(axis=1), -np.inf)

    def _value_tail(self, rows: np.ndarray, pieces: np.ndarray, feasible: np.ndarray,
                    logits: np.ndarray, greedy: np.ndarray) -> np.ndarray:
        """``--tail value``: for R tail rows, the best of the model's ``VALUE_TAIL_TOP``
        most likely feasible placements by its points plus V of the board it leaves with
        the two pieces after it (a placement that ends the imagined game: its points
        minus the death penalty); ties to the more likely proposal."""
        R, top_n = rows.shape[0], VALUE_TAIL_TOP
        z = np.where(feasible, logits, -np.inf)
        top = np.argsort(-z, axis=1, kind="stable")[:, :top_n]  # (R, top_n)
        ok = np.take_along_axis(feasible, top, axis=1).reshape(-1)
        row = np.repeat(np.arange(R), top_n)[ok]
        after, lines, over = T.place_rows(rows[row], pieces[row, 0], top.reshape(-1)[ok])
        nxt, then = pieces[row, 1], pieces[row, 2]
        nxt0 = np.maximum(nxt, 0)
        stuck = ~T.valid_mask_rows(after, nxt0).any(axis=1) & (nxt >= 0)
        by_next = self.value.pair_values(after)[np.arange(after.shape[0]), nxt0]  # (n, 7)
        v = np.where(then >= 0, by_next[np.arange(after.shape[0]), np.maximum(then, 0)],
                     by_next.mean(axis=1))  # one forward pass; the mean where n+1 is unknown
        score = np.full(R * top_n, -np.inf)
        score[ok] = T.POINTS[lines] + np.where(over | stuck, -self.death_penalty, v)
        best = np.argmax(score.reshape(R, top_n), axis=1)
        return np.where(ok.reshape(R, top_n).any(axis=1), top[np.arange(R), best], greedy)

    def _death_cost(self) -> float:
        """What an imagined death costs under ``score``: the teacher's, plus the penalty."""
        return tetris_params().death + self.death_penalty

    def _choose(self, rollout: np.ndarray, critic: np.ndarray | None, plans) -> int:
        """k* = argmax of the rerank value over usable candidates, ties to the lowest index."""
        mode = self.rerank_mode
        if mode in ("heuristic", "eltetris", "score", "value"):
            return int(np.argmax(rollout))
        alive = plans.usable & ~plans.leaf_dead.all(axis=1)
        if mode in ("dqn", "mpc"):
            if alive.any():
                return int(np.argmax(np.where(alive, critic, -np.inf)))
            return int(np.argmax(rollout))
        return int(np.argmax(rollout + self.alpha * zscore(np.where(alive, critic, 0.0), alive)))
