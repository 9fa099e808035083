"""The ``difftetris`` command line: parse, build a config, call one library function.

Errors are one line on stderr (``Error: ...``) with exit code 2; results go to
stdout; progress bars go to stderr.
"""

from __future__ import annotations

import sys
from pathlib import Path

import typer

try:  # typer >= 0.20 vendors its own click
    from typer._click import exceptions as click_exc
except ImportError:  # pragma: no cover - older typer
    from click import exceptions as click_exc

from ..errors import OptionError, UserError
from ..planning.device import DEVICES
from ..runs.lifecycle import MARKED_INTERRUPTED, signal_behind
from ..runs.registry import DEFAULT_DB  # noqa: F401  (the --db default of every command)

app = typer.Typer(
    name="difftetris",
    help="Diffusion-MPC for Tetris: data, training, evaluation, and the paper's table.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    rich_markup_mode=None,
)

DB_HELP = "Run registry (SQLite). Created if missing."
DEVICE_HELP = (f"Torch device of the networks ({', '.join(DEVICES)}; auto: cuda, else mps, "
               "else cpu); one this machine lacks is refused before anything is written. "
               "Kept in the run's config, out of its hash (like --threads). cpu is the "
               "reference: the same bits at any thread count; cuda/mps run other "
               "kernels, so float results (and then decisions or trained weights) may "
               "differ: compare records within one device (docs/device.md).")
"""``--device`` of eval, bench, train-denoiser and train-dqn (choices: ``DEVICES``)."""


def _check_out_path(out: str, option: str = "--out") -> Path:
    """``out`` as a path to write, or a one-line error naming ``option`` (the flag the user
    gave it with: ``--out``, ``--gif``, ``--html``) when it is a folder or lies in none."""
    p = Path(out)
    if p.is_dir():
        raise UserError(f"{option} {p} is a directory; give a file path")
    if not p.parent.exists():
        raise UserError(f"{option} {p}: folder {p.parent} does not exist (create it first)")
    return p


def positive_ints(flag: str, text: str, example: str) -> tuple[int, ...]:
    """A comma-separated list of positive integers (``--conv-channels 32,32``), or a
    one-line ``UserError`` naming ``flag`` and an ``example``."""
    try:
        values = tuple(int(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise UserError(f"{flag} must be comma-separated integers, e.g. {example} "
                        f"(got {text!r})") from None
    if not values or min(values) <= 0:
        raise UserError(f"{flag} must be positive integers, e.g. {example} (got {text!r})")
    return values


def _choice(name: str, value: str, choices: tuple[str, ...]) -> None:
    if value not in choices:
        raise UserError(f"{name} must be one of {', '.join(choices)} (got {value!r})")


def _interrupted(marked_before: int) -> str:
    """The Ctrl-C line: it names the run this command marked ``interrupted`` and says
    nothing of the registry when it marked none (a Ctrl-C before any run began)."""
    marked = MARKED_INTERRUPTED[marked_before:]
    if not marked:
        return "Error: interrupted"
    run_id, db = marked[-1]
    return f"Error: interrupted (run {run_id} is marked 'interrupted' in the registry {db})"


def main(argv: list[str] | None = None) -> None:
    """Console entry point: one-line errors, exit code 2."""
    marked_before = len(MARKED_INTERRUPTED)
    try:
        rc = app(args=argv, standalone_mode=False, prog_name="difftetris")
        if rc == 130:  # typer turns Ctrl-C into Exit(130) and returns it
            raise KeyboardInterrupt
        if isinstance(rc, int) and rc:
            sys.exit(rc)
    except OptionError as exc:
        print(f"Error: {exc.as_flag()}", file=sys.stderr)
        sys.exit(2)
    except UserError as exc:  # every layer's one-line errors derive from it
        print(f"Error: {exc}", file=sys.stderr)
        sys.exit(2)
    except click_exc.NoArgsIsHelpError as exc:
        exc.show()
        sys.exit(0)
    except click_exc.UsageError as exc:
        print(f"Error: {exc.format_message()}", file=sys.stderr)
        sys.exit(2)
    except typer.Abort:
        print("Error: aborted", file=sys.stderr)
        sys.exit(130)
    except KeyboardInterrupt:
        print(_interrupted(marked_before), file=sys.stderr)
        sys.exit(130)
    except SystemError as exc:  # a signal inside C code that called back into Python
        if signal_behind(exc) is None:
            raise
        print(_interrupted(marked_before), file=sys.stderr)
        sys.exit(130)
    except typer.Exit as exc:
        sys.exit(exc.exit_code)
