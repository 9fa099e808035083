"""v2's choice rules on hand-built inputs: which candidate ``PlannerV2`` picks, and the values
it ranks by (survival and leaf tails, El-Tetris, the critic, the MPC value).

The plans are built here, as the sampler would return them, by playing hand-chosen action
sequences with the per-cell reference engine; the critic is a fake whose value is a known
function of the board and the two pieces, so every expected number is computed by hand.
"""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
import reference as ref
import torch

from difftetris_cli.game import engine as T
from difftetris_cli.planning.base import PlanState
from difftetris_cli.planning.causal.model import PlanModelV2, PlanModelV2Config
from difftetris_cli.planning.causal.planner import PlannerV2
from difftetris_cli.planning.causal.sampler import PlansV2
from difftetris_cli.planning.critic import NO_MOVE_VALUE

I, J, L, O, S, Z, TT = range(7)  # noqa: E741 (the pieces, by their letters)
PENALTY = 100.0


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    return PlanModelV2(PlanModelV2Config(horizon=4, d_model=32, n_layers=1, n_heads=2, d_ff=32))


class CellCritic:
    """A fake critic: value = filled cells + 100 x piece + 1000 x next piece."""

    def __init__(self):
        self.calls = []

    def values(self, rows, piece, nxt):
        self.calls.append((np.array(rows), np.array(piece), np.array(nxt)))
        cells = T.unpack_rows(rows).sum(axis=(1, 2))
        return (cells + 100 * np.asarray(piece) + 1000 * np.asarray(nxt)).astype(np.float32)


def planner(model, rerank: str, critic=None, **kw) -> PlannerV2:
    kw = {"K": 3, "H": 3, "death_penalty": PENALTY, "gamma": 0.9,
          "critic_reward": "env"} | kw
    return PlannerV2(model, rerank=rerank, critic=critic, **kw)


# --------------------------------------------------------------------------- hand-built plans
def tall_board() -> np.ndarray:
    """Rows 1-19 filled in columns 0-8: column 9 is a well down to the floor.

    With c = I and n = O: a flat I at x=0 (action 0) locks in row 0, a top-out; an upright
    I down column 9 (action 19) clears rows 16-19 (4 lines), leaving rows 5-19 filled in
    columns 0-8 (135 cells). Then an O at x=8 (action 8) rests on column 8 in rows 3-4
    (139 cells), an O at x=0 (action 0) on columns 0-1 in rows 3-4 (also 139).
    """
    board = np.zeros((20, 10), dtype=bool)
    board[1:, :9] = True
    return board


def simulate(board: list[list[bool]], seq: list[int], actions: list[int], H: int) -> dict:
    """Play ``actions`` (-1: the plan stopped) with the reference engine, with the sampler's
    death rules: a row-0 top-out, or no feasible action for the next piece where it is
    given; a death within the prefix (L = min(H, 2) placements) is a prefix death, except
    that no move for s[2] after the prefix is the tail's."""
    prefix_len = min(H, 2)
    lines, terms, dead, prefix_dead = 0, 0.0, False, False
    prefix = None
    for h in range(H):
        a = actions[h]
        if a < 0:
            assert dead, "a plan stops only where its game ended"
            break
        assert ref.feasible(board, seq[h], a), (h, a)
        terms += ref.weighted(ref.eltetris_placement_features(board, seq[h], a))
        board, n_lines, over = ref.place(board, seq[h], a)
        lines += n_lines
        no_move = h + 1 < len(seq) and not any(ref.valid_actions(board, seq[h + 1]))
        dead = over or no_move
        if h < prefix_len and (over or (h == 0 and no_move)):
            prefix_dead = True
        if h == prefix_len - 1 or (prefix is None and dead):
            prefix = (board, lines, prefix_dead, terms)
        if dead:
            assert all(x < 0 for x in actions[h + 1:])
            break
    return {"prefix": prefix, "leaf": (board, lines, dead, terms)}


