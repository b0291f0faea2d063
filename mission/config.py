"""The mission file: a TOML document, validated on load; every error names the bad field.

A complete example lives in ``mission/examples/mission.toml``.  Sections:

``[mission]``      backend, rate, altitude, per-agent altitude step, timeouts, ``capture``
                   (``auto`` | ``mavlink`` | ``none``, see :data:`CAPTURE_MODES`)
``[origin]``       lat / lon / alt of the region frame's (0, 0) (optional)
``[region]``       ``vertices`` in local metres, or ``lonlat`` vertices, or a
                   ``geojson`` / ``kml`` polygon file, or a QGroundControl ``plan`` (its Survey or
                   geofence polygon), relative to the mission file
``[density]``      ``preset`` (given on the paper's 1.5 m square, mapped onto the region's box)
                   or ``floor`` + ``components`` (region metres); or ``density = "learn"`` (phi learned in
                   flight from a flat start, :mod:`mission.shell.learning`), or ``learn = true`` in the
                   table, whose preset or components are then the prior the learning starts from
``[coverage]``     ``radius`` directly, or ``fov_deg`` (with the mission altitude);
                   ``gain``, ``controller`` ("refined": paper controller then an H_h
                   refinement; "paper": the paper's controller only),
                   ``refine_softness``, ``refine_speed``, ``refine_decay_s``
``[camera]``       the survey camera: ``sensor_width_mm``, ``sensor_height_mm``, ``focal_mm``,
                   ``image_width_px``, ``image_height_px``, and optionally ``gsd_cm`` (cm/px) instead of
                   the mission altitude; r is then the footprint's inscribed circle (no ``coverage.radius``)
``[safety]``       ``max_speed``, ``min_separation``, ``margin``, ``barrier_rate`` (1/s: how
                   fast a pair may use up its separation slack; keep it well below
                   1 / (velocity lag) so real vehicles do not overshoot), ``fence_tolerance``
                   (m a vehicle may be measured outside Q before the mission is a breach)
``[convergence]``  ``speed_threshold``, ``hold_s``, ``timeout_s``
``[battery]``      ``rtl_below``
``[tello]``        Tello backend options (:mod:`mission.backends.tello.options`; what they do:
                   :func:`mission.backends.tello.vehicle.make_tello_fleet`)
``[[vehicles]]``   ``connect`` URL, ``system_id``, optional ``home_offset`` [x, y]
                   (region-frame position of the vehicle's local origin; overrides
                   HOME_POSITION), ``signing_key`` (hex, 32 bytes), ``baud``

Only this module and the CLI read files; everything downstream gets values.
"""

from __future__ import annotations

import math
import tomllib
from collections.abc import Collection
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from covphoto.errors import InputError
from covphoto.files import (
    check_plausible,
    check_region_size,
    lonlat_to_local,  # noqa: F401  (kept importable from here)
    read_polygon_lonlat,
    read_region,
    region_from_lonlat,
)
from mission.backends.tello.options import validate_tello_options
from mission.backends.vehicle import GeoPoint
from mission.core.feasibility import packing_refusal

BACKENDS = ("pymavlink", "mavsdk", "tello")

#: ``--capture`` / ``mission.capture``: what to do about cameras, decided before take-off.
#: ``auto`` captures with the vehicles that have a MAVLink camera and warns once, by name, for the others;
#: ``mavlink`` refuses to take off unless every vehicle has one; ``none`` takes no images.
CAPTURE_MODES = ("auto", "mavlink", "none")


def add_capture_flag(parser: Any) -> None:
    """The ``--capture`` flag of ``fly`` and ``agent`` (overrides ``mission.capture``)."""
    parser.add_argument("--capture", choices=CAPTURE_MODES,
                        help="auto (default): capture with the vehicles that have a MAVLink camera, warn for the "
                             "others; mavlink: refuse to take off unless every vehicle has one; none: no images")


