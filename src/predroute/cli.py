"""The `predroute` command line.

Each command is a plain typed function (its docstring is the help, its keyword arguments are the
flags) registered below by import path, so that `predroute --help` stays fast and every module owns
its own command. Flags are parsed by tyro, following openpi's pattern; named presets are resolved
inside the command (`--preset cpu`) and individual fields override them.

Errors (issue 18): a user error (`predroute.errors.UserError`) and an operating-system error about a
path the user gave (a read-only folder, a full disk, a file where a folder goes) print one line
`predroute: error: ...` and exit with status 2; Ctrl-C prints `predroute: interrupted` and exits with
130 (`predroute.interrupts` makes sure it is never swallowed); a closed output pipe (`| head`) ends
quietly with 141, as a shell tool killed by SIGPIPE does. Anything else is a bug and keeps its
traceback. `--debug` (before the command) shows the traceback of every error.
"""

from __future__ import annotations

import importlib
import os
import sys

# (group, command) -> "module:function". A group with a single command uses the key (group,).
COMMANDS: dict[tuple[str, ...], str] = {
    ("data", "generate"): "predroute.data.cli:generate",
    ("data", "inspect"): "predroute.data.cli:inspect",
    ("data", "compare"): "predroute.data.cli:compare",
    ("data", "collect-libero"): "predroute.data.libero_cli:collect_libero",
    ("data", "annotate-libero"): "predroute.data.libero_cli:annotate_libero",
    ("train", "forecast"): "predroute.train.cli:forecast",
    ("train", "policy"): "predroute.train.cli:policy",
    ("study", "rq1"): "predroute.studies.rq1:main",
    ("study", "rq2"): "predroute.studies.rq2:main",
    ("study", "rq3"): "predroute.studies.rq3:main",
    ("study", "rq1-sources"): "predroute.studies.rq1_sources:main",
    ("audit", "credit"): "predroute.diagnostics.credit_cli:audit_credit",
    ("protocol", "sheets"): "predroute.stats.protocol_cli:sheets",
    ("protocol", "score"): "predroute.stats.protocol_cli:score",
    ("eval", "policy"): "predroute.eval.evaluate:evaluate_policy",
    ("eval", "curve"): "predroute.eval.curve:learning_curve",
    ("eval", "compare"): "predroute.eval.compare:compare",
    ("audit", "probes"): "predroute.diagnostics.policy_audit:audit_probes",
    ("audit", "forecast"): "predroute.diagnostics.policy_audit:audit_forecast",
    ("report",): "predroute.report.cli:report",
}


def _usage() -> str:
    lines = ["usage: predroute [--debug] COMMAND [ARGS]   (predroute COMMAND --help for its flags;",
             "       --debug shows the traceback of an error)", "", "commands:"]
    for key, target in COMMANDS.items():
        lines.append(f"  predroute {' '.join(key):<20s} {_summary(target)}")
    return "\n".join(lines)


def _summary(target: str) -> str:
    try:
        fn = _load(target)
    except Exception:  # a command whose module is not installed still lists
        return ""
    doc = (fn.__doc__ or "").strip().splitlines()
    return doc[0] if doc else ""


def _load(target: str):
    module, name = target.split(":")
    return getattr(importlib.import_module(module), name)


def _match(argv: list[str]) -> tuple[tuple[str, ...], list[str]] | None:
    for n in (2, 1):
        key = tuple(argv[:n])
        if key in COMMANDS:
            return key, argv[n:]
    return None


def _unknown(argv: list[str]) -> str:
    """One line for a command that does not exist, with the ones that do (of its group, if it has one)."""
    group = [" ".join(k) for k in COMMANDS if k[0] == argv[0]]
    words = " ".join(argv[:2] if group else argv[:1])
    known = group or [" ".join(k) for k in COMMANDS]
    return f"predroute: error: unknown command {words!r}; expected one of: {', '.join(known)} (predroute --help)"


def main(argv: list[str] | None = None) -> int:
    try:
        status = _main(list(sys.argv[1:] if argv is None else argv))
        sys.stdout.flush()  # here, not at interpreter exit, where a closed pipe could not be caught
        return status
    except BrokenPipeError:
        return _broken_pipe()


