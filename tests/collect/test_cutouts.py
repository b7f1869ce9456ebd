from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from perloc.cli import main
from perloc.collect.cutouts import CutoutError, CutoutPlan, View, default_views, view_rays
from perloc.collect.depth import decode_depth_payload, encode_depth_payload
from perloc.collect.panorama import read_panorama
from perloc.sim.render import render_panorama
from perloc.sim.street import street_scene

REAL_PANO = "data/street_panoramas/fuenwang_Equirec2Perspec/src/image.jpg"


def ncc(a: np.ndarray, b: np.ndarray) -> float:
    a = a.astype(np.float64).ravel() - a.mean()
    b = b.astype(np.float64).ravel() - b.mean()
    return float(a @ b / math.sqrt((a @ a) * (b @ b)))


@pytest.fixture(scope="module")
def street():
    scene = street_scene(seed=3)
    image, model = render_panorama(scene, (0.0, 0.0, 2.5), 30.0, 1024, 512)
    return image, model


@pytest.mark.shared
def test_same_views_as_py360convert_on_a_real_panorama(shared):
    py360convert = pytest.importorskip("py360convert")
    pano = read_panorama(shared / REAL_PANO)
    heading = 37.0
    plan = CutoutPlan(pano.shape[1], pano.shape[0])
    views = default_views()
    assert len(views) == 24
    for view in views:
        vfov = 2 * math.degrees(math.atan(math.tan(math.radians(view.fov / 2)) * 768 / 1024))
        u_deg = (view.yaw - heading + 180) % 360 - 180
        theirs = py360convert.e2p(pano, (view.fov, vfov), u_deg, view.pitch, (768, 1024),
                                  mode="bilinear")
        ours = plan.cut_image(pano, heading, view)
        assert ours.shape == (768, 1024, 3)
        assert ncc(ours, theirs) >= 0.99, view


def test_seam_wraps_around():
    rng = np.random.default_rng(0)
    pano = cv2.resize(rng.integers(0, 255, (64, 128, 3), dtype=np.uint8), (512, 256),
                      interpolation=cv2.INTER_CUBIC)
    plan = CutoutPlan(512, 256)
    view = View(yaw=180.0, pitch=0.0, fov=60, width=200, height=150)
    across_seam = plan.cut_image(pano, heading=0.0, view=view)
    rolled = np.roll(pano, 256, axis=1)  # the seam moves to the centre column
    centred = plan.cut_image(rolled, heading=0.0, view=View(0.0, 0.0, 60, 200, 150))
    assert np.abs(across_seam.astype(int) - centred).max() <= 1
    # a compass yaw is relative to the heading
    shifted = plan.cut_image(pano, heading=90.0, view=View(270.0, 0.0, 60, 200, 150))
    assert np.abs(shifted.astype(int) - across_seam).max() <= 1


def test_views_look_where_they_say():
    up = view_rays(View(0, pitch=30, fov=60, width=11, height=11))
    assert math.degrees(math.asin(up[5, 5, 2])) == pytest.approx(30)
    right = view_rays(View(90, pitch=0, fov=60, width=11, height=11))
    assert right[5, 5] == pytest.approx([1, 0, 0], abs=1e-12)
    # image x grows to the right, image y grows downwards
    rays = view_rays(View(0, 0, 60, 11, 11))
    assert rays[5, 10, 0] > 0 and rays[10, 5, 2] < 0
    with pytest.raises(CutoutError):
        View(0, 0, fov=180)


