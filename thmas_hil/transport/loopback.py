"""Loopback addresses for runs that stay on this machine."""

import socket


def free_port() -> int:
    """A TCP port on 127.0.0.1 that is free now (the OS's pick; a race with other processes is
    possible but harmless here: opening the endpoint would fail loudly)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def zenoh_endpoint() -> str:
    """A fresh Zenoh TCP endpoint on 127.0.0.1."""
    return f"tcp/127.0.0.1:{free_port()}"
