"""View synthesis from the panorama's plane-based depth model (Torii et al., 24/7, section 4),
checked against the synthetic city's own renders at the virtual positions."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from perloc.cli import main as cli
from perloc.collect.cutouts import CutoutPlan, View, view_rays
from perloc.collect.depth import DepthModel
from perloc.collect.synthesis import (
    PlaneCaster,
    SynthesisConfig,
    in_free_space,
    pano_offset,
    synthesize_view,
    virtual_positions,
)
from perloc.collect.synthesize import main as synthesize
from perloc.geo.naming import parse_file_name
from perloc.geo.views import is_dataset, read_views
from perloc.layout import LOCK_FILE, SYNTHESIS_MANIFEST
from perloc.sim.city import CAMERA_HEIGHT, DEFAULT_CAPTURES, City, CityConfig

CITY = CityConfig(seed=21, blocks=(1, 1), captures=DEFAULT_CAPTURES[:1])
STREET = ("v", 0, 0)  # the western south-north street


@pytest.fixture(scope="module")
def city() -> City:
    return City(CITY)


@pytest.fixture(scope="module")
def street(city) -> list[str]:
    """The panoramas of one street, south to north."""
    ids = [p for p in city.nodes if city.nodes[p].street == STREET]
    return sorted(ids, key=lambda p: city.nodes[p].y)


@pytest.fixture(scope="module")
def pano(city, street):
    """A panorama in the middle of the street: (node, image at zoom 1, depth model)."""
    pid = street[len(street) // 2]
    return city.nodes[pid], city.render(pid, 1), city.depth_model(pid)


def _world_planes(caster: PlaneCaster, origin: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Every plane of a model as seen from ``origin`` (panorama frame): normals, distances."""
    return caster.normals, caster.distances - caster.normals @ origin


def test_zero_offset_is_the_cutout(pano):
    node, image, model = pano
    plan = CutoutPlan(image.shape[1], image.shape[0])
    caster = PlaneCaster(model)
    for yaw in (0.0, 75.0, 200.0):
        view = View(yaw, 12.0, 60.0, 320, 240)
        synth, depth = synthesize_view(image, caster, node.heading, (0.0, 0.0), view)
        cut = plan.cut_image(image, node.heading, view)
        cut_depth = plan.cut_depth(model, node.heading, view)
        valid = np.isfinite(depth)
        assert valid.mean() > 0.3
        diff = np.abs(synth.astype(int) - cut.astype(int)).max(axis=2)
        assert diff[valid].mean() < 0.05 and np.percentile(diff[valid], 99) <= 1
        # the same depth, to rounding; only a cell boundary may fall on the other side
        err = np.abs(depth[valid] - cut_depth[valid])
        assert np.isfinite(cut_depth[valid]).all()
        assert np.mean(err > 1e-3) < 1e-3 and np.median(err) < 1e-5
        # what the cut-out sees and the synthesis leaves out is the ground
        ground = np.abs(model.planes[:, 2]) > 0.9
        labels = model.labels_at(*plan.sampling_maps(view, node.heading), image.shape[1],
                                 image.shape[0])
        assert (ground[labels] | (labels == 0))[~valid].all()
        assert not synth[~valid].any()  # invalid pixels are black


def test_synthesized_view_agrees_with_the_cutout_at_its_pose(city, pano):
    """The key test: the view of a camera moved a few metres sees the depth the city's own
    depth model gives a panorama there, to 1 cm where both see the same plane, and the
    colours the city renders there."""
    from perloc.sim.render import render_panorama

    node, image, model = pano
    caster = PlaneCaster(model)
    scene = city.visible_scene(node.capture, node.x, node.y)
    lighting = city.config.captures[node.capture].lighting
    compared = []
    for offset in [(0.0, 4.0), (2.5, -3.0)]:
        cam = (node.x + offset[0], node.y + offset[1], CAMERA_HEIGHT)
        truth_image, truth_model = render_panorama(scene, cam, node.heading, image.shape[1],
                                                   image.shape[0], lighting)
        truth = PlaneCaster(truth_model)
        plan = CutoutPlan(image.shape[1], image.shape[0])
        origin = pano_offset(node.heading, offset)
        for yaw in (0.0, 90.0, 180.0, 270.0):
            view = View(yaw, 12.0, 60.0, 320, 240)
            relative = (yaw - node.heading) % 360.0
            synth, depth = synthesize_view(image, caster, node.heading, offset, view)
            _, planes, _ = caster.cast_view(origin, view, relative)
            truth_depth = plan.cut_depth(truth_model, node.heading, view)
            _, truth_planes, _ = truth.cast_view(np.zeros(3), view, relative)
            # the same plane: the same normal and, from the virtual camera, distance
            n, d = _world_planes(caster, origin)
            tn, td = _world_planes(truth, np.zeros(3))
            same = ((planes > 0) & (truth_planes > 0)
                    & (np.abs(n[planes] - tn[truth_planes]).max(axis=-1) < 1e-3)
                    & (np.abs(d[planes] - td[truth_planes]) < 1e-2) & np.isfinite(depth))
            share = same.mean()
            compared.append(share)
            assert share > 0.3, (offset, yaw, share)
            assert np.isfinite(truth_depth[same]).all()
            assert np.abs(depth[same] - truth_depth[same]).max() < 0.01
            # nearly every valid pixel sees the plane the truth sees (the rest: surfaces
            # the panorama did not see, and cells' edges)
            assert same.sum() >= 0.9 * np.isfinite(depth).sum()
            # and its colour: the render there, not the panorama's own view
            rendered = plan.cut_image(truth_image, node.heading, view).astype(int)
            unmoved = plan.cut_image(image, node.heading, view).astype(int)
            err = np.abs(synth.astype(int) - rendered).mean(axis=2)[same].mean()
            base = np.abs(unmoved - rendered).mean(axis=2)[same].mean()
            assert err < 10 and err < base / 3, (offset, yaw, err, base)
    print(f"pixels compared (same plane in both): {np.mean(compared):.0%} on average, "
          f"{min(compared):.0%} at least")


