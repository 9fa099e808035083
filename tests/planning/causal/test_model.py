"""The v2 plan model (causal, piece-aware, KV-cached) and its candidate sampler."""

from __future__ import annotations

from dataclasses import asdict

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from difftetris_cli.game import engine as T
from difftetris_cli.planning.causal import sampler as causal_sampler
from difftetris_cli.planning.causal.model import (
    BOS,
    NEG,
    PlanModelV2,
    PlanModelV2Config,
    first_action_metrics,
    load_plan_model_v2,
    save_plan_model_v2,
    v2_loss,
    window_feasibility,
)
from difftetris_cli.planning.causal.sampler import (
    log_probs,
    sample_plans_v2,
    top_k_stable,
    truncated_gumbels,
)

SMALL = {"d_model": 32, "n_layers": 1, "n_heads": 2, "d_ff": 64, "conv_channels": 8}


@pytest.fixture(autouse=True)
def _one_thread(one_thread):
    """Tiny ops on a shared machine: one torch thread."""


def make_model(seed: int = 0, logit_scale: float = 1.0, **kw) -> PlanModelV2:
    torch.manual_seed(seed)
    model = PlanModelV2(PlanModelV2Config(**kw)).eval()
    if logit_scale != 1.0:  # peaked distributions: an untrained model is near uniform
        with torch.no_grad():
            model.head.weight.mul_(logit_scale)
    return model


def play(rng: np.random.Generator, n: int, rows: np.ndarray | None = None) -> list[np.ndarray]:
    """Boards ``(1,20)`` met while playing up to n placements, mostly heuristic-greedy."""
    rows = np.zeros((1, T.ROWS), np.int32) if rows is None else rows
    out = []
    for _ in range(n):
        piece = int(rng.integers(T.N_PIECES))
        feas = np.flatnonzero(T.valid_mask_rows(rows, np.array([piece]))[0])
        if feas.size == 0:
            break
        out.append(rows.copy())
        cand, lines, over = T.place_rows(np.repeat(rows, feas.size, 0),
                                         np.full(feas.size, piece), feas)
        score = T.heuristic_score_rows(cand, lines, over)
        i = int(np.argmax(score)) if rng.random() < 0.9 else int(rng.integers(feas.size))
        rows = cand[i:i + 1]
        if over[i]:
            break
    return out


def stack(top: int) -> np.ndarray:
    """Rows ``top..19`` filled but one cell (a diagonal of holes): a high, fragile stack."""
    rows = np.zeros((1, T.ROWS), np.int32)
    rows[0, top:] = [T.FULL_ROW & ~(1 << (i % 10)) for i in range(T.ROWS - top)]
    return rows


def boards_for_tests(seed: int = 0) -> list[np.ndarray]:
    """An empty board, mid-game boards and tall ones (many infeasible actions)."""
    rng = np.random.default_rng(seed)
    mid = play(rng, 60)
    tall = np.zeros((1, T.ROWS), np.int32)
    tall[0, 5:] = np.array([(0b1111111111 & ~(1 << (i % 10))) for i in range(15)])
    tall[0, 3:5] = [0b0000011000, 0b0110011110]
    return [np.zeros((1, T.ROWS), np.int32), mid[20], mid[40], mid[-1], tall]


def replay(rows: np.ndarray, pieces: np.ndarray, actions: np.ndarray):
    """Play one plan slowly: (rows, lines, dead, feasible_so_far, n_played)."""
    lines, dead = 0, False
    for h, a in enumerate(actions):
        if a < 0:
            break
        if not T.valid_mask_rows(rows, pieces[h:h + 1])[0, a]:
            return rows, lines, False, False, h
        rows, nl, over = T.place_rows(rows, pieces[h:h + 1], np.array([a]))
        lines += int(nl[0])
        if over[0]:
            return rows, lines, True, True, h + 1
        if h + 1 < len(pieces) and not T.valid_mask_rows(rows, pieces[h + 1:h + 2])[0].any():
            return rows, lines, True, True, h + 1
    return rows, lines, dead, True, len(actions)


