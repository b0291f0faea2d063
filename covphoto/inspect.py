"""Read covphoto recordings back and summarise a run (``covphoto inspect``).

Reads ``.rrd`` files with rerun-sdk's own reader (:mod:`rerun.chunk`) and
knows the entity tree that :mod:`covphoto.recording` writes. A recording
whose process was killed has no footer and may end in a half-written frame:
it is read as far as its last complete frame, and the summary says so.

A leaf module: nothing in the core imports it.
"""

from __future__ import annotations

import math
import os
import re
import shutil
import socket
import struct
import subprocess
import sys
import tempfile
import time as _time
import warnings
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["Rows", "Recording", "read", "summarize", "render_screenshot"]

_MAGIC = b"RRF2"
_STREAM_HEADER = 12  # magic, version, options
_FRAME_HEADER = 16  # message kind (u64), payload length (u64)
_FAILSAFE = re.compile(r"failsafe", re.IGNORECASE)


@dataclass
class Rows:
    """The rows logged to one entity, in file order.

    Attributes
    ----------
    step, time
        (k,) float arrays (NaN where the row has no such timeline).
    components
        Component name (e.g. ``"Points3D:positions"``) -> list of k per-row values
        (numpy arrays for numeric lists, lists of str for text, None where absent).
    static
        Number of static rows among them (their step and time are NaN).
    """

    step: np.ndarray = field(default_factory=lambda: np.zeros(0))
    time: np.ndarray = field(default_factory=lambda: np.zeros(0))
    components: dict[str, list[Any]] = field(default_factory=dict)
    static: int = 0

    def __len__(self) -> int:
        return len(self.step)

    def values(self, component: str) -> list[Any]:
        """Per-row values of ``component`` (None where the row lacks it)."""
        return self.components.get(component, [None] * len(self))


@dataclass
class Recording:
    """A recording read back: rows per entity path, plus how the read went."""

    path: Path
    application_id: str
    recording_id: str
    entities: dict[str, Rows]
    complete: bool
    warnings: list[str]

    def entity(self, path: str) -> Rows:
        """Rows of one entity (empty if it was never logged)."""
        return self.entities.get(path, Rows())

    def under(self, prefix: str) -> dict[str, Rows]:
        """Entities strictly below ``prefix`` (e.g. ``"/events"``)."""
        p = prefix.rstrip("/") + "/"
        return {k: v for k, v in self.entities.items() if k.startswith(p)}


# ---------------------------------------------------------------------------------------------
# Reading


def _complete_prefix(data: bytes) -> int:
    """Byte length of the stream header plus every complete frame of an ``.rrd``."""
    off = _STREAM_HEADER
    while off + _FRAME_HEADER <= len(data):
        _kind, n = struct.unpack_from("<QQ", data, off)
        if off + _FRAME_HEADER + n > len(data):
            break
        off += _FRAME_HEADER + n
    return off


def _timeline(rb: Any, name: str) -> np.ndarray:
    import pyarrow as pa

    if name not in rb.schema.names:
        return np.full(rb.num_rows, np.nan)
    col = rb.column(name)
    if pa.types.is_duration(col.type) or pa.types.is_timestamp(col.type):
        ns = col.cast(pa.int64())
        out = ns.to_numpy(zero_copy_only=False).astype(float) / 1e9
    else:
        out = col.cast(pa.float64()).to_numpy(zero_copy_only=False)
    mask = col.is_null().to_numpy(zero_copy_only=False)
    out = np.array(out, dtype=float)
    out[mask] = np.nan
    return out


