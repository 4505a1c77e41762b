"""Paths users bring: ``package.module:factory`` in Python, or a file that needs no code.

:func:`load_path` turns a *path spec* into a checked :class:`~cspr_gym.references.Reference`:

- ``package.module:factory``: ``factory()`` (no arguments) returns a ``Reference``, or
  ``factory`` is a ``Reference`` subclass whose constructor needs no arguments. The module is
  imported from the installed packages, then from the current folder.
- ``FILE.csv``: columns ``t, x, y, z`` (s, m), a header line optional; ``FILE.npz``: arrays
  ``t`` (N,) s and ``position`` (N, 3) m. Both become a :class:`~cspr_gym.references.SampledPath`
  (a clamped C² cubic spline through the samples: velocity and acceleration are its derivatives).
- ``FILE.yaml`` / ``FILE.yml``: waypoints and timing, see :data:`YAML_KEYS`.

Every path, user or built in, passes :func:`cspr_gym.references.check_reference` (the contract
of the ``Reference`` class, finite samples, inside the workspace); a path that does not is a
ValueError naming it. A file path is named after its file's stem unless the YAML gives a name.
"""

from __future__ import annotations

import importlib
import inspect
import os
import sys
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from cspr_gym.params import RobotParams
from cspr_gym.references import Reference, SampledPath, SplineCurve, TimedPath, WaypointPath, check_reference

#: File suffixes :func:`load_path` reads.
FILE_SUFFIXES = (".csv", ".npz", ".yaml", ".yml")
#: Keys of a YAML path (SI units). ``kind: moves`` (default): straight rest-to-rest moves between
#: the waypoints (:class:`~cspr_gym.references.WaypointPath`); ``kind: spline``: one C² spline
#: through them in ``motion_time`` with ``rest`` before and after (``TimedPath`` of a ``SplineCurve``).
YAML_KEYS = {
    "name": "the path's name (default: the file's stem)",
    "kind": "moves (default) or spline",
    "waypoints": "list of [x, y, z] (m), at least two",
    "move_time": "moves: time of each move (s), one value or one per move (default 1.0)",
    "dwell": "moves: rest at each waypoint (s), one value or one per waypoint (default 0.5)",
    "motion_time": "spline: time of the whole motion (s)",
    "rest": "spline: rest before and after the motion (s, default 1.0)",
}


def is_user_spec(spec: str) -> bool:
    """True for ``package.module:factory`` or a file name with a suffix of :data:`FILE_SUFFIXES`."""
    return ":" in spec or Path(spec).suffix.lower() in FILE_SUFFIXES


def load_path(spec: str, params: RobotParams | None = None) -> Reference:
    """The checked path of a user's spec (see the module docstring); ValueError naming the spec."""
    if Path(spec).suffix.lower() in FILE_SUFFIXES:
        return check_reference(_load_file(Path(spec), params), params, spec)
    if ":" in spec:
        return check_reference(_call_factory(spec, params), params, spec)
    raise ValueError(f"path {spec!r}: expected 'package.module:factory' or a file ending in {', '.join(FILE_SUFFIXES)}")


def resolve_path(item: str | Reference, params: RobotParams | None = None) -> Reference:
    """A path from a name of the built-in paths and families, a user's spec, or a ``Reference``."""
    from cspr_gym.references import make_reference

    if isinstance(item, str) and is_user_spec(item):
        return load_path(item, params)
    if isinstance(item, str):
        return make_reference(item, params)
    return check_reference(item, params)


# --- Python factories ---------------------------------------------------------------------


def _call_factory(spec: str, params: RobotParams | None) -> Reference:
    module_name, _, attr = spec.partition(":")
    if not module_name or not attr:
        raise ValueError(f"path {spec!r}: expected 'package.module:factory'")
    if os.getcwd() not in sys.path:  # the current folder is importable too, after everything installed
        sys.path.append(os.getcwd())
    try:
        factory = getattr(importlib.import_module(module_name), attr)
    except (ImportError, AttributeError, SyntaxError) as exc:
        raise ValueError(f"cannot load path {spec!r}: {type(exc).__name__}: {exc}") from exc
    if not callable(factory):
        raise ValueError(f"path {spec!r}: {attr} is a {type(factory).__name__}, expected a factory or Reference class")
    if inspect.isclass(factory) and not issubclass(factory, Reference):
        raise ValueError(f"path {spec!r}: class {attr} is not a subclass of cspr_gym.references.Reference")
    try:
        return factory()  # type: ignore[no-any-return]
    except Exception as exc:
        raise ValueError(f"path {spec!r}: {attr}() raised {type(exc).__name__}: {exc}") from exc


