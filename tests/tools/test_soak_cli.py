"""`hil soak` refuses what it cannot run in one line with status 2, before anything starts."""

from tools.cli import main


def test_a_bad_duration_or_a_scenario_that_is_not_a_track_is_a_usage_error(tmp_path, capsys):
    assert main(["soak", "--duration", "0", "-o", str(tmp_path)]) == 2
    assert "--duration 0 must be > 0" in capsys.readouterr().err
    assert main(["soak", "--scenario", "nominal", "--duration", "10", "-o", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip()
    assert "not a track" in err and len(err.splitlines()) == 1


def test_the_soak_writes_a_copy_of_the_track_with_its_duration(tmp_path):
    from plant.scenario import load_scenario
    from tools.soak import track_file
    path = track_file("track", 90.0, tmp_path)
    sc = load_scenario(path)
    assert sc.duration_s == 90.0 and sc.track == load_scenario("track").track