def _rows_of(col: Any) -> list[Any]:
    """A list-typed component column -> one value per row (numpy array, list of str, or None)."""
    import pyarrow as pa
    import pyarrow.compute as pc

    if not pa.types.is_list(col.type) and not pa.types.is_large_list(col.type):
        return col.to_pylist()
    lengths = pc.fill_null(pc.list_value_length(col), 0).to_numpy(zero_copy_only=False)
    nulls = col.is_null().to_numpy(zero_copy_only=False)
    flat = pc.list_flatten(col)
    item = flat.type
    width = 1
    if pa.types.is_fixed_size_list(item):
        width = item.list_size
        flat = flat.flatten()
    if pa.types.is_integer(flat.type) or pa.types.is_floating(flat.type):
        values = flat.to_numpy(zero_copy_only=False)
        if width > 1:
            values = values.reshape(-1, width)
        bounds = np.concatenate([[0], np.cumsum(lengths)])
        return [None if nulls[k] else values[bounds[k] : bounds[k + 1]] for k in range(len(lengths))]
    if pa.types.is_string(flat.type) or pa.types.is_large_string(flat.type):
        return [None if v is None else list(v) for v in col.to_pylist()]
    # Binary blobs (images) and nested structs: only their presence matters here.
    return [None if nulls[k] else True for k in range(len(lengths))]


_SKIP = {"rerun.controls.RowId", "log_time", "step", "time"}


def read(path: str | os.PathLike[str], *, skip: tuple[str, ...] = ("/reconstruction/",)) -> Recording:
    """Read every chunk of a recording into rows per entity.

    Parameters
    ----------
    path
        The ``.rrd`` file.
    skip
        Entity-path prefixes whose component values are not decoded (large
        point clouds); their row counts are still kept under ``Rows.components``
        as ``True`` markers.

    Returns
    -------
    Recording
        ``complete`` is False (and ``warnings`` say why) for a file without footer or
        cut inside a frame.

    Raises
    ------
    covphoto.errors.InputError
        The file is missing or is not a rerun recording.
    """
    from rerun.chunk import RrdReader

    from covphoto.errors import InputError

    path = Path(path)
    if not path.is_file():
        raise InputError(f"RECORDING: no such file: {path}")
    with path.open("rb") as fh:
        head = fh.read(len(_MAGIC))
    if head != _MAGIC:
        raise InputError(f"RECORDING: {path} is not a rerun recording (.rrd)")
    notes: list[str] = []
    complete = True
    tmp: str | None = None
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            reader = RrdReader(path)
        if any("footer" in str(w.message) for w in caught):
            complete = False
            notes.append("recording has no footer (the process was killed, is still writing, or it was streamed)")
        try:
            chunks = reader.stream().to_chunks()
            entries = reader.recordings()
        except RuntimeError:
            data = path.read_bytes()
            cut = _complete_prefix(data)
            complete = False
            notes.append(f"recording is truncated: read its first {cut} of {len(data)} bytes (complete frames only)")
            fd, tmp = tempfile.mkstemp(suffix=".rrd")
            with os.fdopen(fd, "wb") as out:
                out.write(data[:cut])
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                reader = RrdReader(tmp)
                chunks = reader.stream().to_chunks()
                entries = reader.recordings()
    except RuntimeError as exc:
        raise InputError(f"RECORDING: cannot read {path}: {exc}") from None
    finally:
        if tmp is not None:
            os.unlink(tmp)

    acc: dict[str, dict[str, Any]] = defaultdict(lambda: {"step": [], "time": [], "comp": defaultdict(list), "n": 0, "static": 0})
    for chunk in chunks:
        ent = chunk.entity_path
        if ent == "/__properties":
            continue
        rb = chunk.to_record_batch()
        k = rb.num_rows
        a = acc[ent]
        a["step"].append(_timeline(rb, "step"))
        a["time"].append(_timeline(rb, "time"))
        if chunk.is_static:
            a["static"] += k
        decode = not any(ent.startswith(s) for s in skip)
        names = [n for n in rb.schema.names if n not in _SKIP and not n.startswith("rerun.")]
        for name in names:
            values = _rows_of(rb.column(name)) if decode else [True] * k
            # Pad components missing from earlier chunks of the same entity.
            col = a["comp"][name]
            col.extend([None] * (a["n"] - len(col)))
            col.extend(values)
        a["n"] += k
    entities: dict[str, Rows] = {}
    for ent, a in acc.items():
        comps = {name: col + [None] * (a["n"] - len(col)) for name, col in a["comp"].items()}
        entities[ent] = Rows(
            step=np.concatenate(a["step"]) if a["step"] else np.zeros(0),
            time=np.concatenate(a["time"]) if a["time"] else np.zeros(0),
            components=comps,
            static=a["static"],
        )
    app = entries[0].application_id if entries else ""
    rid = entries[0].recording_id if entries else ""
    return Recording(path, app, rid, entities, complete, notes)


