"""``python -m difftetris_cli``: the same entry point as the ``difftetris`` command."""

from .cli import main

if __name__ == "__main__":
    main()
