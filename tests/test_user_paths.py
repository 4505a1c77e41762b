"""User-defined paths (issue 11): package.module:factory, a Reference class, CSV, NPZ and YAML
files; each bad one a clear error naming the path; `cspr evaluate --reference`."""

from __future__ import annotations

import json

import numpy as np
import pytest

from cspr_gym.cli import main
from cspr_gym.references import SampledPath, TimedPath, WaypointPath
from cspr_gym.user_paths import is_user_spec, load_path, resolve_path

MYPATHS = """
import math
import numpy as np
from cspr_gym.references import HelixCurve, Hold, Polyline, Reference, TimedPath

def helix():
    return TimedPath(HelixCurve((0.0, 0.2), 0.2, -0.6, -0.8, 1.0), 2.0, 0.5, 0.5, name="my-helix")

class Corner(Hold):
    def __init__(self):
        super().__init__((0.1, 0.1, -0.7), 1.0, name="corner")

def deep():
    return TimedPath(HelixCurve((0.0, 0.2), 0.2, -0.6, -3.0, 1.0), 2.0, name="deep")

def nothing():
    return None

def raises():
    raise RuntimeError("no path today")

class Bare(Reference):
    # a user's own Reference subclass, without the built-in classes' checks at construction
    name, duration = "bare", 1.0
    initial_position = np.array([0.0, 0.0, -0.6])
    path = Polyline(initial_position[None])

    def sample(self, t):
        shape = np.shape(t) + (3,)
        return np.broadcast_to(self.initial_position, shape).copy(), np.zeros(shape), np.zeros(shape)

class NaNs(Bare):
    def sample(self, t):
        p, v, a = super().sample(t)
        return p, v * math.nan, a

class Flat(Bare):
    def sample(self, t):
        p, v, a = super().sample(t)
        return p[..., :2], v, a

NOT_CALLABLE = 3
"""


@pytest.fixture
def user_folder(tmp_path, monkeypatch):
    """A current folder with the user's mypaths.py, CSV, NPZ and YAML paths."""
    (tmp_path / "mypaths_mod.py").write_text(MYPATHS)
    t = np.linspace(0.0, 1.5, 16)
    pts = np.stack([0.1 * np.sin(2 * t), 0.05 * t, -0.7 + 0.0 * t], axis=-1)
    rows = "\n".join(",".join(f"{v:.6f}" for v in (tt, *p)) for tt, p in zip(t, pts, strict=True))
    (tmp_path / "rec.csv").write_text("t,x,y,z\n" + rows + "\n")
    (tmp_path / "plain.csv").write_text(rows + "\n")
    np.savez(tmp_path / "rec.npz", t=t, position=pts)
    (tmp_path / "square.yaml").write_text(
        "name: my-square\nwaypoints: [[0, 0, -0.6], [0.2, 0, -0.6], [0.2, 0.2, -0.6]]\n"
        "move_time: [0.6, 0.8]\ndwell: 0.3\n"
    )
    (tmp_path / "smooth.yml").write_text(
        "kind: spline\nwaypoints: [[0, 0, -0.6], [0.2, 0.1, -0.7], [0.0, 0.3, -0.6]]\nmotion_time: 2.0\nrest: 0.5\n"
    )
    monkeypatch.chdir(tmp_path)
    return tmp_path


def test_every_user_form_loads_a_checked_path(user_folder) -> None:
    helix = load_path("mypaths_mod:helix")
    assert isinstance(helix, TimedPath) and helix.name == "my-helix"
    assert load_path("mypaths_mod:Corner").name == "corner"  # a Reference subclass
    assert load_path("mypaths_mod:Bare").name == "bare"
    for spec, cls, name in (
        ("rec.csv", SampledPath, "rec"),
        ("plain.csv", SampledPath, "plain"),
        ("rec.npz", SampledPath, "rec"),
        ("square.yaml", WaypointPath, "my-square"),
        ("smooth.yml", TimedPath, "smooth"),
    ):
        ref = load_path(spec)
        assert isinstance(ref, cls) and ref.name == name, spec
    csv, npz = load_path("rec.csv"), load_path("rec.npz")
    t = np.linspace(0.0, 1.5, 50)
    np.testing.assert_allclose(csv.sample(t)[0], npz.sample(t)[0], atol=1e-5)
    square = load_path("square.yaml")
    assert square.duration == pytest.approx(3 * 0.3 + 0.6 + 0.8)
    assert resolve_path("circle").name == "circle" and resolve_path("helix").name == "helix"
    assert is_user_spec("a.b:c") and is_user_spec("x.CSV") and not is_user_spec("random-3")


