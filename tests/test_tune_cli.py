"""``marabunta tune`` as a user runs it: on the shipped example config, which starts the
emulated firmware itself (``emulate: true``), through the real driver over a pty."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
import yaml
from conftest import base_config, run_cli, run_python
from heading_model import discrete_crossover

from marabunta import config
from marabunta.emulators.ebot import FirmwareOptions

EXAMPLE = Path(__file__).resolve().parent.parent / "marabunta" / "examples" / "ebot-emulated.yaml"


def _crossover_at(lag_ms: float) -> tuple[float, float]:
    """Ku and Tu of the emulator's loop (its documented d, T_s, τ_w) with the commands'
    measured lag after their samples on top: the sampled loop's closed-form crossover."""
    fw = FirmwareOptions()
    return discrete_crossover(fw.wheel_tau, fw.stream_period, fw.latency + lag_ms * 1e-3)


@pytest.mark.slow
def test_tune_the_example_twice_json_gains_file_backup(tmp_path: Path) -> None:
    cfg_path = tmp_path / "ebot-emulated.yaml"
    shutil.copy(EXAMPLE, cfg_path)
    original = cfg_path.read_bytes()
    gains = tmp_path / "ebot-gains.yaml"
    assert not gains.exists()

    proc = run_cli("tune", "--config", str(cfg_path), "--json", cwd=tmp_path, timeout=300)
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.splitlines()
    assert len(lines) == 1
    first = json.loads(lines[0])
    assert set(first) == {"Ku", "Tu", "Kp", "Ti", "Td"}
    written = yaml.safe_load(gains.read_text())
    lag = written["command_lag_ms"]  # the loop's delay beyond the firmware's, as measured
    assert 0 <= lag < 25, lag  # a busy machine answers late, but within half a sample
    ku, tu = _crossover_at(lag)
    # the bracketed estimate, in real time (docs/control.md): 0.6 % off this model idle,
    # 3.1 % beside two CPU hogs, whose scheduling jitter the sampled-loop model leaves out.
    # The 1 % bound and the check that the interpolation (not the relay's own cycle) gave
    # Ku are in test_tune_emulator, on a virtual clock, where no jitter enters
    assert first["Ku"] == pytest.approx(ku, rel=0.05)
    assert first["Tu"] == pytest.approx(tu, rel=0.02)
    assert written["bracketed_by"][0] == pytest.approx(written["relay_cycle"]["Tu"])
    assert written["Ku"] != written["relay_cycle"]["Ku"]  # the bracketed one was written
    assert first["Kp"] == pytest.approx(0.6 * first["Ku"])
    assert first["Ti"] == pytest.approx(first["Tu"] / 2)
    assert first["Td"] == pytest.approx(first["Tu"] / 8)
    assert written["kp"] == pytest.approx(first["Kp"], abs=1e-5)
    assert written["ti"] == pytest.approx(first["Ti"], abs=1e-5)
    assert written["td"] == pytest.approx(first["Td"], abs=1e-5)
    assert cfg_path.read_bytes() == original  # the user's commented config is untouched

    # the runtime's body reads these gains: the loader's options give them to EbotBody
    loaded = config.load(cfg_path)
    assert loaded.body_options.gains() == pytest.approx(
        (written["kp"], written["ti"], written["td"])
    )

    # a second run keeps the first gains file as .bak and prints the human report
    proc = run_cli("tune", "--config", str(cfg_path), cwd=tmp_path, timeout=300)
    assert proc.returncode == 0, proc.stderr
    backup = tmp_path / "ebot-gains.yaml.bak"
    assert yaml.safe_load(backup.read_text()) == written
    out = proc.stdout
    assert "Ku = " in out and "Tu = " in out and "Ziegler–Nichols PID: Kp = " in out
    assert "relay cycle: Ku = " in out and "interpolated between it" in out
    assert "ms (median) after their samples" in out
    assert "relay |" in out  # the sketch of the last cycles
    assert f"wrote {gains}" in out and "previous kept as ebot-gains.yaml.bak" in out
    second = yaml.safe_load(gains.read_text())
    assert second["Ku"] == pytest.approx(first["Ku"], rel=0.1)
    assert cfg_path.read_bytes() == original


@pytest.mark.offclock
def test_tune_needs_an_ebot_body_and_a_gains_file(write_config) -> None:
    sim = write_config(base_config(), "sim.yaml")
    proc = run_cli("tune", "--config", str(sim))
    assert proc.returncode == 2
    assert proc.stderr.count("\n") == 1 and "Traceback" not in proc.stderr
    assert "sim.yaml: body.backend: tune drives an ebot body, got 'sim'" in proc.stderr
    bare = write_config(
        base_config(body={"backend": "ebot", "settings": {"emulate": True}}), "bare.yaml"
    )
    proc = run_cli("tune", "--config", str(bare))
    assert proc.returncode == 2 and proc.stderr.count("\n") == 1
    assert "bare.yaml: body.settings.gains_file: must name the file tune writes" in proc.stderr


@pytest.mark.offclock
def test_a_body_registered_as_ebot_without_a_heading_loop_is_one_line(tmp_path: Path) -> None:
    """A plugin may register another class under ``ebot``; tune needs the heading loop
    (``pid``, ``turn``, ...) and says so instead of failing inside the experiment."""
    cfg_path = tmp_path / "ebot-emulated.yaml"
    shutil.copy(EXAMPLE, cfg_path)
    code = (
        "import sys\n"
        "from marabunta.body import registry\n"
        "from marabunta.body.base import Body\n"
        "from marabunta.body.ebot import EbotOptions\n"
        "from marabunta.cli import main\n"
        "class NoLoop(Body):\n"
        "    Options = EbotOptions\n"
        "    def pose(self): raise AssertionError('never read')\n"
        "    def command(self, heading, speed): raise AssertionError('never driven')\n"
        "    def stop(self): print('stopped', file=sys.stderr)\n"
        "registry.register('ebot', NoLoop)\n"
        f"sys.exit(main(['tune', '--config', {str(cfg_path)!r}]))\n"
    )
    proc = run_python(code)
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.splitlines()
    assert lines[0] == "stopped"  # the body was closed (stopped) before the error
    assert len(lines) == 2 and "Traceback" not in proc.stderr
    assert lines[1].endswith("body.backend: NoLoop has no heading loop to tune"), lines[1]
    assert str(cfg_path) in lines[1]


@pytest.mark.parametrize(
    ("args", "match"),
    [
        (["--amplitude", "0"], "--amplitude must be a positive turn rate"),
        (["--hysteresis", "-1"], "--hysteresis must be >= 0 degrees"),
        (["--cycles", "1"], "--cycles must be at least 2"),
        (["--max-time", "nan"], "--max-time must be positive"),
    ],
)
@pytest.mark.offclock
def test_bad_arguments_are_one_line(args: list[str], match: str) -> None:
    proc = run_cli("tune", "--config", str(EXAMPLE), *args)
    assert proc.returncode == 2
    assert proc.stderr.count("\n") == 1 and match in proc.stderr
