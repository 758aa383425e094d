"""benchmarks/scaling.py's measuring helpers: a child's CPU seconds and peak memory, and the fitted exponent."""
from __future__ import annotations

import json
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.scaling import run_child, shown, slope  # noqa: E402


def test_slope_is_the_exponent_of_a_power_law():
    assert slope([64, 128, 256, 512], [3 * n ** 2 for n in (64, 128, 256, 512)]) == pytest.approx(2.0)
    assert slope([1, 10], [5.0, 5.0]) == pytest.approx(0.0)


def test_run_child_measures_the_childs_own_cpu_and_peak_memory(tmp_path):
    """Measured from a small parent, as benchmarks/scaling.py is one: a child's ru_maxrss also counts the
    parent's pages it starts with, so the script keeps torch out of its own process."""
    code = textwrap.dedent(f"""
        import json, sys
        sys.path.insert(0, {str(ROOT)!r})
        from benchmarks.scaling import run_child
        burn = "import time\\nt = time.process_time()\\nwhile time.process_time() - t < 1.0: pass"
        big = "b = bytearray(300 * 2**20); b[::4096] = b'x' * len(b[::4096])"
        out = {{name: run_child([sys.executable, "-c", c], __import__("pathlib").Path({str(tmp_path)!r}) / name)
               for name, c in (("busy", burn), ("idle", "import time; time.sleep(1.0)"), ("big", big))}}
        print(json.dumps(out))
    """)
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr
    m = json.loads(run.stdout)
    busy, idle, big = m["busy"], m["idle"], m["big"]
    assert busy["cpu"] >= 1.0 and idle["wall"] >= 1.0                       # CPU counts work, not waiting:
    assert idle["cpu"] < busy["cpu"] - 0.5, (idle, busy)                     # the sleeper's is its start-up alone
    assert big["rss_mib"] > 300 > idle["rss_mib"], (big, idle)              # this child's peak, not the earlier's


def test_run_child_stops_on_a_failing_command_with_its_output(tmp_path):
    with pytest.raises(SystemExit, match=r"(?s)failed \(3\).*boom"):
        run_child([sys.executable, "-c", "import sys; print('boom'); sys.exit(3)"], tmp_path / "f.log")


def test_commands_are_shown_as_a_reader_types_them():
    root = str(Path(__file__).resolve().parents[1])
    assert shown([sys.executable, f"{root}/benchmarks/scaling.py", "--code", root]) == \
        "python benchmarks/scaling.py --code ."