def build_plans(board: np.ndarray, piece: int, next_piece: int, futures: np.ndarray,
                plans: list[list[list[int]]]) -> PlansV2:
    """``plans[k][m]``: candidate k's H actions under future m (its prefix the same in all)."""
    K, M, H = len(plans), futures.shape[0], len(plans[0][0])
    seqs = [[piece, next_piece, *map(int, futures[m])] for m in range(M)]
    sims = [[simulate(ref.to_lists(board), seqs[m], plans[k][m], H) for m in range(M)]
            for k in range(K)]
    for k in range(K):
        assert all(plans[k][m][:2] == plans[k][0][:2] for m in range(M))
    pack = T.pack_rows
    return PlansV2(
        actions=np.array([plans[k][0] for k in range(K)], dtype=np.int64),
        exists=np.ones(K, bool), usable=np.ones(K, bool),
        prefix_rows=pack(np.array([ref.to_array(s[0]["prefix"][0]) for s in sims])),
        prefix_lines=np.array([s[0]["prefix"][1] for s in sims], dtype=np.int64),
        prefix_dead=np.array([s[0]["prefix"][2] for s in sims]),
        leaf_rows=np.stack([pack(np.array([ref.to_array(x["leaf"][0]) for x in s]))
                            for s in sims]),
        leaf_lines=np.array([[x["leaf"][1] for x in s] for s in sims], dtype=np.int64),
        leaf_dead=np.array([[x["leaf"][2] for x in s] for s in sims]),
        leaf_usable=np.ones((K, M), bool),
        leaf_pieces=np.array([seq[H:H + 2] for seq in seqs], dtype=np.int64),
        future_actions=np.array(plans, dtype=np.int64),
        prefix_logp=np.zeros(K), prefix_gumbel=-np.arange(K, dtype=np.float64),
        masked_fraction=0.0, forward_rows=0, forward_calls=0,
        leaf_terms=np.array([[x["leaf"][3] for x in s] for s in sims]),
        prefix_terms=np.array([s[0]["prefix"][3] for s in sims]),
    )


# The scene of most tests below: c = I, n = O on the tall board, H = 3, two futures whose
# tail piece is an L (future 0) or an O (future 1).
FUTURES = np.array([[L, S, Z], [O, TT, J]])
SCENE_PLANS = [
    [[0, -1, -1], [0, -1, -1]],  # 0: the flat I tops out at once (a prefix death)
    [[19, 8, 18], [19, 8, 0]],   # 1: clears 4; the upright L at x=8 tops out under future 0
    [[19, 0, 2], [19, 0, 2]],    # 2: clears 4, alive under both futures
]


def scene() -> tuple[PlanState, PlansV2]:
    board = tall_board()
    state = PlanState(rows=T.pack_rows(board[None]), piece=I, next_piece=O)
    return state, build_plans(board, I, O, FUTURES, SCENE_PLANS)


def test_the_scene_is_what_the_comments_say():
    _, plans = scene()
    assert plans.prefix_dead.tolist() == [True, False, False]
    assert plans.leaf_dead.tolist() == [[True, True], [True, False], [False, False]]
    assert plans.prefix_lines.tolist() == [0, 4, 4]
    assert T.unpack_rows(plans.prefix_rows).sum(axis=(1, 2)).tolist() == [175, 139, 139]
    assert T.unpack_rows(plans.leaf_rows[1, 1]).sum() == 143


# --------------------------------------------------------------------------- survival tail
def test_survival_heuristic_penalises_a_prefix_death_once(model):
    state, plans = scene()
    rollout, critic = planner(model, "heuristic")._score(state, plans, FUTURES)
    assert critic is None
    prefix = [ref.to_lists(T.unpack_rows(plans.prefix_rows[k:k + 1])[0]) for k in range(3)]
    want = [ref.heuristic_score(prefix[0], 0, True, PENALTY),  # once, not once more per tail
            ref.heuristic_score(prefix[1], 4, False, PENALTY) - PENALTY * 0.5,  # 1 of 2 tails
            ref.heuristic_score(prefix[2], 4, False, PENALTY)]
    assert rollout.tolist() == pytest.approx(want, abs=1e-9)


