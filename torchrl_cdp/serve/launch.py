"""Start the policy server's command line (``python -m torchrl_cdp.serve``) in a child process on loopback.

Example:
    >>> from torchrl_cdp.serve.launch import launch_server   # doctest: +SKIP
    >>> process, port = launch_server("policy.safetensors", "--deterministic")   # doctest: +SKIP
"""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

__all__ = ["launch_server"]

_READY = "torchrl_cdp.serve: listening on"


def launch_server(policy_path: str | os.PathLike, *extra_args: str, cwd: str | os.PathLike | None = None,
                  env: dict | None = None) -> tuple[subprocess.Popen, int]:
    """Run the server for ``policy_path`` on ``127.0.0.1`` with a free port, one torch thread and quiet
    logs (``extra_args`` add or override flags), wait for its ready line, and return ``(process, port)``.
    The caller terminates the process. SystemExit with the line it printed instead when it did not start."""
    command = [sys.executable, "-m", "torchrl_cdp.serve", "--policy", str(Path(policy_path)), "--host", "127.0.0.1",
               "--port", "0", "--num-threads", "1", "--log-every", "0", "--log-level", "WARNING", *extra_args]
    process = subprocess.Popen(command, stdout=subprocess.PIPE, text=True, cwd=cwd, env=env)
    line = process.stdout.readline()
    if not line.startswith(_READY):
        process.kill()
        raise SystemExit(f"the policy server did not start: {line!r}")
    return process, int(line.rsplit(":", 1)[1])