@dataclass(frozen=True)
class VehicleConfig:
    """One vehicle of the fleet."""

    connect: str
    system_id: int = 1
    home_offset: tuple[float, float] | None = None
    signing_key: bytes | None = None
    baud: int = 57600
    name: str = ""

    @property
    def label(self) -> str:
        """Name used in logs and JSON (``sysK`` unless given)."""
        return self.name or f"sys{self.system_id}"

    @classmethod
    def from_table(cls, table: Any, where: str) -> VehicleConfig:
        """One ``[[vehicles]]`` table, validated; errors name ``where.FIELD`` (``vehicles[k].connect``, ...).

        Raises
        ------
        InputError
            Naming the first bad field.
        """
        if not isinstance(table, dict):
            raise InputError(f"{where} must be a table")
        _check_unknown(table, {"connect", "system_id", "home_offset", "signing_key", "baud", "name"}, where)
        if not isinstance(table.get("connect"), str) or not table["connect"]:
            raise InputError(f"{where}.connect is required (a URL such as udpin://0.0.0.0:14540)")
        sid = table.get("system_id", 1)
        if isinstance(sid, bool) or not isinstance(sid, int) or not 1 <= sid <= 255:
            raise InputError(f"{where}.system_id must be an integer in 1..255, got {sid!r}")
        off = table.get("home_offset")
        if off is not None:
            if not _is_xy(off):
                raise InputError(f"{where}.home_offset must be [x, y] metres")
            off = (float(off[0]), float(off[1]))
        key = _signing_key(table, where)
        baud = table.get("baud", 57600)
        if isinstance(baud, bool) or not isinstance(baud, int) or baud <= 0:
            raise InputError(f"{where}.baud must be a positive integer")
        name = table.get("name", "")
        if not isinstance(name, str):
            raise InputError(f"{where}.name must be a string")
        return cls(table["connect"], sid, off, key, baud, name)


@dataclass(frozen=True)
class MissionConfig:
    """A validated mission.  Distances in metres, speeds in m/s, times in seconds."""

    vertices: np.ndarray  # (m, 2) region in the region frame
    density: dict[str, Any]  # GaussianMixture.to_dict() form, or {"preset": name}
    radius: float
    altitude: float = 2.5
    altitude_step: float = 0.0
    backend: str = "pymavlink"
    rate_hz: float = 20.0
    gain: float = 1.0
    max_speed: float = 0.5
    min_separation: float = 0.15
    margin: float = 0.05
    barrier_rate: float = 1.0
    #: how far outside Q a vehicle may be measured before the mission ends in a breach (m)
    fence_tolerance: float = 0.3
    controller: str = "refined"
    refine_softness: float = 0.05
    refine_speed: float = 0.2
    refine_decay_s: float = 3.0
    speed_threshold: float = 0.02
    hold_s: float = 2.0
    converge_timeout_s: float = 120.0
    step_timeout_s: float = 30.0
    rtl_below: float = 0.2
    origin: GeoPoint | None = None
    vehicles: tuple[VehicleConfig, ...] = ()
    fov_deg: float | None = None
    #: ``[camera]`` / ``--camera`` (a :class:`covphoto.camera.CameraModel`): r and the altitude follow from it
    camera: Any = None
    allow_implausible: bool = False  # --allow-implausible: skip the plausible-range checks
    capture: str = "auto"  # see CAPTURE_MODES
    #: ``density = "learn"``: phi is learned in flight, ``density`` is only where the estimate starts
    learn: bool = False
    #: the density the mission described before ``--density learn`` replaced it: the world that
    #: ``fly --sim``'s cameras image by default (the fleet never sees it)
    world_density: dict[str, Any] | None = None
    source: str = "<defaults>"
    extra: dict[str, Any] = field(default_factory=dict)

    def with_overrides(self, **kw: Any) -> MissionConfig:
        """A copy with the given fields replaced (None values are ignored), re-validated."""
        kw = {k: v for k, v in kw.items() if v is not None}
        cfg = replace(self, **kw)
        _check_numbers(cfg)
        return cfg

    def imaging(self):  # -> covphoto.camera.Imaging | None
        """The camera at the mission altitude (GSD, footprint, r), or None without a camera."""
        if self.camera is None:
            return None
        from covphoto.camera import imaging

        return imaging(self.camera, altitude=self.altitude)

    def altitude_of(self, k: int) -> float:
        """Take-off altitude of the k-th vehicle (paper Remark 2: optional per-agent offset)."""
        return self.altitude + k * self.altitude_step


# -- helpers that name the field ----------------------------------------------------


def _num(d: dict, key: str, where: str, default: float | None = None, lo: float | None = None,
         lo_open: bool = False, hi: float | None = None) -> float | None:
    if key not in d:
        return default
    v = d[key]
    name = f"{where}.{key}"
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise InputError(f"{name} must be a finite number, got {v!r}")
    v = float(v)
    if lo is not None and (v <= lo if lo_open else v < lo):
        raise InputError(f"{name} must be {'>' if lo_open else '>='} {lo:g}, got {v:g}")
    if hi is not None and v > hi:
        raise InputError(f"{name} must be <= {hi:g}, got {v:g}")
    return v