# ---------------------------------------------------------------------------- the model
def test_config_round_trips_and_validates():
    cfg = PlanModelV2Config()
    assert (cfg.horizon, cfg.d_model, cfg.n_layers, cfg.n_heads, cfg.d_ff, cfg.dropout,
            cfg.conv_channels) == (8, 128, 2, 4, 256, 0.1, 32)
    assert PlanModelV2Config(**asdict(cfg)) == cfg
    a, b = make_model(1), PlanModelV2(PlanModelV2Config(**asdict(make_model(1).cfg)))
    b.load_state_dict(a.state_dict())
    with pytest.raises(ValueError, match="n_heads"):
        PlanModelV2Config(d_model=30, n_heads=4)


def test_checkpoint_round_trip(tmp_path):
    from difftetris_cli.planning.checkpoints import CheckpointError
    from difftetris_cli.planning.maskgit.model import DenoiserConfig, PlanDenoiser, save_denoiser

    model = make_model(16, horizon=4, **SMALL)
    path = tmp_path / "v2.safetensors"
    save_plan_model_v2(model, path, {"epochs": 1}, "0" * 64)
    back = load_plan_model_v2(path)
    assert back.cfg == model.cfg and not back.training
    for (k, a), (_, b) in zip(model.state_dict().items(), back.state_dict().items(),
                              strict=True):
        assert torch.equal(a, b), k
    v1 = tmp_path / "v1.safetensors"
    save_denoiser(PlanDenoiser(DenoiserConfig(horizon=4, d_model=32, n_layers=1, n_heads=2,
                                              d_ff=64)), v1, {}, None)
    with pytest.raises(CheckpointError, match="format"):
        load_plan_model_v2(v1)


def test_forward_shapes_and_horizon_error():
    model = make_model(horizon=4, **SMALL)
    B = 3
    boards = torch.zeros(B, 20, 10)
    pp = torch.randint(0, 7, (B, 4))
    acts = torch.randint(0, 40, (B, 4))
    assert model(boards, pp[:, 0], pp[:, 1], pp, acts).shape == (B, 4, 40)
    assert model(boards, pp[:, 0], pp[:, 1], pp[:, :2], acts[:, :2]).shape == (B, 2, 40)
    with pytest.raises(ValueError, match=r"5.*4"):
        model(boards, pp[:, 0], pp[:, 1], torch.zeros(B, 5, dtype=torch.long),
              torch.zeros(B, 5, dtype=torch.long))


def _random_inputs(B: int, H: int, seed: int):
    g = torch.Generator().manual_seed(seed)
    boards = (torch.rand(B, 20, 10, generator=g) > 0.6).float()
    pp = torch.randint(0, 7, (B, H), generator=g)
    acts = torch.randint(0, 40, (B, H), generator=g)
    return boards, pp, acts


@pytest.mark.parametrize("kw", [{}, SMALL])
def test_cached_steps_equal_full_forward(kw):
    model = make_model(2, **kw)
    for H in (1, 2, 4, 8):
        for B in (1, 3):
            boards, pp, acts = _random_inputs(B, max(H, 2), seed=10 * H + B)
            nxt = pp[:, 1]
            pp, acts = pp[:, :H], acts[:, :H]
            with torch.no_grad():
                full = model(boards, pp[:, 0], nxt, pp, acts)
            cache = model.start(boards, pp[:, 0], nxt, capacity=H + 1)
            for h in range(1, H + 1):
                prev = torch.full((B,), BOS) if h == 1 else acts[:, h - 2]
                step = model.step(cache, pp[:, h - 1], prev)
                assert step.dtype == torch.float32
                torch.testing.assert_close(step, full[:, h - 1], atol=1e-5, rtol=0)
            cache2, first = model.start_first(boards, pp[:, 0], nxt)
            torch.testing.assert_close(first, full[:, 0], atol=1e-5, rtol=0)
            for h in range(2, H + 1):
                step = model.step(cache2, pp[:, h - 1], acts[:, h - 2])
                torch.testing.assert_close(step, full[:, h - 1], atol=1e-5, rtol=0)


