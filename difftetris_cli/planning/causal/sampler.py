"""Candidate plans from the v2 model: a stochastic beam over the known pieces, greedy tails.

A decision knows the current piece c and the next piece n; later pieces are imagined.
``sample_plans_v2`` therefore splits a plan of length H into

* the known prefix, positions 1..L with L = min(H, 2) (pieces c, n): K *distinct*
  prefixes drawn without replacement from the model's distribution at temperature tau by
  stochastic beam search (Kool, van Hoof & Welling 2019, "Stochastic Beams and Where to
  Find Them"), feasibility-masked by default;
* the tail, positions L+1..H: for each prefix and each of M imagined piece sequences
  ("futures"), the model's greedy continuation, batched over the K*M rows.

One ``PlanModelV2.step`` per horizon step (one row at step 1, one per expandable beam
at step 2, one per live (prefix, future) pair after that), the KV cache ``select``-ed
from the beams; no loop over candidates. The Gumbels come from the caller's numpy
generator in float64, so a seed reproduces the output bit for bit (in one torch build).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from ...game import engine as T
from ...game.expert import placement_terms
from ..timing import NO_TIMER
from .model import KVCache, PlanModelV2


@dataclass
class PlansV2:
    """K candidate plans of one decision and their simulations under M futures.

    Slots are in decreasing order of the prefixes' perturbed log-probability
    (``prefix_gumbel``); slots ``exists == False`` (fewer distinct prefixes exist than K)
    hold action -1, the start board, 0 lines, not dead, not usable. Action -1 also pads
    positions after a plan's imagined game ended or after an infeasible action.
    """

    actions: np.ndarray  # (K, H) int64: the prefix, then the tail played under future 0
    exists: np.ndarray  # (K,) bool: the slot holds a distinct prefix
    usable: np.ndarray  # (K,) bool: exists, and no infeasible action sampled (prefix or any tail)
    prefix_rows: np.ndarray  # (K, 20) int32: board after the prefix (or the one it died on)
    prefix_lines: np.ndarray  # (K,) int64: lines cleared by the prefix
    prefix_dead: np.ndarray  # (K,) bool: the imagined game ended within the prefix
    leaf_rows: np.ndarray  # (K, M, 20) int32: board after the whole plan under future m
    leaf_lines: np.ndarray  # (K, M) int64: lines over the whole plan, prefix included
    leaf_dead: np.ndarray  # (K, M) bool: the imagined game ended (see sample_plans_v2)
    leaf_usable: np.ndarray  # (K, M) bool: no infeasible action in this future's plan
    leaf_pieces: np.ndarray  # (M, 2) int64: the two pieces after the plan (-1: not given)
    future_actions: np.ndarray  # (K, M, H) int64: the whole plan under each future
    prefix_logp: np.ndarray  # (K,) float64: log-prob of the prefix at temperature tau
    prefix_gumbel: np.ndarray  # (K,) float64: its perturbed log-prob G (-inf: no slot)
    masked_fraction: float  # mean share of the 40 logits masked per step and live row
    forward_rows: int  # token rows through the model (the condition and first token: 2)
    forward_calls: int  # model calls (start_first + steps)
    logits: np.ndarray | None = None  # (K, M, H, 40) float32 cached logits, NaN where not run
    leaf_terms: np.ndarray | None = None  # (K, M) El-Tetris placement terms (``eltetris``)
    prefix_terms: np.ndarray | None = None  # (K,) the same over the prefix only
    prefix_points: np.ndarray | None = None  # (K,) int64: the game's points of the prefix
    leaf_points: np.ndarray | None = None  # (K, M) int64: of the whole plan under future m


COMPACT = 0.75
"""The tail's batch drops its stopped rows (a ``KVCache.select``, which copies every cached
position of the rows it keeps) once fewer than this share of them are live; until then
stopped rows ride along and their logits are ignored (rows never interact)."""


# ---------------------------------------------------------------------------- Gumbel tools
def log_probs(logits: np.ndarray, feasible: np.ndarray | None, tau: float) -> np.ndarray:
    """``log_softmax(logits / tau)`` in float64 over the feasible actions (others -inf),
    ``(B, 40)``; ``feasible`` None: over all 40. Every row needs a feasible action."""
    z = logits.astype(np.float64) / tau
    if feasible is not None:
        z = np.where(feasible, z, -np.inf)
    m = z.max(axis=1, keepdims=True)
    return z - m - np.log(np.exp(z - m).sum(axis=1, keepdims=True))


def truncated_gumbels(parent_g: np.ndarray, perturbed: np.ndarray) -> np.ndarray:
    """Children's Gumbels conditioned on their maximum being the parent's, ``(B, n)``.

    ``perturbed (B, n)``: ``G~ = phi_child + Gumbel`` (``-inf`` for children that do not
    exist), ``parent_g (B,)``: the parent's G. Computes
    ``G = -log(exp(-T) - exp(-Z) + exp(-G~))``, ``Z = max G~`` per row, in the stable
    form of Kool et al.'s appendix B: ``v = T - G~ + log1mexp(G~ - Z)``,
    ``G = T - max(v, 0) - log1p(exp(-|v|))``. The argmax child gets exactly T and the
    order of the children is kept.
    """
    t = parent_g[:, None]
    z = perturbed.max(axis=1, keepdims=True)
    exists = np.isfinite(perturbed)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        u = np.where(exists, perturbed - z, -np.inf)  # <= 0
        # log(1 - exp(u)): expm1 near 0, log1p far from it (Maechler's log1mexp)
        log1mexp = np.where(u > -np.log(2.0), np.log(-np.expm1(u)), np.log1p(-np.exp(u)))
        v = t - perturbed + log1mexp  # -inf at the argmax child
        g = t - np.maximum(v, 0.0) - np.log1p(np.exp(-np.abs(v)))
    return np.where(exists, g, -np.inf)


def top_k_stable(values: np.ndarray, k: int) -> np.ndarray:
    """Indices of the ``k`` largest finite entries of ``values (n,)``, largest first;
    ties to the lower index (a stable sort). Fewer when fewer are finite."""
    order = np.argsort(-values, kind="stable")
    return order[: min(k, int(np.isfinite(values).sum()))]


# ---------------------------------------------------------------------------- the sampler
def _check(model: PlanModelV2, rows: np.ndarray, piece: int, next_piece: int, K: int, H: int,
           tau: float, futures: np.ndarray) -> None:
    if rows.shape != (1, T.ROWS):
        raise ValueError(f"rows must be one board of row masks, shape (1, 20) (got {rows.shape})")
    if not (0 <= piece < T.N_PIECES and 0 <= next_piece < T.N_PIECES):
        raise ValueError(f"pieces must be in 0..6 (got {piece}, {next_piece})")
    if K < 1:
        raise ValueError(f"K must be at least 1 (got {K})")
    if not 1 <= H <= model.cfg.horizon:
        raise ValueError(f"H {H} must be in 1..{model.cfg.horizon}, the model's horizon")
    if not tau > 0:
        raise ValueError(f"tau must be positive (got {tau})")
    need = max(H - 2, 0)
    if futures.ndim != 2 or futures.shape[0] < 1 or futures.shape[1] < need:
        raise ValueError(f"futures must be (M >= 1, at least {need}) pieces for H = {H} "
                         f"(got shape {futures.shape})")
    if futures.size and (futures.min() < 0 or futures.max() >= T.N_PIECES):
        raise ValueError("futures must hold pieces 0..6")


def sample_plans_v2(model: PlanModelV2, rows: np.ndarray, piece: int, next_piece: int, K: int,
                    H: int, tau: float, rng: np.random.Generator, futures: np.ndarray,
                    masked: bool = True, keep_logits: bool = False,
                    eltetris: bool = False, timer=NO_TIMER, tail_choice=None) -> PlansV2:
    """K distinct candidate plans of length H for board ``rows (1,20)``, pieces c, n.

    ``futures (M, F)`` int, ``F >= max(H-2, 0)``: the imagined pieces. Future m's piece
    sequence is ``s = (c, n, futures[m, 0], futures[m, 1], ...)``; plan position h
    (1-based) places ``s[h-1]``, and ``leaf_pieces[m] = (s[H], s[H+1])`` are the two
    pieces after the plan (for a critic at the leaf). So pass ``F = H`` for H >= 2
    (``H-2`` tail pieces, then the two after the plan) and ``F = 1`` for H = 1 (the piece
    after n); a shorter F leaves ``leaf_pieces`` -1 where s ends.

    Prefix (positions 1..L, L = min(H, 2)): stochastic beam search without replacement
    over ``softmax(logits / tau)`` (restricted to the feasible actions when ``masked``):
    step 1 keeps the top K children of the root by G, step 2 expands every beam by all
    its (feasible) actions and keeps the top K of all children and complete beams by G,
    ties to the lower parent, then the lower action (a stable sort). A beam whose
    imagined game ended after step 1 (row-0 top-out, or no feasible action for n), or
    (unmasked) whose action was infeasible, is complete: it competes with its G unchanged.

    Tail (positions L+1..H): greedy (argmax of the masked logits, ties to the lowest id),
    for every live prefix and future, with pieces ``futures[m, :H-2]``. A row whose game
    ends stops there: no feasible action for its piece, or a row-0 top-out.

    Death: ``prefix_dead`` is a top-out in the prefix, or no feasible action for n after
    c (n is known); ``leaf_dead`` adds the tail's deaths and, where ``s[H]`` is given, no
    feasible action for it on the final board (as v1's ``sample_masked`` scores a plan).

    ``masked=False`` (v1's ``--constraint none`` analogue): no masking; a sampled
    infeasible action makes the plan unusable under that future (``leaf_usable``) and the
    whole candidate unusable (``usable``); it is not simulated further. With ``masked``,
    every sampled action is feasible. ``keep_logits``: also return the cached logits of
    every position run (for tests). ``eltetris``: place through
    ``game.expert.placement_terms`` and return in ``leaf_terms`` the sum of every
    placement's El-Tetris terms (landing height, eroded cells), so an El-Tetris rerank
    needs no second simulation. ``timer`` (``planning.timing``): the model's steps are
    timed as the part ``decode`` (and each position h as the detail ``decode_h``, its
    token rows counted as ``rows_h``), the prefix's feasibility and placements as
    ``engine``, the tail's plan replay and its ``tail_choice`` as ``tail``; the beam
    search's arithmetic and the leaves' assembly are the rest. ``tail_choice(rows (R, 20),
    pieces (R, 3), feasible (R, 40), logits (R, 40), greedy (R,)) -> (R,)``: where given,
    it picks each tail placement instead of the greedy argmax (``pieces``: the piece
    placed, then the two after it, -1 past the futures); masked, it must pick feasible
    actions.
    """
    place = placement_terms if eltetris else None  # the engine's place_rows, or with terms
    rows = np.asarray(rows, dtype=np.int32).reshape(-1, T.ROWS)
    futures = np.asarray(futures, dtype=np.int64)
    if futures.ndim == 1:
        futures = futures[None, :]
    piece, next_piece = int(piece), int(next_piece)
    _check(model, rows, piece, next_piece, K, H, tau, futures)
    A = T.N_ACTIONS
    L = min(H, 2)
    M = futures.shape[0]
    seq = np.concatenate([np.full((M, 1), piece), np.full((M, 1), next_piece), futures], axis=1)
    leaf_pieces = np.full((M, 2), -1, dtype=np.int64)
    avail = seq[:, H:H + 2]
    leaf_pieces[:, : avail.shape[1]] = avail

    # per slot (the prefix); slots beyond the distinct prefixes keep these values
    actions = np.full((K, H), -1, dtype=np.int64)
    exists = np.zeros(K, dtype=bool)
    usable = np.zeros(K, dtype=bool)
    p_rows = np.repeat(rows, K, axis=0)
    p_lines = np.zeros(K, dtype=np.int64)
    p_dead = np.zeros(K, dtype=bool)
    p_logp = np.full(K, -np.inf)
    p_gumbel = np.full(K, -np.inf)
    p_terms = np.zeros(K, dtype=np.float64)
    p_points = np.zeros(K, dtype=np.int64)
    logits_out = np.full((K, M, H, A), np.nan, dtype=np.float32) if keep_logits else None
    masked_sum, masked_n = 0, 0
    calls, n_rows = 1, 2  # start_first: the condition and the first token, one row

    # ---- step 1: the root (one row) -> the top K first placements
    with timer.part("engine"):
        feas1 = T.valid_mask_rows(rows, np.array([piece]))  # (1, 40)
    if masked and not feas1.any():  # the game is already over: no plan exists
        return _empty(actions, exists, usable, p_rows, M, H, leaf_pieces, logits_out)
    with timer.part("decode"), timer.detail("decode_1"):
        cache, l1 = model.start_first(rows, piece, next_piece, capacity=H + 1)
        l1 = l1.numpy()
    timer.count("rows_0", 1)
    timer.count("rows_1", 1)
    if masked:
        masked_sum, masked_n = int((~feas1).sum()), A
    logp1 = log_probs(l1, feas1 if masked else None, tau)[0]
    g1 = truncated_gumbels(np.zeros(1), (logp1 + rng.gumbel(size=A))[None])[0]
    a1 = top_k_stable(g1, K)  # (B1,) action ids, best first
    b1 = a1.size
    phi1, gb1 = logp1[a1], g1[a1]
    # the first placement (n is known: no feasible action for it ends the game)
    with timer.part("engine"):
        s1 = T.play_step(np.repeat(rows, b1, axis=0), np.full(b1, piece), a1,
                         np.full(b1, next_piece), mask=np.repeat(feas1, b1, axis=0),
                         place=place)
    ok1, rows1, lines1, dead1 = s1.feasible, s1.rows, s1.lines, s1.game_over
    feas_n = s1.next_mask  # (B1, 40) n's mask after the beam's placement
    terms1 = np.zeros(b1, dtype=np.float64) if s1.terms is None else s1.terms

    if L == 1:
        n_k = b1
        exists[:n_k] = True
        actions[:n_k, 0] = a1
        usable[:n_k] = ok1
        p_rows[:n_k], p_lines[:n_k], p_dead[:n_k] = rows1, lines1, dead1
        p_points[:n_k] = s1.points
        p_terms[:n_k] = terms1
        p_logp[:n_k], p_gumbel[:n_k] = phi1, gb1
        if keep_logits:
            logits_out[:n_k, :, 0] = l1[0]
        tail_k = np.flatnonzero(exists & usable & ~p_dead)
        tail_cache, tail_cache_rows = cache, np.zeros(tail_k.size, dtype=np.int64)
    else:
        # ---- step 2: expand every live beam by all its actions, keep the top K overall
        expand = np.flatnonzero(ok1 & ~dead1)  # (E,) beams with a next placement
        pool = np.full((b1, A), -np.inf)  # G of every child (row = parent beam)
        complete = ~(ok1 & ~dead1)
        pool[complete, 0] = gb1[complete]  # a complete beam competes as itself
        e = expand.size
        phi2 = np.full((b1, A), -np.inf)
        cache2 = cache
        l2 = None
        if e:
            with timer.part("decode"), timer.detail("decode_2"):
                cache2 = cache.expand(e)
                l2 = model.step(cache2, torch.full((e,), next_piece),
                                torch.from_numpy(a1[expand])).numpy()
            timer.count("rows_2", e)
            calls, n_rows = calls + 1, n_rows + e
            f2 = feas_n[expand]
            if masked:
                masked_sum, masked_n = masked_sum + int((~f2).sum()), masked_n + f2.size
            phi2[expand] = phi1[expand, None] + log_probs(l2, f2 if masked else None, tau)
            pool[expand] = truncated_gumbels(gb1[expand], phi2[expand]
                                             + rng.gumbel(size=(e, A)))
        top = top_k_stable(pool.ravel(), K)  # parent-major, action-minor flat indices
        n_k = top.size
        parent, act = top // A, top % A
        child = ~complete[parent]
        exists[:n_k] = True
        actions[:n_k, 0] = a1[parent]
        actions[:n_k, 1] = np.where(child, act, -1)
        p_gumbel[:n_k] = pool.ravel()[top]
        p_logp[:n_k] = np.where(child, phi2[parent, act], phi1[parent])
        p_rows[:n_k], p_lines[:n_k] = rows1[parent], lines1[parent]
        p_points[:n_k] = s1.points[parent]
        p_terms[:n_k] = terms1[parent]
        p_dead[:n_k] = dead1[parent]
        usable[:n_k] = ok1[parent]
        # place the second piece for the children (the pieces after n are imagined, so only
        # the row-0 rule ends a game here; the tail checks each future's next piece)
        ch = np.flatnonzero(child)
        with timer.part("engine"):
            s2 = T.play_step(rows1[parent[ch]], np.full(ch.size, next_piece), act[ch],
                             mask=feas_n[parent[ch]], place=place)
        usable[ch[~s2.feasible]] = False
        c_i = ch[s2.feasible]
        p_rows[c_i] = s2.rows[s2.feasible]
        p_lines[c_i] += s2.lines[s2.feasible]
        p_points[c_i] += s2.points[s2.feasible]
        if s2.terms is not None:
            p_terms[c_i] += s2.terms[s2.feasible]
        over2 = s2.game_over[s2.feasible]
        p_dead[c_i] = over2
        row_of_beam = np.full(b1, -1, dtype=np.int64)  # beam -> its row in cache2 / l2
        row_of_beam[expand] = np.arange(e)
        if keep_logits:
            logits_out[:n_k, :, 0] = l1[0]
            if ch.size:
                logits_out[ch, :, 1] = l2[row_of_beam[parent[ch]]][:, None]
        tail_k = c_i[~over2]  # complete, live, usable length-2 prefixes
        tail_cache, tail_cache_rows = cache2, row_of_beam[parent[tail_k]]

    # ---- tail: greedy continuation of every live prefix under every future, played by the
    # engine's plan replay: its masks restrict the argmax, and a row stops where its game
    # ends (no feasible action for its piece, or a row-0 top-out) or, unmasked, at an
    # infeasible action; the piece after the plan, where given, must have a place
    r = tail_k.size * M
    k_of = np.repeat(tail_k, M)
    m_of = np.tile(np.arange(M), tail_k.size)
    with timer.part("tail"):
        tail = T.PlanReplay(p_rows[k_of], seq[m_of, L:], lines=p_lines[k_of],
                            terms=p_terms[k_of], place=place)
    t_acts = np.full((r, H - L), -1, dtype=np.int64)
    prev = actions[k_of, L - 1].copy()
    cached = np.arange(r)  # rows of the tail that ``cache`` holds, in order (live ones and
    # some stopped ones: their outputs are ignored, and their inputs are valid ids)
    if r and H > L:
        with timer.part("decode"), timer.detail(f"decode_{L + 1}"):
            cache = tail_cache.select(torch.from_numpy(np.repeat(tail_cache_rows, M)))
    for j in range(H - L):
        pcs = seq[m_of, L + j]
        with timer.part("tail"):
            live = tail.live()
            if live.size == 0:
                break
            feas = tail.mask[live]
        with timer.part("decode"), timer.detail(f"decode_{L + 1 + j}"):
            if live.size < COMPACT * cached.size:  # drop the stopped rows from the batch
                cache = cache.select(torch.from_numpy(np.searchsorted(cached, live)))
                cached = live
            lg = _step(model, cache, pcs[cached], prev[cached])
        timer.count(f"rows_{L + 1 + j}", cached.size)
        calls, n_rows = calls + 1, n_rows + cached.size
        if cached.size != live.size:
            lg = lg[np.searchsorted(cached, live)]
        if keep_logits:
            logits_out[k_of[live], m_of[live], L + j] = lg
        if masked:
            masked_sum, masked_n = masked_sum + int((~feas).sum()), masked_n + feas.size
            a = np.where(feas, lg, -np.inf).argmax(axis=1)
        else:
            a = lg.argmax(axis=1)
        if tail_choice is not None:  # e.g. the best of the model's top proposals by a value
            with timer.part("tail"):
                a = tail_choice(tail.rows[live], seq[m_of[live], L + j:L + j + 3], feas, lg, a)
        t_acts[live, j] = a
        with timer.part("tail"):
            ok = tail.play(live, a, checked=masked)  # masked: chosen among the feasible
        prev[live[ok]] = a[ok]
    t_rows, t_lines, t_dead, t_usable = tail.rows, tail.lines, tail.dead, tail.usable
    t_terms = p_terms[k_of] if tail.terms is None else tail.terms

    # ---- leaves: the prefix's values, overwritten by the tails that ran
    leaf_rows = np.repeat(p_rows[:, None], M, axis=1)
    leaf_lines = np.repeat(p_lines[:, None], M, axis=1)
    leaf_terms = np.repeat(p_terms[:, None], M, axis=1)
    leaf_dead = np.repeat(p_dead[:, None], M, axis=1)
    leaf_usable = np.repeat(usable[:, None], M, axis=1)
    leaf_points = np.repeat(p_points[:, None], M, axis=1)
    future_actions = np.repeat(actions[:, None], M, axis=1)
    leaf_rows[k_of, m_of] = t_rows
    leaf_lines[k_of, m_of] = t_lines
    leaf_terms[k_of, m_of] = t_terms
    leaf_dead[k_of, m_of] = t_dead
    leaf_usable[k_of, m_of] = t_usable
    leaf_points[k_of, m_of] = p_points[k_of] + tail.points
    future_actions[k_of, m_of, L:] = t_acts
    usable &= leaf_usable.all(axis=1)
    return PlansV2(
        actions=future_actions[:, 0].copy(), exists=exists, usable=usable, prefix_rows=p_rows,
        prefix_lines=p_lines, prefix_dead=p_dead, leaf_rows=leaf_rows, leaf_lines=leaf_lines,
        leaf_dead=leaf_dead, leaf_usable=leaf_usable, leaf_pieces=leaf_pieces,
        leaf_terms=leaf_terms, prefix_terms=p_terms, prefix_points=p_points,
        leaf_points=leaf_points, future_actions=future_actions, prefix_logp=p_logp,
        prefix_gumbel=p_gumbel,
        masked_fraction=masked_sum / masked_n if masked_n else 0.0,
        forward_rows=n_rows, forward_calls=calls, logits=logits_out,
    )


def _step(model: PlanModelV2, cache: KVCache, pieces: np.ndarray,
          prev: np.ndarray) -> np.ndarray:
    """``model.step`` on numpy pieces and previous actions, float32 logits ``(B, 40)``."""
    return model.step(cache, torch.from_numpy(pieces), torch.from_numpy(prev)).numpy()


def _empty(actions: np.ndarray, exists: np.ndarray, usable: np.ndarray, p_rows: np.ndarray,
           M: int, H: int, leaf_pieces: np.ndarray, logits_out: np.ndarray | None) -> PlansV2:
    """The result when the root has no feasible action (masked): no slot exists, no pass."""
    K = actions.shape[0]
    return PlansV2(
        actions=actions, exists=exists, usable=usable, prefix_rows=p_rows,
        prefix_lines=np.zeros(K, np.int64), prefix_dead=np.zeros(K, bool),
        leaf_rows=np.repeat(p_rows[:, None], M, axis=1), leaf_lines=np.zeros((K, M), np.int64),
        leaf_dead=np.zeros((K, M), bool), leaf_usable=np.zeros((K, M), bool),
        leaf_pieces=leaf_pieces, future_actions=np.full((K, M, H), -1, np.int64),
        prefix_logp=np.full(K, -np.inf), prefix_gumbel=np.full(K, -np.inf),
        masked_fraction=1.0, forward_rows=0, forward_calls=0, logits=logits_out,
        leaf_terms=np.zeros((K, M), np.float64), prefix_terms=np.zeros(K, np.float64),
        prefix_points=np.zeros(K, np.int64), leaf_points=np.zeros((K, M), np.int64),
    )
