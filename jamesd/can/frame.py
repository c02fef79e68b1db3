"""Frame: a :class:`can.Message` that is cheap to make and to deep-copy, for every frame jamesd sends.

python-can's ``virtual`` bus (``jamesd --virtual``, the tests, the emulator) deep-copies every sent frame once per
receiving bus object, and ``Message.__deepcopy__`` goes through ``Message.__init__``'s keyword arguments and
:func:`copy.deepcopy` of the data bytearray: about 13–23 µs a frame on the project's 2-vCPU VM. :class:`Frame` sets
the message's slots directly — the same fields python-can's own constructor and ``__deepcopy__`` set, and the copy
is a plain :class:`can.Message` with its own data bytearray — for about 3 µs. Other interfaces (SocketCAN,
udp_multicast, ...) serialise the frame inside ``send()`` and never copy it, so nothing changes for them.
``tests/test_frame.py`` checks every slot against python-can's constructor and copy (a field a newer python-can
adds fails it).
"""

from __future__ import annotations

import copy
from typing import Any

import can

_new_object = object.__new__  # a Message without running __init__: Frame sets every slot itself


class Frame(can.Message):
    """A :class:`can.Message` with a cheap constructor (:meth:`standard`) and a cheap, complete deep copy."""

    __slots__ = ()

    @classmethod
    def standard(cls, ident: int, data: bytes | bytearray) -> Frame:
        """``can.Message(arbitration_id=ident, data=data, is_extended_id=False)``: an 11-bit data frame."""
        m = _new_object(cls)
        m.timestamp = 0.0
        m.arbitration_id = ident
        m.is_extended_id = False
        m.is_remote_frame = False
        m.is_error_frame = False
        m.channel = None
        m.is_fd = False
        m.is_rx = True
        m.bitrate_switch = False
        m.error_state_indicator = False
        m.data = bytearray(data)
        m.dlc = len(data)
        return m

    def __deepcopy__(self, memo: dict[int, Any] | None) -> can.Message:
        m = _new_object(can.Message)
        m.timestamp = self.timestamp
        m.arbitration_id = self.arbitration_id
        m.is_extended_id = self.is_extended_id
        m.is_remote_frame = self.is_remote_frame
        m.is_error_frame = self.is_error_frame
        channel = self.channel
        m.channel = channel if channel is None or type(channel) is str else copy.deepcopy(channel, memo)
        m.is_fd = self.is_fd
        m.is_rx = self.is_rx
        m.bitrate_switch = self.bitrate_switch
        m.error_state_indicator = self.error_state_indicator
        m.data = bytearray(self.data)
        m.dlc = self.dlc
        return m