def test_cache_expand_and_select_follow_their_rows():
    """Beams: one root, expanded, then rows gathered in another order (with repeats)."""
    model = make_model(3)
    H = 6
    boards, pp, acts = _random_inputs(1, H, seed=5)
    cache, _ = model.start_first(boards, pp[:, 0], pp[:, 1], capacity=H + 1)
    a2 = torch.tensor([3, 17, 25])  # three beams after the first placement
    beams = cache.expand(3)
    model.step(beams, torch.full((3,), int(pp[0, 1])), torch.full((3,), int(acts[0, 0])))
    order = torch.tensor([2, 0, 0, 1])
    rows = beams.select(order)
    prev = a2[order]
    pieces3 = torch.tensor([0, 4, 6, 2])
    got = model.step(rows, pieces3, prev)
    # the same sequences, through the full forward
    b = order.numel()
    plan_pieces = torch.cat([pp[:, :2].expand(b, 2), pieces3[:, None]], dim=1)
    plan_actions = torch.stack([acts[0, 0].expand(b), prev, torch.zeros(b, dtype=torch.long)], 1)
    with torch.no_grad():
        full = model(boards.expand(b, -1, -1), pp[:, 0].expand(b), pp[:, 1].expand(b),
                     plan_pieces, plan_actions)
    torch.testing.assert_close(got, full[:, 2], atol=1e-5, rtol=0)
    assert rows.length == 4 and rows.batch == 4 and beams.length == 3


def test_cache_refuses_to_overflow():
    model = make_model(horizon=2, **SMALL)
    cache, _ = model.start_first(np.zeros((1, 20), np.int32), 0, 1)
    model.step(cache, torch.tensor([1]), torch.tensor([0]))
    with pytest.raises(ValueError, match="full"):
        model.step(cache, torch.tensor([1]), torch.tensor([0]))


def test_an_imagined_piece_changes_its_position_only():
    model = make_model(4)
    with torch.no_grad():
        model.piece_emb.weight.normal_(std=1.0)  # make the piece visible in the logits
    boards, pp, acts = _random_inputs(4, 8, seed=7)
    for h in (3, 5, 8):  # 1-based position of an imagined piece
        other = pp.clone()
        other[:, h - 1] = (pp[:, h - 1] + 3) % 7
        with torch.no_grad():
            a = model(boards, pp[:, 0], pp[:, 1], pp, acts)
            b = model(boards, pp[:, 0], pp[:, 1], other, acts)
        torch.testing.assert_close(a[:, : h - 1], b[:, : h - 1], atol=1e-6, rtol=0)
        assert (a[:, h - 1] - b[:, h - 1]).abs().amax(-1).min() > 1e-3


# ---------------------------------------------------------------------------- training
def test_v2_loss_masks_infeasible_and_ignores_padding():
    model = make_model(5, horizon=4, **SMALL)
    B, H = 6, 4
    boards, pp, acts = _random_inputs(B, H, seed=9)
    valid = torch.tensor([[1, 1, 1, 1], [1, 1, 0, 0], [1, 0, 0, 0]] * 2, dtype=torch.bool)
    g = torch.Generator().manual_seed(1)
    feasible = torch.rand(B, H, 40, generator=g) > 0.5
    feasible.scatter_(2, acts[..., None], True)  # the teacher's action is always feasible
    loss = v2_loss(model, boards, pp[:, 0], pp[:, 1], pp, acts, valid, feasible)
    logits = model(boards, pp[:, 0], pp[:, 1], pp, acts)
    manual = F.cross_entropy(torch.where(feasible, logits, NEG)[valid], acts[valid])
    torch.testing.assert_close(loss, manual)
    plain = F.cross_entropy(logits[valid], acts[valid])
    assert loss < plain  # masking removes competitors
    # padded positions: other actions and pieces there change nothing (causal model)
    acts2, pp2 = acts.clone(), pp.clone()
    acts2[~valid] = 0
    pp2[~valid] = 6
    loss2 = v2_loss(model, boards, pp[:, 0], pp[:, 1], pp2, acts2, valid, feasible)
    torch.testing.assert_close(loss, loss2)
    loss.backward()
    assert model.head.weight.grad is not None and torch.isfinite(model.head.weight.grad).all()
    none = v2_loss(model, boards, pp[:, 0], pp[:, 1], pp, acts, torch.zeros_like(valid),
                   feasible)
    assert float(none.detach()) == 0.0


