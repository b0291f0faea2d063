"""Recordings written by covphoto.recording, read back with rerun's own reader (rerun.chunk)."""

from __future__ import annotations

import argparse
import datetime as dt

import numpy as np
import pyarrow.compute as pc
import pytest
from rerun.chunk import RrdReader

from covphoto import Coverage, GaussianMixture, Region, plan, random_configuration, recording
from covphoto.errors import InputError


def _parse(argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    parser.add_argument("--json", action="store_true")
    recording.add_args(parser)
    return parser.parse_args(argv)


def _chunks(path, entity: str):
    return [c for c in RrdReader(path).stream().filter(content=entity).to_chunks() if c.entity_path == entity]


def _column(chunks, name: str) -> list:
    out: list = []
    for c in chunks:
        out.extend(c.to_record_batch().column(name).to_pylist())
    return out


@pytest.fixture(scope="module")
def planned():
    region = Region.rectangle(0.0, 0.0, 1.5, 1.5)
    cov = Coverage(region, GaussianMixture.preset("phi2"), radius=0.5, resolution=60)
    res = plan(cov, random_configuration(region, 5, 3), controller="paper", max_steps=30)
    return cov, res


def test_plan_recording_holds_the_run(tmp_path, planned):
    cov, res = planned
    path = tmp_path / "plan.rrd"
    rec = recording.open(_parse(["--save", str(path)]), "covphoto", "plan", argv=["covphoto", "plan"])
    recording.record_plan(rec, cov, res, cells=4)
    assert rec.close(announce=False) == path

    reader = RrdReader(path)
    paths = set(reader.store().schema().entity_paths())
    for p in ("/world/region", "/world/density", "/world/agents", "/world/agents/fov", "/world/cells",
              "/world/trajectories", "/costs/H_h", "/costs/H_g", "/costs/upper", "/run"):
        assert p in paths, p
    assert reader.blueprints(), "the default blueprint is stored in the file"
    assert reader.recordings()[0].application_id == "covphoto"

    # Agents: one row per step, positions equal to the plan's (stored as float32).
    agents = _chunks(path, "/world/agents")
    steps = _column(agents, "step")
    positions = _column(agents, "Points3D:positions")
    order = np.argsort(steps)
    assert sorted(steps) == list(range(len(res.positions)))
    got = np.array([positions[k] for k in order])[:, :, :2]
    np.testing.assert_allclose(got, res.positions, atol=1e-6)
    labels = _column(agents, "Points3D:labels")
    assert labels[0] == [str(i) for i in range(5)]

    # Costs: the full curves, exactly (float64 scalars).
    for name, series in (("H_h", res.H_h), ("H_g", res.H_g), ("upper", res.upper)):
        ch = _chunks(path, f"/costs/{name}")
        s, v = _column(ch, "step"), _column(ch, "Scalars:scalars")
        values = np.array([x[0] for _, x in sorted(zip(s, v))])
        np.testing.assert_array_equal(values, series)
    assert np.all(res.H_h <= res.upper)  # what the bound plot shows

    # Cells at the chosen steps, first and last included, as many strips as pairs with cells.
    cells = _chunks(path, "/world/cells")
    cell_steps = _column(cells, "step")
    assert 0 in cell_steps and len(res.positions) - 1 in cell_steps
    strips = _column(cells, "LineStrips3D:strips")
    last = strips[cell_steps.index(len(res.positions) - 1)]
    assert len(last) == len(cov.cells(res.final))
    pair_labels = _column(cells, "LineStrips3D:labels")[cell_steps.index(len(res.positions) - 1)]
    assert pair_labels == [f"{i}-{j}" for i, j in sorted(cov.cells(res.final))]

    # Region outline is closed and static; the density mesh covers Q.
    region = _chunks(path, "/world/region")
    assert region[0].is_static
    outline = np.array(_column(region, "LineStrips3D:strips")[0][0])
    np.testing.assert_allclose(outline[0], outline[-1])
    mesh = _chunks(path, "/world/density")
    verts = np.array(_column(mesh, "Mesh3D:vertex_positions")[0])
    assert verts[:, 0].min() == pytest.approx(0.0) and verts[:, 0].max() == pytest.approx(1.5)


def test_default_path_goes_to_the_runs_folder(tmp_path):
    args = _parse(["--runs-dir", str(tmp_path / "runs")])
    rec = recording.open(args, "covphoto", "plan")
    rec.log_region(np.array([[0, 0], [1, 0], [1, 1], [0, 1]]))
    path = rec.close(announce=False)
    assert path is not None and path.parent == tmp_path / "runs"
    assert path.name.startswith("plan-") and path.suffix == ".rrd" and path.stat().st_size > 0
    # Two runs in the same second do not overwrite each other.
    now = dt.datetime(2026, 1, 2, 3, 4, 5, tzinfo=dt.timezone.utc)
    a = recording.default_path(tmp_path, "fly", now)
    a.write_bytes(b"x")
    assert recording.default_path(tmp_path, "fly", now) != a


def test_no_rrd_records_nothing(tmp_path):
    rec = recording.open(_parse(["--no-rrd", "--runs-dir", str(tmp_path)]), "covphoto", "plan")
    assert not rec.enabled
    rec.log_step(0, np.zeros((2, 2)), costs={"H_h": 1.0})
    rec.log_vehicle(0.0, 1, [0, 0, 0], 0.0, "POSCTL", False, True)
    assert rec.close() is None
    assert list(tmp_path.iterdir()) == []


def test_stdout_conflicts_with_json():
    with pytest.raises(InputError, match="--stdout"):
        recording.open(_parse(["--stdout", "--json"]), "covphoto", "plan")


def test_rerun_flags_are_rerun_own():
    args = _parse([])
    for flag in ("save", "connect", "url", "serve", "headless", "stdout", "no_rrd", "runs_dir"):
        assert hasattr(args, flag), flag


def test_vehicle_states_are_buffered_then_sent_as_columns(tmp_path):
    path = tmp_path / "fly.rrd"
    rec = recording.open(_parse(["--save", str(path)]), "covphoto", "fly")
    times = np.arange(0.0, 3.0, 0.05)
    for t in times:
        for v in (1, 2):
            rec.log_vehicle(t, v, [0.1 * v, t, 1.5], 0.2 * v, "OFFBOARD" if t >= 1.0 else "AUTO.LOITER", True, True)
    rec.close(announce=False)
    for v in (1, 2):
        ch = _chunks(path, f"/world/vehicles/{v}")
        t = [x.total_seconds() for x in _column([c for c in ch if not c.is_static], "time")]
        assert len(t) == len(times)
        np.testing.assert_allclose(sorted(t), times, atol=1e-9)
        speed = _chunks(path, f"/vehicles/speed/{v}")
        np.testing.assert_allclose([x[0] for x in _column(speed, "Scalars:scalars")], 0.2 * v)
        modes = _column(_chunks(path, f"/vehicles/mode/{v}"), "TextLog:text")
        assert modes == [["AUTO.LOITER"], ["OFFBOARD"]]  # logged once per change, not per call
    labels = _chunks(path, "/world/vehicles/2")
    assert any(c.is_static for c in labels)


def test_images_point_cloud_and_table(tmp_path):
    path = tmp_path / "compare.rrd"
    rng = np.random.default_rng(0)
    rec = recording.open(_parse(["--save", str(path)]), "covphoto", "compare")
    pose = np.eye(4)
    pose[:3, :3] = np.diag([1.0, -1.0, -1.0])  # nadir
    pose[:3, 3] = [0.5, 0.5, 1.2]
    rec.log_image("grid/img_000", rng.integers(0, 255, (60, 80, 3), dtype=np.uint8), pose, time=1.0)
    import cv2

    png = tmp_path / "img_001.png"
    cv2.imwrite(str(png), rng.integers(0, 255, (40, 50, 3), dtype=np.uint8))
    rec.log_image("grid/img_001", png, pose, time=2.0)  # a file, read on the worker thread
    rec.log_point_cloud(rng.uniform(size=(123, 3)), rng.integers(0, 255, (123, 3)), np.stack([pose, pose]), name="grid")
    rec.log_table("| config | points |\n|---|---|\n| grid | 123 |\n")
    rec.close(announce=False)
    paths = set(RrdReader(path).store().schema().entity_paths())
    assert {"/world/cameras/grid/img_000", "/world/cameras/grid/img_000/image", "/world/cameras/grid/img_001/image",
            "/reconstruction/grid/points",
            "/reconstruction/grid/cameras", "/comparison"} <= paths
    pts = _chunks(path, "/reconstruction/grid/points")
    col = pts[0].to_record_batch().column("Points3D:positions")
    assert pc.list_value_length(col).to_pylist() == [123]
    doc = _column(_chunks(path, "/comparison"), "TextDocument:text")
    assert "| grid | 123 |" in doc[0][0]


def test_a_command_keeps_its_own_connect_flag(tmp_path):
    parser = argparse.ArgumentParser()
    parser.add_argument("--connect", action="append", default=None, help="vehicle link URL")
    recording.add_args(parser)
    args = parser.parse_args(["--connect", "udpin://127.0.0.1:14540", "--save", str(tmp_path / "f.rrd")])
    assert args.connect == ["udpin://127.0.0.1:14540"] and args.url is None
    rec = recording.open(args, "covphoto", "fly")  # the link list is not taken for a viewer address
    assert rec.close(announce=False) == tmp_path / "f.rrd"


def test_inspect_summarises_captures_and_reconstructions(tmp_path):
    from covphoto import inspect

    path = tmp_path / "compare.rrd"
    rng = np.random.default_rng(2)
    rec = recording.open(_parse(["--save", str(path)]), "covphoto", "compare")
    pose = np.eye(4)
    for k in range(3):
        rec.log_image(f"coverage/img_{k:03d}", rng.integers(0, 255, (30, 40, 3), dtype=np.uint8), pose)
    cams = np.stack([pose] * 3)
    rec.log_point_cloud(rng.uniform(size=(77, 3)), None, cams, name="coverage")
    rec.log_point_cloud(rng.uniform(size=(12, 3)), None, cams[:2], name="grid")
    rec.log_table("| a |\n|---|\n| 1 |\n")
    rec.close(announce=False)
    s = inspect.summarize(inspect.read(path))
    assert s["captures"] == 3 and s["capture_names"] == [f"coverage/img_{k:03d}" for k in range(3)]
    assert s["reconstructions"] == {"coverage": {"points": 77, "cameras": 3}, "grid": {"points": 12, "cameras": 2}}
    assert s["comparison"] is True
