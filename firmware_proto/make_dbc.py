"""Generate ``james_mc.dbc`` (a DBC for cantools, SavvyCAN, ...) from the protocol tables ``james_mc.toml``.

Run from the repository root: ``python firmware_proto/make_dbc.py [--boards 11,12] > firmware_proto/james_mc.dbc``.
``tests/test_dbc.py`` checks that the committed file equals this script's output and that cantools decodes every
golden vector with it.

Per board ``b`` (default: James's arm boards 11 and 12) and the PC at address 0:

* ``CMD_b``   (0x00b): polling commands PC -> board, multiplexed on ``code`` = data[0] & 0x7F; ``axis`` = bit 7;
* ``REPLY_b`` (0x0b0): the board's replies, multiplexed the same way (data[0] is echoed);
* ``<TYPE>_b`` (0x1bT): the periodic broadcasts (POSITION, PID_VAL, STATUS, ...);
* ``BOOT_REQ_b`` (0x70b) / ``BOOT_REPLY_b`` (0x7b0): bootloader discovery and ping; ``BOOT_REQ_ALL`` (0x70F).

A DBC has one layout per identifier, so G1 and G2 are merged: where they differ the G2-only bytes are extra
signals (frames shorter than the message decode with ``allow_truncated=True``), ``reserved`` bytes are left out,
and a field with two widths (SET_VEL_SHIFT: G1 u8, G2 i16 — values 0..16) gets the narrower one.
"""

from __future__ import annotations

import argparse
import sys

from cantools.database.can import Database, Message, Node, Signal
from cantools.database.conversion import BaseConversion

from jamesd.can.tables import Layout, ProtocolTables, load_tables

_BITS = {"u8": (8, False), "i8": (8, True), "u16": (16, False), "i16": (16, True), "u32": (32, False),
         "i32": (32, True)}
GENS = ("g1", "g2")


def _fields(layouts: list[tuple[Layout, int]]) -> list[tuple[str, int, str]]:
    """Merge (layout, byte offset) pairs into (field, byte offset, type), skipping reserved bytes."""
    merged: dict[str, tuple[int, str]] = {}
    for layout, base in layouts:
        off = base
        for name, tp in zip(layout.fields, layout.types, strict=True):
            size = _BITS[tp][0] // 8
            if not name.startswith("reserved"):
                if name in merged:
                    o, t = merged[name]
                    if o != off:
                        raise ValueError(f"field {name} at byte {o} and {off}")
                    if _BITS[tp][0] < _BITS[t][0]:
                        merged[name] = (off, tp)
                else:
                    merged[name] = (off, tp)
            off += size
    return sorted(((n, o, t) for n, (o, t) in merged.items()), key=lambda x: x[1])


def _signal(name: str, byte: int, tp: str, mux: int | None = None, comment: str | None = None) -> Signal:
    bits, signed = _BITS[tp]
    return Signal(name, start=byte * 8, length=bits, byte_order="little_endian", is_signed=signed,
                  multiplexer_ids=None if mux is None else [mux], multiplexer_signal=None if mux is None else "code",
                  comment=comment)


def _polling(t: ProtocolTables, frame_id: int, name: str, reply: bool, sender: str) -> Message:
    codes: dict[int, str] = {}
    per_code: dict[int, list[tuple[Layout, int]]] = {}
    for g in GENS:
        for spec in t.generation(g).commands.values():
            layout = spec.reply if reply else spec.request
            if layout is None:
                continue
            codes[spec.code] = spec.name
            per_code.setdefault(spec.code, []).append((layout, 1))
    mux = Signal("code", start=0, length=7, byte_order="little_endian", is_multiplexer=True,
                 conversion=BaseConversion.factory(scale=1, offset=0, choices=dict(sorted(codes.items())),
                                                   is_float=False),
                 comment="data[0] & 0x7F: command code")
    signals = [mux, Signal("axis", start=7, length=1, byte_order="little_endian", comment="data[0] bit 7: axis 1")]
    for code in sorted(per_code):
        for field, off, tp in _fields(per_code[code]):
            signals.append(_signal(f"{codes[code]}_{field}", off, tp, mux=code))
    return Message(frame_id, name, 8, signals, senders=[sender], strict=True,
                   comment="replies to GET-type commands, data[0] echoed" if reply else "polling commands")


def build(boards: tuple[int, ...] = (11, 12), pc: int = 0) -> Database:
    """The DBC database for ``boards`` and the PC address ``pc``."""
    t = load_tables()
    messages: list[Message] = []
    for b in boards:
        node = f"BOARD_{b}"
        messages.append(_polling(t, (pc << 4) | b, f"CMD_{b}", reply=False, sender="PC"))
        messages.append(_polling(t, (b << 4) | pc, f"REPLY_{b}", reply=True, sender=node))
        btypes: dict[int, tuple[str, list[tuple[Layout, int]]]] = {}
        for g in GENS:
            for spec in t.generation(g).broadcasts.values():
                btypes.setdefault(spec.type, (spec.name, []))[1].append((spec.payload, 0))
        for btype, (bname, layouts) in sorted(btypes.items()):
            sigs = [_signal(f, o, tp) for f, o, tp in _fields(layouts)]
            messages.append(Message(0x100 | (b << 4) | btype, f"{bname}_{b}", 8, sigs, senders=[node],
                                    comment=f"periodic broadcast type {btype}, both axes of board {b}"))
        messages.append(Message(0x700 | (pc << 4) | b, f"BOOT_REQ_{b}", 8,
                                [_signal("command", 0, "u8", comment="0xFF discovery, 4 ping")], senders=["PC"]))
        disc = t.generation("g1").discovery_reply
        sigs = [_signal("command", 0, "u8")] + [_signal(f, o, tp) for f, o, tp in _fields([(disc, 1)])]
        messages.append(Message(0x700 | (b << 4) | pc, f"BOOT_REPLY_{b}", 8, sigs, senders=[node],
                                comment="discovery reply: 5 bytes G1/G2, 4 bytes G0"))
    messages.append(Message(0x700 | (pc << 4) | t.broadcast_address, "BOOT_REQ_ALL", 8,
                            [_signal("command", 0, "u8")], senders=["PC"]))
    nodes = [Node("PC")] + [Node(f"BOARD_{b}") for b in boards]
    return Database(messages=messages, nodes=nodes)


def dbc_text(boards: tuple[int, ...] = (11, 12), pc: int = 0) -> str:
    """The DBC file's text."""
    return build(boards, pc).as_dbc_string()


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--boards", default="11,12", help="comma-separated board addresses (default 11,12)")
    p.add_argument("--pc", type=int, default=0, help="the PC's CAN address (default 0)")
    a = p.parse_args(argv)
    sys.stdout.write(dbc_text(tuple(int(x) for x in a.boards.split(",")), a.pc))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