# ---------------------------------------------------------------------------------------------
# Summary


def _last(rows: Rows, component: str) -> Any:
    """Latest value of a component, ordered by step then time (static rows count as earliest)."""
    vals = rows.values(component)
    order = [k for k in range(len(rows)) if vals[k] is not None]
    if not order:
        return None
    key = lambda k: (  # noqa: E731
        -math.inf if np.isnan(rows.step[k]) else rows.step[k],
        -math.inf if np.isnan(rows.time[k]) else rows.time[k],
        k,
    )
    return vals[max(order, key=key)]


def _scalar(v: Any) -> float | None:
    if v is None:
        return None
    return float(np.asarray(v).ravel()[0])


def _min_pairwise(P: np.ndarray) -> float:
    if len(P) < 2:
        return math.inf
    d = np.linalg.norm(P[:, None, :] - P[None, :, :], axis=-1)
    d[np.diag_indices(len(P))] = np.inf
    return float(d.min())


def _vehicle_of(path: str, kind: str) -> str | None:
    parts = path.strip("/").split("/")
    return parts[2] if len(parts) > 2 and parts[1] == kind else None


def summarize(rec: Recording) -> dict[str, Any]:
    """Summarise a run: vehicles, duration, final positions and costs, captures,
    minimum separation, mode changes, failsafes and dropped vehicles.

    Parameters
    ----------
    rec
        A recording from :func:`read`.

    Returns
    -------
    dict
        JSON-ready summary (see ``covphoto inspect --help``).
    """
    out: dict[str, Any] = {
        "recording": str(rec.path),
        "complete": rec.complete,
        "warnings": list(rec.warnings),
        "application_id": rec.application_id,
        "recording_id": rec.recording_id,
    }
    run = _last(rec.entity("/run"), "TextDocument:text")
    out["command"] = run[0].splitlines()[0].strip() if run else None

    # Timelines.
    steps = np.concatenate([r.step for r in rec.entities.values()] or [np.zeros(0)])
    times = np.concatenate([r.time for r in rec.entities.values()] or [np.zeros(0)])
    steps, times = steps[~np.isnan(steps)], times[~np.isnan(times)]
    # As ``plan`` counts them: steps taken after the first logged one.
    out["steps"] = int(steps.max() - steps.min()) if steps.size else 0
    out["first_step"] = int(steps.min()) if steps.size else None
    out["last_step"] = int(steps.max()) if steps.size else None
    out["duration_s"] = float(times.max() - times.min()) if times.size else None

    # Agents (plan steps / fleet-loop cycles).
    agents = rec.entity("/world/agents")
    P_last = _last(agents, "Points3D:positions")
    out["agents"] = int(len(P_last)) if P_last is not None else 0
    out["final_positions"] = None if P_last is None else np.asarray(P_last, dtype=float)[:, :2].round(6).tolist()
    out["final_costs"] = {
        name: _scalar(_last(rec.entity(f"/costs/{name}"), "Scalars:scalars")) for name in ("H_h", "H_g", "upper")
    }

    # Vehicles.
    vehicle_ids = sorted(
        {p.split("/")[3] for p in rec.entities if p.startswith("/world/vehicles/")}
        | {p.split("/")[3] for p in rec.entities if p.startswith("/vehicles/") and p.count("/") >= 3},
        key=lambda v: (len(v), v),
    )
    out["vehicles"] = vehicle_ids
    vehicles: dict[str, Any] = {}
    mode_changes: list[dict[str, Any]] = []
    tracks: list[tuple[float, str, np.ndarray]] = []
    for vid in vehicle_ids:
        pos = rec.entity(f"/world/vehicles/{vid}")
        vals = pos.values("Points3D:positions")
        alt = rec.entity(f"/vehicles/altitude/{vid}")
        alt_at = {float(t): float(v[0]) for t, v in zip(alt.time, alt.values("Scalars:scalars")) if v is not None}
        for k in range(len(pos)):
            if vals[k] is not None and not np.isnan(pos.time[k]) and len(vals[k]):
                t = float(pos.time[k])
                x, y = (float(c) for c in vals[k][0][:2])
                tracks.append((t, vid, np.array([x, y, alt_at.get(t, 0.0)])))
        modes = rec.entity(f"/vehicles/mode/{vid}")
        texts = modes.values("TextLog:text")
        seq = sorted((modes.time[k], texts[k][0]) for k in range(len(modes)) if texts[k])
        for (t0, m0), (t1, m1) in zip(seq, seq[1:]):
            if m1 != m0:
                mode_changes.append({"vehicle": vid, "time": round(float(t1), 6), "from": m0, "to": m1})
        mine = [tr for tr in tracks if tr[1] == vid]
        last_pos = max(mine, key=lambda tr: tr[0])[2] if mine else None
        vehicles[vid] = {
            "final_position": None if last_pos is None else last_pos.round(6).tolist(),
            "mode": seq[-1][1] if seq else None,
            "armed": bool(_scalar(_last(rec.entity(f"/vehicles/armed/{vid}"), "Scalars:scalars")) or 0.0),
            "link_ok": bool(_scalar(_last(rec.entity(f"/vehicles/link/{vid}"), "Scalars:scalars")) or 0.0),
            "max_speed": _max_scalar(rec.entity(f"/vehicles/speed/{vid}")),
        }
    out["vehicle_states"] = vehicles
    out["mode_changes"] = sorted(mode_changes, key=lambda m: (m["time"], m["vehicle"]))

    # Events: failsafes, dropped vehicles.
    failsafes: list[dict[str, Any]] = []
    dropped: list[str] = []
    n_events = 0
    for path, rows in sorted(rec.under("/events").items()):
        texts = rows.values("TextLog:text")
        for k in range(len(rows)):
            if not texts[k]:
                continue
            n_events += 1
            text = texts[k][0]
            t = None if np.isnan(rows.time[k]) else round(float(rows.time[k]), 6)
            if path.startswith("/events/failsafe") or _FAILSAFE.search(text):
                failsafes.append({"time": t, "vehicle": _vehicle_of(path, path.split("/")[2]), "text": text})
            if path.startswith("/events/dropped/"):
                vid = _vehicle_of(path, "dropped")
                if vid is not None and vid not in dropped:
                    dropped.append(vid)
    out["events"] = n_events
    out["failsafes"] = sorted(failsafes, key=lambda f: (f["time"] is None, f["time"] or 0.0))
    out["dropped"] = dropped

    # Minimum separation: vehicle tracks (telemetry at the fleet rate) when there are any,
    # else the agents of every step (a plan).
    sep = math.inf
    source = None
    if tracks:
        source = "vehicles"
        sep = _track_separation(tracks, rec)
    else:
        pos_vals = agents.values("Points3D:positions")
        for k in range(len(agents)):
            if pos_vals[k] is not None and len(pos_vals[k]) >= 2:
                sep = min(sep, _min_pairwise(np.asarray(pos_vals[k], dtype=float)[:, :2]))
                source = "agents"
    out["min_separation_m"] = None if not math.isfinite(sep) else round(sep, 6)
    out["min_separation_source"] = source

    # Captures, reconstruction, comparison.
    captures = []
    for path, rows in rec.under("/world/cameras").items():
        if path.endswith("/image"):
            n = sum(1 for k in range(len(rows)) if any(rows.components[c][k] is not None for c in rows.components))
            captures.extend([path.removeprefix("/world/cameras/").removesuffix("/image")] * n)
    out["captures"] = len(captures)
    out["capture_names"] = sorted(set(captures))
    recon: dict[str, dict[str, int]] = {}
    for path, rows in rec.under("/reconstruction").items():
        parts = path.strip("/").split("/")
        if len(parts) == 3 and parts[2] == "points":
            recon.setdefault(parts[1], {})["points"] = _count_points(rec, path)
        if len(parts) == 3 and parts[2] == "cameras":
            recon.setdefault(parts[1], {})["cameras"] = _count_points(rec, path)
    out["reconstructions"] = recon
    out["comparison"] = bool(rec.entity("/comparison").components)
    return out


