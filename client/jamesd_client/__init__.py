"""jamesd-client: talk to jamesd, the James arm's control daemon, over Zenoh — without the robot stack.

A vision process, a monitor or an operator's laptop needs only this distribution (eclipse-zenoh and msgpack)::

    pip install ./client

* :class:`ArmClient` — send targets and commands, read the state stream, :meth:`ArmClient.reach` a target;
* :mod:`jamesd_client.messages` — the message schemas of the contract (docs/zenoh.md), the one definition the
  daemon uses too;
* ``jamesd-target X Y Z`` and ``jamesd-ctl hold|resume|stop|status`` — the same from a shell.
"""

from jamesd_client.client import DEFAULT_CONNECT, ArmClient, UnreachableTarget, client_config
from jamesd_client.messages import MessageError, Target, decode_state, encode_command, encode_target

__version__ = "0.1.0"

__all__ = ["DEFAULT_CONNECT", "ArmClient", "MessageError", "Target", "UnreachableTarget", "__version__",
           "client_config", "decode_state", "encode_command", "encode_target"]
