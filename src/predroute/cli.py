"""The `predroute` command line.

Each command is a plain typed function (its docstring is the help, its keyword arguments are the
flags) registered below by import path, so that `predroute --help` stays fast and every module owns
its own command. Flags are parsed by tyro, following openpi's pattern; named presets are resolved
inside the command (`--preset cpu`) and individual fields override them.

User errors (`predroute.errors.UserError`) are printed as one line and exit with status 2.
"""

from __future__ import annotations

import importlib
import os
import sys

# (group, command) -> "module:function". A group with a single command uses the key (group,).
COMMANDS: dict[tuple[str, ...], str] = {
    ("data", "generate"): "predroute.data.cli:generate",
    ("data", "inspect"): "predroute.data.cli:inspect",
    ("data", "collect-libero"): "predroute.data.libero_cli:collect_libero",
    ("data", "annotate-libero"): "predroute.data.libero_cli:annotate_libero",
    ("train", "forecast"): "predroute.train.cli:forecast",
    ("train", "policy"): "predroute.train.cli:policy",
    ("study", "rq1"): "predroute.studies.rq1:main",
    ("study", "rq2"): "predroute.studies.rq2:main",
    ("audit", "credit"): "predroute.diagnostics.credit_cli:audit_credit",
    ("protocol", "sheets"): "predroute.stats.protocol_cli:sheets",
    ("protocol", "score"): "predroute.stats.protocol_cli:score",
    ("eval", "policy"): "predroute.eval.evaluate:evaluate_policy",
    ("report",): "predroute.report.cli:report",
}


def _usage() -> str:
    lines = ["usage: predroute COMMAND [ARGS]   (predroute COMMAND --help for its flags)", "", "commands:"]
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


def main(argv: list[str] | None = None) -> int:
    import tyro

    from predroute.errors import UserError

    argv = list(sys.argv[1:] if argv is None else argv)
    found = _match(argv)
    if found is None:
        print(_usage(), file=sys.stderr if argv and argv[0] not in ("-h", "--help") else sys.stdout)
        return 0 if not argv or argv[0] in ("-h", "--help") else 2
    key, rest = found
    fn = _load(COMMANDS[key])
    try:
        result = tyro.cli(fn, args=rest, prog="predroute " + " ".join(key))
    except UserError as err:
        print(f"predroute: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("predroute: interrupted", file=sys.stderr)
        return 130
    if os.environ.get("PREDROUTE_DEBUG_RESULT") and result is not None:
        print(result)
    return 0 if not isinstance(result, int) else result


if __name__ == "__main__":
    sys.exit(main())