def test_survival_eltetris_penalises_a_prefix_death_once(model):
    state, plans = scene()
    rollout, _ = planner(model, "eltetris")._score(state, plans, FUTURES)
    board = ref.to_lists(tall_board())
    want = []
    for k, (tail_share, dead) in enumerate([(0.0, True), (0.5, False), (0.0, False)]):
        acts = SCENE_PLANS[k][0][:2]
        sim = simulate(board, [I, O, L, S, Z], acts + [-1], 2)["prefix"]
        want.append(sim[3] + ref.weighted(ref.eltetris_board_features(sim[0]))
                    - PENALTY * dead - PENALTY * tail_share)
    assert rollout.tolist() == pytest.approx(want, abs=1e-9)


def test_survival_mpc_value_by_hand(model):
    """Prefix (2 placements) rewards in the env reward, plus gamma^2 x the critic at the
    prefix's board with the two pieces after it (s[2], s[3]), mean over futures, minus the
    tail deaths' share of the penalty. The prefix death: its rewards only, penalised once."""
    state, plans = scene()
    critic = CellCritic()
    _, value = planner(model, "mpc", critic)._score(state, plans, FUTURES)
    g = 0.9
    lead = 60.2 + g * 0.2  # 4 lines (60 points) + 0.2 each placement
    leaf = [139 + 100 * L + 1000 * S, 139 + 100 * O + 1000 * TT]
    want = [0.2 - 10.0,
            np.mean([lead + g ** 2 * v for v in leaf]) - PENALTY * 0.5,
            np.mean([lead + g ** 2 * v for v in leaf])]
    assert value.tolist() == pytest.approx(want, abs=1e-6)


def test_mpc_sums_the_reward_the_critic_was_trained_on(model):
    """Without ``critic_reward`` the plan's rewards are in the critic's own reward: a critic
    trained on ``env`` (the game's points) gives the env sums above, one trained on
    ``shaped`` the shaped ones -- not one fixed reward for every critic."""
    state, plans = scene()
    env_critic, shaped_critic = CellCritic(), CellCritic()
    env_critic.reward, shaped_critic.reward = "env", "shaped"
    by_critic = {c.reward: planner(model, "mpc", c, critic_reward=None)._score(
        state, plans, FUTURES)[1] for c in (env_critic, shaped_critic)}
    for reward in ("env", "shaped"):
        named = planner(model, "mpc", CellCritic(), critic_reward=reward)._score(
            state, plans, FUTURES)[1]
        assert by_critic[reward].tolist() == named.tolist()
    assert by_critic["env"].tolist() != pytest.approx(by_critic["shaped"].tolist())


def test_survival_dqn_value_by_hand(model):
    state, plans = scene()
    _, value = planner(model, "dqn", CellCritic())._score(state, plans, FUTURES)
    leaf = [139 + 100 * L + 1000 * S, 139 + 100 * O + 1000 * TT]
    assert value[0] <= NO_MOVE_VALUE  # the prefix's game ended: below every live value
    assert value[1:].tolist() == pytest.approx([np.mean(leaf) - PENALTY * 0.5, np.mean(leaf)])


# --------------------------------------------------------------------------- leaf tail
def test_leaf_eltetris_value_is_its_formula(model):
    """Mean over futures of (the plan's placement terms + the leaf board's terms - penalty
    if the imagined game ended), every term from the per-cell reference."""
    state, plans = scene()
    rollout, _ = planner(model, "eltetris", tail="leaf")._score(state, plans, FUTURES)
    board = ref.to_lists(tall_board())
    want = []
    for k in range(3):
        per = []
        for m in range(2):
            seq = [I, O, *map(int, FUTURES[m])]
            leaf_board, _, dead, terms = simulate(board, seq, SCENE_PLANS[k][m], 3)["leaf"]
            per.append(terms + ref.weighted(ref.eltetris_board_features(leaf_board))
                       - PENALTY * dead)
        want.append(np.mean(per))
    assert rollout.tolist() == pytest.approx(want, abs=1e-9)
    # and the candidate terms are really different (the formula is not trivially met)
    assert len(set(np.round(rollout, 6))) == 3