def _windows(seed: int, n_episodes: int, H: int):
    """Windows (start rows, plan pieces, actions, valid) of short random episodes, some of
    which end in a top-out inside a window."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n_episodes):
        rows = np.zeros((1, 20), np.int32)
        rows[0, 8:] = rng.integers(0, 1 << 10, size=12) & 0b1111011111  # a messy stack
        ep_rows, ep_pieces, ep_actions = [], [], []
        for _ in range(30):
            piece = int(rng.integers(7))
            feas = np.flatnonzero(T.valid_mask_rows(rows, np.array([piece]))[0])
            if feas.size == 0:
                break
            a = int(rng.choice(feas))
            ep_rows.append(rows[0].copy())
            ep_pieces.append(piece)
            ep_actions.append(a)
            rows, _, over = T.place_rows(rows, np.array([piece]), np.array([a]))
            if over[0]:
                break
        n = len(ep_actions)
        t = np.arange(n)[:, None] + np.arange(H)[None, :]
        valid = t < n
        tc = np.minimum(t, n - 1)
        out.append((np.array(ep_rows), np.where(valid, np.array(ep_pieces)[tc], 0),
                    np.where(valid, np.array(ep_actions)[tc], 0), valid))
    return [np.concatenate(x) for x in zip(*out, strict=True)]


def _slow_feasibility(rows, pieces, actions, valid):
    n, h = pieces.shape
    out = np.ones((n, h, 40), dtype=bool)
    for i in range(n):
        r = rows[i:i + 1].astype(np.int32)
        for j in range(h):
            if not valid[i, j]:
                break
            out[i, j] = T.valid_mask_rows(r, pieces[i, j:j + 1])[0]
            r, _, over = T.place_rows(r, pieces[i, j:j + 1], actions[i, j:j + 1])
            if over[0]:
                break
    return out


def test_window_feasibility_matches_a_slow_replay():
    rows, pieces, actions, valid = _windows(0, 6, H=8)
    assert (~valid).any()
    got = window_feasibility(rows, pieces, actions, valid, chunk=7)
    np.testing.assert_array_equal(got, _slow_feasibility(rows, pieces, actions, valid))
    assert (~got[valid]).any()  # real masks, not all True
    # the teacher's action is feasible wherever it is valid
    assert np.take_along_axis(got, actions[..., None], 2)[..., 0][valid].all()
    bad = actions.copy()
    i = int(np.flatnonzero(valid[:, 0])[0])
    bad[i, 0] = int(np.flatnonzero(~got[i, 0])[0])
    with pytest.raises(ValueError, match="infeasible"):
        window_feasibility(rows, pieces, bad, valid)


def test_first_action_metrics():
    model = make_model(6, horizon=4, logit_scale=30.0, **SMALL)
    rows, pieces, actions, valid = _windows(1, 4, H=4)
    boards = torch.from_numpy(T.unpack_rows(rows).astype(np.float32))
    p, nxt = torch.from_numpy(pieces[:, 0]), torch.from_numpy(pieces[:, 1])
    feas = window_feasibility(rows, pieces, actions, valid)
    m = first_action_metrics(model, boards, p, nxt, torch.from_numpy(actions), feas,
                             batch_size=16)
    assert m["n"] == len(rows)
    assert 0 <= m["top1"] <= m["top5"] <= m["top10"] <= 1
    assert m["accuracy"] == pytest.approx(m["top1"])
    assert m["accuracy"] >= m["accuracy_unmasked"] - 1e-12
    # the same figures in one default batch: the counts exactly, the mean NLL to float
    # rounding (a CPU's kernels may sum a batch of 16 and one of 31 in another order)
    whole = first_action_metrics(model, boards, p, nxt, torch.from_numpy(actions), None)
    assert whole.pop("nll") == pytest.approx(m.pop("nll"), rel=1e-6)
    assert m == whole
    only = np.zeros((len(rows), 40), dtype=bool)
    only[np.arange(len(rows)), actions[:, 0]] = True
    m1 = first_action_metrics(model, boards, p, nxt, torch.from_numpy(actions[:, 0]), only)
    assert m1["accuracy"] == m1["top1"] == 1.0 and m1["nll"] < 1e-6
    assert not model.training


# ---------------------------------------------------------------------------- Gumbels
def test_truncated_gumbels_keep_order_and_maximum():
    rng = np.random.default_rng(0)
    phi = np.log(rng.dirichlet(np.ones(12), size=5))
    phi[0, 3:] = -np.inf  # children that do not exist
    perturbed = phi + rng.gumbel(size=phi.shape)
    parent = rng.normal(size=5) * 3
    g = truncated_gumbels(parent, perturbed)
    np.testing.assert_array_equal(g.max(axis=1), parent)
    assert np.isneginf(g[0, 3:]).all()
    for i in range(5):
        ok = np.isfinite(perturbed[i])
        np.testing.assert_array_equal(np.argsort(g[i, ok]), np.argsort(perturbed[i, ok]))
    z = perturbed.max(axis=1, keepdims=True)  # the naive formula, where it is safe
    naive = -np.log(np.exp(-parent[:, None]) - np.exp(-z) + np.exp(-perturbed))
    fin = np.isfinite(perturbed)
    np.testing.assert_allclose(g[fin], naive[fin], rtol=1e-9, atol=1e-9)
    np.testing.assert_array_equal(top_k_stable(np.array([1.0, 3.0, 3.0, -np.inf, 2.0]), 9),
                                  [1, 2, 4, 0])


# ---------------------------------------------------------------------------- the sampler
def _futures(rng, M, H):
    return rng.integers(7, size=(M, max(H, 1)))


def test_plans_are_distinct_legal_and_simulated_right():
    """Every sampled action is feasible (masked) and the leaves are the engine's replay."""
    model = make_model(7, **SMALL)
    rng = np.random.default_rng(1)
    for b, rows in enumerate(boards_for_tests()):
        for H, K in ((1, 16), (2, 64), (4, 64), (8, 16)):
            M = 3
            c, n = int(rng.integers(7)), int(rng.integers(7))
            fut = _futures(rng, M, H)
            plans = sample_plans_v2(model, rows, c, n, K, H, 1.0, np.random.default_rng(b),
                                    fut)
            L = min(H, 2)
            ex = np.flatnonzero(plans.exists)
            assert ex.size and plans.exists[: ex.size].all()  # existing slots come first
            prefixes = {tuple(a) for a in plans.actions[ex, :L]}
            assert len(prefixes) == ex.size
            assert (plans.usable == plans.exists).all()
            assert np.all(np.diff(plans.prefix_gumbel[ex]) <= 0)
            assert 0.0 <= plans.masked_fraction < 1.0
            np.testing.assert_array_equal(plans.actions, plans.future_actions[:, 0])
            if b < 3:  # boards with room: the tails ran to the end
                assert (plans.future_actions[ex] >= 0).all(-1).any()
            for k in ex:
                for m in range(M):
                    seq = np.concatenate([[c, n], fut[m]])
                    got = replay(rows, seq, plans.future_actions[k, m])
                    r, lines, dead, legal, _ = got
                    assert legal
                    np.testing.assert_array_equal(plans.leaf_rows[k, m], r[0])
                    assert plans.leaf_lines[k, m] == lines and plans.leaf_dead[k, m] == dead
                r, lines, _, _, _ = replay(rows, np.array([c, n]), plans.actions[k, :L])
                np.testing.assert_array_equal(plans.prefix_rows[k], r[0])
                assert plans.prefix_lines[k] == lines