def _table(doc: dict, key: str) -> dict:
    v = doc.get(key, {})
    if not isinstance(v, dict):
        raise InputError(f"[{key}] must be a table")
    return v


def _check_unknown(d: dict, allowed: Collection[str], where: str) -> None:
    for k in d:
        if k not in allowed:
            raise InputError(f"{where}.{k} is not a known field (known: {', '.join(sorted(allowed))})")


def _section(doc: dict, key: str, allowed: Collection[str]) -> dict:
    """The table ``[key]`` of ``doc`` (empty when absent), refusing any field not in ``allowed``."""
    t = _table(doc, key)
    _check_unknown(t, allowed, key)
    return t


def _points(v: Any, name: str) -> np.ndarray:
    try:
        arr = np.asarray(v, dtype=float)
    except (TypeError, ValueError):
        raise InputError(f"{name} must be a list of [x, y] pairs") from None
    if arr.ndim != 2 or arr.shape[1] != 2 or len(arr) < 3 or not np.all(np.isfinite(arr)):
        raise InputError(f"{name} must be a list of at least three finite [x, y] pairs")
    return arr


def _is_xy(v: Any) -> bool:
    return isinstance(v, list) and len(v) == 2 and all(isinstance(x, (int, float)) for x in v)


def _check_numbers(cfg: MissionConfig) -> None:
    checks = [
        ("mission.rate_hz", cfg.rate_hz, 1.0), ("coverage.radius", cfg.radius, 0.0),
        ("mission.altitude", cfg.altitude, 0.0), ("safety.max_speed", cfg.max_speed, 0.0),
        ("coverage.gain", cfg.gain, 0.0), ("convergence.hold_s", cfg.hold_s, -1e-12),
        ("convergence.timeout_s", cfg.converge_timeout_s, 0.0),
        ("mission.step_timeout_s", cfg.step_timeout_s, 0.0),
    ]
    for name, v, lo in checks:
        if not (isinstance(v, (int, float)) and math.isfinite(v) and v > lo):
            raise InputError(f"{name} must be > {lo:g}, got {v!r}")
    if cfg.min_separation < 0:
        raise InputError(f"safety.min_separation must be >= 0, got {cfg.min_separation!r}")
    _check_plausible(cfg)
    if cfg.backend not in BACKENDS:
        raise InputError(f"mission.backend must be one of {', '.join(BACKENDS)}, got {cfg.backend!r}")
    if cfg.capture not in CAPTURE_MODES:
        raise InputError(f"mission.capture must be one of {', '.join(CAPTURE_MODES)}, got {cfg.capture!r}")
    refusal = packing_refusal(len(cfg.vehicles), cfg.vertices, cfg.min_separation, cfg.margin)
    if refusal is not None:
        raise InputError(f"safety: {refusal}")
    links: dict[str, set[int]] = {}
    for k, v in enumerate(cfg.vehicles):
        if v.system_id in links.get(v.connect, set()):
            raise InputError(f"vehicles[{k}].system_id {v.system_id} appears twice on {v.connect}")
        links.setdefault(v.connect, set()).add(v.system_id)


def _check_plausible(cfg: MissionConfig) -> None:
    """Refuse values that cannot be meant (a unit mix-up), unless ``allow_implausible``."""
    allow = cfg.allow_implausible
    top = cfg.altitude_of(max(len(cfg.vehicles), 1) - 1)
    for name, v in (("mission.altitude", cfg.altitude), ("mission.altitude_step (highest vehicle)", top)):
        check_plausible(name, v, "altitude", allow, "metres above take-off")
    check_plausible("coverage.radius", cfg.radius, "radius", allow, "metres on the ground")
    check_plausible("safety.max_speed", cfg.max_speed, "speed", allow)
    check_plausible("safety.min_separation", cfg.min_separation, "separation", allow)


# -- the sections: each table of the file, validated on its own ---------------------------
#
# A section's fields are the MissionConfig fields of the same name; parse_mission composes them.

#: the tables a mission file may have
SECTIONS = ("mission", "origin", "region", "density", "coverage", "camera", "safety", "convergence", "battery",
            "vehicles", "tello")


