#!/usr/bin/env bash
# Mutation tests of the safety code (issue #11): mutmut mutates plant/gate.py, dbc/codec.py and
# dbc/e2e.py (config: [tool.mutmut] in pyproject.toml) and runs their unit tests against each
# mutant. The score counts the gate, the receive checks (dbc.codec.Receiver) and dbc/e2e.py;
# Contract loading and Packer in the same file are mutated too but not scored (not receive checks).
#   tools/mutation.sh            run (a few minutes on 2 cores), print the score and every survivor
set -euo pipefail
cd "$(dirname "$0")/.."
PY=.venv/bin/python
[ -x "$PY" ] || { echo "mutation.sh: no .venv; run tools/setup.sh first" >&2; exit 2; }
rm -rf mutants
.venv/bin/mutmut run > mutants.log 2>&1 || { tail -20 mutants.log >&2; exit 1; }
.venv/bin/mutmut results --all true > mutants.results 2>/dev/null
"$PY" - <<'PY'
import re, subprocess, sys
scored = re.compile(r"^(dbc\.codec\.xǁReceiverǁ|dbc\.e2e\.|plant\.gate\.)")
rows = [line.strip().rsplit(": ", 1) for line in open("mutants.results") if ": " in line]
rows = [(name, status) for name, status in rows if scored.match(name)]
killed = sum(status == "killed" for _, status in rows)
others = [(name, status) for name, status in rows if status != "killed"]
score = 100.0 * killed / len(rows) if rows else 0.0
print(f"mutation score (gate, receive checks, e2e): {killed}/{len(rows)} killed = {score:.1f} %")
for name, status in others:
    diff = subprocess.run([".venv/bin/mutmut", "show", name], capture_output=True, text=True).stdout
    change = [l for l in diff.splitlines() if l.startswith(("-    ", "+    ", "- ", "+ ")) and not l.startswith(("---", "+++"))]
    print(f"  {status:9} {name}\n      " + "\n      ".join(change))
sys.exit(0 if score >= 90.0 else 1)
PY