def _max_scalar(rows: Rows) -> float | None:
    vals = [float(np.asarray(v).ravel()[0]) for v in rows.values("Scalars:scalars") if v is not None and len(v)]
    return round(max(vals), 6) if vals else None


AIRBORNE_M = 0.2  # vehicles below this altitude (on the ground) do not count for separation


def _track_separation(tracks: list[tuple[float, str, np.ndarray]], rec: Recording) -> float:
    """Minimum horizontal distance between airborne vehicles over time.

    The latest position of each vehicle counts until it is dropped, and only
    while it is above ``AIRBORNE_M``: the same rule as the fleet's own record.
    """
    drop_time: dict[str, float] = {}
    for path, rows in rec.under("/events/dropped").items():
        vid = _vehicle_of(path, "dropped")
        if vid is not None and len(rows):
            drop_time[vid] = float(np.nanmin(rows.time)) if np.isfinite(rows.time).any() else -math.inf
    tracks.sort(key=lambda r: r[0])
    latest: dict[str, np.ndarray] = {}
    best = math.inf
    k = 0
    while k < len(tracks):
        t = tracks[k][0]
        while k < len(tracks) and tracks[k][0] == t:  # one fleet cycle logs every vehicle at the same time
            _, vid, p = tracks[k]
            latest[vid] = p
            k += 1
        live = [p[:2] for vid, p in latest.items() if drop_time.get(vid, math.inf) > t and p[2] > AIRBORNE_M]
        if len(live) >= 2:
            best = min(best, _min_pairwise(np.asarray(live)))
    return best