def test_depth_cutout_is_exact_plane_intersection(street):
    image, model = street
    model = decode_depth_payload(encode_depth_payload(model))  # through the wire format
    plan = CutoutPlan(image.shape[1], image.shape[0])
    # the east wall stands at x = +8 m; a view of compass yaw 90 faces it squarely
    view = View(yaw=90.0, pitch=0.0, fov=60, width=161, height=121)
    depth = plan.cut_depth(model, heading=30.0, view=view)
    assert depth.shape == (121, 161)
    assert depth[60, 80] == pytest.approx(8.0, rel=1e-4)
    # every pixel lies exactly on the plane it was labelled with (no interpolation)
    rays = view_rays(view, relative_yaw=60.0)
    points = rays * depth[..., None]
    h = math.radians(30.0)
    east = points[..., 0] * math.cos(h) + points[..., 1] * math.sin(h)
    map_x, map_y = plan.sampling_maps(view, heading=30.0)
    labels = model.labels_at(map_x, map_y, image.shape[1], image.shape[0])
    plane = model.planes[labels]
    assert np.isfinite(depth[labels > 0]).all()
    residual = np.einsum("...i,...i->...", points, plane[..., :3]) - plane[..., 3]
    assert np.abs(residual[labels > 0]).max() < 1e-4
    on_wall = plane[..., 2] == 0
    assert 0.3 < on_wall.mean() < 0.9
    assert np.allclose(east[on_wall & (labels > 0)], 8.0, atol=1e-3)
    assert np.allclose(points[~on_wall][:, 2], -2.5, atol=1e-3)


def test_cli_writes_named_views_and_depth(tmp_path, street):
    image, model = street
    pano = tmp_path / "pano.jpg"
    cv2.imwrite(str(pano), image)
    payload = tmp_path / "depth.txt"
    payload.write_text(encode_depth_payload(model, compress=True, double_base64=False))
    out = tmp_path / "views"
    rc = main([
        "cutout", str(pano), "--heading", "30", "--depth", str(payload), "--yaw", "0,90",
        "--pitch", "4", "--size", "64x48", "-o", str(out)])
    assert rc == 0
    names = sorted(p.name for p in out.iterdir())
    assert names == sorted([
        "pano_yaw000_pitch04.jpg", "pano_yaw000_pitch04_depth.npy", "pano_yaw000_pitch04_depth.png",
        "pano_yaw090_pitch04.jpg", "pano_yaw090_pitch04_depth.npy", "pano_yaw090_pitch04_depth.png",
    ])
    depth = np.load(out / "pano_yaw090_pitch04_depth.npy")
    assert depth.dtype == np.float32 and depth.shape == (48, 64)
    assert cv2.imread(str(out / "pano_yaw090_pitch04.jpg")).shape == (48, 64, 3)
    single = tmp_path / "one.jpg"
    assert main(["cutout", str(pano), "--heading", "0", "--yaw", "10", "--pitch", "0",
                 "-o", str(single)]) == 0
    assert cv2.imread(str(single)).shape == (768, 1024, 3)


@pytest.mark.parametrize("args,needle", [
    (["--fov", "180"], "field of view"),
    (["--fov", "0"], "field of view"),
    (["--size", "64by48"], "WIDTHxHEIGHT"),
    (["--size", "0x48"], "size"),
    (["--yaw", "north"], "numbers"),
])
def test_cli_bad_arguments_are_one_line_exit_2(tmp_path, capsys, street, args, needle):
    pano = tmp_path / "pano.jpg"
    cv2.imwrite(str(pano), street[0])
    rc = main(["cutout", str(pano), "--heading", "0", "-o", str(tmp_path / "o"), *args])
    err = capsys.readouterr().err
    assert rc == 2 and needle in err and err.count("\n") == 1


def test_cli_bad_images_are_one_line_exit_2(tmp_path, capsys):
    square = tmp_path / "square.jpg"
    cv2.imwrite(str(square), np.zeros((64, 64, 3), np.uint8))
    garbage = tmp_path / "garbage.jpg"
    garbage.write_bytes(b"not an image")
    for path, needle in [(square, "not equirectangular"), (garbage, "not a readable image"),
                         (tmp_path / "none.jpg", "not a readable image")]:
        rc = main(["cutout", str(path), "--heading", "0", "-o", str(tmp_path / "o")])
        err = capsys.readouterr().err
        assert rc == 2 and needle in err and str(path) in err and err.count("\n") == 1
    bad_depth = tmp_path / "depth.txt"
    bad_depth.write_text("@@@@")
    pano = tmp_path / "pano.jpg"
    cv2.imwrite(str(pano), np.zeros((64, 128, 3), np.uint8))
    rc = main(["cutout", str(pano), "--heading", "0", "--depth", str(bad_depth),
               "-o", str(tmp_path / "o")])
    assert rc == 2 and "depth payload" in capsys.readouterr().err
