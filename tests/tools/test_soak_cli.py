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


def test_a_campaign_run_of_a_track_keeps_its_track_table(tmp_path):
    """The campaign writes each run's scenario file from its spec (tools/runspec.py): a track's
    [track] table and lists survive, so a campaign can run a track of any length."""
    from plant.scenario import load_scenario
    from tools.runspec import make_spec, materialise
    spec = make_spec("track", "planar", {"duration_s": 7200.0})
    path, _ = materialise(spec, tmp_path)
    sc = load_scenario(path)
    assert sc.duration_s == 7200.0 and sc.track == load_scenario("track").track


def test_misses_are_attributed_to_the_minutes_the_host_stole_time_in():
    from tools.soak import _steal
    rows = [{"host_steal_ms": 0.0, "deadline_misses": 2}, {"host_steal_ms": 40.0, "deadline_misses": 3},
            {"host_steal_ms": 10.0, "deadline_misses": 0}]
    assert _steal(rows) == {"run": 50.0, "worst_minute": 40.0, "misses_in_steal_minutes": 3}
    assert _steal([{"host_steal_ms": None, "deadline_misses": 1}])["run"] is None
