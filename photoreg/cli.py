"""The ``photoreg`` command: thin, one subcommand per pipeline step, plus ``demo`` and ``info``.

Errors of the :class:`~photoreg.errors.PhotoregError` family are printed as one message without a
traceback (``--debug`` shows it); bad input exits with status 2.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import sys
import time
from pathlib import Path

from . import __version__
from .errors import InputError, PhotoregError

log = logging.getLogger("photoreg")

# Subcommands register themselves here: name -> (help, add_arguments(parser), run(args) -> int)
COMMANDS: dict[str, tuple] = {}


def register(name: str, help: str, add_arguments, run) -> None:
    """Add a subcommand: ``add_arguments(parser)`` declares its options, ``run(args)`` returns the exit code."""
    COMMANDS[name] = (help, add_arguments, run)


def number(kind=float, *, ge=None, gt=None, le=None, lt=None):
    """An argparse ``type``: a finite number of ``kind`` in the range; NaN, infinities and values out of range
    are refused with the flag's name (exit 2, as other bad input)."""
    from .config import out_of_range

    def parse(text: str):
        try:
            v = kind(text)
        except ValueError:
            v = None
        want = out_of_range(v, ge=ge, gt=gt, le=le, lt=lt, integer=kind is int)
        if want:
            raise argparse.ArgumentTypeError(f"must be {want}, got {text!r}")
        return v

    parse.__name__ = kind.__name__
    return parse


def file_stem(text: str) -> str:
    """An argparse ``type``: the base name of output files (``--stem``, ``--name``), a plain name that stays in
    the output folder (no path separators, not ``.``/``..``, not empty)."""
    if not text or text in (".", "..") or "/" in text or "\\" in text or "\0" in text:
        raise argparse.ArgumentTypeError(f"must be a plain file name (no folders: the files go into --out), "
                                         f"got {text!r}")
    return text


@contextlib.contextmanager
def flag_errors(flags: dict):
    """Options built from command-line flags: an error of one of their fields (``{"pmvs.poisson_depth":
    "--depth"}``) names the flag instead."""
    try:
        yield
    except InputError as e:
        flag = flags.get(e.field)
        if flag is None or e.path is not None:
            raise
        raise InputError(e.message, field=flag) from None


def _print(msg: str = "") -> None:
    print(msg, flush=True)


# ----------------------------------------------------------------------------- info
def _add_info(p):
    p.add_argument("files", nargs="+", type=Path, help="scan, mesh or camera file(s)")
    p.add_argument("--json", action="store_true", help="print JSON")


def _run_info(args) -> int:
    from .info import describe

    for f in args.files:
        d = describe(f)
        if args.json:
            _print(json.dumps(d, indent=2, default=str))
        else:
            _print(f"{f}:")
            _print_fields(d, "  ")
    return 0


def _fmt_value(v) -> str:
    if isinstance(v, float):  # georeferenced coordinates keep their millimetres
        return f"{v:.3f}" if abs(v) >= 1e4 else f"{v:.6g}"
    if isinstance(v, (list, tuple)) and v and all(isinstance(x, (int, float)) for x in v):
        return "[" + ", ".join(_fmt_value(x) for x in v) + "]"
    if isinstance(v, (list, tuple)):
        return ", ".join(str(x) for x in v) if v else "none"
    return "none" if v is None else str(v)


def _print_fields(d: dict, indent: str) -> None:
    """One ``key: value`` line per field; a nested summary (one scan of a file) indented below its key."""
    for k, v in d.items():
        if isinstance(v, dict):
            _print(f"{indent}{k}:")
            _print_fields(v, indent + "  ")
        else:
            _print(f"{indent}{k}: {_fmt_value(v)}")


COMMANDS["info"] = ("summarise a scan, mesh or camera file", _add_info, _run_info)


