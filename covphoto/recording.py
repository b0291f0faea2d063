"""Rerun recordings of covphoto runs: the one module that knows the entity tree.

Every command (``plan``, ``sim``, ``fly``, ``agent``, ``compare``,
``reconstruct``) records what it does into a rerun recording (``.rrd``) by
handing plain numpy values to a :class:`Recorder`; only this module knows
entity paths, archetypes, colours and the default blueprint, in the manner of
rerun's ``structure_from_motion`` example::

    parser = argparse.ArgumentParser()
    recording.add_args(parser)          # rerun's own flags + --no-rrd, --runs-dir
    args = parser.parse_args()
    rec = recording.open(args, "covphoto", "plan")
    rec.log_region(region.vertices)
    rec.log_density(phi, region)
    for k, P in enumerate(positions):
        rec.log_step(k, P, costs={"H_h": ..., "H_g": ..., "upper": ...}, radius=0.5)
    rec.close()                         # prints the recording's path on stderr

By default a recording goes to ``runs/<command>-<UTC timestamp>.rrd``; a viewer
is never spawned (a companion computer has no display): ``--connect`` streams
to a running viewer, ``--serve`` hosts the web viewer.

Entity tree (region frame: east-north-up metres, z up)::

    /run                                 TextDocument: command and arguments (static)
    /world                               ViewCoordinates RIGHT_HAND_Z_UP (static)
    /world/region                        LineStrips3D: the region outline (static)
    /world/density                       Mesh3D: phi as colours over Q (static)
    /world/agents                        Points3D with labels          [step, time]
    /world/agents/fov                    Ellipsoids3D: flat translucent FOV discs [step, time]
    /world/cells                         LineStrips3D: second-order cells, colour per pair
    /world/trajectories                  LineStrips3D: one segment per agent and step
                                         (the blueprint shows its whole history)
    /world/vehicles/<id>                 Points3D: vehicle position on the map (ground plane)  [time]
    /world/cameras/<name>                Transform3D + Pinhole: camera pose at capture (true 3D;
                                         shown in the "Cameras in 3D" view, not on the map)
    /world/cameras/<name>/image          Image (JPEG-compressed)
    /world/trails/<id>                   LineStrips3D: the vehicle's path, one piece per flush
                                         (the blueprint shows its whole history)
    /costs/H_h, /costs/H_g, /costs/upper Scalars (upper = H_g / beta^2)
    /vehicles/altitude|speed|armed|link/<id>  Scalars (m, m/s, 0/1, 0/1)  [time]
    /vehicles/mode/<id>                  TextLog, one row per mode change
    /events[/<kind>[/<vehicle>]]         TextLog: fleet events, STATUSTEXT; kinds such as
                                         "failsafe", "dropped", "capture", "statustext"
    /reconstruction/<name>/points        Points3D: reconstructed cloud (static)
    /reconstruction/<name>/cameras       Points3D camera centres + LineStrips3D view axes
    /comparison                          TextDocument (markdown table)

Timelines: ``step`` (sequence: planner iteration or fleet-loop cycle) and
``time`` (duration: seconds of flight, from the caller's injected clock).

Cost: a flight loop must never wait for logging. Every ``log_*`` call only
copies its arrays onto a bounded queue (a full queue drops and counts, it never
blocks); a worker thread builds the archetypes, handing the GIL back after each
call, and the SDK encodes and writes in its own threads. Vehicle states are
buffered per vehicle and sent as columns about once a second. Measured in
``bench/bench_logging.py``.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import functools
import logging
import os
import queue
import re
import sys
import threading
import time as _time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

__all__ = [
    "Recorder",
    "add_args",
    "open",
    "blueprint",
    "entity_id",
    "COST_NAMES",
    "EVENT_LEVELS",
]

#: The three cost curves, in the order they are plotted.
COST_NAMES: tuple[str, ...] = ("H_h", "H_g", "upper")
#: Text-log levels accepted by :meth:`Recorder.log_event`.
EVENT_LEVELS: tuple[str, ...] = ("TRACE", "DEBUG", "INFO", "WARN", "ERROR", "CRITICAL")

# A colour-blind-safe qualitative palette (Okabe-Ito, then Tableau) for agents and cells.
_PALETTE = np.array(
    [
        [0, 114, 178], [230, 159, 0], [0, 158, 115], [204, 121, 167], [86, 180, 233],
        [213, 94, 0], [240, 228, 66], [148, 103, 189], [140, 86, 75], [127, 127, 127],
        [188, 189, 34], [23, 190, 207], [214, 39, 40], [44, 160, 44], [31, 119, 180],
        [255, 127, 14],
    ],
    dtype=np.uint8,
)
# Anchors of matplotlib's viridis, enough for a smooth density ramp without matplotlib.
_VIRIDIS = np.array(
    [[68, 1, 84], [72, 40, 120], [62, 73, 137], [49, 104, 142], [38, 130, 142],
     [31, 158, 137], [53, 183, 121], [110, 206, 88], [181, 222, 43], [253, 231, 37]],
    dtype=float,
)
_MAP_Z = 0.0  # plan agents sit on the map plane; flights carry their own altitude
_log = logging.getLogger("covphoto.recording")
_QUEUE_MAX = 20_000  # pending calls; beyond this calls are dropped (counted), never waited for
_VEHICLE_FLUSH_ROWS = 20  # ~1 s at the 20 Hz fleet rate
_VEHICLE_FLUSH_SECONDS = 1.0


def entity_id(value: object) -> str:
    """Return ``value`` as one safe entity-path component (vehicle ids, camera names).

    Examples
    --------
    >>> entity_id(3), entity_id("tello 10.0.0.2")
    ('3', 'tello_10_0_0_2')
    """
    text = re.sub(r"[^A-Za-z0-9_\-]+", "_", str(value)).strip("_")
    return text or "_"


# ---------------------------------------------------------------------------------------------
# Flags


def add_args(parser: argparse.ArgumentParser | argparse._ArgumentGroup) -> None:
    """Add the recording flags to a command's parser.

    These are rerun's own script flags (``rr.script_add_args``: ``--save``,
    ``--connect``, ``--url``, ``--serve``, ``--headless``, ``--stdout``) plus
    ``--no-rrd`` and ``--runs-dir``, in an argument group of their own. A flag the
    command already defines is left to the command (``fly --connect URL`` names
    vehicle links; ``--url`` then alone streams to a viewer).

    Parameters
    ----------
    parser
        The subcommand's parser.
    """
    import rerun as rr

    group = parser.add_argument_group(
        "recording (rerun)",
        "By default the run is recorded to RUNS_DIR/<command>-<time>.rrd; no viewer is spawned.",
    )
    # Take rerun's own definitions, but leave a command its own flag where names clash
    # (``fly --connect`` names vehicle links; there ``--url`` alone reaches a viewer).
    rerun_flags = argparse.ArgumentParser(add_help=False)
    rr.script_add_args(rerun_flags)
    taken = parser._option_string_actions
    for action in rerun_flags._actions:
        if any(opt in taken for opt in action.option_strings) or any(a.dest == action.dest for a in parser._actions):
            continue
        group._add_action(action)
    group.add_argument("--no-rrd", action="store_true", help="don't write the default .rrd file")
    group.add_argument(
        "--runs-dir",
        default=os.environ.get("COVPHOTO_RUNS_DIR", "runs"),
        metavar="DIR",
        help="folder for the default recording (default: $COVPHOTO_RUNS_DIR or runs)",
    )


def default_path(runs_dir: str | os.PathLike[str], command: str, now: _dt.datetime | None = None) -> Path:
    """Return a fresh ``runs_dir/<command>-<UTC timestamp>.rrd`` path (not yet created).

    Parameters
    ----------
    runs_dir
        Folder of recordings; created if missing.
    command
        Subcommand name, the file's prefix.
    now
        The time to stamp (default: the current UTC time).
    """
    now = now or _dt.datetime.now(_dt.timezone.utc)
    folder = Path(runs_dir)
    folder.mkdir(parents=True, exist_ok=True)
    stem = f"{entity_id(command)}-{now.strftime('%Y%m%dT%H%M%SZ')}"
    path = folder / f"{stem}.rrd"
    k = 1
    while path.exists():  # two runs in the same second
        path = folder / f"{stem}-{k}.rrd"
        k += 1
    return path


def open(  # noqa: A001  # module-level verb, as in ``recording.open(args, ...)``
    args: argparse.Namespace,
    app_id: str,
    command: str,
    *,
    argv: Sequence[str] | None = None,
) -> Recorder:
    """Start recording one run according to the flags of :func:`add_args`.

    Parameters
    ----------
    args
        Parsed arguments (missing recording flags mean the defaults).
    app_id
        Rerun application id (``"covphoto"``); recordings of one app share blueprints.
    command
        The subcommand being recorded (names the default file).
    argv
        The command line to store under ``/run`` (default ``sys.argv``).

    Returns
    -------
    Recorder
        A disabled recorder (every method a no-op) when ``--no-rrd`` is given
        and no other sink is asked for.

    Raises
    ------
    covphoto.errors.InputError
        ``--stdout`` together with ``--json`` (both want standard output).
    """
    import rerun as rr

    from covphoto.errors import InputError

    get = lambda name, default=None: getattr(args, name, default)  # noqa: E731
    if get("stdout") and get("json"):
        raise InputError("--stdout: the recording and --json cannot both use standard output")
    stream = rr.RecordingStream(app_id, recording_id=None)
    bp = blueprint()
    path: Path | None = None
    serve_url: str | None = None
    if get("stdout"):
        # rerun's stdout sink replaces all others, so no file is written; the recording owns
        # standard output, so the command's own text goes to stderr from here on.
        stream.stdout(default_blueprint=bp)
        sys.stdout = sys.stderr
    else:
        sinks: list[Any] = []
        if not get("no_rrd"):
            path = Path(get("save")) if get("save") else default_path(get("runs_dir") or "runs", command)
            path.parent.mkdir(parents=True, exist_ok=True)
            sinks.append(rr.FileSink(str(path)))
        # ``is True``: a command may own ``--connect`` for something else (fly's vehicle links).
        if get("connect") is True or get("url"):
            sinks.append(rr.GrpcSink(get("url")))
        if get("serve"):
            server = rr.GrpcServerSink()
            sinks.append(server)
        if not sinks:
            return Recorder(None, command=command)
        stream.set_sinks(*sinks, default_blueprint=bp)
        if get("serve"):
            serve_url = server.uri
            rr.serve_web_viewer(open_browser=not get("headless"), connect_to=serve_url)
    rec = Recorder(stream, command=command, path=path, serve=bool(get("serve")))
    argv = list(sys.argv if argv is None else argv)
    if argv:
        argv[0] = Path(argv[0]).name  # the program, not where it is installed
    rec._log_run(argv)
    return rec


# ---------------------------------------------------------------------------------------------
# Blueprint


def blueprint(
    *,
    region_bounds: Sequence[float] | None = None,
    cameras: Sequence[str] = (),
    reconstructions: Sequence[str] = (),
    has_vehicles: bool = True,
    vehicles: Sequence[str] = (),
    has_events: bool = True,
    has_table: bool = False,
    timeline: str = "step",
    has_map: bool = True,
) -> Any:
    """Build the default layout: map, cost plots, vehicles, events, cameras, 3D reconstruction.

    Parameters
    ----------
    region_bounds
        ``(xmin, ymin, xmax, ymax)`` of the region, to aim the map's eye straight down at it.
    cameras
        Camera entity names (under ``/world/cameras``) to give image views (at most 6).
    reconstructions
        Names under ``/reconstruction`` that exist (a 3D view is added if any).
    has_vehicles
        Whether to show the per-vehicle plots.
    vehicles
        Vehicle ids, whose trails the map shows whole.
    has_events
        Whether to show the event log (else the ``/run`` command line).
    has_table
        Whether to show the ``/comparison`` document.
    timeline
        The timeline selected on opening: ``"step"`` for plans, ``"time"`` for flights.
    has_map
        Whether anything was put on the map (region, agents, vehicles).

    Returns
    -------
    rerun.blueprint.Blueprint
    """
    import rerun.blueprint as rrb

    forever = [
        rrb.VisibleTimeRange(timeline, start=rrb.TimeRangeBoundary.infinite(), end=rrb.TimeRangeBoundary.cursor_relative())
        for timeline in ("step", "time")
    ]
    eye = None
    if region_bounds is not None:
        xmin, ymin, xmax, ymax = (float(v) for v in region_bounds)
        cx, cy, span = (xmin + xmax) / 2, (ymin + ymax) / 2, max(xmax - xmin, ymax - ymin)
        # Straight down, north up, the region filling the view: a map.
        eye = rrb.EyeControls3D(position=[cx, cy, 1.3 * span], look_target=[cx, cy, 0.0], eye_up=[0.0, 1.0, 0.0])
    map_view = rrb.Spatial3DView(
        origin="/world",
        contents=["+ /world/**", "- /world/cameras/**"],
        name="Map",
        eye_controls=eye,
        overrides={
            path: rrb.VisibleTimeRanges(forever)
            for path in ["/world/trajectories", *[f"/world/trails/{v}" for v in vehicles]]
        },
    )
    right: list[Any] = [
        rrb.TimeSeriesView(origin="/costs", contents=["/costs/H_h", "/costs/H_g"], name="Costs H_h, H_g"),
        rrb.TimeSeriesView(origin="/costs", contents="/costs/upper", name="Lemma 2 bound H_g / beta^2"),
    ]
    if has_vehicles:
        right.append(
            rrb.Tabs(
                rrb.TimeSeriesView(origin="/vehicles/speed", name="Vehicle speed m/s"),
                rrb.TimeSeriesView(origin="/vehicles", contents=["/vehicles/armed/**", "/vehicles/link/**"],
                                   name="Armed / link ok"),
            )
        )
    if has_events:
        right.append(rrb.TextLogView(origin="/events", name="Events"))
    else:
        right.append(rrb.TextDocumentView(origin="/run", name="Run"))
    tabs: list[Any] = []
    if cameras:
        tabs.append(
            rrb.Grid(
                *[rrb.Spatial2DView(origin=f"/world/cameras/{c}", name=c) for c in list(cameras)[:6]],
                name="Camera images",
            )
        )
    if cameras:
        tabs.append(
            rrb.Spatial3DView(
                origin="/world",
                contents=["+ /world/region", "+ /world/density", "+ /world/cameras/**"],
                name="Cameras in 3D",
            )
        )
    if reconstructions:
        tabs.append(rrb.Spatial3DView(origin="/reconstruction", name="3D reconstruction"))
    if has_table:
        tabs.append(rrb.TextDocumentView(origin="/comparison", name="Comparison"))
    if not has_map and tabs:  # e.g. ``reconstruct``: no region, no agents; its 3D views take the room
        layout = rrb.Horizontal(rrb.Tabs(*tabs), rrb.Vertical(*right[2:]), column_shares=[3, 1])
    else:
        left: list[Any] = [map_view]
        if tabs:
            left.append(rrb.Tabs(*tabs))
        layout = rrb.Horizontal(
            rrb.Vertical(*left, row_shares=[3, 2]) if len(left) > 1 else map_view,
            rrb.Vertical(*right),
            column_shares=[3, 2],
        )
    return rrb.Blueprint(
        layout,
        rrb.SelectionPanel(state="collapsed"),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.TimePanel(timeline=timeline),
    )


# ---------------------------------------------------------------------------------------------
# The recorder


def _colour(k: int) -> np.ndarray:
    return _PALETTE[k % len(_PALETTE)]


def _pair_colour(i: int, j: int) -> np.ndarray:
    # Mix the two agents' colours so that a cell visibly belongs to its pair.
    return ((_colour(i).astype(np.uint16) + _colour(j)) // 2).astype(np.uint8)


def _viridis(t: np.ndarray) -> np.ndarray:
    t = np.clip(np.asarray(t, dtype=float), 0.0, 1.0) * (len(_VIRIDIS) - 1)
    lo = np.minimum(t.astype(int), len(_VIRIDIS) - 2)
    w = (t - lo)[..., None]
    return ((1 - w) * _VIRIDIS[lo] + w * _VIRIDIS[lo + 1]).round().astype(np.uint8)


def _xyz(points: np.ndarray, z: float = _MAP_Z) -> np.ndarray:
    """(n, 2) or (n, 3) -> (n, 3) float32, planar points lifted to height ``z``."""
    p = np.asarray(points, dtype=np.float32)
    if p.ndim == 1:
        p = p[None, :]
    if p.shape[1] == 3:
        return p
    return np.column_stack([p, np.full(len(p), z, dtype=np.float32)])


def _closed_ring(polygon: np.ndarray, z: float = _MAP_Z) -> np.ndarray:
    v = _xyz(polygon, z)
    return np.vstack([v, v[:1]])


def _deferred(method: Callable[..., None]) -> Callable[..., None]:
    """Run a logging method on the recorder's worker thread; the caller only enqueues.

    Arrays are copied on the caller's side (the caller may reuse them); a full queue
    drops the call and counts it rather than block a flight loop.
    """

    @functools.wraps(method)
    def wrapper(self: Recorder, *args: Any, **kwargs: Any) -> None:
        if self.stream is None:
            return
        if self._worker is not None and threading.current_thread() is self._worker:
            method(self, *args, **kwargs)  # a logging method calling another one
            return
        if self._closed:
            return
        if self._worker is None:
            method(self, *args, **kwargs)
            return
        args = tuple(np.array(a) if isinstance(a, np.ndarray) else a for a in args)
        kwargs = {k: np.array(v) if isinstance(v, np.ndarray) else v for k, v in kwargs.items()}
        try:
            self._queue.put_nowait((method, args, kwargs))
        except queue.Full:
            self.dropped += 1

    return wrapper


@dataclass
class _VehicleBuffer:
    rows: list[tuple[float, float, float, float, float, float, float]] = field(default_factory=list)
    mode: str | None = None
    armed: bool | None = None
    link_ok: bool | None = None
    colour: np.ndarray | None = None
    tail: np.ndarray | None = None  # last point of the trail logged so far


class Recorder:
    """Records one run into a rerun recording; every method takes plain values.

    Obtain one with :func:`open`. A recorder built with ``stream=None`` is
    disabled: every method returns at once.

    Parameters
    ----------
    stream
        The rerun recording stream, already given its sinks, or ``None``.
    command
        The subcommand being recorded.
    path
        The ``.rrd`` file being written, if any.
    serve
        Whether a web viewer is being served (``close`` then waits for Ctrl-C).
    threaded
        Log from a worker thread: the ``log_*`` methods then only copy their
        arguments onto a queue (a few microseconds), so a flight loop never waits
        for encoding. The SDK then batches and writes in its own thread.

    Attributes
    ----------
    dropped
        Calls dropped because the queue was full (reported by ``close``).
    """

    def __init__(
        self,
        stream: Any | None,
        *,
        command: str = "",
        path: Path | None = None,
        serve: bool = False,
        threaded: bool = True,
    ):
        self._rr: Any = None
        if stream is not None:
            import rerun as rr

            self._rr = rr
        self.stream = stream
        self.command = command
        self.path = path
        self._serve = serve
        self._prev: np.ndarray | None = None  # previous agent positions, for trajectory segments
        self._vehicles: dict[str, _VehicleBuffer] = {}
        self._bounds: tuple[float, float, float, float] | None = None
        self._cameras: list[str] = []
        self._clouds: list[str] = []
        self._table = False
        self._has_vehicles = False
        self._has_events = False
        self._closed = False
        #: Vehicle states are buffered and sent as columns this often (rows, seconds): each send costs a
        #: few hundred bytes of chunk overhead per entity, so a long-running recorder raises these.
        self.vehicle_flush_rows = _VEHICLE_FLUSH_ROWS
        self.vehicle_flush_s = _VEHICLE_FLUSH_SECONDS
        self.dropped = 0
        self.errors = 0
        self._queue: queue.Queue[Any] = queue.Queue(maxsize=_QUEUE_MAX)
        self._worker: threading.Thread | None = None
        if stream is not None:
            stream.log("/world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
            if threaded:
                self._worker = threading.Thread(target=self._work, name="covphoto recording", daemon=True)
                self._worker.start()

    def _work(self) -> None:
        while True:
            item = self._queue.get()
            if item is None:
                return
            if isinstance(item, threading.Event):
                item.set()
                continue
            method, args, kwargs = item
            try:
                method(self, *args, **kwargs)
            except Exception:  # noqa: BLE001  # a bad value must not end the recording, nor the flight
                self.errors += 1
                if self.errors == 1:
                    _log.exception("recording: %s failed (further failures are only counted)", method.__name__)
            # Hand the GIL back between calls, so a waking flight loop waits for one call at most,
            # not for Python's 5 ms switch interval.
            _time.sleep(0)

    def _sync(self, timeout: float = 60.0) -> None:
        """Wait until the worker has run every call queued so far."""
        if self._worker is None or threading.current_thread() is self._worker or not self._worker.is_alive():
            return
        done = threading.Event()
        self._queue.put(done)
        done.wait(timeout)

    @property
    def enabled(self) -> bool:
        """Whether anything is being recorded."""
        return self.stream is not None

    # -- time -----------------------------------------------------------------------------------

    def _set_time(self, step: int | None, time: float | None) -> None:
        s = self.stream
        if step is None:
            s.disable_timeline("step")
        else:
            s.set_time("step", sequence=int(step))
        if time is None:
            s.disable_timeline("time")
        else:
            s.set_time("time", duration=float(time))

    def _log_run(self, argv: list[str]) -> None:
        if not self.enabled:
            return
        import shlex

        text = f"covphoto {self.command}\n\n    {shlex.join(argv)}\n"
        self.stream.log("/run", self._rr.TextDocument(text, media_type="text/markdown"), static=True)

    # -- static scene ---------------------------------------------------------------------------

    @_deferred
    def log_region(self, vertices: np.ndarray) -> None:
        """Log the region outline (static).

        Parameters
        ----------
        vertices
            (m, 2) polygon vertices in the region frame, in order.
        """
        if not self.enabled:
            return
        v = np.asarray(vertices, dtype=float)
        self._bounds = (float(v[:, 0].min()), float(v[:, 1].min()), float(v[:, 0].max()), float(v[:, 1].max()))
        self.stream.log(
            "/world/region", self._rr.LineStrips3D([_closed_ring(v)], colors=[[255, 255, 255]], radii=[0.006]), static=True
        )
        self._send_blueprint()

    @_deferred
    def log_density(self, phi: Callable[[np.ndarray], np.ndarray], region: Any, resolution: int = 61,
                    time: float | None = None) -> None:
        """Log the density phi over the region as a colour-mapped mesh (static, or at ``time``).

        Parameters
        ----------
        phi
            Density: maps (N, 2) points to (N,) values (e.g. a ``GaussianMixture``).
        region
            A ``Region`` (``bounds``, ``contains``, ``vertices``).
        resolution
            Grid nodes per side.
        time
            Seconds on the ``time`` timeline: the density as it was then (phi learned in flight:
            the estimate evolving over the map; log every version with a time, none static).
        """
        if not self.enabled:
            return
        xmin, ymin, xmax, ymax = (float(b) for b in region.bounds)
        xs, ys = np.linspace(xmin, xmax, resolution), np.linspace(ymin, ymax, resolution)
        X, Y = np.meshgrid(xs, ys)
        Q = np.column_stack([X.ravel(), Y.ravel()])
        values = np.asarray(phi(Q), dtype=float)
        lo, hi = float(values.min()), float(values.max())
        colours = _viridis((values - lo) / (hi - lo) if hi > lo else np.zeros_like(values))
        # Two triangles per grid square; keep the squares whose corners all lie in Q.
        idx = np.arange(resolution * resolution).reshape(resolution, resolution)
        a, b = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel()
        c, d = idx[1:, :-1].ravel(), idx[1:, 1:].ravel()
        tris = np.vstack([np.column_stack([a, b, d]), np.column_stack([a, d, c])])
        inside = np.asarray(region.contains(Q), dtype=bool)
        tris = tris[inside[tris].all(axis=1)]
        z = np.full(len(Q), -0.002)  # just below the map plane so that lines on it stay visible
        if time is not None:
            self._set_time(None, time)
        self.stream.log(
            "/world/density",
            self._rr.Mesh3D(
                vertex_positions=np.column_stack([Q, z]).astype(np.float32),
                triangle_indices=tris.astype(np.uint32),
                vertex_colors=colours,
            ),
            static=time is None,
        )
        if self._bounds is None:
            self.log_region(region.vertices)

    # -- the coverage iteration -----------------------------------------------------------------

    @_deferred
    def log_step(
        self,
        step: int,
        positions: np.ndarray,
        cells: Mapping[tuple[int, int], np.ndarray] | None = None,
        costs: Mapping[str, float] | None = None,
        radius: float | None = None,
        *,
        time: float | None = None,
        labels: Sequence[str] | None = None,
    ) -> None:
        """Log one planner step or fleet-loop cycle.

        Parameters
        ----------
        step
            Iteration index (the ``step`` timeline).
        positions
            (n, 2) agent positions (or (n, 3) with altitude) in the region frame.
        cells
            Second-order cells ``{(i, j): (m, 2) polygon}``, e.g. ``Coverage.cells(P)``;
            skip (None) on steps where they were not computed.
        costs
            Any of ``H_h``, ``H_g``, ``upper`` (= H_g / beta^2).
        radius
            FOV radius r: draws each agent's FOV circle.
        time
            Seconds of flight (the ``time`` timeline), for fleet-loop cycles.
        labels
            Agent labels (default ``"0"``, ``"1"``, ...).
        """
        if not self.enabled:
            return
        rr, s = self._rr, self.stream
        self._set_time(step, time)
        P = _xyz(positions)
        n = len(P)
        colours = _PALETTE[np.arange(n) % len(_PALETTE)]
        s.log(
            "/world/agents",
            rr.Points3D(P, colors=colours, radii=[0.025], labels=list(labels) if labels else [str(k) for k in range(n)]),
        )
        if radius is not None:
            # A flat ellipsoid per agent: a translucent disc, a few bytes each (a circle polyline is ~50x more).
            r = float(radius)
            s.log(
                "/world/agents/fov",
                rr.Ellipsoids3D(
                    centers=P,
                    half_sizes=np.tile(np.float32([r, r, 1e-3]), (n, 1)),
                    colors=np.column_stack([colours, np.full(n, 40, dtype=np.uint8)]),
                    line_radii=[0.002],
                    fill_mode=rr.components.FillMode.TransparentFillMajorWireframe,
                ),
            )
        if cells is not None:
            pairs = sorted(cells)
            s.log(
                "/world/cells",
                rr.LineStrips3D(
                    [_closed_ring(cells[p], z=0.001) for p in pairs],
                    colors=[_pair_colour(i, j) for i, j in pairs],
                    labels=[f"{i}-{j}" for i, j in pairs],
                    show_labels=False,
                    radii=[0.004],
                ),
            )
        if self._prev is not None and len(self._prev) == n:
            segments = np.stack([self._prev, P], axis=1)
            s.log("/world/trajectories", rr.LineStrips3D(segments, colors=colours, radii=[0.004]))
        self._prev = P
        if costs:
            for name in COST_NAMES:
                if name in costs and costs[name] is not None:
                    s.log(f"/costs/{name}", rr.Scalars(float(costs[name])))

    @_deferred
    def log_steps(
        self,
        steps: np.ndarray,
        costs: Mapping[str, np.ndarray],
    ) -> None:
        """Log whole cost curves at once (columnar; far cheaper than one call per step).

        Parameters
        ----------
        steps
            (T,) step indices.
        costs
            ``{"H_h": (T,), "H_g": (T,), "upper": (T,)}`` (any subset).
        """
        if not self.enabled:
            return
        rr = self._rr
        index = [rr.TimeColumn("step", sequence=np.asarray(steps, dtype=np.int64))]
        for name in COST_NAMES:
            if name in costs and costs[name] is not None:
                values = np.asarray(costs[name], dtype=np.float64)
                self.stream.send_columns(f"/costs/{name}", indexes=index, columns=rr.Scalars.columns(scalars=values))

    # -- vehicles and events --------------------------------------------------------------------

    @_deferred
    def log_vehicle(
        self,
        time: float,
        vehicle_id: object,
        position: np.ndarray,
        speed: float,
        mode: str,
        armed: bool,
        link_ok: bool,
    ) -> None:
        """Record one vehicle's state (cheap: buffered, sent as columns about once a second).

        Mode changes, arming and link loss are also logged at once as events.

        Parameters
        ----------
        time
            Seconds of flight (``time`` timeline), from the caller's clock.
        vehicle_id
            The vehicle's id (system id, name or address).
        position
            (3,) east, north, up in the region frame (or (2,) on the ground plane).
        speed
            Horizontal speed, m/s.
        mode
            Flight mode name, e.g. ``"OFFBOARD"``.
        armed
            Whether the motors are armed.
        link_ok
            Whether the link is healthy (heartbeat recent).
        """
        if not self.enabled:
            return
        vid = entity_id(vehicle_id)
        buf = self._vehicles.get(vid)
        if buf is None:
            buf = self._vehicles[vid] = _VehicleBuffer()
            self._first_sight(vid)
        p = np.asarray(position, dtype=float).ravel()
        z = float(p[2]) if p.size > 2 else _MAP_Z
        t = float(time)
        buf.rows.append((t, float(p[0]), float(p[1]), z, float(speed), float(bool(armed)), float(bool(link_ok))))
        mode = str(mode)
        if mode != buf.mode:
            self._set_time(None, t)
            self.stream.log(f"/vehicles/mode/{vid}", self._rr.TextLog(mode, level="INFO"))
            buf.mode = mode
        if buf.armed is not None and bool(armed) != buf.armed:
            self.log_event(t, f"vehicle {vid} {'armed' if armed else 'disarmed'}", "INFO", vehicle=vid, kind="arming")
        if buf.link_ok is not None and bool(link_ok) != buf.link_ok:
            self.log_event(
                t, f"vehicle {vid} link {'restored' if link_ok else 'lost'}", "INFO" if link_ok else "WARN",
                vehicle=vid, kind="link",
            )
        buf.armed, buf.link_ok = bool(armed), bool(link_ok)
        if len(buf.rows) >= self.vehicle_flush_rows or t - buf.rows[0][0] >= self.vehicle_flush_s:
            self._flush_vehicle(vid, buf)

    def _first_sight(self, vid: str) -> None:
        rr = self._rr
        k = len(self._vehicles) - 1
        self._vehicles[vid].colour = _colour(k)
        self._has_vehicles = True
        self.stream.log(
            f"/world/vehicles/{vid}",
            rr.Points3D.from_fields(labels=[vid], colors=[_colour(k)], radii=[0.03], show_labels=True),
            static=True,
        )

    def _flush_vehicle(self, vid: str, buf: _VehicleBuffer) -> None:
        if not buf.rows:
            return
        rr, s = self._rr, self.stream
        rows = np.asarray(buf.rows, dtype=np.float64)
        buf.rows.clear()
        index = [rr.TimeColumn("time", duration=rows[:, 0])]
        # The map is the ground plane (seen from above): positions at z = 0, altitude as its own scalar.
        ground = np.column_stack([rows[:, 1:3], np.full(len(rows), _MAP_Z)]).astype(np.float32)
        s.send_columns(f"/world/vehicles/{vid}", indexes=index, columns=rr.Points3D.columns(positions=ground))
        for col, name in ((3, "altitude"), (4, "speed"), (5, "armed"), (6, "link")):
            s.send_columns(f"/vehicles/{name}/{vid}", indexes=index, columns=rr.Scalars.columns(scalars=rows[:, col]))
        # The path flown since the last flush, joined to the previous piece.
        path = ground
        if buf.tail is not None:
            path = np.vstack([buf.tail, path])
        buf.tail = path[-1:]
        s.set_time("time", duration=float(rows[-1, 0]))
        s.disable_timeline("step")
        s.log(f"/world/trails/{vid}", rr.LineStrips3D([path], colors=[buf.colour], radii=[0.004]))

    @_deferred
    def log_event(
        self,
        time: float | None,
        text: str,
        level: str = "INFO",
        *,
        vehicle: object | None = None,
        kind: str | None = None,
        step: int | None = None,
    ) -> None:
        """Log a fleet event or a vehicle's STATUSTEXT as a text log line.

        Parameters
        ----------
        time
            Seconds of flight (``time`` timeline), or None.
        text
            The message, one line an operator understands.
        level
            One of :data:`EVENT_LEVELS` (``"WARNING"`` is accepted for ``"WARN"``).
        vehicle
            The vehicle it concerns, if any.
        kind
            Event kind, e.g. ``"failsafe"``, ``"dropped"``, ``"capture"``, ``"statustext"``;
            ``covphoto inspect`` counts failsafes and dropped vehicles by kind.
        step
            Fleet-loop cycle or planner step, if known.
        """
        if not self.enabled:
            return
        level = str(level).upper()
        level = {"WARNING": "WARN", "FATAL": "CRITICAL"}.get(level, level)
        if level not in EVENT_LEVELS:
            level = "INFO"
        path = "/events"
        if kind:
            path += f"/{entity_id(kind)}"
        if vehicle is not None:
            path += f"/{entity_id(vehicle)}"
        self._set_time(step, time)
        self.stream.log(path, self._rr.TextLog(str(text), level=level))
        self._has_events = True

    # -- images, reconstruction, tables ---------------------------------------------------------

    @_deferred
    def log_image(
        self,
        name: str,
        image: np.ndarray | str | os.PathLike[str],
        pose: np.ndarray,
        *,
        time: float | None = None,
        focal_length: float | Sequence[float] | None = None,
        jpeg_quality: int | None = 90,
    ) -> None:
        """Log a captured image at its camera pose.

        Parameters
        ----------
        name
            Camera or image name (e.g. the vehicle id, or ``"grid/img_003"``); one entity each.
        image
            (h, w) or (h, w, 3) uint8 image, RGB; or the path of an image file, read on the
            recorder's worker thread (so a flight loop does not pay for decoding it).
        pose
            (4, 4) camera-to-region transform, camera axes x right, y down, z forward
            (OpenCV / COLMAP convention); a nadir camera looks along -z of the region frame.
        time
            Seconds of flight at capture, or None.
        focal_length
            Focal length in pixels (default: a 90 degree horizontal field of view).
        jpeg_quality
            Compress to JPEG at this quality (None: store raw pixels).
        """
        if not self.enabled:
            return
        rr, s = self._rr, self.stream
        cam = "/world/cameras/" + "/".join(entity_id(part) for part in str(name).split("/"))
        if isinstance(image, (str, os.PathLike)):
            import cv2

            raw = cv2.imread(os.fspath(image), cv2.IMREAD_COLOR)
            if raw is None:
                raise ValueError(f"log_image: cannot read {image}")
            image = cv2.cvtColor(raw, cv2.COLOR_BGR2RGB)
        img = np.asarray(image)
        h, w = img.shape[:2]
        T = np.asarray(pose, dtype=float)
        self._set_time(None, time)
        s.log(cam, rr.Transform3D(translation=T[:3, 3], mat3x3=T[:3, :3]))
        s.log(
            cam,
            rr.Pinhole(
                focal_length=focal_length if focal_length is not None else w / 2.0,
                width=w, height=h, camera_xyz=rr.ViewCoordinates.RDF, image_plane_distance=0.15,
            ),
        )
        archetype = rr.Image(img)
        if jpeg_quality is not None and img.dtype == np.uint8 and (img.ndim == 2 or img.shape[2] in (1, 3)):
            archetype = archetype.compress(jpeg_quality=jpeg_quality)
        s.log(cam + "/image", archetype)
        key = cam.removeprefix("/world/cameras/")
        if key not in self._cameras:
            self._cameras.append(key)

    @_deferred
    def log_point_cloud(
        self,
        points: np.ndarray,
        colors: np.ndarray | None = None,
        cameras: np.ndarray | None = None,
        *,
        name: str = "model",
    ) -> None:
        """Log a reconstructed point cloud and its camera poses in 3D (static).

        Parameters
        ----------
        points
            (N, 3) points.
        colors
            (N, 3) uint8 RGB colours, or None.
        cameras
            (k, 4, 4) camera-to-world transforms (OpenCV axes), or (k, 3) camera centres.
        name
            Which reconstruction (``"coverage"``, ``"grid"``, ...).
        """
        if not self.enabled:
            return
        rr, s = self._rr, self.stream
        root = f"/reconstruction/{entity_id(name)}"
        pts = np.asarray(points, dtype=np.float32).reshape(-1, 3)
        s.log(
            f"{root}/points",
            rr.Points3D(pts, colors=None if colors is None else np.asarray(colors, dtype=np.uint8), radii=[0.002]),
            static=True,
        )
        if cameras is not None:
            C = np.asarray(cameras, dtype=float)
            if C.ndim == 3:
                centres = C[:, :3, 3]
                axes = np.stack([centres, centres + 0.1 * C[:, :3, 2]], axis=1)  # 10 cm along the view axis
            else:
                centres, axes = C.reshape(-1, 3), None
            s.log(f"{root}/cameras", rr.Points3D(centres, colors=[[255, 80, 80]], radii=[0.01]), static=True)
            if axes is not None:
                s.log(f"{root}/cameras/axes", rr.LineStrips3D(axes, colors=[[255, 80, 80]], radii=[0.003]), static=True)
        if name not in self._clouds:
            self._clouds.append(entity_id(name))

    @_deferred
    def log_table(self, markdown: str, *, name: str = "comparison") -> None:
        """Log a markdown document (the comparison table) under ``/<name>`` (static)."""
        if not self.enabled:
            return
        self.stream.log(f"/{entity_id(name)}", self._rr.TextDocument(markdown, media_type="text/markdown"), static=True)
        self._table = True

    # -- lifetime -------------------------------------------------------------------------------

    def _send_blueprint(self) -> None:
        self.stream.send_blueprint(
            blueprint(
                region_bounds=self._bounds,
                cameras=self._cameras,
                reconstructions=self._clouds,
                has_vehicles=self._has_vehicles,
                vehicles=list(self._vehicles),
                has_events=self._has_events,
                has_table=self._table,
                timeline="time" if self._has_vehicles else "step",
                has_map=self._bounds is not None or self._has_vehicles or self._prev is not None,
            ),
            make_active=False,
            make_default=True,
        )

    @_deferred
    def _flush_vehicles(self) -> None:
        for vid, buf in self._vehicles.items():
            self._flush_vehicle(vid, buf)

    @_deferred
    def _final_blueprint(self) -> None:
        self._send_blueprint()

    def flush(self) -> None:
        """Send queued calls and buffered vehicle states, and wait until the sinks have them."""
        if not self.enabled or self._closed:
            return
        self._flush_vehicles()
        self._sync()
        self.stream.flush()

    def close(self, *, announce: bool = True) -> Path | None:
        """Finish the recording (footer written) and print its path on stderr.

        With ``--serve`` this keeps serving the web viewer until Ctrl-C, as rerun's
        ``script_teardown`` does.

        Returns
        -------
        pathlib.Path or None
            The ``.rrd`` written, if any.
        """
        if not self.enabled or self._closed:
            return self.path
        self._flush_vehicles()
        self._final_blueprint()
        self._closed = True
        if self._worker is not None:
            self._queue.put(None)
            self._worker.join()
        self.stream.flush()
        if self.dropped or self.errors:
            _log.warning("recording: %d call(s) dropped (queue full), %d failed", self.dropped, self.errors)
        if announce and self.path is not None:
            print(f"recording: {self.path}", file=sys.stderr)
        if self._serve:
            print("serving the web viewer; Ctrl-C to stop", file=sys.stderr)
            try:
                while True:
                    _time.sleep(1.0)
            except KeyboardInterrupt:
                pass
        self.stream.disconnect()
        return self.path

    @_deferred
    def log_plan(
        self,
        positions: np.ndarray,
        costs: Mapping[str, np.ndarray],
        radius: float,
        cells: Mapping[int, Mapping[tuple[int, int], np.ndarray]] | None = None,
    ) -> None:
        """Log a whole planned trajectory: agents, FOV, trajectories per step, cost curves as columns.

        Parameters
        ----------
        positions
            (T, n, 2) positions, ``positions[0]`` the start.
        costs
            ``{"H_h": (T,), "H_g": (T,), "upper": (T,)}``.
        radius
            FOV radius r.
        cells
            ``{step: {(i, j): polygon}}`` for the steps whose cells were computed.
        """
        if not self.enabled:
            return
        cells = cells or {}
        for k, P in enumerate(np.asarray(positions)):
            self.log_step(k, P, cells=cells.get(k), radius=radius)
        self.log_steps(np.arange(len(positions)), costs)

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def record_plan(rec: Recorder, cov: Any, res: Any, *, cells: int = 40) -> None:
    """Record a ``covphoto.plan`` run: region, density, every step, cells at about ``cells`` steps.

    Parameters
    ----------
    rec
        The recorder.
    cov
        The ``Coverage`` planned on.
    res
        Its ``PlanResult``.
    cells
        How many steps get their second-order cells drawn (they cost one
        ``Coverage.cells`` call each); the first and last always do.
    """
    if not rec.enabled:
        return
    T = len(res.positions)
    every = max(1, -(-T // max(cells, 1)))
    chosen = sorted(set(range(0, T, every)) | {T - 1})
    rec.log_region(cov.region.vertices)
    rec.log_density(cov.density, cov.region)
    rec.log_plan(
        res.positions,
        {"H_h": res.H_h, "H_g": res.H_g, "upper": res.upper},
        cov.radius,
        cells={k: cov.cells(res.positions[k]) for k in chosen},
    )
