"""The ``facefit`` command line.

Every command turns a :class:`facefit.FacefitError` into a one-line message on stderr and
exit status 1; output files are written atomically, so a failed run leaves none behind.

One module per subcommand (:mod:`facefit.cli.personalize`, :mod:`~facefit.cli.track`, ...),
what they share in :mod:`facefit.cli._common`; :func:`main` runs the command line on an
argument list and returns its exit status (the ``facefit`` console script).
"""

from __future__ import annotations

from typing import Annotated

import typer

from facefit.cli._common import console, out
from facefit.cli.animate import animate_command
from facefit.cli.batch import batch_command
from facefit.cli.demo import demo_command
from facefit.cli.export_livelink import export_livelink_command
from facefit.cli.info import info_command, models_command
from facefit.cli.personalize import personalize_command
from facefit.cli.track import track_command
from facefit.cli.track_video import track_video_command

__all__ = ["app", "main"]

app = typer.Typer(
    name="facefit",
    help="Personalise statistical 3D face models to scans, then track and animate.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    # click's plain help: flags show as flags (``--quick``), options with their value
    rich_markup_mode=None,
)


def _version(value: bool) -> None:
    if value:
        from importlib.metadata import version

        out.print(f"facefit {version('facefit')}", highlight=False)
        raise typer.Exit()


@app.callback()
def _main(
    version: Annotated[bool, typer.Option(
        "--version", callback=_version, is_eager=True,
        help="Print facefit's version and exit.")] = False,
) -> None:
    """Personalise statistical 3D face models to scans, then track and animate."""


# the commands, in the order ``facefit --help`` lists them
for _name, _command in (("models", models_command), ("info", info_command),
                        ("animate", animate_command),
                        ("export-livelink", export_livelink_command),
                        ("personalize", personalize_command), ("batch", batch_command),
                        ("track", track_command), ("track-video", track_video_command),
                        ("demo", demo_command)):
    app.command(_name)(_command)


def main(argv: list[str] | None = None) -> int:
    """Run the ``facefit`` command line and return its exit status.

    The interpreter keeps running: the status a command would exit with (0 on success, 1
    for bad input with its one-line error on stderr, 2 for a usage error) is returned.

    Parameters
    ----------
    argv : list of str, optional
        The arguments after the program name, e.g. ``["info", "default"]``; default
        ``sys.argv[1:]`` (the program name then comes from ``sys.argv[0]``, otherwise it
        is ``facefit``).

    Returns
    -------
    int
        The exit status.
    """
    try:
        if argv is None:
            app()
        else:
            app(args=[str(a) for a in argv], prog_name="facefit")
    except SystemExit as exc:
        if exc.code is None or isinstance(exc.code, int):
            return exc.code or 0
        console.print(str(exc.code), markup=False, highlight=False)  # as the interpreter would
        return 1
    return 0
