"""The ECU's calibration and tuning files are read as strictly as the plant's parameters: an
unknown, missing, mistyped or non-finite key is one line naming the file and the key."""

import re
from pathlib import Path

import pytest

from ecu import calibration
from ecu.calibration import CalibrationError, load_tuning, load_vehicle


def test_the_shipped_calibrations_and_tuning_load():
    for name, path in calibration.CALIBRATIONS.items():
        assert load_vehicle(path).mass_kg > 0, name
    assert load_tuning().weights["y"] > 0


def _edited(tmp_path, source: Path, pattern: str, replacement: str) -> Path:
    text, n = re.subn(pattern, replacement, source.read_text(), count=1, flags=re.M)
    assert n == 1, pattern
    out = tmp_path / source.name
    out.write_text(text)
    return out


@pytest.mark.parametrize("pattern, replacement, message", [
    (r"^mass_kg = .*$", "mass_kg = 1400.0\nmass_kgs = 1.0", "unknown key(s) mass_kgs"),
    (r"^yaw_inertia_kgm2 = .*$", "", "lacks yaw_inertia_kgm2"),
    (r"^mass_kg = .*$", "mass_kg = nan", "not finite"),
    (r"^mass_kg = .*$", 'mass_kg = "heavy"', "is not a float"),
    (r"^\[brake\]", "[brakes]", "unknown section or key brakes"),
])
def test_a_bad_vehicle_file_is_refused_in_one_line(tmp_path, pattern, replacement, message):
    path = _edited(tmp_path, calibration.VEHICLE_FILE, pattern, replacement)
    with pytest.raises(CalibrationError) as err:
        load_vehicle(path)
    text = str(err.value)
    assert message in text and str(path) in text and "\n" not in text


@pytest.mark.parametrize("pattern, replacement, message", [
    (r"^psi = .*$", "", "[weights] lacks psi"),
    (r"^hpipm_iter_max = .*$", "hpipm_iter_max = 2.5", "is not a int"),
    (r"^l1 = .*$", "l1 = inf", "not finite"),
])
def test_a_bad_tuning_file_is_refused_in_one_line(tmp_path, pattern, replacement, message):
    path = _edited(tmp_path, calibration.CONTROLLER_FILE, pattern, replacement)
    with pytest.raises(CalibrationError, match=re.escape(message)):
        load_tuning(path)


def test_a_missing_file_says_so(tmp_path):
    with pytest.raises(CalibrationError, match="no such file"):
        load_vehicle(tmp_path / "nope.toml")