def test_leaf_mpc_value_by_hand(model):
    """Discounted env rewards along the whole plan plus gamma^L x the critic's value of the
    leaf (with the two pieces after the plan), 0 for the leaf of a game that ended; L is the
    number of placements made."""
    state, plans = scene()
    critic = CellCritic()
    _, value = planner(model, "mpc", critic, tail="leaf")._score(state, plans, FUTURES)
    g = 0.9
    dead_tail = 60.2 + g * 0.2 + g ** 2 * (0.2 - 10.0)  # the L tops out: leaf value 0
    live_0 = 60.2 + g * 0.2 + g ** 2 * 0.2 + g ** 3 * (143 + 100 * TT + 1000 * J)
    # candidate 2 under future 0: the L (rows 3-4) then under future 1 the O: 143 cells
    live_2 = [60.2 + g * 0.2 + g ** 2 * 0.2 + g ** 3 * (143 + 100 * S + 1000 * Z),
              60.2 + g * 0.2 + g ** 2 * 0.2 + g ** 3 * (143 + 100 * TT + 1000 * J)]
    want = [0.2 - 10.0, (dead_tail + live_0) / 2, np.mean(live_2)]
    assert value.tolist() == pytest.approx(want, abs=1e-6)
    # the critic saw every leaf with the pieces after the plan
    rows, piece, nxt = critic.calls[-1]
    assert piece.tolist() == [S, TT] * 3 and nxt.tolist() == [Z, J] * 3


def test_leaf_dqn_value_by_hand(model):
    state, plans = scene()
    _, value = planner(model, "dqn", CellCritic(), tail="leaf")._score(state, plans, FUTURES)
    assert value[0] <= NO_MOVE_VALUE
    assert value[1] == pytest.approx((NO_MOVE_VALUE + 143 + 100 * TT + 1000 * J) / 2)
    assert value[2] == pytest.approx(np.mean([143 + 100 * S + 1000 * Z,
                                              143 + 100 * TT + 1000 * J]))


# --------------------------------------------------------------------------- the choice
def choice_inputs(usable, leaf_dead):
    """The two fields of the plans that ``_choose`` reads."""
    return SimpleNamespace(usable=np.array(usable), leaf_dead=np.array(leaf_dead))


@pytest.mark.parametrize("rerank", ["heuristic", "eltetris", "dqn", "mpc", "hybrid"])
def test_ties_go_to_the_lowest_index(model, rerank):
    p = planner(model, rerank, CellCritic(), K=5)
    plans = choice_inputs([False, True, True, True, True], [[False]] * 5)
    rollout = np.array([-np.inf, 1.0, 3.0, 3.0, 3.0])
    critic = np.array([-np.inf, 1.0, 3.0, 3.0, 3.0])
    assert p._choose(rollout, critic, plans) == 2


@pytest.mark.parametrize("rerank", ["dqn", "mpc"])
def test_alive_candidates_beat_dead_ones(model, rerank):
    """dqn and mpc rank the candidates alive under some future first: a candidate dead under
    every future loses even with the higher critic value (under mpc a dead plan's value is
    just its rewards, which can exceed a live plan's negative value)."""
    p = planner(model, rerank, CellCritic(), K=4)
    plans = choice_inputs([False, True, True, True],
                          [[False, False], [True, True], [False, False], [True, False]])
    rollout = np.array([-np.inf, 9.0, 1.0, 2.0])
    critic = np.array([-np.inf, 5.0, -3.0, -2.0])
    assert p._choose(rollout, critic, plans) == 3  # best of the alive: 2 and 3
    # with none alive, the rollout score decides among the usable
    plans = choice_inputs([False, True, True, True], [[True, True]] * 4)
    assert p._choose(np.array([-np.inf, 1.0, 4.0, 2.0]), critic, plans) == 2


def test_hybrid_z_scores_over_the_candidates_alive_under_some_future(model):
    """hybrid = rollout + alpha x z(critic), the z-score over the usable candidates that
    survive at least one future. Candidate 1 dies under one future (in the pool); 2 dies
    under both (out of it); 3 is unusable."""
    p = planner(model, "hybrid", CellCritic(), K=4, alpha=1.0)
    plans = choice_inputs([True, True, True, False],
                          [[False, False], [True, False], [True, True], [False, False]])
    rollout = np.array([0.0, 1.5, -1000.0, -np.inf])
    critic = np.array([1.0, 0.0, -50.0, -np.inf])
    # pool {0, 1}: mean 0.5, std 0.5 -> z = (1, -1); totals 1.0, 0.5 -> candidate 0
    assert p._choose(rollout, critic, plans) == 0
    # the same with candidate 1 alive under both futures: nothing changes
    plans.leaf_dead[1] = [False, False]
    assert p._choose(rollout, critic, plans) == 0
    # and with a flatter critic the rollout wins: z = (1, -1) x alpha 0.2
    p.alpha = 0.2
    assert p._choose(rollout, critic, plans) == 1


