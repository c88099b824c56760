"""Run the ``amadeo`` command line on many argument lists in one interpreter.

``python -m tests.cli_driver`` reads a JSON list of argument lists on stdin and writes
a JSON list of ``{"code", "stdout", "stderr"}`` on stdout, one per list: what
``python -m amadeo_tui.cli ARGS...`` would have exited with and printed. Each run calls
the CLI's entry point (``amadeo_tui.cli.main``) with its own ``sys.argv``, its own
captured streams and the warning filters reset (a warning shown once per location shows
again in the next run, as in a new process); an exception that escapes is printed as
the interpreter prints it, a traceback, exit code 1. It saves the second or so of
start-up a process per case costs (``tests/test_bad_files.py`` checks that a run here
and a process of its own agree).
"""

from __future__ import annotations

import contextlib
import io
import json
import sys
import traceback
import warnings

from amadeo_console.tui import cli


def run(args: list[str]) -> dict[str, object]:
    """One command line: its exit code and what it printed."""
    out, err = io.StringIO(), io.StringIO()
    code = 0
    with (
        warnings.catch_warnings(),
        contextlib.redirect_stdout(out),
        contextlib.redirect_stderr(err),
    ):
        sys.argv = ["amadeo", *args]
        try:
            cli.main()
        except SystemExit as exc:
            if isinstance(exc.code, str):
                print(exc.code, file=sys.stderr)
                code = 1
            else:
                code = int(exc.code or 0)
        except BaseException:  # noqa: BLE001 - printed as the interpreter would
            traceback.print_exc()
            code = 1
    return {"code": code, "stdout": out.getvalue(), "stderr": err.getvalue()}


def main() -> None:
    cases = json.load(sys.stdin)
    results = [run([str(a) for a in args]) for args in cases]
    sys.__stdout__.write(json.dumps(results))


if __name__ == "__main__":
    main()