class _Section:
    """A validated table of the mission file (a frozen dataclass): :meth:`values` for :class:`MissionConfig`."""

    def values(self) -> dict[str, Any]:
        return {f.name: getattr(self, f.name) for f in fields(self)}  # type: ignore[arg-type]


@dataclass(frozen=True)
class _MissionSection(_Section):
    """``[mission]``: backend, rate, altitudes, the step timeout, capture (checked with the whole config)."""

    backend: str
    rate_hz: float
    altitude: float
    altitude_step: float
    step_timeout_s: float
    capture: str

    @classmethod
    def parse(cls, doc: dict) -> _MissionSection:
        m = _section(doc, "mission", {"name", "backend", "rate_hz", "altitude", "altitude_step", "step_timeout_s",
                                      "capture"})
        backend = m.get("backend", "pymavlink")
        if backend not in BACKENDS:
            raise InputError(f"mission.backend must be one of {', '.join(BACKENDS)}, got {backend!r}")
        return cls(backend=backend,
                   altitude=_num(m, "altitude", "mission", 2.5, lo=0.0, lo_open=True),
                   altitude_step=_num(m, "altitude_step", "mission", 0.0),
                   rate_hz=_num(m, "rate_hz", "mission", 20.0, lo=1.0, hi=100.0),
                   step_timeout_s=_num(m, "step_timeout_s", "mission", 30.0, lo=0.0, lo_open=True),
                   capture=m.get("capture", "auto"))


def _parse_origin(doc: dict) -> GeoPoint | None:
    """``[origin]``: the geodetic point of the region frame's (0, 0), or None without the table."""
    if "origin" not in doc:
        return None
    o = _section(doc, "origin", {"lat", "lon", "alt"})
    for k in ("lat", "lon"):
        if k not in o:
            raise InputError(f"origin.{k} is required")
    return GeoPoint(_num(o, "lat", "origin", lo=-90, hi=90), _num(o, "lon", "origin", lo=-180, hi=180),
                    _num(o, "alt", "origin", 0.0))


@dataclass(frozen=True)
class _RegionSection(_Section):
    """``[region]``: the polygon in the region frame, and the origin (a lon/lat region's first vertex if none)."""

    vertices: np.ndarray
    origin: GeoPoint | None

    KEYS: ClassVar[tuple[str, ...]] = ("vertices", "lonlat", "geojson", "kml", "plan")

    @classmethod
    def parse(cls, doc: dict, base_dir: Path, origin: GeoPoint | None, allow_implausible: bool) -> _RegionSection:
        r = _section(doc, "region", cls.KEYS)
        given = [k for k in cls.KEYS if k in r]
        if len(given) != 1:
            raise InputError("region needs exactly one of region.vertices, region.lonlat, region.geojson, region.kml, "
                             "region.plan")
        key = given[0]
        if key == "vertices":
            vertices = _points(r["vertices"], "region.vertices")
            check_region_size(vertices, "region.vertices", allow_implausible)
        else:
            spec = region_from_lonlat(_lonlat(r, key, base_dir), origin, f"region.{key}", allow_implausible)
            vertices = spec.vertices
            if origin is None:
                origin = GeoPoint(*spec.origin)
        from covphoto import Region

        try:
            Region(vertices)
        except InputError as exc:
            raise InputError(f"region.{key}: {exc}") from None
        return cls(vertices, origin)


def _lonlat(r: dict, key: str, base_dir: Path) -> np.ndarray:
    """The [lon, lat] vertices of ``region.lonlat``, or of the ``geojson`` / ``kml`` file beside the mission."""
    if key == "lonlat":
        return _points(r["lonlat"], "region.lonlat")
    if not isinstance(r[key], str):
        raise InputError(f"region.{key} must be a file name")
    path = base_dir / r[key]
    if not path.is_file():
        raise InputError(f"region.{key}: no such file {path.name!r}")
    return read_polygon_lonlat(path, f"region.{key}")


