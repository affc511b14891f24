"""The command line: a thin shell that parses, calls the library, and prints.

This module holds the one typer app, the consoles every command prints on,
and ``main``: every error a user can cause ends in one line on stderr and
exit code 2; a run that failed after its directory was written
(``RunFailed``: its manifest says "failed" and why) in one line and exit
code 1. Each command group lives in its own module beside this one and
registers itself on ``app`` when ``cfdeploy.cli`` is imported.
"""

from __future__ import annotations

import sys

import typer
from rich.console import Console

from cfdeploy.runtime.errors import BadInput

app = typer.Typer(
    name="cfdeploy",
    help="Run learned controllers in one fixed-rate loop, in simulation and in flight, and measure them.",
    add_completion=False,
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    rich_markup_mode=None,
)
err = Console(stderr=True)
out = Console()


@app.callback()
def _root() -> None:
    """Run learned controllers in one fixed-rate loop, in simulation and in flight, and measure them."""


def error_line(message: str, prefix: str = "error: ") -> None:
    """One line on stderr, never wrapped."""
    print(f"cfdeploy: {prefix}{' '.join(message.split())}", file=sys.stderr, flush=True)


def _usage_error(exc: BaseException) -> bool:
    """A command-line usage error (bad option, bad value) from typer's click, whichever copy it uses."""
    return getattr(exc, "exit_code", None) == 2 and hasattr(exc, "format_message")


def main(argv: list[str] | None = None) -> int:
    """Entry point: run the app and turn user errors into one line and exit code 2 (a failed run: 1)."""
    try:
        result = app(args=argv, standalone_mode=False, prog_name="cfdeploy")
    except BadInput as exc:
        error_line(str(exc))
        return 2
    except (typer.Exit, typer.Abort, KeyboardInterrupt) as exc:
        if isinstance(exc, typer.Exit):
            return exc.exit_code
        error_line("interrupted", prefix="")
        return 130
    except Exception as exc:
        from cfdeploy.session.run_session import RunFailed  # imported already by whichever run raised it

        if isinstance(exc, RunFailed):  # the manifest says "failed" and why; the traceback is not the user's business
            error_line(str(exc))
            return exc.exit_code
        if type(exc).__name__ == "NoArgsIsHelpError" and getattr(exc, "ctx", None) is not None:
            print(exc.ctx.get_help())
            return 0
        if _usage_error(exc):
            message = " ".join(exc.format_message().split())
            error_line(message)
            return 2
        raise
    return result if isinstance(result, int) else 0


def entry() -> None:
    sys.exit(main())




if __name__ == "__main__":
    # Run as a script this file is a second copy of the module, without the commands; the package's copy has them.
    from cfdeploy.cli.app import entry as registered_entry

    registered_entry()
