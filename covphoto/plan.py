"""``plan``: fly the coverage controller in a kinematic simulation (no I/O, no clock).

Agents are single integrators p_dot = u integrated with a fixed step dt.

Stage 1 (the paper): u_i = -k (p_i - C_i), which descends H_g, until every agent is
slower than ``tol`` m/s.

Stage 2 (``controller="refined"``, beyond the paper): the paper's controller
minimises H_g, which only brackets H_h (Lemma 2); at its limit an agent whose camera
overlaps nobody else's feels no pull from H_h at all.  The refinement descends a
smoothed H_h (the FOV step replaced by a logistic of width eps, annealed from
``softness`` down to a few millimetres) with a step-size search that accepts a move
only when the *true* H_h decreases, so H_h is monotone over this stage.  Each
accepted move is also a kinematic step: it is recorded with dt, its velocity is
(P_new - P) / dt, and the step size is capped so that no agent exceeds ``max_speed``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

from covphoto.coverage import Coverage
from covphoto.errors import InputError

CONTROLLERS = ("paper", "refined")


@dataclass(frozen=True)
class PlanResult:
    """Trajectory and costs of a :func:`plan` run.

    Attributes
    ----------
    positions : ndarray, shape (T, n, 2)
        Positions at every step, ``positions[0]`` the initial configuration.
    H_h, H_g : ndarray, shape (T,)
        Costs at every step.
    stage : ndarray, shape (T,)
        0 for the paper's controller, 1 for refinement steps.
    converged : bool
        Stage 1 reached speeds below ``tol`` (and stage 2, when run, its step floor)
        within ``max_steps``.
    dt : float
    """

    positions: NDArray[np.float64]
    H_h: NDArray[np.float64]
    H_g: NDArray[np.float64]
    stage: NDArray[np.int8]
    converged: bool
    dt: float
    beta: float = field(default=0.0)

    @property
    def final(self) -> NDArray[np.float64]:
        """The last configuration, shape (n, 2)."""
        return self.positions[-1]

    @property
    def initial(self) -> NDArray[np.float64]:
        return self.positions[0]

    @property
    def steps(self) -> int:
        """Number of integration steps taken (T - 1)."""
        return len(self.positions) - 1

    @property
    def upper(self) -> NDArray[np.float64]:
        """H_g / beta^2 at every step (Lemma 2's upper bound)."""
        return self.H_g / self.beta**2


def plan(
    cov: Coverage,
    initial: ArrayLike,
    controller: str = "refined",
    *,
    dt: float = 0.05,
    gain: float = 1.0,
    max_speed: float | None = None,
    max_steps: int = 3000,
    tol: float = 1e-3,
    softness: float = 0.08,
    progress: Callable[[int, float, float], None] | None = None,
) -> PlanResult:
    """Drive agents from ``initial`` to an imaging configuration.

    Parameters
    ----------
    cov : Coverage
    initial : array_like, shape (n, 2)
        Start positions; every one must lie in Q.
    controller : {"refined", "paper"}
        ``"paper"``: the paper's controller (eq. 2) only.  ``"refined"``: then the
        H_h refinement stage described in the module docstring.
    dt : float
        Integration step (s).
    gain : float
        Controller gain k (1/s); ``gain * dt`` must be <= 1 so that the Euler step
        stays inside the convex Q.
    max_speed : float, optional
        Per-agent speed limit (m/s).
    max_steps : int
        Total step budget over both stages.
    tol : float
        Stage 1 stops when every agent is slower than this (m/s).
    softness : float
        Initial smoothing width eps of the refinement (m).
    progress : callable, optional
        Called as ``progress(step, H_h, H_g)`` after every step.

    Returns
    -------
    PlanResult
    """
    if controller not in CONTROLLERS:
        raise InputError(f"unknown controller {controller!r} (choose paper or refined)")
    if not (dt > 0 and gain > 0 and gain * dt <= 1.0):
        raise InputError(f"need dt > 0, gain > 0 and gain * dt <= 1, got dt={dt}, gain={gain}")
    if max_steps < 1:
        raise InputError(f"max_steps must be >= 1, got {max_steps}")
    P = cov._positions(initial).copy()
    outside = ~cov.region.contains(P)
    if outside.any():
        k = int(np.flatnonzero(outside)[0])
        raise InputError(f"initial position of agent {k} {P[k].tolist()} is outside the region")
    region = cov.region
    traj, hh, hg, stage = [P.copy()], [], [], [0]
    ev = cov.evaluate(P)
    hh.append(ev.H_h), hg.append(ev.H_g)
    converged = False
    step = 0
    # Stage 1: the paper's controller.
    while step < max_steps:
        U = cov._limit(-gain * (ev.positions - ev.centroids), max_speed)
        if np.linalg.norm(U, axis=1).max() < tol:
            converged = True
            break
        P = region.project(P + dt * U)
        ev = cov.evaluate(P)
        step += 1
        traj.append(P.copy()), hh.append(ev.H_h), hg.append(ev.H_g), stage.append(0)
        if progress:
            progress(step, ev.H_h, ev.H_g)

    if controller == "refined" and step < max_steps:
        vmax = max_speed if max_speed is not None else 0.5
        eps = softness
        H, G = cov.smoothed_h_gradient(P, eps)
        alpha = None
        floor = 1e-4  # m: moves smaller than this are not worth flying
        stage2_done = False
        while step < max_steps:
            gnorm = np.linalg.norm(G, axis=1).max()
            if gnorm <= 0:
                stage2_done = eps <= 0.005
                if stage2_done:
                    break
                eps *= 0.5
                H, G = cov.smoothed_h_gradient(P, eps)
                continue
            if alpha is None:
                alpha = 0.02 / gnorm
            move = -alpha * G
            m = np.linalg.norm(move, axis=1).max()
            if m > vmax * dt:
                move *= vmax * dt / m
                m = vmax * dt
            if m < floor:
                if eps <= 0.005:
                    stage2_done = True
                    break
                eps *= 0.5  # anneal towards the true step
                alpha = None
                H, G = cov.smoothed_h_gradient(P, eps)
                continue
            cand = region.project(P + move)
            H_new, G_new = cov.smoothed_h_gradient(cand, eps)
            if H_new < H:
                P, H, G = cand, H_new, G_new
                alpha *= 1.5
                ev = cov.evaluate(P)
                step += 1
                traj.append(P.copy()), hh.append(ev.H_h), hg.append(ev.H_g), stage.append(1)
                if progress:
                    progress(step, ev.H_h, ev.H_g)
            else:
                alpha *= 0.3
        converged = converged and stage2_done

    return PlanResult(
        positions=np.array(traj),
        H_h=np.array(hh),
        H_g=np.array(hg),
        stage=np.array(stage, dtype=np.int8),
        converged=converged,
        dt=dt,
        beta=cov.beta,
    )