@dataclass(frozen=True)
class _DensitySection(_Section):
    """``[density]`` (or ``density = "learn"``): phi as a preset or components, and whether it is learned."""

    density: dict[str, Any]
    learn: bool

    @classmethod
    def parse(cls, doc: dict) -> _DensitySection:
        learn = False
        if doc.get("density") == "learn":
            learn, doc = True, {**doc, "density": {"floor": 1.0, "components": []}}
        d = _section(doc, "density", {"preset", "floor", "components", "learn"})
        if "learn" in d:
            if not isinstance(d["learn"], bool):
                raise InputError("density.learn must be true or false")
            learn = learn or d["learn"]
            if learn and not ("preset" in d or "components" in d):
                d = {**d, "floor": 1.0, "components": []}  # no prior: flat
        if "preset" in d and "components" in d:
            raise InputError("density needs density.preset or density.components, not both")
        if "components" in d:
            _check_components(d["components"], learn)
            density = {"floor": _num(d, "floor", "density", 0.0, lo=0.0), "components": d["components"]}
        else:
            preset = d.get("preset", "phi1")
            if not isinstance(preset, str):
                raise InputError("density.preset must be a string")
            density = {"preset": preset}
        build_density(density, "density")
        return cls(density, learn)


def _check_components(comps: Any, learn: bool) -> None:
    """``density.components``: tables of amplitude, mean, sigma (none at all only as a learning prior)."""
    if not isinstance(comps, list) or not (comps or learn):
        raise InputError("density.components must be a non-empty array of tables")
    for k, c in enumerate(comps):
        w = f"density.components[{k}]"
        if not isinstance(c, dict):
            raise InputError(f"{w} must be a table")
        _check_unknown(c, {"amplitude", "mean", "sigma"}, w)
        for f in ("amplitude", "mean", "sigma"):
            if f not in c:
                raise InputError(f"{w}.{f} is required")
        _num(c, "amplitude", w, lo=0.0)
        _num(c, "sigma", w, lo=0.0, lo_open=True)
        if not _is_xy(c["mean"]):
            raise InputError(f"{w}.mean must be [x, y]")


@dataclass(frozen=True)
class _CoverageSection(_Section):
    """``[coverage]``: the radius (given, or from ``fov_deg`` at the mission altitude), gain and controller."""

    radius: float
    fov_deg: float | None
    gain: float
    controller: str
    refine_softness: float
    refine_speed: float
    refine_decay_s: float

    @classmethod
    def parse(cls, doc: dict, altitude: float) -> _CoverageSection:
        cv = _section(doc, "coverage", {"radius", "fov_deg", "gain", "controller", "refine_softness",
                                        "refine_speed", "refine_decay_s"})
        controller = cv.get("controller", "refined")
        if controller not in ("paper", "refined"):
            raise InputError(f"coverage.controller must be paper or refined, got {controller!r}")
        fov = None
        if "radius" in cv and "fov_deg" in cv:
            raise InputError("coverage needs coverage.radius or coverage.fov_deg, not both")
        if "fov_deg" in cv:
            fov = _num(cv, "fov_deg", "coverage", lo=0.0, lo_open=True, hi=179.0)
            radius = altitude * math.tan(math.radians(fov) / 2.0)
        else:
            radius = _num(cv, "radius", "coverage", 0.5, lo=0.0, lo_open=True)
        return cls(radius=radius, fov_deg=fov, controller=controller,
                   gain=_num(cv, "gain", "coverage", 1.0, lo=0.0, lo_open=True),
                   refine_softness=_num(cv, "refine_softness", "coverage", 0.05, lo=0.0, lo_open=True),
                   refine_speed=_num(cv, "refine_speed", "coverage", 0.2, lo=0.0, lo_open=True),
                   refine_decay_s=_num(cv, "refine_decay_s", "coverage", 3.0, lo=0.0, lo_open=True))


@dataclass(frozen=True)
class _SafetySection(_Section):
    """``[safety]``: the speed limit, the separation and its barrier."""

    max_speed: float
    min_separation: float
    margin: float
    barrier_rate: float
    fence_tolerance: float

    @classmethod
    def parse(cls, doc: dict) -> _SafetySection:
        s = _section(doc, "safety", {"max_speed", "min_separation", "margin", "barrier_rate", "fence_tolerance"})
        return cls(max_speed=_num(s, "max_speed", "safety", 0.5, lo=0.0, lo_open=True),
                   min_separation=_num(s, "min_separation", "safety", 0.15, lo=0.0),
                   margin=_num(s, "margin", "safety", 0.05, lo=0.0),
                   barrier_rate=_num(s, "barrier_rate", "safety", 1.0, lo=0.0, lo_open=True),
                   fence_tolerance=_num(s, "fence_tolerance", "safety", 0.3, lo=0.0))