def test_masked_actions_are_always_feasible_on_many_boards():
    model = make_model(15, **SMALL)
    rng = np.random.default_rng(6)
    boards = [b for s in range(4) for b in play(np.random.default_rng(10 + s), 80)[::8]]
    boards += [stack(top) for top in range(4, 13)]
    assert len(boards) >= 30
    for i, rows in enumerate(boards):
        c, n = (int(x) for x in rng.integers(7, size=2))
        fut = _futures(rng, 2, 4)
        plans = sample_plans_v2(model, rows, c, n, 16, 4, 2.0, np.random.default_rng(i), fut)
        assert plans.usable[plans.exists].all()
        for k in np.flatnonzero(plans.exists):
            for m in range(2):
                seq = np.concatenate([[c, n], fut[m]])
                assert replay(rows, seq, plans.future_actions[k, m])[3]


def test_plans_stop_only_when_the_game_ends(monkeypatch):
    """Positions -1 only after a death; a live plan has all H actions. Stopped rows left
    in the model's batch or dropped from it (``COMPACT``) give the same plans."""
    model = make_model(8, **SMALL)
    rng = np.random.default_rng(2)
    rows = stack(8)  # about half the plans die
    fut = _futures(rng, 2, 8)
    runs = {}
    for compact in (0.0, causal_sampler.COMPACT, 1.01):  # never, by default, at every death
        monkeypatch.setattr(causal_sampler, "COMPACT", compact)
        runs[compact] = sample_plans_v2(model, rows, 2, 6, 64, 8, 1.0,
                                        np.random.default_rng(0), fut, keep_logits=True)
    plans = runs[0.0]
    full = (plans.future_actions >= 0).all(-1)
    ex = plans.exists[:, None]
    assert (full | plans.leaf_dead)[np.broadcast_to(ex, full.shape)].all()
    assert plans.leaf_dead.any() and full.any()
    assert runs[0.0].forward_rows > runs[1.01].forward_rows
    for other in runs.values():
        for name in ("future_actions", "leaf_rows", "leaf_lines", "leaf_dead", "exists"):
            np.testing.assert_array_equal(getattr(other, name), getattr(plans, name))
        np.testing.assert_allclose(other.logits, plans.logits, atol=1e-5, rtol=0)


