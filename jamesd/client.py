"""The client moved to the jamesd-client distribution: :mod:`jamesd_client` (``client/``; ``pip install ./client``
is all a vision host needs). This name re-exports it for code written against ``jamesd.client``."""

from jamesd_client.client import DEFAULT_CONNECT, ArmClient, UnreachableTarget, client_config

__all__ = ["DEFAULT_CONNECT", "ArmClient", "UnreachableTarget", "client_config"]