def test_ground_and_sky_are_invalid(city, pano):
    node, image, model = pano
    caster = PlaneCaster(model)
    scene = city.visible_scene(node.capture, node.x, node.y)
    from perloc.sim.render import depth_model

    offset = (1.5, 3.0)
    origin = pano_offset(node.heading, offset)
    truth = PlaneCaster(depth_model(scene, np.array([node.x + offset[0], node.y + offset[1],
                                                     CAMERA_HEIGHT]), node.heading))
    ground_share = []
    for yaw in (0.0, 180.0):  # along the street: road and sky
        view = View(yaw, 12.0, 60.0, 320, 240)
        relative = (yaw - node.heading) % 360.0
        synth, depth = synthesize_view(image, caster, node.heading, offset, view)
        _, planes, _ = caster.cast_view(origin, view, relative)
        _, truth_planes, _ = truth.cast_view(np.zeros(3), view, relative)
        assert not np.isfinite(depth[caster.ground()[planes]]).any()  # ground: never
        assert not np.isfinite(depth[planes == 0]).any()  # nothing hit: never
        ground, sky = truth.ground()[truth_planes], truth_planes == 0
        assert ground.mean() > 0.1 and sky.mean() > 0.05
        # where the truth sees ground or sky, the synthesis has nothing, but for the edges
        # of surfaces (a cell of either label grid is 4 pixels here)
        import cv2

        wrong = (ground | sky) & np.isfinite(depth)
        near_edge = cv2.dilate((~(ground | sky)).astype(np.uint8), np.ones((9, 9), np.uint8))
        ground_share.append(wrong.sum() / (ground | sky).sum())
        assert (wrong & (near_edge > 0)).sum() >= 0.95 * wrong.sum()
        assert not synth[~np.isfinite(depth)].any()
    assert max(ground_share) < 0.03, ground_share


def _box_model() -> DepthModel:
    """A ground plane 2.5 m below and a wall 10 m ahead (y), 4 m high, on a 64 x 32 grid."""
    from perloc.collect.panorama import equirect_rays

    rays = equirect_rays(64, 32)
    with np.errstate(divide="ignore"):
        wall = 10.0 / rays[..., 1]
        ground = 2.5 / -rays[..., 2]
    wall_ok = (rays[..., 1] > 0) & (rays[..., 2] * wall < 1.5) & (np.abs(rays[..., 0] * wall)
                                                                  < 20)
    ground_ok = rays[..., 2] < 0
    labels = np.zeros((32, 64), np.uint8)
    labels[ground_ok] = 1
    labels[wall_ok & (~ground_ok | (wall < ground))] = 2
    planes = np.array([[0, 0, 0, 0], [0, 0, -1, 2.5], [0, 1, 0, 10]], np.float32)
    return DepthModel(labels, planes)


