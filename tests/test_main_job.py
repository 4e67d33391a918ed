"""The README's main job, run exactly as the README writes it (only the output folder moved).

The first of the README's two set-up commands ends in ``marabunta swarm ...``: this reads
that command from the README, runs it as a user would, and checks what the README says a
user gets: every follower's H_i, the collective response near 0.6 with a verdict that the
run held its clock, the heading plot and ``response.json``.  A run on a machine too busy
for the speed-up must say so (``valid: false``, its problems named, exit 3) rather than
print a figure it cannot support.
"""

from __future__ import annotations

import json
import math
import re
import shlex
from pathlib import Path

import pytest
from conftest import run_cli

pytestmark = pytest.mark.slow

README = Path(__file__).resolve().parent.parent / "README.md"


def main_job_args() -> list[str]:
    """The arguments of the ``marabunta swarm`` that ends the README's first command."""
    text = README.read_text(encoding="utf-8")
    setup = text.split("## Set-up: two commands", 1)[1].split("<!-- test-command -->", 1)[0]
    lines = [ln for ln in setup.splitlines() if ln.startswith("python3 -m venv")]
    assert len(lines) == 1, lines
    swarm = lines[0].split("&&")[-1].strip()
    words = shlex.split(swarm)
    assert words[0].endswith("marabunta") and words[1] == "swarm", words
    return words[2:]


def test_the_readme_names_the_paper_experiment() -> None:
    args = main_job_args()
    # 11 robots, all-to-all (k = 10), a leader at 0.04 Hz: the paper's experiment
    for flag, value in (("--robots", "11"), ("--k", "10"), ("--frequency", "0.04")):
        assert args[args.index(flag) + 1] == value, args


def test_the_main_job_as_the_readme_writes_it(tmp_path: Path) -> None:
    args = main_job_args()
    out = tmp_path / "paper"
    args[args.index("--out") + 1] = str(out)
    proc = run_cli("swarm", *args, timeout=300)
    assert proc.returncode in (0, 3), proc.stderr
    result = json.loads((out / "response.json").read_text())
    assert (out / "headings.png").stat().st_size > 10_000
    # every follower's H_i is printed, and H²/N is (1/N) Σ H_i² of those (paper, Methods)
    h_i = {int(k): v for k, v in result["H_i"].items()}
    assert sorted(h_i) == list(range(1, 11))
    for rid, h in h_i.items():
        assert re.search(rf"^\s+{rid}\s+[+-]{abs(h):.3f}", proc.stdout, re.M), (rid, proc.stdout)
    assert math.isclose(result["H2_over_N"], sum(h * h for h in h_i.values()) / 10, abs_tol=1e-9)
    if proc.returncode == 3:
        # not valid: it says so, names what went wrong, and prints no bare figure
        assert result["valid"] is False and result["problems"], result
        assert "NOT VALID" in proc.stdout + proc.stderr
        return
    assert result["valid"] is True and result["problems"] == []
    assert "valid: the robots held their clock" in proc.stdout
    # the README: "a good result is H²/N ≈ 0.6" (docs/benchmarks.md: 0.61-0.62 idle)
    assert 0.55 <= result["H2_over_N"] <= 0.66, result["H2_over_N"]
