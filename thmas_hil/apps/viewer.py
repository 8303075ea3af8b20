"""A live Rerun viewer on loopback: the viewer binary started with ``--bind 127.0.0.1`` (never
``rr.serve_grpc`` or ``rr.spawn``, whose servers listen on every interface), usage analytics
off in its environment."""

import os
import subprocess
from pathlib import Path

import rerun_cli

from thmas_hil.errors import ThmasError
from thmas_hil.transport.loopback import free_port


def viewer_binary() -> Path:
    """The native ``rerun`` binary shipped in rerun-sdk (not the Python wrapper script, whose
    SIGTERM would orphan it)."""
    return Path(rerun_cli.__file__).with_name("rerun")


def spawn_viewer(port: int | None = None) -> tuple[subprocess.Popen[bytes], str]:
    """Start a viewer listening on 127.0.0.1; returns it and the URL to stream to."""
    if not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        raise ThmasError(
            "--viewer needs a display (neither DISPLAY nor WAYLAND_DISPLAY is set): open the "
            "recording afterwards with `rerun FILE`, or stream to a viewer elsewhere with "
            "--connect URL"
        )
    if port is None:
        port = free_port()
    env = os.environ | {"RERUN_ANALYTICS": "0"}
    proc = subprocess.Popen(
        [str(viewer_binary()), "--bind", "127.0.0.1", "--port", str(port)],
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )
    try:  # a viewer that cannot start (no GPU, no display server) says so at once
        proc.wait(1.0)
    except subprocess.TimeoutExpired:
        return proc, f"rerun+http://127.0.0.1:{port}/proxy"
    assert proc.stderr is not None
    why = proc.stderr.read().decode(errors="replace").strip().splitlines()
    raise ThmasError(f"the Rerun viewer exited at start: {why[-1] if why else proc.returncode}")
