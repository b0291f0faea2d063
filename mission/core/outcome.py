"""How a mission ends, and the exit status each ending gives ``covphoto fly`` and ``covphoto agent``.

One table, used by both commands and listed in the README:

======  ===========  ==============================================================================
status  outcome      meaning
======  ===========  ==============================================================================
0       converged    the fleet converged, captured, and every vehicle landed (or was dropped)
1       failed       the mission could not be flown to the end (too few vehicles reached control,
                     own vehicle lost, no neighbour heard, no vehicle answering on the link), or a
                     vehicle was not confirmed landed
2       (bad input)  a flag, file or value was refused before anything flew (``covphoto.cli``)
2       refused      the vehicles answered, but the separation cannot hold (take-off points too close,
                     positions less certain than the margin): refused before any vehicle armed
3       timeout      not converged within the convergence timeout; every vehicle held and landed
4       breach       two airborne vehicles came closer than the minimum separation, or one went further
                     outside Q than the fence tolerance, by measured positions, at any moment from the
                     first take-off to the last touchdown (whatever the control phase's own outcome;
                     the images are kept)
130     aborted      stopped by SIGINT / SIGTERM; every vehicle held and landed
======  ===========  ==============================================================================
"""

from __future__ import annotations

import enum


class Outcome(enum.Enum):
    """How the control phase of a mission ended."""

    CONVERGED = "converged"
    TIMEOUT = "timeout"
    ABORTED = "aborted"
    FAILED = "failed"
    REFUSED = "refused"
    BREACH = "breach"


EXIT_OK = 0
EXIT_FAILED = 1
EXIT_INPUT = 2
EXIT_TIMEOUT = 3
EXIT_BREACH = 4
EXIT_ABORTED = 130


def exit_status(outcome: Outcome, landed: bool) -> int:
    """The process exit status of a mission that ended with ``outcome``.

    Parameters
    ----------
    outcome : Outcome
    landed : bool
        Every vehicle we flew is confirmed on the ground (or was dropped after losing its link).

    Returns
    -------
    int
        See the module table; a vehicle left in the air makes any outcome a failure (1).
    """
    if not landed:
        return EXIT_FAILED
    return {Outcome.CONVERGED: EXIT_OK, Outcome.TIMEOUT: EXIT_TIMEOUT, Outcome.ABORTED: EXIT_ABORTED,
            Outcome.FAILED: EXIT_FAILED, Outcome.REFUSED: EXIT_INPUT, Outcome.BREACH: EXIT_BREACH}[outcome]


def judged(outcome: Outcome, breached: bool) -> Outcome:
    """The mission's outcome once its separation record is read: a breach is never a success.

    A breach outranks every outcome of the control phase (converged, timeout, failed, aborted): it is what
    an operator must hear first.  Only a vehicle not confirmed landed outranks it (:func:`exit_status`).
    """
    return Outcome.BREACH if breached else outcome
