"""A breach of the separation is an outcome of its own and a non-zero exit, for the fleet and for an agent.

The breach is scripted: the safety limits the shell hands its supervisor keep 0.3 m where the mission asks
for 1.0 m (a filter that is wrong, however it came to be), and fixed targets 0.5 m apart send two vehicles
there.  The separation watch judges measured positions against the mission's d_min, not against what the
filter was told, so it must catch the filter's failure.  Flown by the real Fleet / run_agent and pymavlink
backend over the PX4-like emulator on virtual time.
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from flying import fast_mission  # noqa: E402
from virtual_fleet import fly_virtual, fly_virtual_agents  # noqa: E402

import mission.core.motion  # noqa: E402
import mission.shell.agent  # noqa: E402
import mission.shell.fleet  # noqa: E402
from mission.core.outcome import EXIT_BREACH, Outcome, exit_status  # noqa: E402

LAYOUT = np.array([[1.5, 3.0], [4.5, 3.0]])  # 3 m apart on the 6 m square
TARGETS = np.array([[2.75, 3.0], [3.25, 3.0]])  # 0.5 m apart: under the mission's 1.0 m


def too_little_separation(module, monkeypatch) -> None:
    """The shell's supervisor keeps 0.3 m (its filter's limits, with no margin from measurement), the mission
    asks for 1.0 m."""
    real = module.safety_limits
    monkeypatch.setattr(module, "safety_limits", lambda cfg: dataclasses.replace(real(cfg), min_separation=0.3))
    monkeypatch.setattr(mission.core.motion.Motion, "limits_for", lambda self, name: self.limits)


def toward(target: np.ndarray, P: np.ndarray) -> np.ndarray:
    """Straight at ``target`` (row by row), at most 1 m/s."""
    d = target - P
    return d * np.minimum(1.0, 1.0 / np.maximum(np.linalg.norm(d, axis=-1, keepdims=True), 1e-9))


def to_targets(P: np.ndarray) -> np.ndarray:
    """The fleet's controller: vehicle i to target i."""
    return toward(TARGETS[: len(P)], P)


def test_a_fleet_that_breaches_the_separation_ends_in_breach_with_its_images(monkeypatch):
    cfg = fast_mission()
    too_little_separation(mission.shell.fleet, monkeypatch)
    result, _, _ = fly_virtual(cfg, LAYOUT, controller=to_targets)
    assert result.control_outcome is Outcome.CONVERGED  # the control phase itself says converged ...
    assert result.outcome is Outcome.BREACH and not result.converged  # ... the mission does not
    assert exit_status(result.outcome, landed=True) == EXIT_BREACH
    b = result.breaches[0]
    assert b["kind"] == "separation" and sorted(b["vehicles"]) == ["sys1", "sys2"], result.breaches
    assert b["distance"] < cfg.min_separation and b["limit"] == cfg.min_separation
    assert b["phase"] in ("control", "hold", "capture", "return", "landing"), b
    assert result.min_separation == b["distance"] or result.min_separation <= b["distance"]
    assert result.reason.startswith("separation breached: sys1 and sys2"), result.reason
    assert "breach" in result.to_dict()["outcome"] and result.to_dict()["breaches"] == result.breaches
    assert len(result.captures) == 2  # the images are kept
    assert all(v["landed"] for v in result.vehicles.values())


def test_a_fleet_that_keeps_its_separation_reports_no_breach(monkeypatch):
    cfg = fast_mission()
    result, _, _ = fly_virtual(cfg, LAYOUT, controller=to_targets)  # the real limits: the filter holds them apart
    assert result.outcome is Outcome.CONVERGED and result.breaches == [], result.breaches
    assert result.min_separation >= cfg.min_separation


def test_an_agent_that_breaches_the_separation_ends_in_breach(monkeypatch):
    cfg = fast_mission()
    too_little_separation(mission.shell.agent, monkeypatch)

    class Targets:  # the agent's controller: row 0 is its own vehicle, the others its neighbours
        stage = 1

        def __init__(self, *a, **kw) -> None:
            self.stages = 1

        def __call__(self, P):
            own = TARGETS[int(np.argmin(np.linalg.norm(TARGETS - P[0], axis=1)))]  # the nearer target is ours
            U = np.zeros_like(P)
            U[0] = toward(own, P[0])
            return U

        def advance(self) -> bool:
            return False

        def describe(self) -> str:
            return "stage 1"

        def restart(self) -> None:
            pass

    monkeypatch.setattr(mission.shell.agent, "AgentController", Targets)
    results = fly_virtual_agents(cfg, LAYOUT)
    for r in results:
        assert r.control_outcome == "converged" and r.outcome == "breach", (r.name, r.outcome, r.reason)
        assert r.breaches and r.breaches[0]["kind"] == "separation", r.breaches
        assert r.breaches[0]["distance"] < cfg.min_separation
        assert r.min_separation < cfg.min_separation
        assert r.landed