def test_a_hand_made_model():
    model = _box_model()
    image = np.full((256, 512, 3), 128, np.uint8)
    caster = PlaneCaster(model)
    down = View(0.0, -80.0, 40.0, 64, 48)
    up = View(0.0, 80.0, 40.0, 64, 48)
    for view in (down, up):
        _, depth = synthesize_view(image, caster, 0.0, (0.0, 1.0), view)
        assert not np.isfinite(depth).any()  # ground, sky
    ahead = View(0.0, 0.0, 30.0, 64, 48)
    _, depth = synthesize_view(image, caster, 0.0, (0.0, 2.0), ahead)
    rays = view_rays(ahead, 0.0)
    expected = 8.0 / rays[..., 1]  # the wall, 8 m ahead of the moved camera
    valid = np.isfinite(depth)
    assert valid.mean() > 0.5
    assert np.allclose(depth[valid], expected[valid], atol=1e-4)
    # heading 90: the panorama faces east, so north is to its left (-x); a camera moved
    # 2 m east stands 2 m nearer the wall ahead of the panorama
    _, depth = synthesize_view(image, caster, 90.0, (2.0, 0.0), View(90.0, 0.0, 30.0, 64, 48))
    assert np.allclose(depth[valid], expected[valid], atol=1e-4)
    # behind the wall: the camera sees its back, which the panorama never saw
    _, depth = synthesize_view(image, caster, 0.0, (0.0, 12.0), View(180.0, 0.0, 30.0, 64, 48))
    assert not np.isfinite(depth).any()
    assert in_free_space(caster, 0.0, (0.0, 5.0)) and not in_free_space(caster, 0.0, (0.0, 12.0))


def test_pruned_casting_is_the_exhaustive_one(pano):
    node, _, model = pano
    caster = PlaneCaster(model)
    rng = np.random.default_rng(3)
    for _ in range(6):
        offset = rng.uniform(-4, 4, 2)
        view = View(float(rng.uniform(0, 360)), float(rng.uniform(-20, 30)),
                    float(rng.uniform(30, 120)), 96, 72)
        origin = pano_offset(node.heading, offset)
        relative = (view.yaw - node.heading) % 360.0
        depth, planes, _ = caster.cast_view(origin, view, relative)
        full_depth, full_planes = caster.cast(origin, view_rays(view, relative))
        assert np.array_equal(planes, full_planes)
        assert np.array_equal(depth, full_depth)


def test_virtual_positions():
    track = np.array([[100.0, 200.0], [100.0, 212.0], [101.0, 224.0]])
    positions, nearest = virtual_positions(track, grid=5.0, radius=10.0)
    assert len(positions) and np.allclose(positions % 5.0, 0)
    d = np.linalg.norm(positions[:, None, :] - track[None, :, :], axis=2)
    assert (d.min(axis=1) <= 10 + 1e-9).all() and (d.min(axis=1) >= 2.5).all()
    assert np.array_equal(nearest, d.argmin(axis=1))
    # every lattice point in reach and not at a panorama is there
    e, n = np.meshgrid(np.arange(80, 125, 5.0), np.arange(185, 240, 5.0))
    grid = np.stack([e.ravel(), n.ravel()], 1)
    g = np.linalg.norm(grid[:, None, :] - track[None, :, :], axis=2).min(axis=1)
    assert len(positions) == int(((g <= 10) & (g >= 2.5)).sum())
    assert len(np.unique(positions, axis=0)) == len(positions)
    assert virtual_positions(np.zeros((0, 2)))[0].shape == (0, 2)


# --- the pipeline step -------------------------------------------------------------------

TINY = SynthesisConfig(yaws=4, size=(96, 72))


@pytest.fixture(scope="module")
def tiny_dataset(city, street, tmp_path_factory) -> Path:
    """Three panoramas of the street with depth, written as perloc collect writes them."""
    from perloc.collect.dataset import ViewConfig, metadata_record, save_panorama, write_tables
    from perloc.collect.depth import decode_depth_payload

    out = tmp_path_factory.mktemp("synth") / "dataset"
    records, plans = [], {}
    views = ViewConfig(yaws=4, pitches=(8.0,), size=(96, 72))
    for pid in street[1:4]:
        meta = city.metadata(pid)
        image = city.render(pid, 1)
        files, rows = save_panorama(out, meta, image, decode_depth_payload(meta.depth_payload),
                                    views, plans)
        rec = metadata_record(meta, 1, (image.shape[1], image.shape[0]))
        rec["views"] = rows
        records.append((pid, rec, files))
    write_tables(out, records, {"test": True}, {"panoramas": len(records)})
    return out


def _mtimes(folder: Path) -> dict[str, int]:
    return {str(p.relative_to(folder)): p.stat().st_mtime_ns for p in folder.rglob("*")
            if p.is_file() and p.name != LOCK_FILE}


