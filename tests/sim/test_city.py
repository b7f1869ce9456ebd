from __future__ import annotations

import math
import re
from dataclasses import replace

import cv2
import numpy as np
import pytest
from pyproj import Geod

from perloc.collect.cutouts import CutoutPlan, View, default_views
from perloc.collect.depth import decode_depth_payload, encode_depth_payload
from perloc.collect.streetview import write_photometa
from perloc.sim.city import CAMERA_HEIGHT, QUERY_CONDITIONS, City, CityConfig
from perloc.sim.render import (
    Window,
    range_map,
    render_panorama,
    render_window,
    sampled_window,
)


def test_same_seed_same_city_byte_for_byte(small_city):
    again = City(CityConfig(seed=11, blocks=(2, 2)))
    assert list(again.nodes) == list(small_city.nodes)
    pid = next(iter(small_city.nodes))
    assert write_photometa(again.metadata(pid)) == write_photometa(small_city.metadata(pid))
    a = cv2.imencode(".jpg", small_city.render(pid, 1))[1].tobytes()
    b = cv2.imencode(".jpg", again.render(pid, 1))[1].tobytes()
    assert a == b
    other = City(CityConfig(seed=12, blocks=(2, 2)))
    assert not set(other.nodes) & set(small_city.nodes)


def test_pixels_do_not_depend_on_which_capture_was_built_first(small_city):
    # the server renders several panoramas at once: scenes get built in any order
    pid = next(p for p, n in small_city.nodes.items() if n.capture == 0)
    fresh = City(CityConfig(seed=11, blocks=(2, 2)))
    later = City(CityConfig(seed=11, blocks=(2, 2)))
    for key in (2, 1):
        later.scene(key)
    assert np.array_equal(fresh.render(pid, 2), later.render(pid, 2))  # (zoom 1 hides it)


def test_the_servers_image_is_the_panorama_with_its_depth_model_left_out(small_city):
    # City.render draws the image alone (the server sends the depth with the metadata)
    pid = next(iter(small_city.nodes))
    node = small_city.nodes[pid]
    width, height = small_city.metadata_sizes(pid)[1]
    image, _ = render_panorama(small_city.visible_scene(node.capture, node.x, node.y),
                               (node.x, node.y, CAMERA_HEIGHT), node.heading, width, height,
                               small_city.config.captures[node.capture].lighting)
    assert np.array_equal(small_city.render(pid, 1), image)


def test_pano_ids_look_like_street_view_ids(small_city):
    ids = list(small_city.nodes)
    assert len(set(ids)) == len(ids)
    assert all(re.fullmatch(r"[A-Za-z0-9_-]{22}", p) for p in ids)


def test_links_are_symmetric_and_along_streets(small_city):
    nodes = small_city.nodes
    for pid, node in nodes.items():
        assert node.links, pid
        for other in node.links:
            assert pid in nodes[other].links
            assert nodes[other].capture == node.capture
            d = math.hypot(nodes[other].x - node.x, nodes[other].y - node.y)
            assert 5 < d < 20  # the next panorama along the street, 10-15 m away
    # all branches at an inner intersection
    degrees = [len(n.links) for n in nodes.values() if n.street[0] == "x"]
    assert max(degrees) == 4


def test_temporal_links_land_on_the_same_place(small_city):
    nodes = small_city.nodes
    captures = small_city.config.captures
    assert len(captures) >= 3 and len({c.date for c in captures}) == len(captures)
    assert {c.generation for c in captures} == {13312, 16384}
    per_capture = [sum(n.capture == k for n in nodes.values()) for k in range(len(captures))]
    assert per_capture[0] > max(per_capture[1:])  # some streets are not driven every year
    gaps = []
    for pid, node in nodes.items():
        for other in node.history:
            o = nodes[other]
            assert pid in o.history and o.capture != node.capture
            gaps.append(math.hypot(o.x - node.x, o.y - node.y))
    assert gaps and max(gaps) < 3.0 and np.median(gaps) > 0.5


def test_lat_lng_consistent_with_metres(small_city):
    geod = Geod(ellps="WGS84")
    nodes = list(small_city.nodes.values())
    worst = 0.0
    for a, b in zip(nodes[::7], nodes[3::7], strict=False):
        lat1, lng1 = small_city.to_latlng(a.x, a.y)
        lat2, lng2 = small_city.to_latlng(b.x, b.y)
        _, _, metres = geod.inv(lng1, lat1, lng2, lat2)
        worst = max(worst, abs(metres - math.hypot(a.x - b.x, a.y - b.y)))
        x, y = small_city.to_local(lat1, lng1)
        assert math.hypot(x - a.x, y - a.y) < 1e-6
    assert worst < 0.1


