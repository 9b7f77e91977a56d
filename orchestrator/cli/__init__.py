# PYTHON_ARGCOMPLETE_OK  (argcomplete looks for this marker in the console script's module)
"""`orchestrate` entry point: global options, then one sub-command per module of this package.

Each module `orchestrator/cli/<name>.py` (except those starting with `_` and `common`) defines
`register(subparsers)`, which adds its parser(s) and sets `func=<callable(args) -> int>`. Exit status:
0 all asked work done, 1 some node failed, 2 bad input or configuration (StereoError), 130 interrupted.

The global options are added to every sub-command's parser as well (with suppressed defaults, so a value given
before the sub-command survives), which is why `orchestrate status --results DIR` and
`orchestrate --results DIR status` mean the same.
"""
from __future__ import annotations

import argparse
import difflib
import importlib
import pkgutil
import os
import re
import sys

from stereo.errors import StereoError

_SKIP = {"common"}
_LAST_ERROR: str | None = None   # argparse's last complaint (for the --json object of a bad command line)
DESCRIPTION = ("Rank stereo training datasets by zero-shot generalisation (Stereo Anything, Guo et al.), train "
               "their cumulative mixes, store every result and render the paper's tables.")
EPILOG = """\
Global options may come before or after the command. Shell completion (bash, zsh):
  eval "$(register-python-argcomplete orchestrate)"

Examples:
  orchestrate demo --quick
  orchestrate --results demo-results status --kind mix
  orchestrate config show --set schedule.finetune.iters=100
"""


class HelpFormatter(argparse.HelpFormatter):
    """Keeps hand-wrapped descriptions and epilogs (text with line breaks) as written and wraps the others;
    appends "(default: X)" to an option's help only when it has a real default the help does not state."""

    def _fill_text(self, text, width, indent):
        if "\n" in text:
            return "".join(indent + line for line in text.splitlines(keepends=True))
        return super()._fill_text(text, width, indent)

    def _get_help_string(self, action):
        text = action.help or ""
        default = action.default
        if ("default" in text or default in (None, False, [], "", argparse.SUPPRESS) or action.required
                or not action.option_strings):
            return text
        return f"{text} (default: {default})"


class Parser(argparse.ArgumentParser):
    """argparse with "did you mean" suggestions for a mistyped command, choice or option."""

    def __init__(self, *args, **kwargs):
        kwargs.setdefault("formatter_class", HelpFormatter)
        super().__init__(*args, **kwargs)

    def error(self, message: str):
        global _LAST_ERROR
        _LAST_ERROR = f"{message}{suggestion(self, message)}"
        self.exit(2, f"{self.prog}: error: {message}{suggestion(self, message)}\n"
                     f"(`{self.prog} --help` lists what it accepts)\n")


def suggestion(parser: argparse.ArgumentParser, message: str) -> str:
    """"; did you mean X?" for an invalid choice or an unrecognised option in argparse's message, else ""."""
    m = re.search(r"invalid choice: '([^']*)' \(choose from (.*)\)", message)
    if m:
        choices = re.findall(r"'([^']*)'", m.group(2)) or [c.strip() for c in m.group(2).split(",")]
        close = difflib.get_close_matches(m.group(1), choices, n=3, cutoff=0.5)
        return f"; did you mean {' or '.join(close)}?" if close else ""
    m = re.search(r"unrecognized arguments: (.*)", message)
    if m:
        options = [o for a in parser._actions for o in a.option_strings]
        words = [w for w in m.group(1).split() if w.startswith("-")]
        hints = {w: difflib.get_close_matches(w.split("=", 1)[0], options, n=2, cutoff=0.6) for w in words}
        hints = {w: " or ".join(close) for w, close in hints.items() if close}
        if len(words) == 1 and hints:
            return f"; did you mean {hints[words[0]]}?"
        return "".join(f"; for {w} did you mean {close}?" for w, close in hints.items())
    return ""


class VersionAction(argparse.Action):
    """--version: the package version and the commit of the code (computed only when asked)."""

    def __init__(self, option_strings, dest=argparse.SUPPRESS, default=argparse.SUPPRESS, help=None):
        super().__init__(option_strings, dest=dest, default=default, nargs=0, help=help)

    def __call__(self, parser, namespace, values, option_string=None):
        print(version_text())
        parser.exit()


def version_text() -> str:
    from importlib.metadata import PackageNotFoundError, version
    from orchestrator.planning.plan import code_version
    try:
        number = version("stereo-anything-orchestrator")
    except PackageNotFoundError:
        number = "unknown (not installed)"
    commit, dirty = code_version()
    code = f"commit {commit[:12]}{' with local changes' if dirty else ''}" if commit else "not a git checkout"
    return f"orchestrate {number} ({code})"


