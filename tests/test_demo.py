from perloc.cli import main


def test_demo_writes_views_and_depth(tmp_path, capsys):
    assert main(["demo", "-o", str(tmp_path)]) == 0
    views = sorted((tmp_path / "cutouts").glob("*_yaw*_pitch??.jpg"))
    assert len(views) == 24
    assert len(list((tmp_path / "cutouts").glob("*_depth.npy"))) == 24
    assert str(tmp_path) in capsys.readouterr().out
