"""What names the ``maskgit`` architecture without importing torch: its checkpoint format,
its reranks and the precisions of its passes (read by its record, model and planner)."""

CHECKPOINT_FORMAT = "difftetris-denoiser-v1"
"""The ``format`` entry of a maskgit checkpoint."""
PRECISIONS = ("fp32", "bf16")
"""``--precision``: fp32 (the reference) or bf16 weights and activations."""
RERANKS = ("heuristic", "dqn", "hybrid")
"""The reranks of DESIGN §6."""
