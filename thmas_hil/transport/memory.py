"""What a run would hold in memory, checked against this machine's before it is allocated:
a run too long for the memory it keeps is a one-line refusal with the numbers, not a
MemoryError (or the kernel's OOM killer) after start-up."""

import psutil

from thmas_hil.errors import ConfigError


def room_for(nbytes: float, what: str, key: str, hint: str) -> None:
    """Refuse (:class:`ConfigError` naming ``key``) what needs more than the memory this
    machine has available now."""
    available = psutil.virtual_memory().available
    if nbytes > available:
        raise ConfigError(
            f"{key}: {what} needs {nbytes / 1e9:.3g} GB, this machine has "
            f"{available / 1e9:.3g} GB available; {hint}",
            key=key,
        )
