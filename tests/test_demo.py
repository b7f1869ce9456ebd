import cv2

from perloc.cli import main


def test_demo_crawls_a_place_over_loopback_and_cuts_views(tmp_path, capsys):
    assert main(["demo", "-o", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "http://127.0.0.1:" in out
    panoramas = sorted((tmp_path / "panoramas").glob("*.jpg"))
    assert len(panoramas) == 3  # one place, every capture date
    dates = {p.name[:7] for p in panoramas}
    assert len(dates) == 3
    views = sorted((tmp_path / "cutouts").glob("*_yaw*_pitch??.jpg"))
    assert len(views) == 3 * 24
    assert len(list((tmp_path / "cutouts").glob("*_depth.npy"))) == 3 * 24
    assert cv2.imread(str(views[0])).shape == (480, 640, 3)
    assert (tmp_path / "city" / "city.json").is_file()
