"""`halo` command line: parses arguments, then calls the library. Errors print one line and exit 2.

One module per command group (`data`, `training`, `vqa`, `analysis`, `jobs`), each adding its
commands to the parser; `common` holds what they share."""

from __future__ import annotations

import argparse
import errno
import os
import sys

from halo_policy.cli import analysis, data, jobs, training, vqa


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="halo", description="HALO: memory tasks, demonstrations, policies")
    sub = p.add_subparsers(dest="command", required=True)
    for group in (data, training, vqa, analysis, jobs):  # the order `halo --help` lists them in
        group.add_commands(sub)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        args.fn(args)
    except ValueError as e:  # our clear input errors (DatasetError included): one line, no traceback
        print(f"halo: error: {e}", file=sys.stderr)
        return 2
    except BrokenPipeError:  # `halo data info | head`: the reader left; stop quietly, as Unix tools do
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())  # the exit's flush must not fail again
        return 141  # what a shell reports for a command ended by SIGPIPE
    except OSError as e:
        if e.errno not in (errno.ENOSPC, errno.EDQUOT):
            raise
        # every write is atomic (a temporary file renamed into place): what was finished is kept
        where = f" writing {e.filename}" if e.filename else ""
        print(f"halo: error: no space left on the device{where}; free some and rerun the same command: finished "
              "files are kept and it resumes" + (" (with --resume)" if args.fn is training.cmd_train else ""),
              file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        again = "rerun it with --resume to continue" if args.fn is training.cmd_train and not args.resume else \
            "rerun the same command to resume"
        print(f"halo: interrupted; {again}", file=sys.stderr)
        return 130
    return 0
