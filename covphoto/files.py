"""Reading and writing the project's small input files (a leaf module: it touches files).

* density: a preset name (``phi1``, ``phi2``) or a TOML / JSON file holding
  ``floor`` and ``[[components]]`` tables (``amplitude``, ``mean``, ``sigma``), at the
  top level or under a ``[density]`` table;
* region: ``x0,y0,x1,y1`` (a rectangle) or a file: JSON ``[[x, y], ...]``, a GeoJSON
  Polygon in local metres, or CSV ``x,y`` rows;
* positions: JSON ``[[x, y], ...]`` (or ``{"final": ...}`` / ``{"positions": ...}``,
  so a ``plan --json`` output can seed the next run) or CSV ``x,y`` rows.
"""

from __future__ import annotations

import csv
import json
import tomllib
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from covphoto.density import PRESETS, GaussianMixture
from covphoto.errors import InputError
from covphoto.region import Region


def _read_table(path: Path) -> Any:
    try:
        text = path.read_text()
    except OSError as exc:
        raise InputError(f"cannot read {path}: {exc.strerror or exc}") from None
    try:
        if path.suffix.lower() == ".toml":
            return tomllib.loads(text)
        return json.loads(text)
    except (tomllib.TOMLDecodeError, json.JSONDecodeError) as exc:
        raise InputError(f"{path}: not valid {path.suffix.lstrip('.').upper() or 'JSON'}: {exc}") from None


def load_density(spec: str | Path) -> GaussianMixture:
    """A preset name or a density file (TOML or JSON); errors name the bad field."""
    if isinstance(spec, str) and spec in PRESETS:
        return GaussianMixture.preset(spec)
    path = Path(spec)
    if not path.exists():
        raise InputError(f"unknown density {str(spec)!r}: not a preset ({', '.join(PRESETS)}) nor a file")
    data = _read_table(path)
    if isinstance(data, dict) and "density" in data and isinstance(data["density"], dict):
        data = data["density"]
    try:
        return GaussianMixture.from_dict(data)
    except InputError as exc:
        raise InputError(f"{path}: {exc}") from None


def density_toml(phi: GaussianMixture) -> str:
    """The TOML text of a density file that :func:`load_density` reads back."""
    lines = ["# covphoto feature density: phi(q) = floor + sum A exp(-|q - mean|^2 / (2 sigma^2))",
             f"floor = {phi.floor!r}", ""]
    for c in phi.to_dict()["components"]:
        lines += ["[[components]]", f"amplitude = {c['amplitude']!r}",
                  f"mean = [{c['mean'][0]!r}, {c['mean'][1]!r}]", f"sigma = {c['sigma']!r}", ""]
    return "\n".join(lines)


def save_density(path: str | Path, phi: GaussianMixture) -> Path:
    """Write ``phi`` as TOML (``.toml``) or JSON (any other suffix)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.suffix.lower() == ".toml":
        path.write_text(density_toml(phi))
    else:
        path.write_text(json.dumps(phi.to_dict(), indent=2) + "\n")
    return path


def _points_from(data: Any, what: str) -> NDArray[np.float64]:
    try:
        arr = np.asarray(data, dtype=float)
    except (TypeError, ValueError):
        raise InputError(f"{what}: expected a list of [x, y] pairs") from None
    if arr.ndim != 2 or arr.shape[1] != 2:
        raise InputError(f"{what}: expected a list of [x, y] pairs, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise InputError(f"{what}: coordinates must be finite")
    return arr


def _read_points(path: Path, keys: tuple[str, ...]) -> NDArray[np.float64]:
    if path.suffix.lower() == ".csv":
        try:
            with path.open(newline="") as fh:
                rows = [r for r in csv.reader(fh) if r and not r[0].lstrip().startswith("#")]
        except OSError as exc:
            raise InputError(f"cannot read {path}: {exc.strerror or exc}") from None
        if rows and not _is_number(rows[0][0]):
            rows = rows[1:]  # header
        try:
            return _points_from([[float(r[0]), float(r[1])] for r in rows], str(path))
        except (IndexError, ValueError):
            raise InputError(f"{path}: every row must be x,y numbers") from None
    data = _read_table(path)
    if isinstance(data, dict):
        if data.get("type") == "Feature":
            data = data.get("geometry", {})
        if data.get("type") == "Polygon":
            data = data["coordinates"][0]
        else:
            for k in keys:
                if k in data:
                    data = data[k]
                    break
            else:
                raise InputError(f"{path}: expected a list of [x, y] or one of the keys {', '.join(keys)}")
    return _points_from(data, str(path))


def _is_number(s: str) -> bool:
    try:
        float(s)
        return True
    except ValueError:
        return False


def load_region(spec: str | Path) -> Region:
    """``x0,y0,x1,y1`` or a polygon file (JSON list, GeoJSON Polygon in metres, CSV)."""
    text = str(spec)
    parts = text.split(",")
    if len(parts) == 4 and all(_is_number(p) for p in parts):
        return Region.rectangle(*(float(p) for p in parts))
    path = Path(spec)
    if not path.exists():
        raise InputError(f"region {text!r} is neither x0,y0,x1,y1 nor an existing file")
    return Region(_read_points(path, ("region", "vertices")))


def load_positions(path: str | Path) -> NDArray[np.float64]:
    """Agent positions from JSON or CSV (see the module docstring)."""
    path = Path(path)
    if not path.exists():
        raise InputError(f"positions file {str(path)!r} does not exist")
    return _read_points(path, ("final", "positions", "initial"))
