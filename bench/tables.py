"""The one way the bench scripts print their results: a Markdown table, then the summary lines under it."""

from __future__ import annotations

from collections.abc import Sequence


def print_table(head: Sequence[str], rows: Sequence[Sequence[str]], notes: Sequence[str] = ()) -> None:
    """Print ``rows`` under ``head`` as a Markdown table (as docs/ quotes it), then a blank line and ``notes``."""
    print("| " + " | ".join(head) + " |")
    print("|" + "---|" * len(head))
    for r in rows:
        print("| " + " | ".join(r) + " |")
    if notes:
        print()
        for line in notes:
            print(line)
