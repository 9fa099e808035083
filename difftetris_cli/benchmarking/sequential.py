"""The paper's sampler, one candidate at a time: the reference ``bench`` compares the
batched planner with (the same model and options, K x H passes of batch 1)."""

from __future__ import annotations

import time

import numpy as np
import torch

from ..game import engine as T
from ..game import seeds
from ..planning.base import Decision, PlanState, decision_regret
from ..planning.maskgit import planner as D
from ..planning.maskgit.model import ROT_MASK, X_MASK, PlanDenoiser


class SequentialReference:
    """The paper's sampler, one candidate at a time (a reference for ``bench`` only).

    For each candidate k and each horizon step h: one forward pass of batch 1 that
    rebuilds the board tensor and the condition token (as the paper's code does),
    its logits masked with that candidate's own board, a sample, a batch-1
    simulation. Candidates are then scored one at a time (rollout score, critic)
    and reranked with ``maskgit.planner.rerank``. Under ``--constraint none`` each
    candidate is decoded by MaskGIT on its own (S passes of batch 1) and
    simulated on its own. The decisions are not those of the batched planner
    (the random draws differ); only the cost is compared.
    """

    def __init__(self, model: PlanDenoiser, K: int, H: int, S: int = 8, tau: float = 1.0,
                 constraint: str = "mask", rerank: str = "heuristic", alpha: float = 0.05,
                 death_penalty: float = T.DEFAULT_DEATH_PENALTY, critic=None):
        self.model = model.eval()
        self.K, self.H, self.S, self.tau = K, H, S, tau
        self.constraint, self.rerank_mode, self.alpha = constraint, rerank, alpha
        self.death_penalty, self.critic = death_penalty, critic
        self.rng = np.random.default_rng(0)

    def start_episode(self, seed: int, episode: int) -> None:
        self.rng = np.random.default_rng([int(seed), int(episode), seeds.SEQUENTIAL_REFERENCE])

    @torch.inference_mode()
    def _pass(self, state: PlanState, actions: np.ndarray, known: np.ndarray,
              position: int | None) -> tuple[np.ndarray, np.ndarray]:
        """One batch-1 forward pass, everything rebuilt: ``(1,4)``/``(1,10)`` logits at
        ``position``, or ``(1,H,4)``/``(1,H,10)`` at every position."""
        dev = self.model.pos_emb.device  # the model's device; the logits come back to numpy
        board = torch.from_numpy(T.unpack_rows(state.rows).astype(np.float32)).to(dev)
        cond = self.model.condition(board, torch.tensor([state.piece], device=dev),
                                    torch.tensor([state.next_piece], device=dev))
        rot = torch.from_numpy(np.where(known, actions // 10, ROT_MASK)[None]).to(dev)
        xs = torch.from_numpy(np.where(known, actions % 10, X_MASK)[None]).to(dev)
        z = self.model.encode(cond, rot, xs)
        if position is not None:
            z = z[:, position]
        return self.model.rot_head(z).cpu().numpy(), self.model.x_head(z).cpu().numpy()

    def sample_masked(self, state: PlanState, pieces: np.ndarray) -> D.Candidates:
        """K candidates, each sampled alone with the feasibility mask of its own board."""
        K, H = self.K, self.H
        actions = np.zeros((K, H), dtype=np.int64)
        rows = np.repeat(state.rows, K, axis=0)
        lines = np.zeros(K, dtype=np.int64)
        dead = np.zeros(K, dtype=bool)
        masked_sum, masked_n = 0, 0
        for k in range(K):
            board = state.rows.copy()
            known = np.zeros(H, dtype=bool)
            for h in range(H):
                feas = T.valid_mask_rows(board, pieces[h:h + 1])  # (1, 40)
                if not feas.any():
                    dead[k] = True
                    break
                l_rot, l_x = self._pass(state, actions[k], known, position=h)
                joint = (l_rot[:, :, None] + l_x[:, None, :]).reshape(1, T.N_ACTIONS) / self.tau
                joint = np.where(feas, joint, D.NEG)
                masked_sum += int((~feas).sum())
                masked_n += feas.size
                a = D.sample_categorical(joint, self.rng.random(1))
                board, n_lines, over = T.place_rows(board, pieces[h:h + 1], a)
                actions[k, h] = a[0]
                known[h] = True
                lines[k] += int(n_lines[0])
                if over[0]:
                    dead[k] = True
                    break
            else:
                dead[k] = not T.valid_mask_rows(board, pieces[H:H + 1]).any()
            rows[k] = board[0]
        return D.Candidates(actions, rows, lines, dead, np.ones(K, dtype=bool), pieces,
                            masked_sum / masked_n if masked_n else 0.0)

    def sample_maskgit(self, state: PlanState, pieces: np.ndarray) -> D.Candidates:
        """K candidates, each decoded by MaskGIT alone and simulated alone."""
        K, H = self.K, self.H
        parts = []
        for _ in range(K):
            actions = np.zeros(H, dtype=np.int64)
            known = np.zeros(H, dtype=bool)
            for n_masked in D.maskgit_schedule(H, self.S):
                if known.all():
                    break
                l_rot, l_x = self._pass(state, actions, known, position=None)
                lr = D.log_softmax_np(l_rot[0] / self.tau)
                lx = D.log_softmax_np(l_x[0] / self.tau)
                r = D.sample_categorical(lr, self.rng.random(H))
                x = D.sample_categorical(lx, self.rng.random(H))
                conf = np.where(known, np.inf, lr[np.arange(H), r] + lx[np.arange(H), x])
                stay = np.zeros(H, dtype=bool)
                stay[np.argsort(conf, kind="stable")[:n_masked]] = True
                newly = ~known & ~stay
                actions = np.where(newly, r * 10 + x, actions)
                known |= newly
            parts.append(D.simulate(state, actions[None], pieces))
        return D.Candidates(
            np.concatenate([c.actions for c in parts]), np.concatenate([c.rows for c in parts]),
            np.concatenate([c.lines for c in parts]), np.concatenate([c.dead for c in parts]),
            np.concatenate([c.usable for c in parts]), pieces, 0.0)

    def plan(self, state: PlanState) -> Decision:
        t0 = time.perf_counter()
        pieces = np.concatenate([[state.piece, state.next_piece],
                                 self.rng.integers(T.N_PIECES, size=self.H)]).astype(np.int64)
        if self.constraint == "mask":
            cands = self.sample_masked(state, pieces)
        else:
            cands = self.sample_maskgit(state, pieces)
        rollout = np.array([D.rollout_scores(_one(cands, k), self.death_penalty)[0]
                            for k in range(self.K)])
        dqn = None
        if self.critic is not None:
            values = np.array([
                self.critic.values(cands.rows[k:k + 1], pieces[self.H:self.H + 1],
                                   pieces[self.H + 1:self.H + 2])[0] for k in range(self.K)])
            dqn = np.where(cands.usable, values.astype(np.float64), -np.inf)
        chosen = D.rerank(rollout, dqn, cands, self.rerank_mode, self.alpha)
        scores = rollout.astype(np.float32)
        return Decision(
            action=int(cands.actions[chosen, 0]), chosen=chosen,
            n_usable=int(cands.usable.sum()), masked_fraction=cands.masked_fraction,
            rollout_scores=scores, dqn_values=None if dqn is None else dqn.astype(np.float32),
            regret=decision_regret(scores, chosen),
            latency_ms=(time.perf_counter() - t0) * 1e3)


def _one(c: D.Candidates, k: int) -> D.Candidates:
    s = slice(k, k + 1)
    return D.Candidates(c.actions[s], c.rows[s], c.lines[s], c.dead[s], c.usable[s], c.pieces,
                        c.masked_fraction)
