"""What names the ``causal`` architecture without importing torch: its checkpoint format,
its reranks, the tails and the defaults of its own options (read by its record, model and
planner)."""

ARCH_NAME = "causal"
"""The architecture's name in the table (``planning.architectures``) and in its files."""
CHECKPOINT_FORMAT = "difftetris-denoiser-v2"
"""The ``format`` entry of a causal checkpoint (the maskgit loader refuses it)."""
RERANKS = ("heuristic", "dqn", "hybrid", "eltetris", "mpc", "score", "value")
"""Its reranks: DESIGN §6's three, El-Tetris' evaluation at the leaf, the MPC value, the
score-seeking teacher's evaluation of the plan (its points and the board it leaves), and
the plan's real points plus the learned value of the future at its end (``--value``)."""
VALUE_RERANKS = ("value",)
"""The reranks whose leaf is the learned value of the future (``planning.value``): they
need ``--value``."""
TAILS = ("survival", "leaf", "expectimax", "value", "teacher", "search")
"""How the imagined tail enters a candidate's value. ``survival`` (the default): the value
is the known prefix's leaf score minus the death penalty times the share of futures in
which the greedy tail dies; ``leaf``: the score of the board at the end of the tail;
``expectimax`` (``--rerank score`` only): the known prefix's value in expectation over the
7 possible third pieces, each placed at its best (the teacher's ply), minus the death
cost times the share of futures in which the greedy tail dies; ``value`` (``--rerank
value`` only): each tail placement chosen among the model's top ``VALUE_TAIL_TOP``
proposals by its points plus the learned value of the board it leaves, not only the
model's greedy guess; ``teacher`` (``--rerank score`` only): a rollout, the prefixes
valued with the teacher's ply as under ``expectimax``, the best ``ROLLOUT_TOP`` of them
each played on for H - 2 placements by a fixed cheap policy (``game.rollout``: the
teacher's two-piece search without its ply) under the M common futures, and charged the
death cost times the share of futures in which the rollout dies; ``search`` (``--rerank
score`` only): no imagined tail at all, the H - 2 placements after the two known ones are
searched over every piece that may come (expectimax: the mean over the 7 pieces of the
best continuation, each unknown piece's ``SEARCH_WIDTH`` best placements searched on, the
last one's best), so the plan's value looks H placements ahead in exact expectation up to
``SEARCH_EXACT_H``, and past it H = 4's value less the deaths of its plans played on
over the imagined futures' pieces; H = 3 is ``expectimax`` at H = 2 and H = 2 the two
placements' own value."""
SEARCH_WIDTH = 2
"""``--tail search``: the placements of each unknown piece (but the last) searched on,
best first by the evaluation of the plan they make."""
SEARCH_EXACT_H = 5
"""``--tail search``: the longest plan searched exactly (H = 5 is three unknown pieces: 7^3
piece sequences per prefix). A longer plan is H = 4's search with a survival check: each
plan it values is played on over the M imagined futures' next H - 4 pieces, each placed by
the evaluation, and charged the death cost times the share of the futures whose game ends."""
SEARCH_MAX_H = 16
"""``--tail search``: the longest plan (its last H - 4 pieces from the imagined futures)."""
VALUE_TAIL_TOP = 4
"""``--tail value``: each tail placement is the best, by its points plus the learned value
of the board it leaves, of the model's this many most likely feasible proposals."""
ROLLOUT_TOP = 8
"""``--tail teacher``: the prefixes (best first by the teacher's ply) that are rolled out."""
DEFAULT_FUTURES = 1
"""One imagined future: the speed target at K=64, H=8 holds with it (docs/reproduction.md)."""
DEFAULT_TAIL = "survival"
DEFAULT_GAMMA = 0.9
"""MPC discount: the shipped critic's training gamma."""
MAX_FUTURES = 64
