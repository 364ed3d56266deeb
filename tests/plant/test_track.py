"""The track scenario: loading, its manoeuvres (alternating sides, stepping speed and mu), the
re-base of the plant's frame, and the one-line refusals."""

import pytest

from plant.params import load_vehicle_params
from plant.scenario import ScenarioError, load_scenario
from plant.track import Track, manoeuvre
from plant.vehicle import VehicleSim


def test_the_shipped_track_is_an_hour_of_alternating_lane_changes():
    sc = load_scenario("track")
    assert sc.duration_s == 3600.0 and sc.track.segment_length_m == 300.0
    sides = [manoeuvre(sc, j).ref_amplitude_m for j in range(4)]
    assert sides == [3.5, -3.5, 3.5, -3.5]
    speeds = {round(manoeuvre(sc, j).speed_set_mps * 3.6) for j in range(10)}
    assert speeds == {70, 75, 80, 85, 90}
    assert len({manoeuvre(sc, j).mu for j in range(14)}) >= 4
    info = sc.bus_info()
    assert info.duration_s == 3600.0                       # fits SCN_BRAKE.duration (plant run packs it)


def test_a_rebase_moves_the_pose_into_the_next_frame_and_steps_speed_and_mu():
    sc, params = load_scenario("track"), load_vehicle_params()
    track = Track(sc, params)
    sim = VehicleSim(params, track.scenario)
    sim.x_m, sim.y_m, sim.yaw_rad = 300.01, 3.49, 0.001
    assert track.due(sim.x_m)
    dx, dy = track.advance()
    sim.rebase(dx, dy, track.scenario)
    assert sim.x_m == pytest.approx(0.01) and sim.y_m == pytest.approx(-0.01) and sim.yaw_rad == 0.001
    assert sim.frame_seq == 1 and track.info().frame_seq == 1
    assert sim.speed_set_mps == pytest.approx(80 / 3.6) and track.info().mu_nominal == 1.0
    assert track.info().ref_amplitude_m == -3.5           # the next lane change is to the right
    assert sim.measurement().frame_seq == 1


def _variant(tmp_path, old, new):
    text = open(load_scenario("track").path).read()
    assert old in text
    path = tmp_path / "t.toml"
    path.write_text(text.replace(old, new))
    return path


def test_bad_track_tables_are_one_line_errors(tmp_path):
    with pytest.raises(ScenarioError, match="unknown key.*laps"):
        load_scenario(_variant(tmp_path, "segment_length_m = 300.0", "segment_length_m = 300.0\nlaps = 3"))
    with pytest.raises(ScenarioError, match="speeds_kph must be a non-empty list"):
        load_scenario(_variant(tmp_path, "speeds_kph = [90.0, 80.0, 70.0, 85.0, 75.0]", "speeds_kph = []"))


def test_a_single_manoeuvre_that_drives_past_the_pose_range_is_refused(tmp_path):
    text = open(load_scenario("nominal").path).read().replace("duration_s = 7.0", "duration_s = 90.0")
    path = tmp_path / "long.toml"
    path.write_text(text)
    with pytest.raises(ScenarioError, match="position range.*make it a track"):
        load_scenario(path)
