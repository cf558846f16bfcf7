"""The bench scripts are user-facing: a bad value is one line and exit 2, before any work, not a traceback."""

import subprocess
import sys
from pathlib import Path

import pytest

BENCH = Path(__file__).resolve().parents[1] / "bench"


@pytest.mark.parametrize("args, message", [
    (["build.py", "--cells", "0", "1", "1"], "body.cells[0]: must be an integer in [1, 100000], got 0"),
    (["build.py", "--levels", "9"], "levels: must be an integer in [0, 4], got 9"),
    (["paper_box.py", "--duration", "0"], "--duration: must be a number in (0, 1e7] (s), got 0.0"),
    (["realtime.py", "--duration", "-1"], "--duration: must be a number in (0, 1e7] (s), got -1.0"),
    (["local_push.py", "--duration", "nan"], "--duration: must be a number in (0, 1e7] (s), got nan"),
    (["inhomogeneous.py", "--replot", "nonexist.json"], "--replot nonexist.json: no such results file"),
    (["inhomogeneous.py", "--switching", "{bad"], "--switching must be a JSON mapping"),
    (["inhomogeneous.py", "--only", "bogus"], "--only: no body named bogus; the bodies: gradient"),
])
def test_a_bench_refuses_a_bad_value_in_one_line(args, message):
    """They gave tracebacks (InputError, ZeroDivisionError, JSONDecodeError) or ran on ([] for --only bogus)."""
    proc = subprocess.run([sys.executable, *args], cwd=BENCH, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2, (proc.returncode, proc.stdout[-500:], proc.stderr[-2000:])
    assert "Traceback" not in proc.stderr and message in proc.stderr.splitlines()[-1], proc.stderr