def test_depth_model_round_trip_is_within_a_centimetre(small_city):
    pid = [p for p, n in small_city.nodes.items() if n.street[0] == "v"][3]
    node = small_city.nodes[pid]
    model = small_city.depth_model(pid)
    decoded = decode_depth_payload(encode_depth_payload(model))
    assert np.array_equal(decoded.labels, model.labels)
    depth = decoded.equirect_depth(512, 256)
    scene = small_city.visible_scene(node.capture, node.x, node.y)
    truth = range_map(scene, np.array([node.x, node.y, CAMERA_HEIGHT]), node.heading, 512, 256)
    labelled = decoded.labels > 0
    assert labelled.mean() > 0.5 and np.isinf(truth[~labelled]).all()
    assert np.abs(depth[labelled] - truth[labelled]).max() < 0.01


def test_rendered_views_have_hundreds_of_sift_keypoints(small_city):
    sift = cv2.SIFT_create()
    counts = []
    for pid in list(small_city.nodes)[:2]:
        image = small_city.render(pid, 2)
        plan = CutoutPlan(image.shape[1], image.shape[0])
        for view in default_views(pitches=(4,)):
            gray = cv2.cvtColor(plan.cut_image(image, small_city.nodes[pid].heading, view),
                                cv2.COLOR_BGR2GRAY)
            counts.append(len(sift.detect(gray)))
    assert np.mean(counts) >= 300


def test_query_photos_come_from_the_sidewalk_at_unseen_times(small_city):
    c = small_city.config
    queries = list(small_city.queries(4, size=(320, 240), pano_width=1024))
    assert [q.condition for q in queries[:3]] == list(QUERY_CONDITIONS)
    database_light = {cap.lighting for cap in c.captures}
    for q in queries:
        assert q.image.shape == (240, 320, 3)
        assert 1.5 <= q.height <= 1.8 and 50 <= q.fov <= 70 and abs(q.roll) <= 3
        assert QUERY_CONDITIONS[q.condition] not in database_light
        # distance to the nearest street centre line: on the sidewalk
        dx = abs(q.x - round(q.x / small_city.pitch_x) * small_city.pitch_x)
        dy = abs(q.y - round(q.y / small_city.pitch_y) * small_city.pitch_y)
        assert c.road / 2 <= min(dx, dy) <= c.road / 2 + c.sidewalk
        lat, lng = small_city.to_latlng(q.x, q.y)
        assert (lat, lng) == pytest.approx((q.lat, q.lng))
    # the phone lifts the night to a day's brightness (low-light metering, as the real night
    # of docs/night.md), and at its gain the colour is denoised away
    night = next(q for q in queries if q.condition == "night")
    day = next(q for q in queries if q.condition == "morning")
    assert np.median(night.image) > 60
    saturation = [cv2.cvtColor(q.image, cv2.COLOR_BGR2HSV)[..., 1].mean() for q in (night, day)]
    assert saturation[0] < 0.05 * 255 < saturation[1]


def test_a_query_photo_renders_only_what_its_cut_reads_and_the_same_bytes(small_city):
    specs = small_city.query_specs(4)
    specs += [replace(specs[0], yaw=179.9),                # across the panorama's seam
              replace(specs[1], yaw=-179.5, roll=5.0),
              replace(specs[2], fov=120.0, pitch=30.0)]
    width = 1024
    plan = CutoutPlan(width, width // 2)
    checked = 0
    for spec in specs:
        light = small_city.query_light(spec, size=(320, 240), pano_width=width)
        # the photo's light as a cut of the whole panorama (what it was before windows)
        scene = small_city.visible_scene(spec.condition, spec.x, spec.y)
        if spec.occluder is not None:
            continue  # its extra wall is render_query's own
        pano = render_window(scene, (spec.x, spec.y, spec.height), 0.0, width, width // 2,
                             Window.full(width, width // 2), QUERY_CONDITIONS[spec.condition],
                             light_values=True)
        view = View(spec.yaw, spec.pitch, spec.fov, 320, 240, spec.roll)
        assert np.array_equal(light, plan.cut_image(pano, 0.0, view)), spec.name
        map_x, map_y = plan.sampling_maps(view, 0.0)
        window = sampled_window(map_x, map_y, width, width // 2)
        assert window is not None and window.shape[0] * window.shape[1] < width * width / 4
        checked += 1
    assert checked >= 5
    # a cut that reads the panorama's first row falls back to the whole panorama
    view = View(0.0, 80.0, 90.0, 320, 240)
    assert sampled_window(*plan.sampling_maps(view, 0.0), width, width // 2) is None
