"""Ctrl-C and SIGTERM on ``bofr`` (issue 15): sent to the whole process group at several
moments of a real run, they end it with exit 130 / 143 and one line on stderr, no
traceback, no process left, nothing half-written (no output folder, no temporary
folder beside it; an earlier output set stays whole)."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="process groups and /proc")

STOPPED = "bofr: stopped by {}: nothing was written"


def group_members(pgid: int) -> list[int]:
    """Live processes of process group ``pgid``."""
    out = []
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                fields = Path(f"/proc/{d}/stat").read_text().rsplit(")", 1)[1].split()
            except OSError:
                continue
            if int(fields[2]) == pgid and fields[0] != "Z":
                out.append(int(d))
    return out


def run_and_signal(tmp_path: Path, trigger: str, signals: list[tuple[float, int]], *extra: str,
                   out: Path | None = None) -> tuple[int, list[str], list[str]]:
    """Run ``bofr demo`` in its own process group; when a stderr line contains ``trigger``,
    send each signal (after its delay) to the whole group, as a terminal's Ctrl-C does.

    Returns the exit code, the stderr lines after the first signal, and every stderr line.
    """
    out = out or tmp_path / "out"
    cmd = [sys.executable, "-m", "bofr_core", "demo", "-o", str(out), "--evals", "30", "--workers", "2", *extra]
    env = {k: v for k, v in os.environ.items() if k != "DISPLAY"}  # the report renders offscreen: no X warnings
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=tmp_path,
                         start_new_session=True, env=env)
    lines: list[tuple[float, str]] = []
    reader = threading.Thread(target=lambda: lines.extend((time.monotonic(), ln.rstrip("\n")) for ln in p.stderr))
    reader.start()
    t0 = time.monotonic()
    while not any(trigger in ln for _, ln in lines):
        if p.poll() is not None or time.monotonic() - t0 > 90:
            p.kill()
            reader.join()
            pytest.fail(f"the run ended or stalled before {trigger!r}: " + "\n".join(ln for _, ln in lines))
        time.sleep(0.005)
    t_sig = time.monotonic()
    for delay, sig in signals:
        time.sleep(delay)
        os.killpg(p.pid, sig)
    try:
        rc = p.wait(timeout=60)
    except subprocess.TimeoutExpired:
        os.killpg(p.pid, signal.SIGKILL)
        p.wait()
        pytest.fail("the run hung after the signal")
    finally:
        reader.join()
    deadline = time.monotonic() + 5
    while group_members(p.pid) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert group_members(p.pid) == [], "processes left behind"
    return rc, [ln for t, ln in lines if t >= t_sig], [ln for _, ln in lines]


def assert_clean(tmp_path: Path, after: list[str]) -> None:
    assert len(after) == 1, after
    assert not any("Traceback" in ln or "NOMAD" in ln for ln in after)
    assert not (tmp_path / "out").exists()
    assert [n for n in os.listdir(tmp_path) if n.startswith(".")] == []


def test_ctrl_c_after_the_first_evaluation(tmp_path):
    rc, after, _ = run_and_signal(tmp_path, "evaluation 1 of", [(0.0, signal.SIGINT)])
    assert rc == 130 and after == [STOPPED.format("SIGINT (Ctrl-C)")]
    assert_clean(tmp_path, after)


def test_ctrl_c_during_the_alignment(tmp_path):
    rc, after, _ = run_and_signal(tmp_path, "align", [(0.0, signal.SIGINT)])
    assert rc == 130 and after == [STOPPED.format("SIGINT (Ctrl-C)")]
    assert_clean(tmp_path, after)


def test_ctrl_c_twice_stops_at_once(tmp_path):
    rc, after, _ = run_and_signal(tmp_path, "evaluation 1 of", [(0.0, signal.SIGINT), (0.2, signal.SIGINT)])
    assert rc == 130 and len(after) == 1 and after[0].startswith("bofr: stopped")
    assert_clean(tmp_path, after)


def test_sigterm(tmp_path):
    rc, after, _ = run_and_signal(tmp_path, "evaluation 2 of", [(0.0, signal.SIGTERM)])
    assert rc == 143 and after == [STOPPED.format("SIGTERM")]
    assert_clean(tmp_path, after)


def test_ctrl_c_while_the_outputs_are_written_keeps_the_old_set(tmp_path):
    """Stopped during the report (written with the results, as one unit): the previous set stays whole."""
    out = tmp_path / "out"
    out.mkdir()
    old = {"result.json": json.dumps({"old": True}), "registered.ply": "old", "members.npz": "old"}
    for name, text in old.items():
        (out / name).write_text(text)
    rc, after, _ = run_and_signal(tmp_path, "defects: done", [(0.3, signal.SIGINT)], "--report", "--evals", "2",
                                  out=out)
    assert rc == 130 and after == [STOPPED.format("SIGINT (Ctrl-C)")]
    assert {n: (out / n).read_text() for n in os.listdir(out)} == old
    assert [n for n in os.listdir(tmp_path) if n.startswith(".")] == []