def _count_points(rec: Recording, path: str) -> int:
    # Decoded lazily: point clouds are skipped by ``read`` to keep inspection fast.
    from rerun.chunk import RrdReader

    total = 0
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            chunks = RrdReader(rec.path).stream().filter(content=path, components="Points3D:positions").to_chunks()
        except RuntimeError:
            return len(rec.entity(path))
    import pyarrow.compute as pc

    for chunk in chunks:
        if chunk.entity_path != path:
            continue
        col = chunk.to_record_batch().column("Points3D:positions")
        total = max(total, int(pc.max(pc.list_value_length(col)).as_py() or 0))
    return total


def format_summary(s: dict[str, Any]) -> str:
    """The summary as a few human-readable lines."""
    lines = [f"recording   {s['recording']}" + ("" if s["complete"] else "  (INCOMPLETE)")]
    if s.get("command"):
        lines.append(f"command     {s['command']}")
    if s["duration_s"] is not None:
        lines.append(f"duration    {s['duration_s']:.2f} s")
    if s["steps"]:
        lines.append(f"steps       {s['steps']}")
    if s["agents"]:
        lines.append(f"agents      {s['agents']}")
    costs = {k: v for k, v in s["final_costs"].items() if v is not None}
    if costs:
        lines.append("final costs " + "  ".join(f"{k}={v:.6g}" for k, v in costs.items()))
    if s["final_positions"]:
        lines.append("final positions " + " ".join(f"({x:.3f},{y:.3f})" for x, y in s["final_positions"]))
    if s["vehicles"]:
        lines.append(f"vehicles    {len(s['vehicles'])}: " + ", ".join(s["vehicles"]))
        for vid, st in s["vehicle_states"].items():
            p = st["final_position"]
            where = "-" if p is None else "(" + ", ".join(f"{c:.2f}" for c in p) + ")"
            lines.append(
                f"  {vid:>6}  at {where}  mode {st['mode']}  {'armed' if st['armed'] else 'disarmed'}"
                f"  link {'ok' if st['link_ok'] else 'LOST'}"
            )
    if s["min_separation_m"] is not None:
        lines.append(f"min separation {s['min_separation_m']:.3f} m ({s['min_separation_source']})")
    lines.append(f"captures    {s['captures']}")
    lines.append(f"mode changes {len(s['mode_changes'])}")
    for m in s["mode_changes"]:
        lines.append(f"  t={m['time']:.2f}s  {m['vehicle']}: {m['from']} -> {m['to']}")
    lines.append(f"failsafes   {len(s['failsafes'])}")
    for f in s["failsafes"]:
        t = "-" if f["time"] is None else f"{f['time']:.2f}s"
        lines.append(f"  t={t}  {f['vehicle'] or ''} {f['text']}")
    lines.append("dropped     " + (", ".join(s["dropped"]) if s["dropped"] else "none"))
    for name, r in s["reconstructions"].items():
        lines.append(f"reconstruction {name}: {r.get('points', 0)} points, {r.get('cameras', 0)} cameras")
    return "\n".join(lines)