@dataclass(frozen=True)
class _ConvergenceSection(_Section):
    """``[convergence]``: when a stage has converged, and when it has taken too long."""

    speed_threshold: float
    hold_s: float
    converge_timeout_s: float  # the file's convergence.timeout_s

    @classmethod
    def parse(cls, doc: dict) -> _ConvergenceSection:
        c = _section(doc, "convergence", {"speed_threshold", "hold_s", "timeout_s"})
        return cls(speed_threshold=_num(c, "speed_threshold", "convergence", 0.02, lo=0.0, lo_open=True),
                   hold_s=_num(c, "hold_s", "convergence", 2.0, lo=0.0),
                   converge_timeout_s=_num(c, "timeout_s", "convergence", 120.0, lo=0.0, lo_open=True))


@dataclass(frozen=True)
class _BatterySection(_Section):
    """``[battery]``: the fraction left at which a vehicle returns."""

    rtl_below: float

    @classmethod
    def parse(cls, doc: dict) -> _BatterySection:
        b = _section(doc, "battery", {"rtl_below"})
        return cls(rtl_below=_num(b, "rtl_below", "battery", 0.2, lo=0.0, hi=1.0))


def _camera_values(doc: dict, altitude: float, allow_implausible: bool) -> dict[str, Any]:
    """``[camera]``: the camera, and the altitude (given, or from ``gsd_cm``) and r it flies with; {} without it.

    The camera decides r (its footprint's inscribed circle), so ``coverage.radius`` and ``fov_deg`` are refused
    beside it, and ``gsd_cm`` decides the altitude, so ``mission.altitude`` is refused beside that.
    """
    if "camera" not in doc:
        return {}
    from covphoto.camera import CAMERA_FIELDS, CameraModel
    from covphoto.files import plausible_imaging

    c = _section(doc, "camera", (*CAMERA_FIELDS, "gsd_cm"))
    camera = CameraModel.from_table(c)
    for key in ("radius", "fov_deg"):
        if key in _table(doc, "coverage"):
            raise InputError(f"coverage.{key} and [camera] both set r (the camera's is its footprint's inscribed "
                             "circle): give one")
    gsd = _num(c, "gsd_cm", "camera", lo=0.0, lo_open=True)
    if gsd is not None and "altitude" in _table(doc, "mission"):
        raise InputError("camera.gsd_cm and mission.altitude both set the altitude: give one")
    img = plausible_imaging(camera, altitude=None if gsd is not None else altitude, gsd=gsd,
                            names=("mission.altitude", "camera.gsd_cm"), allow=allow_implausible)
    return {"camera": camera, "altitude": img.altitude, "radius": img.radius}


def _parse_vehicles(doc: dict) -> tuple[VehicleConfig, ...]:
    """``[[vehicles]]``: one :class:`VehicleConfig` per table."""
    vs = doc.get("vehicles", [])
    if not isinstance(vs, list):
        raise InputError("vehicles must be an array of tables ([[vehicles]])")
    return tuple(VehicleConfig.from_table(v, f"vehicles[{k}]") for k, v in enumerate(vs))


def _signing_key(v: dict, w: str) -> bytes | None:
    """``vehicles[k].signing_key``: 32 bytes as hex, or None."""
    key_hex = v.get("signing_key")
    if key_hex is None:
        return None
    try:
        key = bytes.fromhex(key_hex)
    except (TypeError, ValueError):
        raise InputError(f"{w}.signing_key must be hex") from None
    if len(key) != 32:
        raise InputError(f"{w}.signing_key must be 32 bytes (64 hex digits)")
    return key


def _tello_extra(doc: dict) -> dict[str, Any]:
    """``[tello]``: the Tello backend's options, checked here, as :attr:`MissionConfig.extra` carries them."""
    if "tello" not in doc:
        return {}
    if not isinstance(doc["tello"], dict):
        raise InputError("[tello] must be a table")
    validate_tello_options(doc["tello"])  # raises InputError naming tello.<field>
    return {"tello": dict(doc["tello"])}


