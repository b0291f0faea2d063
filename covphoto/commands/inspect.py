"""``covphoto inspect RECORDING.rrd [--json]``: summarise a recorded run.

Reads a recording written by any covphoto command (rerun-sdk's own reader)
and prints its vehicles, duration, final positions and costs, captures,
minimum separation, mode changes, failsafes and dropped vehicles. A recording
cut short (a killed process) is read as far as it goes, with a warning.
"""

from __future__ import annotations

import argparse

HELP = "summarise a recording (.rrd) of a plan, simulation or flight"


def configure(parser: argparse.ArgumentParser) -> None:
    """Add the inspect flags."""
    parser.add_argument("recording", metavar="RECORDING.rrd", help="a recording written by covphoto")
    parser.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    parser.add_argument(
        "--screenshot",
        metavar="PNG",
        default=None,
        help="also render the recording with rerun's bundled viewer (headless; needs a Vulkan driver) to PNG",
    )


def run(args: argparse.Namespace) -> int:
    """Read, summarise, print; exit status 0 (also for an incomplete recording)."""
    import json
    import logging
    import sys

    from covphoto import inspect

    log = logging.getLogger("covphoto.inspect")
    rec = inspect.read(args.recording)
    for note in rec.warnings:
        print(f"covphoto inspect: warning: {note}", file=sys.stderr)
    summary = inspect.summarize(rec)
    if args.screenshot:
        log.info("rendering %s", args.screenshot)
        try:
            summary["screenshot"] = str(inspect.render_screenshot(args.recording, args.screenshot))
        except RuntimeError as exc:
            print(f"covphoto inspect: warning: no screenshot: {exc}", file=sys.stderr)
    if args.json:
        print(json.dumps(summary))
    else:
        print(inspect.format_summary(summary))
    return 0
