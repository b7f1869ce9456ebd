"""``make demo``: the main job on the built-in synthetic world."""

from __future__ import annotations

from pathlib import Path

from perloc.collect.cutouts import write_cutouts
from perloc.collect.depth import encode_depth_payload
from perloc.io import atomic_write_text, write_image
from perloc.sim.render import render_panorama
from perloc.sim.street import street_scene


def run_demo(out: Path, seed: int = 0) -> list[Path]:
    """Render a synthetic street panorama with its depth payload, then cut its views."""
    out = Path(out)
    heading = 30.0
    scene = street_scene(seed)
    image, model = render_panorama(scene, (0.0, 0.0, 2.5), heading, 2048, 1024)
    pano = write_image(out / "panorama.jpg", image)
    payload = atomic_write_text(out / "panorama.depth.txt", encode_depth_payload(model))
    print(f"panorama:      {pano} (2048x1024, heading {heading} deg)")
    print(f"depth payload: {payload} ({model.planes.shape[0]} planes)")
    paths = write_cutouts(pano, heading, out / "cutouts", depth_payload=payload)
    n_views = sum(1 for p in paths if p.suffix == ".jpg" and "_depth" not in p.name)
    print(f"cut-outs:      {n_views} views with depth in {out / 'cutouts'}")
    return paths