def test_K_beyond_the_distinct_prefixes():
    model = make_model(9, **SMALL)
    rows = boards_for_tests()[2]
    c, n = 6, 1
    feas_c = np.flatnonzero(T.valid_mask_rows(rows, np.array([c]))[0])
    # H = 1: one slot per feasible action
    p1 = sample_plans_v2(model, rows, c, n, 64, 1, 1.0, np.random.default_rng(0),
                         np.zeros((2, 1), np.int64))
    assert p1.exists.sum() == feas_c.size
    assert sorted(p1.actions[p1.exists, 0]) == sorted(feas_c)
    # H = 2: every feasible pair (a complete beam counts once)
    after, _, over = T.place_rows(np.repeat(rows, feas_c.size, 0), np.full(feas_c.size, c),
                                  feas_c)
    feas_n = T.valid_mask_rows(after, np.full(feas_c.size, n))
    alive = ~over & feas_n.any(1)
    expected = int(np.where(alive, feas_n.sum(1), 1).sum())
    K = expected + 500
    p2 = sample_plans_v2(model, rows, c, n, K, 2, 1.0, np.random.default_rng(0),
                         np.zeros((2, 2), np.int64))
    assert p2.exists.sum() == expected
    pairs = {tuple(a) for a in p2.actions[p2.exists]}
    assert len(pairs) == expected
    rest = ~p2.exists
    assert (p2.actions[rest] == -1).all() and not p2.usable[rest].any()
    assert np.isneginf(p2.prefix_gumbel[rest]).all()


def test_sampling_is_reproducible():
    model = make_model(10, **SMALL)
    rows = boards_for_tests()[1]
    fut = _futures(np.random.default_rng(3), 2, 6)
    runs = [sample_plans_v2(model, rows, 3, 4, 32, 6, 0.7, np.random.default_rng(s), fut,
                            keep_logits=True) for s in (5, 5, 6)]
    a, b, c = runs
    for name in a.__dataclass_fields__:
        x, y = getattr(a, name), getattr(b, name)
        if isinstance(x, np.ndarray):
            np.testing.assert_array_equal(x, y, err_msg=name)
        else:
            assert x == y, name
    assert not np.array_equal(a.actions, c.actions)


def _first_action_frequencies(model, rows, c, n, K, H, tau, seeds):
    fut = np.zeros((1, max(H, 1)), np.int64)
    counts = np.zeros(40)
    for s in range(seeds):
        p = sample_plans_v2(model, rows, c, n, K, H, tau, np.random.default_rng(s), fut)
        counts[p.actions[0, 0]] += 1
    return counts / seeds


def test_the_best_prefix_is_a_sample_of_the_model():
    """With K = 1 the first action is distributed as softmax(masked logits / tau); with
    more beams and steps the best candidate descends from the best first beam, with its
    G (what correctly truncated Gumbels guarantee), so it is the same sample."""
    model = make_model(11, logit_scale=40.0, **SMALL)
    rows = boards_for_tests()[2]
    c, n, tau = 5, 2, 1.5
    cache, l1 = model.start_first(rows, c, n)
    feas = T.valid_mask_rows(rows, np.array([c]))
    p = np.exp(log_probs(l1.numpy(), feas, tau)[0])
    assert 0.2 < p.max() < 0.5  # a peaked, non-trivial distribution
    freq = _first_action_frequencies(model, rows, c, n, 1, 1, tau, 1200)
    assert 0.5 * np.abs(freq - p).sum() < 0.05
    fut = np.zeros((2, 4), np.int64)
    for s in range(30):
        one = sample_plans_v2(model, rows, c, n, 1, 1, tau, np.random.default_rng(s), fut)
        for K, H in ((6, 2), (16, 4)):
            many = sample_plans_v2(model, rows, c, n, K, H, tau, np.random.default_rng(s), fut)
            assert many.actions[0, 0] == one.actions[0, 0]
            assert many.prefix_gumbel[0] == one.prefix_gumbel[0]


