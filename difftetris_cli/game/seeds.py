"""Seed salts: the one table of the constants that tell the project's random streams apart.

Every numpy generator derived from a user's seed is ``np.random.default_rng([seed, SALT])``
or, per episode, ``np.random.default_rng([seed, episode, SALT])``, with its own salt from
this table. The salt keeps streams that share a seed independent: the game's pieces of
``(seed, episode)`` are the same whatever planner plays them (common random numbers), and
no planner's draws coincide with the pieces or with another planner's draws.

The values are part of every recorded result (the pieces of an episode, the plans each
planner samples, the bench's states and tokens, the denoiser's validation split): changing
one changes the decisions that use it. ``tests/game/test_seeds.py`` pins them.

Critic training games are not salted here: they are game episodes of the run seed
``seed + game.training.TRAIN_SEED_OFFSET``, whose pieces use ``PIECES``.
"""

from __future__ import annotations

PIECES = 0x7E7
"""``engine.episode_rng(seed, episode)``: the pieces of a game (every planner, every env)."""
MASKGIT_PLANNER = 1
"""The maskgit planner's imagined pieces and sampled tokens, per episode."""
CAUSAL_PLANNER = 2
"""The causal planner's sampled plans and imagined futures, per episode."""
SEARCH_FUTURES = 3
"""The causal planner's survival futures of ``--tail search`` past ``SEARCH_EXACT_H``, per
episode: apart from its plans, so that where no imagined game ends it samples H = 4's."""
SEQUENTIAL_REFERENCE = 0x5E9
"""The bench's sequential reference (the maskgit sampler run one candidate at a time)."""
REALISTIC_STATES = 0xBE7C
"""``states.realistic_states``: the exploration moves that reach the board states (the bench's)."""
BENCH_TOKENS = 0xF10
"""The bench's forward-pass floor: the random token rows it times."""
DENOISER_SPLIT = 17
"""``denoiser_training.split_by_episode``: which dataset episodes are held out."""
DQN_TRAINING = 0xD0
"""``dqn_training.train_dqn``: exploration and replay sampling of the critic's training."""
TEACHER_TUNING = 0xCE7
"""``benchmarks/tune_teacher.py``: the cross-entropy search over the expert's weights."""
VALUE_SPLIT = 0x7A1
"""``planning.value.training.split_games``: which recorded games are held out."""

SALTS: dict[str, int] = {
    "PIECES": PIECES, "MASKGIT_PLANNER": MASKGIT_PLANNER, "CAUSAL_PLANNER": CAUSAL_PLANNER,
    "SEARCH_FUTURES": SEARCH_FUTURES,
    "SEQUENTIAL_REFERENCE": SEQUENTIAL_REFERENCE, "REALISTIC_STATES": REALISTIC_STATES,
    "BENCH_TOKENS": BENCH_TOKENS, "DENOISER_SPLIT": DENOISER_SPLIT,
    "DQN_TRAINING": DQN_TRAINING, "TEACHER_TUNING": TEACHER_TUNING,
    "VALUE_SPLIT": VALUE_SPLIT,
}
"""Every salt by name (each distinct)."""