# ---------------------------------------------------------------------------------------------
# Screenshot with the bundled viewer


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def render_screenshot(
    recording: str | os.PathLike[str],
    png: str | os.PathLike[str],
    *,
    size: tuple[int, int] = (1600, 1000),
    settle: float = 6.0,
) -> Path:
    """Render a recording with rerun's bundled viewer, headless, into a PNG.

    Needs a Vulkan driver (Mesa's software ``lavapipe`` will do: Debian
    ``mesa-vulkan-drivers``). The viewer listens on a free loopback port only.

    Parameters
    ----------
    recording
        The ``.rrd`` to show (its default blueprint lays the viewer out).
    png
        Output file.
    size
        Window size in logical points.
    settle
        Seconds to let the viewer load the data before the shot.

    Returns
    -------
    pathlib.Path
        The PNG written.
    """
    from rerun.experimental import ViewerClient

    exe = shutil.which("rerun", path=str(Path(sys.executable).parent)) or shutil.which("rerun")
    if exe is None:
        raise RuntimeError("the rerun viewer executable is not installed (it ships with rerun-sdk)")
    png = Path(png).resolve()
    port = _free_port()
    cmd = [exe, "--headless", "--bind", "127.0.0.1", "--port", str(port), "--hide-welcome-screen",
           "--window-size", f"{size[0]}x{size[1]}"]
    env = {**os.environ, "RUST_LOG": "error"}
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env)
    try:
        client = None
        for _ in range(150):
            try:
                client = ViewerClient(f"rerun+http://127.0.0.1:{port}/proxy")
                client.get_state()
                break
            except Exception:  # noqa: BLE001  # the viewer is still starting
                client = None
                if proc.poll() is not None:
                    raise RuntimeError("the rerun viewer exited at start (is a Vulkan driver installed?)") from None
                _time.sleep(0.2)
        if client is None:
            raise RuntimeError("the rerun viewer did not start")
        client.open(str(Path(recording).resolve()))
        _time.sleep(settle / 2)
        state = client.get_state()
        rec = state.recordings[0] if state.recordings else None
        if rec is not None:
            # Show the end of the run on its main timeline.
            tl = next((t for t in rec.timelines if t.name == rec.current_timeline), None)
            if tl is not None and tl.end is not None:
                if tl.time_type == "sequence":
                    client.set_time(tl.name, sequence=int(tl.end), play_state="paused")
                else:
                    client.set_time(tl.name, duration=float(tl.end) / 1e9, play_state="paused")
        _time.sleep(settle / 2)
        client.save_screenshot(str(png))
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    return png
