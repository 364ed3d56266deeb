"""Keys on the command line (issue #12): bad key files are one line and status 2; keys stay out of
the repository and out of what the commands print."""

import subprocess
import sys

from dbc import secoc


def _run(*args, env=None):
    r = subprocess.run([sys.executable, "-m", *args], capture_output=True, text=True, timeout=120, env=env)
    return r.returncode, r.stdout, [line for line in r.stderr.strip().splitlines() if line]


def test_keygen_writes_a_key_and_never_prints_it(tmp_path):
    rc, out, err = _run("tools.cli", "keygen", str(tmp_path / "key"))
    assert rc == 0 and not err
    key = (tmp_path / "key").read_text().strip()
    assert len(bytes.fromhex(key)) == 16 and key not in out
    rc, _, err = _run("tools.cli", "keygen", str(tmp_path / "key"))
    assert rc == 2 and len(err) == 1 and "exists" in err[0]
    rc, _, err = _run("tools.cli", "keygen", str(secoc.REPO_ROOT / "dbc" / "key"))
    assert rc == 2 and len(err) == 1 and "inside the repository" in err[0]
    assert not (secoc.REPO_ROOT / "dbc" / "key").exists()


def test_a_bad_key_file_is_one_line_with_rc_2(tmp_path):
    (tmp_path / "bad").write_text("not hex")
    for cmd in (["ecu.cli", "run", "--bus", "virtual", "--key-file", str(tmp_path / "missing")],
                ["plant.cli", "run", "--bus", "virtual", "--lockstep", "--key-file", str(tmp_path / "bad")]):
        rc, _, err = _run(*cmd)
        assert rc == 2 and len(err) == 1 and "hil keygen" in err[0], (cmd, err)