@pytest.mark.parametrize(
    ("spec", "message"),
    [
        (
            "mypaths_mod:deep",
            r"path 'mypaths_mod:deep': deep\(\) raised ValueError: reference 'deep' leaves the workspace",
        ),
        ("mypaths_mod:nothing", r"path 'mypaths_mod:nothing' must be a cspr_gym.references.Reference, got NoneType"),
        ("mypaths_mod:raises", r"path 'mypaths_mod:raises': raises\(\) raised RuntimeError: no path today"),
        ("mypaths_mod:NaNs", r"path 'mypaths_mod:NaNs': sample\(t\) velocity is not finite"),
        ("mypaths_mod:Flat", r"path 'mypaths_mod:Flat': sample\(t\) position has shape \(257, 2\)"),
        ("mypaths_mod:NOT_CALLABLE", r"path 'mypaths_mod:NOT_CALLABLE': NOT_CALLABLE is a int"),
        ("mypaths_mod:missing", r"cannot load path 'mypaths_mod:missing': AttributeError"),
        ("no_such_module:f", r"cannot load path 'no_such_module:f': ModuleNotFoundError"),
        (":f", r"path ':f': expected 'package.module:factory'"),
        ("absent.csv", r"path 'absent.csv': no such file"),
        ("bad_header.csv", r"path 'bad_header.csv': the header must be 't,x,y,z'"),
        ("short_row.csv", r"path 'short_row.csv': data row 2 must hold four numbers"),
        ("nan.csv", r"path 'nan': times and positions must be finite"),
        ("outside.csv", r"reference 'outside' leaves the workspace"),
        ("backwards.csv", r"path 'backwards': times must start at >= 0 s and increase strictly"),
        (
            "shape.npz",
            r"path 'shape': need times \(N >= 2,\) s and positions \(N, 3\) m, got shapes \(3,\) and \(3, 2\)",
        ),
        ("keys.npz", r"path 'keys.npz': needs arrays 't' \(N,\) s and 'position'"),
        ("broken.npz", r"path 'broken.npz': not a readable .npz file"),
        ("broken.yaml", r"path 'broken.yaml': not valid YAML"),
        ("unknown.yaml", r"path 'unknown.yaml': unknown keys \['speed'\]"),
        ("list.yaml", r"path 'list.yaml': must be a YAML mapping"),
        ("kind.yaml", r"kind must be 'moves' or 'spline', got 'zigzag'"),
    ],
)
def test_a_bad_user_path_is_a_clear_error_naming_it(user_folder, spec: str, message: str) -> None:
    d = user_folder
    (d / "bad_header.csv").write_text("time,x,y\n0,0,0\n")
    (d / "short_row.csv").write_text("t,x,y,z\n0,0,0,-0.5\n1,0,0\n")
    (d / "nan.csv").write_text("0,0,0,-0.5\n1,nan,0,-0.5\n")
    (d / "outside.csv").write_text("0,0,0,-0.5\n1,0,0,-3.0\n")
    (d / "backwards.csv").write_text("0,0,0,-0.5\n0,0,0.1,-0.5\n")
    np.savez(d / "shape.npz", t=np.arange(3.0), position=np.zeros((3, 2)))
    np.savez(d / "keys.npz", time=np.arange(3.0), pos=np.zeros((3, 3)))
    (d / "broken.npz").write_bytes(b"PK\x03\x04 not really a zip")
    (d / "broken.yaml").write_text("waypoints: [[0, 0, -0.5]\n")
    (d / "unknown.yaml").write_text("waypoints: [[0, 0, -0.5], [0, 0, -0.6]]\nspeed: 3\n")
    (d / "list.yaml").write_text("- 1\n- 2\n")
    (d / "kind.yaml").write_text("kind: zigzag\nwaypoints: [[0, 0, -0.5], [0, 0, -0.6]]\n")
    with pytest.raises(ValueError, match=message):
        load_path(spec)


def test_cspr_evaluate_runs_a_user_path(user_folder, capsys) -> None:
    out = user_folder / "m.json"
    assert (
        main(["evaluate", "--controller", "feedforward", "--reference", "mypaths_mod:helix", "--json", str(out)]) == 0
    )
    record = json.loads(out.read_text())
    assert record["reference"] == "mypaths_mod:helix" and record["reference_name"] == "my-helix"
    assert record["metrics"]["contour_error_max_m"] < 1e-5  # nominal feedforward follows any feasible path
    assert main(["evaluate", "--controller", "feedforward", "--reference", "square.yaml"]) == 0
    assert main(["evaluate", "--controller", "feedforward", "--reference", "mypaths_mod:deep"]) == 2
    assert "path 'mypaths_mod:deep'" in capsys.readouterr().err
