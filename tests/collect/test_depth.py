from __future__ import annotations

import base64
import struct
import zlib

import cv2
import numpy as np
import pytest

from perloc.collect.depth import (
    DepthModel,
    DepthPayloadError,
    decode_depth_payload,
    encode_depth_blob,
    encode_depth_payload,
    unwrap_payload,
)
from perloc.collect.panorama import decode_tile
from tests.conftest import CASSETTES, load_cassette


@pytest.mark.shared
def test_real_payload_decodes(belgravia_depth_payload):
    model = decode_depth_payload(belgravia_depth_payload)
    assert model.planes.shape == (147, 4)
    assert (model.width, model.height) == (512, 256)
    # the bottom row of the grid is the ground: a plane ~2.26 m below the camera
    ground = model.planes[model.labels[-1, 0]]
    assert ground[2] < -0.99 and 2.2 < ground[3] < 2.3
    depth = model.equirect_depth()
    labelled = model.labels > 0
    assert np.isfinite(depth[labelled]).all() and (depth[labelled] > 0).all()
    assert np.isnan(depth[~labelled]).all()
    # straight down is the camera height
    assert abs(float(depth[-1, 256]) - 2.26) < 0.05


@pytest.mark.shared
def test_real_label_grid_is_aligned_not_mirrored(shared, belgravia_depth_payload):
    """The sky (label 0) lines up with the bright sky of the real zoom-1 image of the pano."""
    model = decode_depth_payload(belgravia_depth_payload)
    cassette = CASSETTES(shared) / "test_that_first_tile_can_be_saved.yaml"
    tiles = [decode_tile(it["response"]["body"]["string"]) for it in load_cassette(cassette)]
    pano = np.hstack(tiles)
    small = cv2.resize(pano, (512, 256), interpolation=cv2.INTER_AREA).mean(axis=2)
    sky = (model.labels == 0).astype(float)
    direct = np.corrcoef(sky.ravel(), small.ravel())[0, 1]
    mirrored = np.corrcoef(sky[:, ::-1].ravel(), small.ravel())[0, 1]
    assert direct > 0.75 and direct > mirrored + 0.05


def _model(rng: np.random.Generator, n_planes: int = 5, w: int = 16, h: int = 8) -> DepthModel:
    normals = rng.normal(size=(n_planes, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    planes = np.hstack([normals, rng.uniform(1, 50, (n_planes, 1))]).astype(np.float32)
    planes[0] = 0
    labels = rng.integers(0, n_planes, (h, w)).astype(np.uint8)
    return DepthModel(labels, planes)


@pytest.mark.parametrize("compress,double", [(False, False), (True, False), (False, True)])
def test_every_transport_wrapper_round_trips(compress, double):
    model = _model(np.random.default_rng(0))
    text = encode_depth_payload(model, compress=compress, double_base64=double)
    back = decode_depth_payload(text)
    assert np.array_equal(back.labels, model.labels)
    assert np.array_equal(back.planes, model.planes)
    # raw bytes are accepted too
    assert np.array_equal(decode_depth_payload(encode_depth_blob(model)).labels, model.labels)


def test_padding_is_computed_not_guessed():
    model = _model(np.random.default_rng(1), w=7, h=3)  # a blob length that needs padding
    raw = encode_depth_blob(model)
    for cut in range(3):  # payloads with the padding stripped or kept
        text = base64.urlsafe_b64encode(raw).decode()
        text = text.rstrip("=") + "=" * cut if cut <= text.count("=") else text
        assert unwrap_payload(text) == raw


def test_offset_is_one_byte():
    """Byte 7 alone holds the label offset; byte 6 is the top byte of the height."""
    model = _model(np.random.default_rng(2), w=4, h=300)  # height 300 = 0x012C
    raw = encode_depth_blob(model)
    assert raw[5:7] == struct.pack("<H", 300) and raw[7] == 8
    assert decode_depth_payload(raw).height == 300


def test_malformed_payloads_raise_one_error_type():
    model = _model(np.random.default_rng(3))
    raw = encode_depth_blob(model)
    bad = {
        "not base64": "this is not base64!",
        "empty": "",
        "truncated": base64.urlsafe_b64encode(raw[:-10]).decode(),
        "header only": base64.urlsafe_b64encode(raw[:5]).decode(),
        "wrong header size": base64.urlsafe_b64encode(b"\x09" + raw[1:]).decode(),
        "zlib garbage": base64.urlsafe_b64encode(zlib.compress(b"garbage" * 10)).decode(),
    }
    too_many = bytearray(raw)
    too_many[8] = 200  # a label past the 5 planes
    bad["label past planes"] = base64.urlsafe_b64encode(bytes(too_many)).decode()
    wrong_size = bytearray(raw)
    wrong_size[3:5] = struct.pack("<H", 17)  # width 17 instead of 16
    bad["wrong sizes"] = base64.urlsafe_b64encode(bytes(wrong_size)).decode()
    for name, payload in bad.items():
        with pytest.raises(DepthPayloadError) as info:
            decode_depth_payload(payload)
        assert "\n" not in str(info.value), name


def test_depth_is_ray_plane_distance():
    # one plane: a wall 5 m to the right (normal +x), and the ground 2 m below
    labels = np.zeros((8, 16), np.uint8)
    labels[4:, :] = 2
    labels[:4, 12] = 1  # the column facing right (lam = +90 deg)
    planes = np.array([[0, 0, 0, 0], [1, 0, 0, 5], [0, 0, -1, 2]], np.float32)
    depth = DepthModel(labels, planes).equirect_depth(16, 8)
    lam = (12 + 0.5) / 16 * 2 * np.pi - np.pi
    phi = np.pi / 2 - (3 + 0.5) / 8 * np.pi
    assert depth[3, 12] == pytest.approx(5 / (np.cos(phi) * np.sin(lam)), rel=1e-5)
    phi = np.pi / 2 - (7 + 0.5) / 8 * np.pi
    assert depth[7, 0] == pytest.approx(2 / -np.sin(phi), rel=1e-5)
    assert np.isnan(depth[0, 0])
