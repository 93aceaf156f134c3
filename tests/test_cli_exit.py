"""cagegs_ns.cli._common.exit_now: a console command's quick exit keeps its output, threads,
atexit handlers and exit code; a host program (here pytest) gets an ordinary SystemExit."""

from __future__ import annotations

import subprocess
import sys
import textwrap

import pytest

SCRIPT = textwrap.dedent(
    """
    import atexit, sys, threading, time
    from pathlib import Path
    from cagegs_ns.cli._common import exit_now

    out = Path(sys.argv[1])


    class Teardown:
        def __del__(self, path=str(out / "teardown.txt"), _open=open):
            # runs only in the interpreter's teardown, which the quick exit skips
            with _open(path, "w") as f:
                f.write("ran")


    kept = Teardown()

    def worker():
        time.sleep(0.2)
        (out / "thread.txt").write_text("done")

    def entrypoint():
        atexit.register(lambda: (out / "atexit.txt").write_text("ran"))
        threading.Thread(target=worker).start()  # not a daemon: waited for
        sys.stdout.write("no newline at the end")  # still buffered when the process ends
        exit_now(7, main=entrypoint)

    entrypoint()
    """
)


def test_console_exit_keeps_output_threads_handlers_and_code(tmp_path):
    script = tmp_path / "cmd.py"
    script.write_text(SCRIPT)
    proc = subprocess.run(
        [sys.executable, str(script), str(tmp_path)], capture_output=True, text=True, timeout=120
    )
    assert proc.returncode == 7, proc.stderr
    assert proc.stdout == "no newline at the end"
    assert (tmp_path / "thread.txt").read_text() == "done"
    assert (tmp_path / "atexit.txt").read_text() == "ran"
    assert not (tmp_path / "teardown.txt").exists()


def test_same_script_tears_down_when_exiting_the_ordinary_way(tmp_path):
    """The check above is meaningful: without the quick exit the teardown does run."""
    script = tmp_path / "cmd.py"
    script.write_text(SCRIPT.replace("exit_now(7, main=entrypoint)", "sys.exit(7)"))
    proc = subprocess.run(
        [sys.executable, str(script), str(tmp_path)], capture_output=True, text=True, timeout=120
    )
    assert proc.returncode == 7, proc.stderr
    assert (tmp_path / "teardown.txt").read_text() == "ran"


def test_hosted_exit_is_an_ordinary_system_exit():
    from cagegs_ns.cli._common import exit_now

    def entrypoint():
        exit_now(3, main=entrypoint)  # pytest's __main__ does not run this entry point

    with pytest.raises(SystemExit) as info:
        entrypoint()
    assert info.value.code == 3
