"""Progress bars in log files: a line every half minute, not ten a second (`rice … > log`)."""

from __future__ import annotations

import io
import os
import subprocess
import sys

from rice_engine.commands import quiet_progress_when_logged


class _Tty(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_a_log_file_gets_a_quiet_bar_a_terminal_keeps_its_own(monkeypatch):
    monkeypatch.delenv("TQDM_MININTERVAL", raising=False)
    quiet_progress_when_logged(_Tty())

    assert "TQDM_MININTERVAL" not in os.environ
    quiet_progress_when_logged(io.StringIO())
    assert os.environ["TQDM_MININTERVAL"] == "30"
    monkeypatch.setenv("TQDM_MININTERVAL", "5")
    quiet_progress_when_logged(io.StringIO())
    assert os.environ["TQDM_MININTERVAL"] == "5"  # the caller's choice stays


def test_the_rice_command_writes_few_progress_updates_to_a_file(tmp_path):
    """A real process with stderr in a file, set up as ``rice``'s ``main`` does: a bar over 300
    steps of 5 ms writes its start and end, not the redraws it writes without the setting."""
    script = (
        "import sys, time\n"
        "from rice_engine import commands\n"
        "commands.quiet_progress_when_logged(sys.stderr)\n"
        "from tqdm import tqdm\n"
        "for _ in tqdm(range(300)):\n"
        "    time.sleep(0.005)\n"
    )
    log = tmp_path / "log"
    env = {k: v for k, v in os.environ.items() if k != "TQDM_MININTERVAL"}
    with open(log, "w") as f:
        subprocess.run([sys.executable, "-c", script], stderr=f, check=True, env=env, timeout=120)
    redraws = log.read_bytes().count(b"\r")
    assert redraws <= 3, redraws
    # the same loop with the default interval, for contrast: many redraws
    with open(log, "w") as f:
        subprocess.run([sys.executable, "-c", script.replace("commands.quiet_progress_when_logged(sys.stderr)\n", "")],
                       stderr=f, check=True, env=env, timeout=120)
    assert log.read_bytes().count(b"\r") > 10