def test_the_step_writes_a_dataset(tiny_dataset, tmp_path):
    from perloc.evaluate.recall import panorama_ids
    from perloc.features.images import list_images
    from perloc.geo.positions import image_positions

    out = tmp_path / "synth"
    summary = synthesize(TINY, tiny_dataset, out, progress=False)
    assert is_dataset(out) and summary.kept > 0 and summary.blocked > 0
    rows = read_views(out)
    real = [r for r in rows if r["synthetic"] == "0"]
    synth = [r for r in rows if r["synthetic"] == "1"]
    assert len(real) == len(read_views(tiny_dataset)) == 12
    assert all(r["source_pano"] == r["pano_id"] for r in real)
    assert len(synth) == summary.kept
    # the real views are the source's files (hard links on one file system)
    for r in real:
        assert os.path.samefile(out / r["file"], tiny_dataset / r["file"])
    with open(tiny_dataset / "panoramas.csv") as f:
        import csv

        panos = {p["pano_id"]: p for p in csv.DictReader(f)}
    track = np.array([(float(p["utm_east"]), float(p["utm_north"])) for p in panos.values()])
    ids = list(panos)
    import cv2

    for r in synth:
        east, north = float(r["utm_east"]), float(r["utm_north"])
        d = np.hypot(track[:, 0] - east, track[:, 1] - north)
        assert r["source_pano"] == ids[int(np.argmin(d))]  # the nearest panorama
        assert d.min() >= TINY.grid / 2 and d.min() <= TINY.radius
        assert r["pano_id"].startswith("virtual_") and r["pano_id"] not in panos
        assert r["date"] == panos[r["source_pano"]]["date"]
        name = parse_file_name(Path(r["file"]).name)  # the @UTM@ name: the virtual position
        assert (name["utm_east"], name["utm_north"]) == (f"{east:010.2f}", f"{north:010.2f}")
        assert name["pano_id"] == r["pano_id"] and int(name["heading"]) == round(float(r["yaw"]))
        image = cv2.imread(str(out / r["file"]))
        assert image.shape == (72, 96, 3)
    # features, positions and evaluation read it: synthesized views are database views
    root, names = list_images(out)
    assert names == sorted(r["file"] for r in rows)
    positions = image_positions(out, names)
    assert np.isfinite(positions).all()
    assert len(np.unique(panorama_ids(out, names))) == 3 + len({r["pano_id"] for r in synth})
    state = json.loads((out / SYNTHESIS_MANIFEST).read_text())
    assert state["status"] == "complete" and state["config"] == TINY.to_json()
    assert state["counts"]["synthetic_views"] == summary.kept
    assert all(v < TINY.min_valid for v in state["skipped"].values())
    assert not any(r["file"] in state["skipped"] for r in synth)
    manifest = json.loads((out / "dataset.json").read_text())
    assert manifest["counts"]["views"] == len(rows) and "synthesis" in manifest

    # a second run with the same settings writes nothing
    before = _mtimes(out)
    again = synthesize(TINY, tiny_dataset, out, progress=False)
    assert again.synthesized == 0 and again.kept == summary.kept
    assert _mtimes(out) == before
    # interrupted: a view and the tables missing; the rerun writes only what is missing
    lost = out / synth[0]["file"]
    lost.unlink()
    (out / "views.csv").unlink()
    again = synthesize(TINY, tiny_dataset, out, progress=False)
    assert again.synthesized == 1 and lost.is_file()
    after = _mtimes(out)
    changed = {k for k in after if after[k] != before.get(k)}
    assert changed == {"views.csv", SYNTHESIS_MANIFEST, synth[0]["file"]}
    assert read_views(out) == rows
    # other settings in the same folder: refused, in one line
    assert cli(["synthesize", str(tiny_dataset), str(out), "--yaws", "3"]) == 2


def test_bad_inputs(tiny_dataset, tmp_path, capsys):
    bare = tmp_path / "bare"
    bare.mkdir()
    proc = subprocess.run([sys.executable, "-m", "perloc.cli", "synthesize", str(bare),
                           str(tmp_path / "out")], capture_output=True, text=True)
    assert proc.returncode == 2
    assert proc.stderr.count("\n") == 1 and "not a perloc dataset" in proc.stderr
    # a dataset without depth models
    flat = tmp_path / "flat"
    flat.mkdir()
    for name in ("dataset.json", "views.csv"):
        (flat / name).write_bytes((tiny_dataset / name).read_bytes())
    text = (tiny_dataset / "panoramas.csv").read_text()
    (flat / "panoramas.csv").write_text(text.replace("_depth.npz", "_nodepth.npz"))
    assert cli(["synthesize", str(flat), str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "no depth models" in err
    assert cli(["synthesize", str(tiny_dataset), str(tiny_dataset)]) == 2
    assert cli(["synthesize", str(tiny_dataset), str(tmp_path / "o"), "--grid", "0"]) == 2
    assert "--grid" in capsys.readouterr().err
    assert not (tmp_path / "out").exists() and not (tmp_path / "o").exists()
