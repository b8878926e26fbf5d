"""progress: what compiled solvers print goes to stderr (or nowhere with --quiet), never stdout.

Run in a subprocess: the redirection works on file descriptors, which pytest's own capture
also replaces.
"""
import subprocess
import sys

import pytest

SCRIPT = """
import sys
import casadi as ca
from phev_ocp.progress import native_output_to_stderr, set_quiet
set_quiet(sys.argv[1] == "quiet")
x = ca.SX.sym("x", 2)
nlp = {"x": x, "f": (x[0] - 1.3) ** 2 + (x[1] - 0.4) ** 2, "g": x[0] + x[1]}
s = ca.nlpsol("s", "bonmin", nlp, {"discrete": [True, False], "print_time": False,
                                    "bonmin": {"print_level": 0, "algorithm": "B-BB"}})
with native_output_to_stderr():
    r = s(x0=[0, 0], lbg=-10, ubg=10)
print("x0 =", float(r["x"][0]), file=sys.stderr)
"""


@pytest.mark.parametrize("mode", ["verbose", "quiet"])
def test_bonmin_node_log_never_reaches_stdout(mode):
    p = subprocess.run([sys.executable, "-c", SCRIPT, mode], capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    assert p.stdout == ""
    assert "x0 = 1.0" in p.stderr  # the solve ran, and found the integer optimum
    # Bonmin logs every node NLP (NLP0014I) whatever its log-level options say
    assert ("NLP0014I" in p.stderr) == (mode == "verbose")
