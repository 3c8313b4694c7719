"""What the command groups share: options, output, checks."""

from __future__ import annotations

from pathlib import Path


# --- helpers ----------------------------------------------------------------------------------
def _parse_options(items: list[str]) -> dict:
    """`KEY=VALUE` pairs; values parsed as JSON where they can be (numbers, booleans)."""
    from halo_policy.stages import parse_options

    return parse_options(items, "--policy-option")


def _require_dataset(directory: str) -> None:
    if not Path(directory).is_dir():
        raise ValueError(f"dataset directory {directory!r} does not exist")


def _write_json(path, obj) -> None:
    from halo_policy.data.store import write_json

    write_json(path, obj)


def _print_table(header, rows) -> None:
    widths = [max(len(str(x)) for x in col) for col in zip(header, *rows)]
    line = "  ".join(f"{h:<{w}}" for h, w in zip(header, widths)).rstrip()
    print(line)
    print("-" * len(line))
    for row in rows:
        print("  ".join(f"{c:<{w}}" for c, w in zip(row, widths)).rstrip())