def add_global_options(parser: argparse.ArgumentParser, *, after_command: bool = False) -> None:
    """The options every command understands. After the command their defaults are suppressed (a value given
    before the command then stays) and --set collects into its own list, merged in `main`."""
    default = (lambda value: argparse.SUPPRESS) if after_command else (lambda value: value)
    group = parser.add_argument_group("global options (before or after the command)")
    group.add_argument("--config", default=default(None), metavar="FILE",
                       help="experiment configuration (default: RESULTS/demo.yaml after `demo`, else "
                            "experiments.yaml)")
    group.add_argument("--store", default=default(None), metavar="URL",
                       help="SQLAlchemy URL of the result store (default: the configuration's, else "
                            "sqlite:///RESULTS/experiments.db)")
    group.add_argument("--results", default=default(None), metavar="DIR",
                       help="output folder of runs, store and reports (default: results/)")
    group.add_argument("--executor", default=default(None), choices=["local", "slurm"],
                       help="where nodes run (default: the configuration's executor block)")
    group.add_argument("--set", dest="overrides_after" if after_command else "overrides", action="append",
                       default=default([]), metavar="KEY=VALUE",
                       help="override a configuration value, e.g. --set schedule.finetune.iters=100 (repeatable)")


def _parsers(sub: argparse._SubParsersAction):
    """Every parser below `sub`, nested sub-commands (datasets check, config show) included."""
    for parser in dict.fromkeys(sub.choices.values()):
        yield parser
        for action in parser._actions:
            if isinstance(action, argparse._SubParsersAction):
                yield from _parsers(action)


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(prog="orchestrate", description=DESCRIPTION, epilog=EPILOG)
    parser.add_argument("--version", action=VersionAction, help="print the package version and code commit")
    add_global_options(parser)
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=Parser)
    from orchestrator import cli as package
    for info in sorted(pkgutil.iter_modules(package.__path__), key=lambda m: m.name):
        if info.name.startswith("_") or info.name in _SKIP:
            continue
        importlib.import_module(f"{package.__name__}.{info.name}").register(sub)
    for p in _parsers(sub):
        p.formatter_class = HelpFormatter
        add_global_options(p, after_command=True)
        p.set_defaults(command_parser=p)   # the innermost parser wins: it names the command for error messages
    return parser


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = build_parser()
    try:
        import argcomplete
    except ImportError:
        pass
    else:
        argcomplete.autocomplete(parser)
    args, extra = parser.parse_known_args(argv)
    if extra:
        getattr(args, "command_parser", parser).error(f"unrecognized arguments: {' '.join(extra)}")
    args.overrides = list(getattr(args, "overrides", None) or []) + list(getattr(args, "overrides_after", None) or [])
    if args.command is None:
        parser.print_help()
        parser.exit(0)
    if not hasattr(args, "func"):      # a command whose action is missing, e.g. `orchestrate datasets`
        parser.parse_args([args.command, "--help"])
    return args


def main(argv: list[str] | None = None) -> int:
    words = sys.argv[1:] if argv is None else list(argv)
    try:
        args = parse_args(argv)
    except SystemExit as exc:          # a bad command line: argparse said why on stderr
        if exc.code == 2 and "--json" in words:
            _json_failure(_LAST_ERROR or "bad command line", 2)
        raise
    from orchestrator.secrets import RedactingStream, forget_passwords, register_url
    forget_passwords()
    register_url(getattr(args, "store", None))   # its password is masked in every message from here on
    register_url(os.environ.get("STEREO_STORE_URL"))
    streams = sys.stdout, sys.stderr
    sys.stdout, sys.stderr = RedactingStream(sys.stdout), RedactingStream(sys.stderr)  # no print can miss it
    try:
        return _run(args)
    finally:
        sys.stdout, sys.stderr = streams


def _json_failure(message: str, code: int) -> None:
    """`--json` promises one object on stdout: a command that fails prints {"error", "exit"}."""
    from orchestrator.cli.common import emit_json
    emit_json({"error": message, "exit": code})


def _run(args) -> int:
    failure = None
    try:
        code = args.func(args)
    except StereoError as exc:
        # an unreachable store is not the user's input: the work done so far is stored; run again later (the
        # store's module is looked up, not imported: a command that never opened a store pays nothing for it)
        engine = sys.modules.get("orchestrator.store.engine")
        failure = str(exc), 1 if engine is not None and isinstance(exc, engine.StoreUnavailable) else 2
    except KeyboardInterrupt:
        failure = "interrupted", 130
    except BrokenPipeError:            # `orchestrate status | head`: the reader left, nothing more to say
        sys.stderr.close()
        return 0
    except Exception as exc:           # a bug: its traceback, printed through the redacting stderr
        import traceback
        traceback.print_exc()
        failure = f"internal error: {type(exc).__name__}: {exc}", 1
    else:
        return int(code or 0)
    message, code = failure
    if code != 1 or not message.startswith("internal error"):
        print(f"orchestrate: {'error: ' if code != 130 else ''}{message}", file=sys.stderr)
    if getattr(args, "json", False):
        _json_failure(message, code)
    return code


if __name__ == "__main__":
    sys.exit(main())