def test_plan_plays_the_chosen_candidate(model):
    """End to end on the tiny model: the decision is the first action of the candidate
    ``_choose`` picks from the recorded scores (ties to the lowest index)."""
    p = planner(model, "heuristic", K=8, H=3)
    p.start_episode(0, 0)
    rows = T.pack_rows(tall_board()[None])
    d = p.plan(PlanState(rows=rows, piece=I, next_piece=O))
    scores = d.rollout_scores
    assert d.chosen == int(np.flatnonzero(scores == scores.max())[0])
    assert T.valid_mask_rows(rows, np.array([I]))[0, d.action]


# --------------------------------------------------------------------------- the score rerank
def test_leaf_score_value_is_the_teachers_evaluation_in_expectation(model):
    """``score`` with ``--tail leaf``: the mean over futures of the teacher's tetris
    evaluation of each whole plan (``game.score.plan_values``), played with each future's
    pieces; its death costs the teacher's death plus the penalty."""
    from difftetris_cli.game.score import plan_values

    state, plans = scene()
    rollout, critic = planner(model, "score", tail="leaf")._score(state, plans, FUTURES)
    assert critic is None
    want = []
    for k in range(3):
        per = []
        for m in range(2):
            seq = np.array([I, O, *map(int, FUTURES[m])])[:3]
            dead = plans.leaf_dead[k, m]
            per.append(plan_values(state.rows, np.array([SCENE_PLANS[k][m]]), seq,
                                   np.array([dead]), PENALTY)[0])
        want.append(np.mean(per))
    assert rollout.tolist() == pytest.approx(want, abs=1e-9)
    # candidate 1 dies under future 0 only: it pays half the death cost of candidate 0
    from difftetris_cli.game.expert import tetris_params

    cost = tetris_params().death + PENALTY
    assert rollout[2] - rollout[1] > cost / 2 - 1e3


def test_survival_score_scores_the_prefix_and_charges_the_tail_death_once(model):
    from difftetris_cli.game.expert import tetris_params
    from difftetris_cli.game.score import plan_values

    state, plans = scene()
    rollout, _ = planner(model, "score")._score(state, plans, FUTURES)
    cost = tetris_params().death + PENALTY
    prefix = plan_values(state.rows, plans.actions[:, :2], np.array([I, O]),
                         plans.prefix_dead, PENALTY)
    tail_death = (plans.leaf_dead & ~plans.prefix_dead[:, None]).mean(axis=1)
    assert rollout.tolist() == pytest.approx((prefix - cost * tail_death).tolist(), abs=1e-9)
    assert tail_death.tolist() == [0.0, 0.5, 0.0]  # the prefix death is not charged twice
    assert planner(model, "score")._choose(rollout, None, plans) == 2


def test_expectimax_tail_is_the_teachers_ply_over_the_prefixes(model):
    from difftetris_cli.errors import OptionError
    from difftetris_cli.game.expert import tetris_params
    from difftetris_cli.game.score import expectimax_values

    state, plans = scene()
    rollout, _ = planner(model, "score", tail="expectimax")._score(state, plans, FUTURES)
    cost = tetris_params().death + PENALTY
    ply = expectimax_values(state.rows, plans.actions[:, :2], np.array([I, O]),
                            plans.prefix_dead, PENALTY, tetris_params().expectimax_plans)
    tail_death = (plans.leaf_dead & ~plans.prefix_dead[:, None]).mean(axis=1)
    assert rollout.tolist() == pytest.approx((ply - cost * tail_death).tolist(), abs=1e-9)
    with pytest.raises(OptionError, match="expectimax goes with --rerank score"):
        planner(model, "eltetris", tail="expectimax")
