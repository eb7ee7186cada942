"""`compensate`: the command-line front of the product.

Each sub-command lives in compensation/commands/<name>.py as a thin wrapper that reads
files, calls the math, and writes files atomically. Bad input ends the command with a
one-line reason and a non-zero exit status; `--debug` shows the traceback instead.
"""
from __future__ import annotations

import importlib
import os
import sys

# Before anything imports numpy (the console script imports this module first): threaded
# BLAS on 2 shared cores made calibrate 6x slower. A library user sets these themselves.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import click  # noqa: E402

from robots.description import DescriptionError  # noqa: E402
from robots.io import TableError  # noqa: E402

# The order of `compensate --help`; a module in compensation/commands/ not listed here is
# still found and listed after these.
COMMAND_ORDER = ("demo", "robots", "show", "simulate", "poses", "calibrate", "intrinsics", "handeye", "vio", "fuse",
                 "predict", "plan",
                 "correct", "table", "export", "export-model", "attribute", "report", "study")


def _discover_commands() -> tuple[str, ...]:
    import pkgutil  # noqa: PLC0415

    from compensation import commands  # noqa: PLC0415
    # a module export_model.py is the command export-model
    found = {m.name.replace("_", "-") for m in pkgutil.iter_modules(commands.__path__) if not m.name.startswith("_")}
    return tuple(n for n in COMMAND_ORDER if n in found) + tuple(sorted(found - set(COMMAND_ORDER)))


COMMANDS = _discover_commands()


class UserInputError(ValueError):
    """Input that the command cannot use: the message says which file, row or field."""


class _Group(click.Group):
    def list_commands(self, ctx):
        return list(COMMANDS)

    def get_command(self, ctx, name):
        if name not in COMMANDS:
            return None
        return importlib.import_module(f"compensation.commands.{name.replace('-', '_')}").command


@click.group(cls=_Group, context_settings={"help_option_names": ["-h", "--help"], "max_content_width": 100})
@click.option("--debug", is_flag=True, help="Show the full traceback on errors.")
@click.pass_context
def cli(ctx, debug):
    """Model-based accuracy compensation for industrial robots.

    Calibrate a robot's DH model (plus compliance and gear errors) from a laser tracker
    or from a camera + IMU on the tool, correct machining programs with it, and find
    which joint causes the error. Every command has --help with an example.

    \b
    Example:
      compensate robots
      compensate predict --model kuka_kr210_r2700 --joints joints.csv --out poses.csv
    """
    ctx.obj = {"debug": debug}


_KERNEL_LISTENER = None


def _say_when_kernels_compile() -> None:
    """One line on stderr when numba compiles a kernel in this process: after an install the
    first correction, calibration or VIO compiles them (about a minute of CPU, silent
    otherwise); numba's compile event fires for real compiles only, not for cache loads."""
    global _KERNEL_LISTENER
    if _KERNEL_LISTENER is not None:   # main() runs more than once in one process (tests, scripts)
        return
    from numba.core import event  # noqa: PLC0415

    class _Once(event.Listener):
        said = False

        def on_start(self, _event):
            if not self.said:
                self.said = True
                click.echo("compensate: compiling the numba kernels, once after an install or an update "
                           "(up to a minute of CPU; cached for later runs)", err=True)

        def on_end(self, _event):
            pass

    _KERNEL_LISTENER = _Once()
    event.register("numba:compile", _KERNEL_LISTENER)


def main(argv=None):
    debug = "--debug" in (argv if argv is not None else sys.argv[1:])
    _say_when_kernels_compile()
    try:
        cli.main(args=argv, prog_name="compensate", standalone_mode=False)
    except click.exceptions.Abort:
        click.echo("compensate: aborted", err=True)
        sys.exit(130)
    except click.ClickException as exc:
        exc.show()
        sys.exit(exc.exit_code)
    except (DescriptionError, TableError, UserInputError, KeyError, ValueError, OSError) as exc:
        # OSError: a disk full or a permission lost during the work (output paths are checked before it)
        if debug:
            raise
        message = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        click.echo(f"compensate: error: {message}", err=True)
        sys.exit(2)
    return 0


if __name__ == "__main__":
    main()
