"""The build cache key covers what shapes the binary, and the artifacts stay out of the repo."""

from pathlib import Path

from ecu import codegen


def test_key_is_stable_and_per_controller():
    assert codegen.cache_key("planar") == codegen.cache_key("planar")
    assert codegen.cache_key("planar") != codegen.cache_key("nl-bicycle")


def test_key_follows_config_and_sources():
    names = {p.name for p in codegen.SOURCES + codegen.configs()}
    assert {"models.py", "ocp.py", "codegen_patch.py", "codegen_direct.py", "limits.py", "vehicle.toml", "controller.toml"} <= names


def test_cache_dir_env_override(monkeypatch, tmp_path):
    monkeypatch.setenv("HIL_CACHE_DIR", str(tmp_path))
    assert codegen.artifact_dir("planar").parent == tmp_path


def test_artifacts_outside_repo(controllers):
    repo = Path(__file__).resolve().parents[2]
    for c in controllers.values():
        assert repo not in c.so_path.resolve().parents


def test_prune_keeps_the_newest_builds_of_that_controller_only(monkeypatch, tmp_path):
    import os
    monkeypatch.setenv("HIL_CACHE_DIR", str(tmp_path))
    for i in range(5):
        for name in ("planar", "nl-bicycle"):
            d = tmp_path / f"{name}-{i:016x}"
            d.mkdir()
            (d / "meta.json").write_text("{}")
            os.utime(d / "meta.json", (1000 + i, 1000 + i))
    (tmp_path / "planar-half-written").mkdir()        # no meta.json: a build in progress, left alone
    removed = codegen.prune("planar", keep=3)
    assert sorted(d.name for d in removed) == [f"planar-{i:016x}" for i in (0, 1)]
    left = sorted(d.name for d in tmp_path.iterdir())
    assert [n for n in left if n.startswith("planar-0")] == [f"planar-{i:016x}" for i in (2, 3, 4)]
    assert sum(n.startswith("nl-bicycle-") for n in left) == 5
    assert "planar-half-written" in left


def test_a_build_leaves_casadi_and_its_blasfeo_out_of_the_building_process(tmp_path):
    """The C is generated in a child process: CasADi's HPIPM plugin, loaded in the builder, would bring
    the wheel's generic libblasfeo.so.0, and a solver loaded there afterwards would bind to it."""
    import os
    import subprocess
    import sys
    code = ("import sys; from ecu import codegen; so = codegen.build('lin-bicycle', progress=False); "
            "maps = open('/proc/self/maps').read(); "
            "print(so.exists(), 'casadi' in sys.modules, 'libcasadi' in maps, 'libblasfeo' in maps)")
    env = dict(os.environ, HIL_CACHE_DIR=str(tmp_path), HIL_BLASFEO="wheel")   # no download: the wheel's library
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=300,
                       cwd=Path(__file__).resolve().parents[2])
    assert r.returncode == 0, r.stderr[-2000:]
    assert r.stdout.split() == ["True", "False", "False", "False"]
