"""Entry point of ``gmld``: known errors are one line and a non-zero exit, never a traceback."""

from __future__ import annotations

import sys
import tempfile
import traceback
from pathlib import Path

import typer
from rich.console import Console

try:  # recent typer (0.29 here) raises the exceptions of its own vendored copy of click
    from typer._click.exceptions import ClickException
except ImportError:  # pragma: no cover - older typer on click itself
    from click.exceptions import ClickException  # type: ignore[assignment]

from gmld_logs.cli import (
    calibrate_cmd,
    dataset_cmd,
    demo_cmd,
    eval_cmd,
    ingest_cmd,
    inspect_cmd,
    merge_cmd,
    model_cmd,
    registration_cmd,
    simulate_cmd,
    weights_cmd,
)
from gmld_logs.cli.default_group import DefaultCommandGroup
from gmld_logs.errors import GmldError

app = typer.Typer(
    name="gmld",
    help="Merge LiDAR maps from separate field sessions (MCAP, ROS 2 bags, ROS 1 bags).",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)
app.command("inspect")(inspect_cmd.inspect)
app.command("ingest")(ingest_cmd.ingest)
app.command("simulate")(simulate_cmd.simulate)
app.command("train")(model_cmd.train)
app.command("describe")(model_cmd.describe)
app.command("merge")(merge_cmd.merge)
eval_app = typer.Typer(
    cls=DefaultCommandGroup,
    help="Evaluate a merge against ground truth (gmld eval OUT --truth T, i.e. gmld eval merge), "
    "registration from descriptors alone, or compare two registration runs.",
    no_args_is_help=True,
)
eval_app.command("merge")(eval_cmd.evaluate)
eval_app.command("registration")(registration_cmd.registration)
eval_app.command("compare")(registration_cmd.compare)
app.add_typer(eval_app, name="eval")
app.command("demo")(demo_cmd.demo)
app.add_typer(dataset_cmd.app, name="dataset")
app.add_typer(weights_cmd.app, name="weights")
app.command("calibrate")(calibrate_cmd.calibrate)

INTERNAL_ERROR = 70


def one_line(text: str) -> str:
    """``text`` with its line breaks and runs of blanks folded into single spaces."""
    return " ".join(text.split())


def main(argv: list[str] | None = None) -> int:
    """Run ``gmld`` with ``argv``; returns the exit code (tests call this in-process)."""
    err_console = Console(stderr=True, highlight=False, soft_wrap=True)
    try:
        result = typer.main.get_command(app).main(
            args=argv if argv is not None else sys.argv[1:], prog_name="gmld", standalone_mode=False
        )
    except GmldError as err:
        err_console.print(f"gmld: error: {one_line(str(err))}", markup=False)
        return err.exit_code
    except typer.Abort:
        err_console.print("gmld: aborted", markup=False)
        return 130
    except ClickException as err:  # bad or missing option or argument: one line, no usage
        message = one_line(err.format_message()).rstrip(".")
        if message:  # empty for a bare command whose help was printed instead
            ctx = getattr(err, "ctx", None)
            hint = f"; see '{ctx.command_path} --help'" if ctx is not None else ""
            err_console.print(f"gmld: error: {message}{hint}", markup=False)
        return err.exit_code
    except Exception as err:  # a bug of ours: keep the traceback for the report, show one line
        log = Path(tempfile.gettempdir()) / "gmld-crash.log"
        log.write_text(traceback.format_exc())
        err_console.print(
            f"gmld: internal error ({type(err).__name__}: {one_line(str(err))}); traceback in "
            f"{log}; please report it",
            markup=False,
        )
        return INTERNAL_ERROR
    return int(result or 0)


def run() -> None:
    """Console-script entry: exit with :func:`main`'s code."""
    sys.exit(main())


if __name__ == "__main__":  # pragma: no cover
    run()