def test_cached_logits_in_the_sampler_equal_the_full_forward():
    model = make_model(12)
    rows = boards_for_tests()[2]
    c, n, H, M = 1, 5, 8, 2
    fut = _futures(np.random.default_rng(4), M, H)
    plans = sample_plans_v2(model, rows, c, n, 8, H, 1.0, np.random.default_rng(0), fut,
                            keep_logits=True)
    ex = np.flatnonzero(plans.exists)
    k, m = np.repeat(ex, M), np.tile(np.arange(M), ex.size)
    seq = np.concatenate([np.full((M, 2), [c, n]), fut], 1)[m, :H]
    acts = np.maximum(plans.future_actions[k, m], 0)
    b = k.size
    board = torch.from_numpy(T.unpack_rows(rows).astype(np.float32)).expand(b, -1, -1)
    with torch.no_grad():
        full = model(board, torch.full((b,), c), torch.full((b,), n), torch.from_numpy(seq),
                     torch.from_numpy(acts)).numpy()
    cached = plans.logits[k, m]
    ran = ~np.isnan(cached)
    assert ran[:, :, 0].all() and ran.sum() > b * 40 * 3
    np.testing.assert_allclose(cached[ran], full[ran], atol=1e-5, rtol=0)


def test_unmasked_sampling_marks_infeasible_plans_unusable():
    model = make_model(13, **SMALL)
    rng = np.random.default_rng(5)
    seen_unusable = False
    for b, rows in enumerate(boards_for_tests()[2:]):
        fut = _futures(rng, 2, 4)
        c, n = int(rng.integers(7)), int(rng.integers(7))
        plans = sample_plans_v2(model, rows, c, n, 32, 4, 1.0, np.random.default_rng(b), fut,
                                masked=False)
        assert plans.masked_fraction == 0.0
        for k in np.flatnonzero(plans.exists):
            ok = []
            for m in range(2):
                seq = np.concatenate([[c, n], fut[m]])
                r, lines, dead, legal, _ = replay(rows, seq, plans.future_actions[k, m])
                assert plans.leaf_usable[k, m] == legal
                ok.append(legal)
                if legal:
                    np.testing.assert_array_equal(plans.leaf_rows[k, m], r[0])
                    assert plans.leaf_lines[k, m] == lines and plans.leaf_dead[k, m] == dead
            assert plans.usable[k] == all(ok)
        seen_unusable |= bool((plans.exists & ~plans.usable).any())
    assert seen_unusable


def test_leaf_pieces_and_bad_arguments():
    model = make_model(14, horizon=4, **SMALL)
    rows = np.zeros((1, 20), np.int32)
    fut = np.array([[1, 2, 3, 4], [5, 6, 0, 1]])
    p = sample_plans_v2(model, rows, 0, 1, 4, 4, 1.0, np.random.default_rng(0), fut)
    np.testing.assert_array_equal(p.leaf_pieces, fut[:, 2:4])
    p = sample_plans_v2(model, rows, 0, 1, 4, 1, 1.0, np.random.default_rng(0), fut[:, :1])
    np.testing.assert_array_equal(p.leaf_pieces, [[1, 1], [1, 5]])
    p = sample_plans_v2(model, rows, 0, 1, 4, 4, 1.0, np.random.default_rng(0), fut[:, :2])
    assert (p.leaf_pieces == -1).all()
    rng = np.random.default_rng(0)
    for kw, msg in (({"H": 5}, "horizon"), ({"K": 0}, "K"), ({"tau": 0.0}, "tau"),
                    ({"futures": np.zeros((2, 1), np.int64)}, "futures"),
                    ({"futures": np.full((1, 4), 7)}, "pieces")):
        args = {"K": 4, "H": 4, "tau": 1.0, "futures": fut} | kw
        with pytest.raises(ValueError, match=msg):
            sample_plans_v2(model, rows, 0, 1, args["K"], args["H"], args["tau"], rng,
                            args["futures"])
    full = np.full((1, 20), T.FULL_ROW, np.int32)  # no feasible action at all
    p = sample_plans_v2(model, full, 0, 1, 4, 4, 1.0, rng, fut)
    assert not p.exists.any() and p.forward_calls == 0