def _main(argv: list[str]) -> int:
    debug = "--debug" in argv[:1]
    argv = argv[1:] if debug else argv
    if not argv or argv[0] in ("-h", "--help"):
        print(_usage())
        return 0
    found = _match(argv)
    if found is None:
        print(_unknown(argv), file=sys.stderr)
        return 2
    key, rest = found
    from predroute import interrupts
    from predroute.provenance import git_commit

    git_commit()  # the commit of the code that runs, read before the command starts (see provenance)

    with interrupts.installed():
        result = _run(key, rest, debug)
        if isinstance(result, int) and result in (2, 130, 141):
            return result
        if interrupts.interrupted():  # every check point passed, yet the interrupt came: no success
            print("predroute: interrupted", file=sys.stderr)
            return 130
    if os.environ.get("PREDROUTE_DEBUG_RESULT") and result is not None:
        print(result)
    return 0 if not isinstance(result, int) else result


def _run(key: tuple[str, ...], rest: list[str], debug: bool):
    """Run one command; user errors, path errors and Ctrl-C become one line and an exit status."""
    from predroute.errors import UserError

    prog = "predroute " + " ".join(key)
    try:
        command = _parse(_load(COMMANDS[key]), rest, prog)
        return command() if callable(command) else command
    except BrokenPipeError:
        raise
    except KeyboardInterrupt:
        _debug_trace(debug)
        print("predroute: interrupted", file=sys.stderr)
        return 130
    except (UserError, OSError) as err:
        _debug_trace(debug)
        print(f"predroute: error: {_one_line(err)}", file=sys.stderr)
        return 2


def _parse(fn, rest: list[str], prog: str):
    """The command with its flags bound (a callable), parsed by tyro; `--help` prints and ends with 0
    (returned as the status); a parse error is one line `predroute: error: ...` and status 2, not
    tyro's framed box (kept for --help)."""
    import contextlib
    import functools
    import io

    import tyro

    @functools.wraps(fn)  # same signature, annotations and docstring: tyro builds the same flags
    def bind(*args, **kwargs):
        return functools.partial(fn, *args, **kwargs)

    box = io.StringIO()
    try:
        with contextlib.redirect_stderr(box):
            return tyro.cli(bind, args=rest, prog=prog)
    except SystemExit as end:
        if end.code in (0, None):
            return 0
        print(f"predroute: error: {_tyro_line(box.getvalue())} (see {prog} --help)", file=sys.stderr)
        return 2


def _tyro_line(text: str) -> str:
    """The first paragraph of a tyro error box, on one line; the flag names of a 'Required options' box."""
    lines = [line.strip().strip("│╭╰").strip() for line in text.splitlines()]
    title = next((" ".join("".join(c for c in line if c.isalnum() or c == " ").split())
                  for line in text.splitlines() if "╭" in line), "")
    body = []
    for line in lines[1:] if title else lines:
        if line.startswith(("─", "Got errors")) or "╰" in line:
            break
        body.append(line)
    if title == "Required options":
        flags = [line.split()[0] for line in body if line.startswith("--")]
        return "missing required option(s) " + ", ".join(flags)
    message = " ".join(" ".join(body).split()).replace("{None}|", "").replace("'None', ", "")
    return message or "invalid arguments"


def _one_line(err: Exception) -> str:
    """A UserError's message; an OSError as 'PATH: reason' (the path the user gave, the system's words)."""
    if isinstance(err, OSError) and not type(err).__module__.startswith("predroute"):
        where = " -> ".join(os.fspath(f) for f in (err.filename, err.filename2) if f is not None)
        reason = err.strerror or str(err)
        return f"{where}: {reason}" if where else reason
    return " ".join(str(err).split())


def _debug_trace(debug: bool) -> None:
    if debug:
        import traceback

        traceback.print_exc()


def _broken_pipe() -> int:
    """The reader of our output went away (`| head`): stop quietly, as `cat` would."""
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())  # so that the interpreter's final flush does not fail again
    except OSError:
        pass
    return 141


if __name__ == "__main__":
    sys.exit(main())
