"""benchmarks/scaling.py's measuring helpers: a child's CPU seconds and peak memory, and the fitted exponent."""
from __future__ import annotations

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.scaling import run_child, shown, slope  # noqa: E402


def test_slope_is_the_exponent_of_a_power_law():
    assert slope([64, 128, 256, 512], [3 * n ** 2 for n in (64, 128, 256, 512)]) == pytest.approx(2.0)
    assert slope([1, 10], [5.0, 5.0]) == pytest.approx(0.0)


def test_run_child_measures_the_childs_own_cpu_and_peak_memory(tmp_path):
    burn = "import time\nt = time.process_time()\nwhile time.process_time() - t < 0.3: pass"
    busy = run_child([sys.executable, "-c", burn], tmp_path / "busy.log")
    idle = run_child([sys.executable, "-c", "import time; time.sleep(0.3)"], tmp_path / "idle.log")
    assert busy["cpu"] >= 0.3 and idle["cpu"] < 0.25 and idle["wall"] >= 0.3   # CPU counts work, not waiting
    big = run_child([sys.executable, "-c", "b = bytearray(300 * 2**20); b[::4096] = b'x' * len(b[::4096])"],
                    tmp_path / "big.log")
    assert big["rss_mib"] > 300 > idle["rss_mib"]                           # this child's peak, not the earlier's


def test_run_child_stops_on_a_failing_command_with_its_output(tmp_path):
    with pytest.raises(SystemExit, match=r"(?s)failed \(3\).*boom"):
        run_child([sys.executable, "-c", "import sys; print('boom'); sys.exit(3)"], tmp_path / "f.log")


def test_commands_are_shown_as_a_reader_types_them():
    root = str(Path(__file__).resolve().parents[1])
    assert shown([sys.executable, f"{root}/benchmarks/scaling.py", "--code", root]) == \
        "python benchmarks/scaling.py --code ."
