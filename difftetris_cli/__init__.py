"""DiffTetris: diffusion-MPC for Tetris, with a run registry and the paper's table."""

__version__ = "0.1.0"

try:  # register the Gymnasium env (entry points are strings: nothing heavy is imported here)
    import gymnasium as _gym
except ImportError:  # gymnasium is optional at import time
    pass
else:
    if "DiffTetris-v0" not in _gym.registry:
        _gym.register(
            id="DiffTetris-v0",
            entry_point="difftetris_cli.game.env:DiffTetrisEnv",
            vector_entry_point="difftetris_cli.game.env:DiffTetrisVectorEnv",
        )
    del _gym
