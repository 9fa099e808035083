"""DiffTetris: diffusion-MPC for Tetris, with a run registry and the paper's table."""

__version__ = "0.1.0"
