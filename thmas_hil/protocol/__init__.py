"""The CAN protocol: ``thmas.dbc`` is the single source of truth for every frame; this package
turns frames into typed objects and back and guards the receive path."""

from importlib import resources
from pathlib import Path


def dbc_path() -> Path:
    """Path of the installed ``thmas.dbc``."""
    return Path(str(resources.files(__package__).joinpath("thmas.dbc")))