# --- files ----------------------------------------------------------------------------------


def _load_file(path: Path, params: RobotParams | None) -> Reference:
    if not path.is_file():
        raise ValueError(f"path {str(path)!r}: no such file")
    ws = (params or RobotParams()).workspace
    suffix = path.suffix.lower()
    try:
        if suffix == ".csv":
            t, p = _read_csv(path)
            return SampledPath(t, p, ws, path.stem)
        if suffix == ".npz":
            t, p = _read_npz(path)
            return SampledPath(t, p, ws, path.stem)
        return _read_yaml(path, ws)
    except ValueError as exc:
        message = str(exc)
        raise ValueError(message if str(path) in message else f"path {str(path)!r}: {message}") from None


def _read_csv(path: Path) -> tuple[np.ndarray, np.ndarray]:
    lines = [ln for ln in path.read_text().splitlines() if ln.strip() and not ln.lstrip().startswith("#")]
    if lines and not _is_numeric_row(lines[0]):
        header = [h.strip().lower() for h in lines[0].split(",")]
        if header[:4] not in (["t", "x", "y", "z"], ["time", "x", "y", "z"]):
            raise ValueError(f"the header must be 't,x,y,z', got {lines[0]!r}")
        lines = lines[1:]
    rows = []
    for k, ln in enumerate(lines, 1):
        cells = ln.split(",")
        if len(cells) != 4 or not _is_numeric_row(ln):
            raise ValueError(f"data row {k} must hold four numbers t, x, y, z, got {ln!r}")
        rows.append([float(c) for c in cells])
    if len(rows) < 2:
        raise ValueError("needs at least two rows of t, x, y, z")
    data = np.asarray(rows)
    return data[:, 0], data[:, 1:]


def _is_numeric_row(line: str) -> bool:
    try:
        [float(c) for c in line.split(",")]
    except ValueError:
        return False
    return True


def _read_npz(path: Path) -> tuple[np.ndarray, np.ndarray]:
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {k: np.asarray(data[k]) for k in data.files}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as exc:
        raise ValueError(f"not a readable .npz file ({exc})") from None
    t = arrays.get("t", arrays.get("time"))
    if t is None or "position" not in arrays:
        raise ValueError(f"needs arrays 't' (N,) s and 'position' (N, 3) m, got {sorted(arrays)}")
    return t, arrays["position"]


def _read_yaml(path: Path, ws: Any) -> Reference:
    try:
        spec = yaml.safe_load(path.read_text())
    except yaml.YAMLError as exc:
        raise ValueError(f"not valid YAML ({exc})") from None
    if not isinstance(spec, dict):
        raise ValueError(f"must be a YAML mapping with the keys {sorted(YAML_KEYS)}")
    unknown = sorted(set(spec) - set(YAML_KEYS))
    if unknown:
        raise ValueError(f"unknown keys {unknown}; expected some of {sorted(YAML_KEYS)}")
    if "waypoints" not in spec:
        raise ValueError("needs 'waypoints': a list of [x, y, z] (m)")
    name = str(spec.get("name", path.stem))
    kind = spec.get("kind", "moves")
    try:
        waypoints = np.asarray(spec["waypoints"], dtype=float)
        if kind == "moves":
            return WaypointPath(waypoints, spec.get("move_time", 1.0), spec.get("dwell", 0.5), ws, name)
        if kind == "spline":
            if "motion_time" not in spec:
                raise ValueError("kind: spline needs 'motion_time' (s)")
            rest = spec.get("rest", 1.0)
            return TimedPath(SplineCurve(waypoints), spec["motion_time"], rest, rest, ws, name)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"path {name!r} ({path}): {exc}") from None
    raise ValueError(f"kind must be 'moves' or 'spline', got {kind!r}")
