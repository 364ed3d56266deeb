"""The build cache key covers what shapes the binary, and the artifacts stay out of the repo."""

from pathlib import Path

from ecu import codegen


def test_key_is_stable_and_per_controller():
    assert codegen.cache_key("planar") == codegen.cache_key("planar")
    assert codegen.cache_key("planar") != codegen.cache_key("nl-bicycle")


def test_key_follows_config_and_sources():
    names = {p.name for p in codegen.SOURCES + codegen.CONFIGS}
    assert {"models.py", "ocp.py", "codegen_patch.py", "limits.py", "vehicle.toml", "controller.toml"} <= names


def test_cache_dir_env_override(monkeypatch, tmp_path):
    monkeypatch.setenv("HIL_CACHE_DIR", str(tmp_path))
    assert codegen.artifact_dir("planar").parent == tmp_path


def test_artifacts_outside_repo(controllers):
    repo = Path(__file__).resolve().parents[2]
    for c in controllers.values():
        assert repo not in c.so_path.resolve().parents
