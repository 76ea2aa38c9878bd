import subprocess
import sys


def test_help_lists_subcommands():
    out = subprocess.run([sys.executable, "-m", "app", "--help"], capture_output=True, text=True, check=True).stdout
    for name in ("console", "bench", "demos", "train", "eval", "replay"):
        assert name in out


def test_unknown_benchmark_is_a_clear_error():
    r = subprocess.run([sys.executable, "-m", "app", "bench", "nope"], capture_output=True, text=True)
    assert r.returncode == 2
    assert "unknown benchmark 'nope'" in r.stderr
