"""The planner's speed paths: what they compute, never how fast.

* default mode (fp32 eager) is the reference: the de-duplicated passes give exactly
  the logits of a plain implementation (bit for bit), and the logits and sampled
  actions of a straightforward full-batch forward;
* the fast modes (bf16, compiled) are options: they run, stay close to fp32, sample
  only feasible actions under the mask, and fall back to eager (with one warning)
  when compiling fails.

One tiny real compile (one graph, one decision) runs in the normal suite; the longer
compiled-mode check is marked ``slow`` (deselect it with ``-m "not slow"``).
"""

from __future__ import annotations

import os
import shutil

import numpy as np
import pytest
import torch

from difftetris_cli.errors import UserError
from difftetris_cli.game import engine as T
from difftetris_cli.planning.base import PlanState
from difftetris_cli.planning.maskgit import inference as I
from difftetris_cli.planning.maskgit import planner as D
from difftetris_cli.planning.maskgit.inference import inference_model
from difftetris_cli.planning.maskgit.model import ROT_MASK, X_MASK, DenoiserConfig, PlanDenoiser

SMALL = DenoiserConfig(horizon=6, d_model=32, n_layers=2, n_heads=2, d_ff=64, conv_channels=4)


pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def model(peaked_maskgit):
    return peaked_maskgit



def a_state(seed: int = 3, placements: int = 12) -> PlanState:
    rng = np.random.default_rng(seed)
    rows = np.zeros((1, T.ROWS), dtype=np.int32)
    for _ in range(placements):
        p = int(rng.integers(7))
        feas = np.flatnonzero(T.valid_mask_rows(rows, np.array([p]))[0])
        new, _, over = T.place_rows(rows, np.array([p]), np.array([rng.choice(feas)]))
        if over[0]:
            break
        rows = new
    return PlanState(rows, int(rng.integers(7)), int(rng.integers(7)))