# ----------------------------------------------------------------------------- demo
def _add_demo(p):
    # dest "out": the output folder gets the same check as every command's --out (_check_out_folder)
    p.add_argument("out", nargs="?", type=Path, default=Path("demo"), metavar="DIR",
                   help="output folder (default: ./demo)")
    p.set_defaults(out_arg="DIR")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--photos", type=number(int, ge=2), default=12, help="number of photos of the grotto (≥ 2)")
    p.add_argument("--quick", action="store_true", help="smaller photos and scan")


def _run_demo(args) -> int:
    from .demo import run_demo

    return run_demo(args.out, seed=args.seed, n_photos=args.photos, quick=args.quick, echo=_print)


COMMANDS["demo"] = ("make the synthetic grotto and run register on it (not texture); errors against its ground "
                    "truth", _add_demo, _run_demo)


def _load_plugins() -> None:
    """Import the modules that add subcommands (each registers itself in COMMANDS)."""
    import importlib

    for mod in ("photoreg.commands",):
        try:
            importlib.import_module(mod)
        except ModuleNotFoundError as e:
            if e.name != mod:
                raise


def build_parser() -> argparse.ArgumentParser:
    _load_plugins()
    p = argparse.ArgumentParser(prog="photoreg", description="Register photographs to laser scans; write "
                                "calibrated cameras and textured meshes.")
    p.add_argument("--version", action="version", version=f"photoreg {__version__}")
    p.add_argument("--debug", action="store_true", help="show tracebacks and debug logging")
    p.add_argument("-q", "--quiet", action="store_true", help="warnings and errors only")
    # the same two flags after the subcommand (photoreg register -q PROJECT); absent there, they leave
    # the top-level values alone
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--debug", action="store_true", default=argparse.SUPPRESS, help="show tracebacks and debug "
                        "logging")
    common.add_argument("-q", "--quiet", action="store_true", default=argparse.SUPPRESS,
                        help="warnings and errors only")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")
    for name, (hlp, add, _run) in COMMANDS.items():
        sp = sub.add_parser(name, help=hlp, description=hlp, parents=[common])
        add(sp)
    return p


def _check_out_folder(args) -> None:
    """Every ``--out`` (and ``demo``'s DIR) is a folder: one that exists as a file (or lies under a file) is
    refused before any work is done. A command whose ``--out`` is one file (``pick``: ``out_file`` set)
    has it refused when it is an existing folder; an existing file is overwritten."""
    out = getattr(args, "out", None)
    if not isinstance(out, Path):
        return
    flag = getattr(args, "out_arg", "--out")
    if getattr(args, "out_file", False):
        if out.is_dir():
            raise InputError(f"is a folder; {flag} names the {args.out_file} file to write (it is overwritten if it "
                             "exists)", path=out, field=flag)
        out = out.parent
    for p in (out, *out.parents):
        if p.exists():
            if not p.is_dir():
                what = f"the folder of the {args.out_file} file" if getattr(args, "out_file", False) else \
                    "the output folder"
                raise InputError(f"exists and is not a folder; {flag} names {what}", path=p, field=flag)
            break


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    level = logging.DEBUG if args.debug else (logging.WARNING if args.quiet else logging.INFO)
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s", stream=sys.stderr)
    if not args.command:  # as argparse does for a missing argument: the usage on stderr, status 2
        parser.print_help(sys.stderr)
        print("photoreg: error: choose a COMMAND", file=sys.stderr)
        return 2
    _help, _add, run = COMMANDS[args.command]
    t0 = time.perf_counter()
    try:
        _check_out_folder(args)
        rc = run(args)
    except PhotoregError as e:
        if args.debug:
            raise
        print(f"photoreg {args.command}: error: {e}", file=sys.stderr)
        return e.exit_code
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except (FileNotFoundError, PermissionError, IsADirectoryError, FileExistsError, NotADirectoryError) as e:
        if args.debug:
            raise
        print(f"photoreg {args.command}: error: {InputError(str(e))}", file=sys.stderr)
        return 2
    log.debug("%s finished in %.1f s", args.command, time.perf_counter() - t0)
    return int(rc or 0)


if __name__ == "__main__":
    raise SystemExit(main())