def parse_mission(doc: dict, base_dir: Path | None = None, source: str = "<mission>",
                  allow_implausible: bool = False) -> MissionConfig:
    """Validate a parsed TOML document into a :class:`MissionConfig`.

    ``allow_implausible`` (``--allow-implausible``) accepts values outside the plausible
    ranges of :data:`covphoto.files.PLAUSIBLE` (an altitude above 120 m, ...).

    Raises
    ------
    InputError
        Naming the first bad field (``section.field`` or ``vehicles[k].field``).
    """
    _check_unknown(doc, SECTIONS, "mission file")
    extra = _tello_extra(doc)
    mission = _MissionSection.parse(doc)
    region = _RegionSection.parse(doc, base_dir or Path("."), _parse_origin(doc), allow_implausible)
    sections = (mission, region, _DensitySection.parse(doc), _CoverageSection.parse(doc, mission.altitude),
                _SafetySection.parse(doc), _ConvergenceSection.parse(doc), _BatterySection.parse(doc))
    values = {k: v for s in sections for k, v in s.values().items()}
    values.update(_camera_values(doc, mission.altitude, allow_implausible))
    cfg = MissionConfig(**values, vehicles=_parse_vehicles(doc), allow_implausible=bool(allow_implausible), source=source,
                        extra=extra)
    _check_numbers(cfg)
    return cfg


def build_density(density: dict[str, Any], name: str, vertices: np.ndarray | None = None):  # -> GaussianMixture
    """The :class:`covphoto.GaussianMixture` of a mission's density dict; errors name ``name``.

    A preset is given on the paper's 1.5 m square; with the region's ``vertices`` it is mapped onto
    their bounding box (:meth:`covphoto.GaussianMixture.preset`), so ``preset = "phi1"`` on an 8 m
    square is the same mission as on the paper's.  Components are the region frame's metres as they are.
    """
    from covphoto import GaussianMixture

    try:
        if "preset" in density:
            bounds = None if vertices is None else (*np.min(vertices, 0).tolist(), *np.max(vertices, 0).tolist())
            return GaussianMixture.preset(density["preset"], bounds)
        return GaussianMixture.from_dict(density)
    except InputError as exc:
        raise InputError(f"{name}: {exc}") from None
    except (KeyError, ValueError, TypeError) as exc:
        raise InputError(f"{name}: {exc}") from None


def load_mission(path: str | Path, allow_implausible: bool = False) -> MissionConfig:
    """Read and validate a mission TOML file (``allow_implausible``: see :func:`parse_mission`).

    Raises
    ------
    InputError
        If the file is missing, is not TOML, or a field is bad (the message names it).
    """
    p = Path(path)
    if not p.is_file():
        raise InputError(f"mission file {str(path)!r} does not exist")
    try:
        doc = tomllib.loads(p.read_text(encoding="utf-8"))
    except tomllib.TOMLDecodeError as exc:
        raise InputError(f"mission file {p.name}: not valid TOML ({exc})") from None
    return parse_mission(doc, p.parent, source=str(p), allow_implausible=allow_implausible)


def default_mission() -> MissionConfig:
    """The embedded default: phi1 on the paper's 1.5 m square, r = 0.5 m, no vehicles."""
    return parse_mission({"region": {"vertices": [[0, 0], [1.5, 0], [1.5, 1.5], [0, 1.5]]},
                          "density": {"preset": "phi1"}, "coverage": {"radius": 0.5}}, source="<default>")


def build_coverage(cfg: MissionConfig):  # -> covphoto.Coverage
    """The :class:`covphoto.Coverage` of a mission."""
    from covphoto import Coverage, Region

    return Coverage(Region(cfg.vertices), build_density(cfg.density, "density", cfg.vertices), radius=cfg.radius)


def parse_density_arg(value: str) -> dict[str, Any]:
    """``--density``: a preset name (kept as ``{"preset": name}``: it is mapped onto the mission's region when
    the density is built, whatever region the flags end with), or a density file (TOML or JSON) as
    ``covphoto`` reads it."""
    from covphoto.density import PRESETS
    from covphoto.files import load_density

    if value in PRESETS:
        return {"preset": value}
    try:
        return load_density(value).to_dict()
    except InputError as exc:
        raise InputError(f"--density: {exc}") from None


def parse_region_arg(value: str, origin: GeoPoint | None, allow_implausible: bool = False
                     ) -> tuple[np.ndarray, GeoPoint | None]:
    """``--region``: ``xmin,ymin,xmax,ymax`` metres or a region file, read by :func:`covphoto.files.read_region`.

    Returns the region-frame vertices and the origin: ``origin`` itself, or, when it is
    None and the file is in lon/lat, the file's first vertex.
    """
    spec = read_region(value, origin, name="--region", allow=allow_implausible)
    if origin is None and spec.origin is not None:
        origin = GeoPoint(*spec.origin)
    return spec.vertices, origin