def token_rows(B: int, H: int, n_known: int | None, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """``(actions, known)`` with many repeated rows: few distinct prefixes."""
    rng = np.random.default_rng(seed)
    actions = rng.integers(3, size=(B, H)) * 13 % 40  # 3 values per position: repeats
    if n_known is None:
        known = rng.random((B, H)) < 0.5
    else:
        known = np.zeros((B, H), dtype=bool)
        known[:, :n_known] = True
    return actions.astype(np.int64), known


# ---------------------------------------------------------------------------- references
@torch.inference_mode()
def plain_logits(model: PlanDenoiser, cond: torch.Tensor, actions: np.ndarray,
                 known: np.ndarray, position: int | None) -> tuple[np.ndarray, np.ndarray]:
    """The plain implementation: np.unique(axis=0) over rows with -1 for [MASK],
    ``encode`` on every position, then the position, then the heads."""
    key = np.where(known, actions, -1)
    uniq, inverse = np.unique(key, axis=0, return_inverse=True)
    inverse = inverse.reshape(-1)
    rot = torch.from_numpy(np.where(uniq >= 0, uniq // 10, ROT_MASK))
    xs = torch.from_numpy(np.where(uniq >= 0, uniq % 10, X_MASK))
    b, h = rot.shape
    act = model.rot_emb(rot) + model.x_emb(xs)
    seq = torch.cat([cond.expand(b, -1).unsqueeze(1), act], dim=1) + model.pos_emb[: h + 1]
    for blk in model.blocks:
        seq = blk(seq)
    z = model.ln_f(seq[:, 1:])
    if position is not None:
        z = z[:, position]
    return model.rot_head(z).numpy()[inverse], model.x_head(z).numpy()[inverse]


@torch.inference_mode()
def full_batch_logits(model: PlanDenoiser, state: PlanState, actions: np.ndarray,
                      known: np.ndarray, position: int | None) -> tuple[np.ndarray, np.ndarray]:
    """The straightforward way: ``model.forward`` on every row, board repeated B times."""
    B = len(actions)
    board = torch.from_numpy(T.unpack_rows(np.repeat(state.rows, B, axis=0)).astype(np.float32))
    rot = torch.from_numpy(np.where(known, actions // 10, ROT_MASK))
    xs = torch.from_numpy(np.where(known, actions % 10, X_MASK))
    l_rot, l_x = model(board, torch.full((B,), state.piece), torch.full((B,), state.next_piece),
                       rot, xs)
    if position is not None:
        l_rot, l_x = l_rot[:, position], l_x[:, position]
    return l_rot.numpy(), l_x.numpy()


def reference_sample_masked(model: PlanDenoiser, state: PlanState, K: int, H: int,
                            rng: np.random.Generator, pieces: np.ndarray) -> np.ndarray:
    """DESIGN §5 ``mask`` written plainly: a full-batch forward of every live candidate
    at every step (no de-duplication, no broadcast condition), ``(K, H)`` actions."""
    rows = np.repeat(state.rows, K, axis=0)
    actions = np.zeros((K, H), dtype=np.int64)
    known = np.zeros((K, H), dtype=bool)
    feas = np.repeat(T.valid_mask_rows(state.rows, pieces[:1]), K, axis=0)
    dead = ~feas.any(axis=1)
    for h in range(H):
        live = np.flatnonzero(~dead)
        if live.size == 0:
            break
        l_rot, l_x = full_batch_logits(model, state, actions[live], known[live], h)
        joint = (l_rot[:, :, None] + l_x[:, None, :]).reshape(live.size, 40)
        a = D.sample_categorical(np.where(feas[live], joint, D.NEG), rng.random(live.size))
        new_rows, _, over = T.place_rows(rows[live], np.full(live.size, pieces[h]), a)
        rows[live] = new_rows
        actions[live, h] = a
        known[live, h] = True
        nxt = T.valid_mask_rows(new_rows, np.full(live.size, pieces[h + 1]))
        feas[live] = nxt
        dead[live] = over | ~nxt.any(axis=1)
    return actions


# ---------------------------------------------------------------------------- default mode
@pytest.mark.parametrize("position", [0, 3, None])
@pytest.mark.parametrize("B", [1, 5, 64])
def test_default_mode_is_bit_identical_to_the_plain_implementation(model, position, B):
    runner = I.DenoiserRunner(model)
    state = a_state()
    cond = runner.condition(state.rows, state.piece, state.next_piece)
    for seed in range(3):
        n_known = None if position is None else position
        actions, known = token_rows(B, SMALL.horizon, n_known, seed)
        got = runner.logits(cond, actions, known, position)
        want = plain_logits(model, cond, actions, known, position)
        np.testing.assert_array_equal(got[0], want[0])
        np.testing.assert_array_equal(got[1], want[1])


def test_packed_keys_keep_the_row_order_of_unique_axis0():
    """Same distinct rows, same order, same inverse as ``np.unique(axis=0)`` with -1."""
    rng = np.random.default_rng(0)
    for H in (1, 4, 8, I.MAX_KEY_H):
        actions = rng.integers(40, size=(300, H))
        actions[::3] = actions[0]  # repeats
        known = rng.random((300, H)) < 0.6
        digits = np.where(known, actions + 1, 0)
        powers = I.KEY_BASE ** np.arange(H - 1, -1, -1, dtype=np.int64)
        _, first, inverse = np.unique(digits @ powers, return_index=True, return_inverse=True)
        ref, ref_inv = np.unique(np.where(known, actions, -1), axis=0, return_inverse=True)
        np.testing.assert_array_equal(np.where(digits[first] > 0, digits[first] - 1, -1), ref)
        np.testing.assert_array_equal(inverse.reshape(-1), ref_inv.reshape(-1))
    assert I.KEY_BASE ** I.MAX_KEY_H < 2 ** 63 <= I.KEY_BASE ** (I.MAX_KEY_H + 1)


def test_default_mode_matches_a_full_batch_forward(model):
    """De-duplication and the broadcast condition change nothing but the cost."""
    runner = I.DenoiserRunner(model)
    state = a_state(seed=4)
    cond = runner.condition(state.rows, state.piece, state.next_piece)
    for position in (0, 2, 5, None):
        actions, known = token_rows(40, SMALL.horizon,
                                    None if position is None else position, seed=position or 9)
        got = runner.logits(cond, actions, known, position)
        want = full_batch_logits(model, state, actions, known, position)
        np.testing.assert_allclose(got[0], want[0], rtol=0, atol=1e-5)
        np.testing.assert_allclose(got[1], want[1], rtol=0, atol=1e-5)
    assert runner.forward_rows < runner.forward_calls * 40  # rows were shared


def test_default_sampler_matches_the_plain_sampler(model):
    """The same draws give the same K x H actions as the straightforward sampler."""
    runner = I.DenoiserRunner(model)
    K, H = 24, 5
    for seed in range(3):
        state = a_state(seed=seed + 10, placements=6 + 4 * seed)
        pieces = np.array([state.piece, state.next_piece, 1, 4, 2, 6, 0], dtype=np.int64)
        got = D.sample_masked(runner, state, K, H, 1.0, np.random.default_rng(seed), pieces)
        want = reference_sample_masked(model, state, K, H, np.random.default_rng(seed), pieces)
        np.testing.assert_array_equal(got.actions, want)


def test_long_rows_fall_back_to_unique_axis0():
    """Rows longer than an int64 key holds still de-duplicate (and the same way)."""
    torch.manual_seed(1)
    H = I.MAX_KEY_H + 1
    m = PlanDenoiser(DenoiserConfig(horizon=H, d_model=16, n_layers=1, n_heads=2, d_ff=32,
                                    conv_channels=4)).eval()
    runner = I.DenoiserRunner(m)
    state = a_state()
    cond = runner.condition(state.rows, state.piece, state.next_piece)
    actions, known = token_rows(20, H, 4, seed=2)
    got = runner.logits(cond, actions, known, 4)
    want = plain_logits(m, cond, actions, known, 4)
    np.testing.assert_array_equal(got[0], want[0])
    np.testing.assert_array_equal(got[1], want[1])


def test_encode_at_is_encode_at_one_position(model):
    """The fast modes' last-layer shortcut computes the same function (fp32, 1e-5)."""
    cond = torch.randn(1, SMALL.d_model)
    actions, known = token_rows(16, SMALL.horizon, None, seed=5)
    rot = torch.from_numpy(np.where(known, actions // 10, ROT_MASK))
    xs = torch.from_numpy(np.where(known, actions % 10, X_MASK))
    with torch.inference_mode():
        full = model.encode(cond, rot, xs)
        for h in range(SMALL.horizon):
            at = model.encode_at(cond, rot, xs, torch.tensor([h]))
            torch.testing.assert_close(at, full[:, h], rtol=0, atol=1e-5)


def test_planner_options_and_from_config_defaults(model, tmp_path):
    from difftetris_cli.benchmarking.bench import BenchConfig
    from difftetris_cli.evaluation.config import EvalConfig, build_planner
    from difftetris_cli.planning.maskgit.model import save_denoiser

    with pytest.raises(UserError, match="precision"):
        D.DiffusionPlanner(model, K=4, H=2, precision="fp16")
    path = tmp_path / "m.safetensors"
    save_denoiser(model, path, {}, None)
    # a stored config from before the speed options: neither field
    old = EvalConfig.from_dict({"denoiser": str(path), "rerank": "heuristic", "K": 4, "H": 2,
                                "S": 2, "tau": 1.0, "constraint": "mask", "alpha": 0.05,
                                "death_penalty": 100.0, "oracle_pieces": False})
    p = build_planner(old)
    assert p.runner.precision == "fp32" and not p.runner.compiled
    assert (p.K, p.H, p.S, p.death_penalty) == (4, 2, 2, 100.0)
    new = EvalConfig.from_dict({**old.to_dict(), "precision": "bf16"})
    assert build_planner(new).runner.precision == "bf16"
    # eval and bench share the planner's fields and defaults, except bench's H=8
    shared = EvalConfig().planner_options()
    assert {**shared, "H": 8} == BenchConfig().planner_options()
    assert set(shared) == {"K", "H", "tau", "constraint", "rerank", "alpha", "death_penalty"}
    # each architecture's own options have one default, in eval and bench alike
    for name in ("S", "precision", "compile", "futures", "gamma", "tail"):
        assert getattr(EvalConfig(), name) == getattr(BenchConfig(), name)


# ---------------------------------------------------------------------------- fast modes
def test_bf16_runs_close_to_fp32_and_samples_only_feasible_actions(model):
    bf = I.DenoiserRunner(model, precision="bf16")
    ref = I.DenoiserRunner(model)
    assert bf.net is not model and bf.dtype == torch.bfloat16
    assert next(model.parameters()).dtype == torch.float32  # the model is not touched
    state = a_state(seed=7)
    actions, known = token_rows(32, SMALL.horizon, 2, seed=3)
    got = bf.logits(bf.condition(state.rows, state.piece, state.next_piece), actions, known, 2)
    want = ref.logits(ref.condition(state.rows, state.piece, state.next_piece), actions, known, 2)
    assert got[0].dtype == np.float32
    scale = max(np.abs(want[0]).max(), np.abs(want[1]).max())
    assert np.abs(got[0] - want[0]).max() < 0.05 * scale
    assert np.abs(got[1] - want[1]).max() < 0.05 * scale
    planner = D.DiffusionPlanner(model, K=32, H=5, precision="bf16")
    for i in range(4):
        s = a_state(seed=20 + i, placements=10 + 5 * i)
        planner.start_episode(0, i)
        cands = planner.sample(s)
        for k in range(32):  # replay every candidate: each action feasible on its board
            rows = s.rows
            for h in range(5):
                feas = T.valid_mask_rows(rows, cands.pieces[h:h + 1])[0]
                if not feas.any():
                    assert cands.dead[k]
                    break
                assert feas[cands.actions[k, h]]
                rows, _, over = T.place_rows(rows, cands.pieces[h:h + 1],
                                             cands.actions[k, h:h + 1])
                if over[0]:
                    assert cands.dead[k]
                    break
        d = planner.plan(s)
        assert T.valid_mask_rows(s.rows, np.array([s.piece]))[0, d.action]


def test_bf16_maskgit_runs(model):
    planner = D.DiffusionPlanner(model, K=16, H=4, S=4, constraint="none", precision="bf16")
    planner.start_episode(0, 0)
    d = planner.plan(a_state())
    assert d.rollout_scores.shape == (16,) and 0 <= d.action < 40


def test_inference_copies_are_shared_and_refreshed(model):
    a = I.DenoiserRunner(model, precision="bf16")
    b = I.DenoiserRunner(model, precision="bf16")
    assert a.net is b.net  # one copy per model and mode
    m = PlanDenoiser(SMALL).eval()
    c = I.DenoiserRunner(m, precision="bf16")
    with torch.no_grad():
        m.rot_head.bias.add_(1.0)  # modified in place: the copy must not be stale
    d = I.DenoiserRunner(m, precision="bf16")
    assert d.net is not c.net
    torch.testing.assert_close(d.net.rot_head.bias, m.rot_head.bias)


def test_bucket_sizes():
    assert [I.bucket_size(n, (1, 8, 16, 32, 64)) for n in (1, 2, 8, 9, 33, 64, 65, 130)] == \
        [1, 8, 8, 16, 64, 64, 128, 192]
    assert [I.bucket_size(n) for n in (5, 16, 17, 33, 48, 49, 64, 65)] == \
        [16, 16, 32, 48, 48, 64, 64, 128]


def test_compile_failure_falls_back_to_eager_with_one_warning(model, capsys, monkeypatch):
    """A missing toolchain (or any compiler error) surfaces at the first call of a graph:
    one warning line, then eager, with the eager results."""
    torch.manual_seed(3)
    m = PlanDenoiser(SMALL).eval()

    class Broken(torch.nn.Module):
        def forward(self, *args):
            raise RuntimeError("InvalidCxxCompiler: No working C++ compiler found\nmore")

    def no_compile(module, **kwargs):
        return Broken()

    monkeypatch.setattr(torch, "compile", no_compile)
    capsys.readouterr()
    planner = D.DiffusionPlanner(m, K=16, H=3, precision="fp32", compile=True)
    planner.prepare()
    err = capsys.readouterr().err
    assert err.count("Warning:") == 1 and "InvalidCxxCompiler" in err
    assert not planner.runner.compiled
    eager = D.DiffusionPlanner(m, K=16, H=3)
    for i in range(2):
        planner.start_episode(0, i)
        eager.start_episode(0, i)
        s = a_state(seed=i)
        assert planner.plan(s).action == eager.plan(s).action
    # a later planner of the same model goes eager at once, without warning again
    again = D.DiffusionPlanner(m, K=16, H=3, compile=True)
    again.prepare()
    assert not again.runner.compiled and "Warning" not in capsys.readouterr().err


def test_padding_rows_do_not_change_real_rows(model):
    """The compiled path pads unique rows with [MASK] rows up to a bucket; rows never
    interact, so the real rows' logits do not depend on what fills the bucket (checked
    here on the eager forward through the same padding code)."""
    net = inference_model(model, "bf16")
    comp = I.CompiledDenoiser.__new__(I.CompiledDenoiser)
    comp.fns = {True: I._AtPosition(net), False: I._AllPositions(net)}
    comp.warm, comp.failed, comp.compile_s = set(), False, 0.0
    comp.inductor_config = torch._inductor.config
    comp.dynamo_config = torch._dynamo.config
    cond = torch.randn(1, SMALL.d_model, dtype=torch.bfloat16)
    actions, known = token_rows(5, SMALL.horizon, 3, seed=1)
    rot = torch.from_numpy(np.where(known, actions // 10, ROT_MASK))
    xs = torch.from_numpy(np.where(known, actions % 10, X_MASK))
    with torch.inference_mode():
        padded = comp(cond, rot, xs, 3, (8,))
        other = comp(cond, torch.cat([rot, rot[:3]]), torch.cat([xs, xs[:3]]), 3, (8,))
    assert padded[0].shape == (5, 4) and padded[1].shape == (5, 10)
    torch.testing.assert_close(padded[0], other[0][:5], rtol=0, atol=0)
    torch.testing.assert_close(padded[1], other[1][:5], rtol=0, atol=0)


class CompiledSpy:
    """Wraps a runner's compiled forwards and records each call: rows, whether it ran."""

    def __init__(self, inner):
        self.inner, self.calls = inner, []

    def __getattr__(self, name):  # failed, compile_s, ...: the wrapped object's
        return getattr(self.inner, name)

    def __call__(self, cond, rot, xs, position, buckets):
        out = self.inner(cond, rot, xs, position, buckets)
        self.calls.append((len(rot), out is not None))
        return out


def has_cxx() -> bool:
    """A C++ compiler inductor can use (it reads $CXX, else looks for g++ / clang++)."""
    return any(shutil.which(c) for c in (os.environ.get("CXX", ""), "g++", "c++", "clang++")
               if c)


def test_compiled_planner_makes_one_decision(capsys):
    """``compile=True`` for real, as small as it gets: K = 16 (the smallest bucket, one
    graph), H = 2, the masked sampler's one-position forward, one decision. With a C++
    compiler present the planner must report ``compiled``, the decision's wide pass must
    have run through the graph, and the graph's logits must match eager fp32; without one,
    it must say so (one warning) and report eager."""
    torch.manual_seed(0)
    m = PlanDenoiser(DenoiserConfig(horizon=2, d_model=16, n_layers=1, n_heads=2, d_ff=32,
                                    conv_channels=4)).eval()
    planner = D.DiffusionPlanner(m, K=16, H=2, compile=True)
    capsys.readouterr()
    spy = planner.runner._compiled = CompiledSpy(planner.runner._compiled)
    state = a_state()
    planner.start_episode(0, 0)
    d = planner.plan(state)
    err = capsys.readouterr().err
    assert T.valid_mask_rows(state.rows, np.array([state.piece]))[0, d.action]
    assert d.n_usable == 16 and np.isfinite(d.rollout_scores).all()
    if not has_cxx():
        assert err.count("Warning:") == 1 and "--compile" in err
        assert not planner.runner.compiled
        return
    assert "Warning" not in err, err
    assert planner.runner.compiled and planner.runner.compile_s > 0
    wide = [ok for n, ok in spy.calls if n > I.REFERENCE_ROWS]
    assert wide and all(wide), spy.calls  # the warm-up and the decision's wide pass ran
    # the compiled graph against eager fp32, on a wide pass of the same shape
    cond = planner.runner.condition(state.rows, state.piece, state.next_piece)
    actions, known = token_rows(13, 2, 1, seed=0)
    actions[:, 0] = np.arange(13)  # 13 distinct rows: more than the eager reference's 8
    rot = torch.from_numpy(np.where(known, actions // 10, ROT_MASK))
    xs = torch.from_numpy(np.where(known, actions % 10, X_MASK))
    n_calls = len(spy.calls)
    with torch.inference_mode():
        fast = planner.runner.forward(cond, rot, xs, 1)
        eager = I.DenoiserRunner(m).forward(cond, rot, xs, 1)
    assert spy.calls[n_calls:] == [(13, True)]  # the same graph, no recompile
    np.testing.assert_allclose(fast[0].numpy(), eager[0].numpy(), atol=1e-4)
    np.testing.assert_allclose(fast[1].numpy(), eager[1].numpy(), atol=1e-4)


@pytest.mark.slow
def test_compiled_mode_runs_and_padding_is_exact():
    """Real compile: the real rows' logits do not depend on what fills the bucket (bit
    for bit: same graph, same row positions), and are close to eager fp32."""
    torch.manual_seed(0)
    m = PlanDenoiser(DenoiserConfig(horizon=3, d_model=16, n_layers=1, n_heads=2, d_ff=32,
                                    conv_channels=4)).eval()
    runner = I.DenoiserRunner(m, compile=True, buckets=(8,))
    state = a_state()
    cond = runner.condition(state.rows, state.piece, state.next_piece)
    actions, known = token_rows(5, 3, 1, seed=0)
    rot = torch.from_numpy(np.where(known, actions // 10, ROT_MASK))
    xs = torch.from_numpy(np.where(known, actions % 10, X_MASK))
    with torch.inference_mode():
        padded = runner._compiled(cond, rot, xs, 1, (8,))  # 3 [MASK] rows appended
        other = runner._compiled(cond, torch.cat([rot, rot[:3] % 4]),
                                 torch.cat([xs, (xs[:3] + 1) % 10]), 1, (8,))
    np.testing.assert_array_equal(padded[0].numpy(), other[0][:5].numpy())
    np.testing.assert_array_equal(padded[1].numpy(), other[1][:5].numpy())
    ref = I.DenoiserRunner(m).logits(cond, actions, known, 1)
    np.testing.assert_allclose(padded[0].numpy(), ref[0], atol=1e-4)
    np.testing.assert_allclose(padded[1].numpy(), ref[1], atol=1e-4)
    assert runner.compiled


def test_compiled_graphs_are_prepared_before_decisions_and_per_thread_count(model):
    """``prepare`` (and the first ``plan``) compiles every bucket up front, once per torch
    thread count: eval builds the planner, then sets --threads."""
    planner = D.DiffusionPlanner(model, K=16, H=3)
    calls: list[tuple[int, int]] = []

    class Recorder:
        failed, compile_s = False, 0.0

        def __call__(self, cond, rot, xs, position, buckets):
            calls.append((I.bucket_size(len(rot), buckets), torch.get_num_threads()))
            return None  # "not compiled": the runner computes it eager

    planner.runner._compiled = Recorder()
    s = a_state()
    planner.start_episode(0, 0)
    planner.plan(s)
    warm = [c for c in calls if c[0] == 16]
    assert warm and warm[0] == (16, 1)
    n = len(calls)
    planner.prepare()
    assert len(calls) == n  # nothing compiled twice
    torch.set_num_threads(2)
    planner.prepare()
    assert calls[n:] == [(16, 2)]
